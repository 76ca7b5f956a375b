"""Tests of the CAN protocol layer: wecs.dbc, E2E protection, codec, validator, bus load."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import wecs_service
from wecs_service.protocol import (
    COUNTER_MODULUS,
    CRC8_CHECK,
    DBC_PATH,
    DEFAULT_MAX_DELTA_COUNTER,
    FAULT_SIGNALS,
    Codec,
    ControllerId,
    CounterMonitor,
    CounterStatus,
    DecodedFrame,
    E2EState,
    EStopSource,
    Fault,
    FrameEncodeError,
    FrameValidator,
    ProtocolConfigError,
    Rejection,
    RejectReason,
    ServiceCommand,
    ServiceState,
    TxCounter,
    ValveMode,
    bus_load,
    crc8_sae_j1850,
    default_codec,
    fault_signals,
    faults_of,
    format_bus_load,
    frame_crc,
    worst_case_frame_bits,
)

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def codec() -> Codec:
    return default_codec()


def crc8_bitwise(data: bytes, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """Reference CRC-8 SAE J1850, bit by bit (independent of the table-driven one); the
    catalogue's init/xor-out 0xFF by default, E2E Profile 1's frame CRC with 0x00/0x00."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def with_crc(codec: Codec, name: str, data: bytes) -> bytes:
    """Return ``data`` with its byte 0 replaced by the right E2E CRC of message ``name``."""
    data_id = codec.data_id(name)
    assert data_id is not None
    return bytes((frame_crc(data_id, data),)) + data[1:]


def raw_frame(codec: Codec, name: str, raw: dict[str, int], counter: int = 0) -> bytes:
    """Pack raw (unscaled, unchecked) values through cantools and fix the CRC."""
    message = codec.message(name)
    values: dict[str, int] = {s.name: 0 for s in message.signals}
    values.update(raw)
    if codec.is_protected(name):
        values["Counter"] = counter
    data = message.encode(values, scaling=False, strict=False)
    return with_crc(codec, name, data) if codec.is_protected(name) else data


# -- CRC ------------------------------------------------------------------------------------


def test_crc8_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B == CRC8_CHECK
    assert crc8_bitwise(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"") == 0x00  # init 0xFF xor-out 0xFF


@given(st.binary(max_size=64))
def test_crc8_table_matches_bitwise(data: bytes) -> None:
    assert crc8_sae_j1850(data) == crc8_bitwise(data)
    assert crc8_sae_j1850(bytearray(data)) == crc8_sae_j1850(memoryview(data))


@given(st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=8))
def test_frame_crc_covers_data_id_low_high_then_payload(data_id: int, data: bytes) -> None:
    """E2E Profile 1: start value 0x00, no final XOR (tests/test_e2e_profile1.py checks
    the frames against the AUTOSAR oracle)."""
    expected = crc8_bitwise(bytes((data_id & 0xFF, data_id >> 8)) + data[1:], 0x00, 0x00)
    assert frame_crc(data_id, data) == expected


# -- DBC contract ---------------------------------------------------------------------------

EXPECTED_IDS = {
    "EStop": 0x010,
    "ValveCommand": 0x100,
    "MotorSpeeds": 0x110,
    "Attitude": 0x120,
    "LoadPressures": 0x130,
    "ServiceControl": 0x200,
    "ServiceStatus": 0x210,
}
EXPECTED_CYCLE_MS = {
    "EStop": 0,
    "ValveCommand": 1,
    "MotorSpeeds": 1,
    "Attitude": 5,
    "LoadPressures": 10,
    "ServiceControl": 0,
    "ServiceStatus": 100,
}
EXPECTED_DATA_IDS = {
    "EStop": 0x5701,
    "ValveCommand": 0x5702,
    "MotorSpeeds": 0x5703,
    "Attitude": 0x5704,
    "LoadPressures": 0x5705,
    "ServiceControl": 0x5706,
    "ServiceStatus": None,
}


def test_dbc_path_is_exported_and_exists() -> None:
    assert wecs_service.DBC_PATH == DBC_PATH
    assert isinstance(DBC_PATH, Path) and DBC_PATH.is_file()
    assert DBC_PATH.name == "wecs.dbc"


def test_messages_ids_cycle_times_and_data_ids(codec: Codec) -> None:
    assert {n: codec.frame_id(n) for n in codec.names} == EXPECTED_IDS
    assert {n: codec.cycle_time_ms(n) for n in codec.names} == EXPECTED_CYCLE_MS
    assert {n: codec.data_id(n) for n in codec.names} == EXPECTED_DATA_IDS
    assert codec.db.buses[0].baudrate == 1_000_000
    assert [node.name for node in codec.db.nodes] == ["WECS_Service", "WECS_Vehicle", "Host"]
    assert sorted(codec.message("EStop").senders) == ["Host", "WECS_Service", "WECS_Vehicle"]


def test_estop_has_the_lowest_id(codec: Codec) -> None:
    ids = sorted((m.frame_id, m.name) for m in codec.db.messages)
    assert ids[0] == (0x010, "EStop")
    assert len({i for i, _ in ids}) == len(ids)


def test_classic_frames_little_endian_e2e_layout(codec: Codec) -> None:
    for message in codec.db.messages:
        assert not message.is_extended_frame and message.frame_id <= 0x7FF
        assert message.length <= 8 and not message.is_fd
        assert all(s.byte_order == "little_endian" for s in message.signals)
        if message.name == "ServiceStatus":
            assert not codec.is_protected(message.name)
            continue
        assert codec.is_protected(message.name)
        crc = message.get_signal_by_name("Crc")
        counter = message.get_signal_by_name("Counter")
        assert (crc.start, crc.length) == (0, 8)
        assert (counter.start, counter.length) == (8, 4)


def test_every_message_and_signal_is_commented(codec: Codec) -> None:
    for message in codec.db.messages:
        assert message.comment, message.name
        for signal in message.signals:
            assert signal.comment, f"{message.name}.{signal.name}"


def test_required_resolutions_and_ranges(codec: Codec) -> None:
    def sig(msg: str, name: str) -> Any:
        return codec.message(msg).get_signal_by_name(name)

    for name in ("LeftSpeed", "RightSpeed"):
        s = sig("MotorSpeeds", name)
        assert s.is_signed and s.scale <= 0.001 and s.minimum <= -30 and s.maximum >= 30
        # 4096-count encoder: one count per 1 ms window is 1.53 rad/s; 1e-3 is far finer.
        assert s.scale < 2 * math.pi / 4096 / 1.0
    for name in ("LeftSpool", "RightSpool"):
        s = sig("ValveCommand", name)
        assert s.is_signed and s.scale <= 1e-4 and s.minimum == -1 and s.maximum == 1
    heading = sig("Attitude", "Heading")
    assert heading.scale <= 1e-4 and heading.minimum <= -3.2 and heading.maximum >= 3.2
    assert sig("Attitude", "YawRate").scale <= 1e-4
    for name in ("LeftPressure", "RightPressure"):
        s = sig("LoadPressures", name)
        assert s.is_signed and s.scale <= 0.01 and s.minimum <= -35 and s.maximum >= 35
    faults = [s for s in codec.message("ServiceStatus").signals if s.start >= 8]
    assert len(faults) == 16 and all(s.length == 1 for s in faults)  # the 16-bit word


@pytest.mark.parametrize(
    ("message", "signal", "enum_type"),
    [
        ("EStop", "Source", EStopSource),
        ("ValveCommand", "Mode", ValveMode),
        ("ServiceStatus", "State", ServiceState),
        ("ServiceStatus", "Controller", ControllerId),
        ("ServiceControl", "Controller", ControllerId),
        ("ServiceControl", "Command", ServiceCommand),
    ],
)
def test_enums_match_value_tables(
    codec: Codec, message: str, signal: str, enum_type: type[Any]
) -> None:
    choices: Any = codec.message(message).get_signal_by_name(signal).choices
    assert {int(k): str(v) for k, v in choices.items()} == {e.value: e.name for e in enum_type}


def test_fault_bits_are_named_one_bit_signals_of_the_dbc(codec: Codec) -> None:
    """Each Fault bit k is the one-bit signal FAULT_SIGNALS[fault] at frame bit 8 + k, value
    table 0 OK / 1 <fault name>, its comment naming the bit; nothing else from bit 8 on."""
    message = codec.message("ServiceStatus")
    assert len(FAULT_SIGNALS) == 16
    for fault, name in FAULT_SIGNALS.items():
        bit = fault.value.bit_length() - 1
        signal = message.get_signal_by_name(name)
        assert (signal.start, signal.length, signal.byte_order, signal.is_signed) == (
            8 + bit, 1, "little_endian", False)
        choices: Any = signal.choices
        assert {int(k): str(v) for k, v in choices.items()} == {0: "OK", 1: fault.name}
        assert f"bit {bit}, {fault.name}" in (signal.comment or "")
    assert {s.name for s in message.signals if s.start >= 8} == set(FAULT_SIGNALS.values())


def test_cantools_decodes_a_faults_frame_to_named_bits(codec: Codec) -> None:
    """cantools alone (the DBC, value tables decoded) names the active faults of a frame;
    the codec's fast path decodes the same bits, and faults_of gives the word back."""
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    word = Fault.SPEED_TIMEOUT | Fault.E2E_ERROR | Fault.ESTOP_OPERATOR | Fault.SENSOR_PLAUSIBILITY
    data = bytes((0x13,)) + int(word).to_bytes(2, "little")  # FAULT(3) | PID_TUNED(1) << 4
    named = db.decode_message("ServiceStatus", data)
    active = {str(v) for k, v in named.items() if k in FAULT_SIGNALS.values() and str(v) != "OK"}
    assert active == {"SPEED_TIMEOUT", "E2E_ERROR", "ESTOP_OPERATOR", "SENSOR_PLAUSIBILITY"}
    assert str(named["State"]) == "FAULT"
    assert codec.uses_fast_path("ServiceStatus")
    fast = codec.decode(codec.frame_id("ServiceStatus"), data)
    assert isinstance(fast, DecodedFrame)
    assert fast.signals == db.decode_message("ServiceStatus", data, decode_choices=False)
    assert faults_of(fast.signals) == word
    assert codec.encode("ServiceStatus", {"State": 3, "Controller": 1,
                                          **fault_signals(word)}) == data


def test_loading_a_dbc_that_breaks_the_e2e_layout_fails(tmp_path: Path) -> None:
    text = (
        DBC_PATH.read_text()
        .replace(
            ' SG_ Counter : 8|4@1+ (1,0) [0|14] "" WECS_Vehicle\n SG_ Mode',
            ' SG_ Counter : 14|2@1+ (1,0) [0|3] "" WECS_Vehicle\n SG_ Mode',
        )
        .replace("SG_ Mode : 12|2@1+", "SG_ Mode : 8|2@1+")
    )
    path = tmp_path / "bad.dbc"
    path.write_text(text)
    with pytest.raises(ProtocolConfigError, match="Counter"):
        Codec(path)


# -- golden bytes ---------------------------------------------------------------------------

# Hand-computed: raw = round(value / scale) in two's complement, little-endian, packed from the
# start bits of the DBC; byte 0 = the E2E Profile 1 CRC (CRC-8 SAE J1850, start 0x00, no final
# XOR) over (data ID low, data ID high, bytes 1..). The CRC bytes changed with the move to
# Profile 1 (they were the catalogue CRC's, init/xor-out 0xFF); every one of them equals the
# autosar-e2e oracle's ``e2e_p01_protect`` of the same bytes (tests/test_e2e_profile1.py).
GOLDEN: list[tuple[str, dict[str, float], int | None, bytes]] = [
    # byte 1 = Counter 5 | Active 1 << 4 | Source OPERATOR(3) << 5 = 0x75
    ("EStop", {"Active": 1, "Source": EStopSource.OPERATOR}, 5, bytes.fromhex("1875")),
    # byte 1 = Counter 7 | Mode 1 << 4; LeftSpool 0.5 -> 5000 = 0x1388; -0.25 -> -2500 = 0xF63C
    (
        "ValveCommand",
        {"Mode": ValveMode.ACTIVE, "LeftSpool": 0.5, "RightSpool": -0.25},
        7,
        bytes.fromhex("6e 17 8813 3cf6"),
    ),
    # 1.234 rad/s -> 1234 = 0x04D2; -0.5 rad/s -> -500 = 0xFE0C
    (
        "MotorSpeeds",
        {"LeftSpeed": 1.234, "RightSpeed": -0.5},
        3,
        bytes.fromhex("d9 03 d204 0cfe"),
    ),
    # Heading 3.1416 -> 31416 = 0x7AB8 at bit 12; YawRate 0.2 -> 2000 = 0x7D0 at bit 28;
    # Pitch 0.01 -> 20 at bit 42; Roll -0.02 -> -40 = 0x7D8 (11 bit) at bit 53:
    # byte1 = 0x9 | 0x8 << 4, byte2 = 0xAB, byte3 = 0x7 | 0x0 << 4, byte4 = 0x7D,
    # byte5 = 20 << 2 = 0x50, byte6 = 0x00, byte7 = 0x7D8 >> 3 = 0xFB
    (
        "Attitude",
        {"Heading": 3.1416, "YawRate": 0.2, "Pitch": 0.01, "Roll": -0.02},
        9,
        bytes.fromhex("df 89 ab 07 7d 50 00 fb"),
    ),
    # 12.34 MPa -> 1234 = 0x04D2; -3.5 MPa -> -350 = 0xFEA2
    (
        "LoadPressures",
        {"LeftPressure": 12.34, "RightPressure": -3.5},
        14,
        bytes.fromhex("f1 0e d204 a2fe"),
    ),
    # byte 1 = Counter 0 | SELECT_CONTROLLER(4) << 4; byte 2 = SMC_SO(3)
    (
        "ServiceControl",
        {"Command": ServiceCommand.SELECT_CONTROLLER, "Controller": ControllerId.SMC_SO},
        0,
        bytes.fromhex("56 40 03"),
    ),
    # no E2E: byte 0 = RUNNING(2) | SMC(2) << 4; Faults = bit 0 | bit 10 = 0x0401
    (
        "ServiceStatus",
        {
            "State": ServiceState.RUNNING,
            "Controller": ControllerId.SMC,
            **fault_signals(Fault.SPEED_TIMEOUT | Fault.ESTOP_HOST),
        },
        None,
        bytes.fromhex("22 0104"),
    ),
]


@pytest.mark.parametrize(("name", "signals", "counter", "expected"), GOLDEN)
def test_golden_bytes(
    codec: Codec, name: str, signals: dict[str, float], counter: int | None, expected: bytes
) -> None:
    data = codec.encode(name, signals, counter)
    assert data == expected
    if counter is not None:
        data_id = EXPECTED_DATA_IDS[name]
        assert data_id is not None
        assert expected[0] == crc8_bitwise(bytes((data_id & 0xFF, data_id >> 8)) + expected[1:],
                                           0x00, 0x00)
    result = codec.decode(EXPECTED_IDS[name], expected)
    assert isinstance(result, DecodedFrame)
    assert result.name == name and result.counter == counter
    assert result.signals.keys() == signals.keys()
    for key, value in signals.items():
        assert result.signals[key] == pytest.approx(float(value), abs=1e-9)


def test_all_messages_have_golden_bytes(codec: Codec) -> None:
    assert {g[0] for g in GOLDEN} == set(codec.names)


def test_enum_names_encode_like_numbers(codec: Codec) -> None:
    by_name = codec.encode("ValveCommand", {"Mode": "ACTIVE", "LeftSpool": 0, "RightSpool": 0}, 1)
    by_value = codec.encode("ValveCommand", {"Mode": 1, "LeftSpool": 0, "RightSpool": 0}, 1)
    assert by_name == by_value


# -- round trip -----------------------------------------------------------------------------


def _value_strategy(signal: Any) -> st.SearchStrategy[float]:
    if signal.choices:
        return st.sampled_from(sorted(int(k) for k in signal.choices))
    if signal.scale == 1 and signal.offset == 0:
        return st.integers(int(signal.minimum), int(signal.maximum))
    return st.floats(signal.minimum, signal.maximum, allow_nan=False, allow_infinity=False)


def _message_strategy() -> st.SearchStrategy[tuple[str, dict[str, float], int]]:
    codec = default_codec()

    def for_message(name: str) -> st.SearchStrategy[tuple[str, dict[str, float], int]]:
        message = codec.message(name)
        values = st.fixed_dictionaries(
            {s: _value_strategy(message.get_signal_by_name(s)) for s in codec.signal_names(name)}
        )
        return st.tuples(st.just(name), values, st.integers(0, COUNTER_MODULUS - 1))

    return st.sampled_from(codec.names).flatmap(for_message)


@SETTINGS
@given(_message_strategy())
def test_round_trip_within_one_scale_step(case: tuple[str, dict[str, float], int]) -> None:
    codec = default_codec()
    name, signals, counter = case
    data = codec.encode(name, signals, counter)
    assert len(data) == codec.message(name).length
    result = codec.decode(codec.frame_id(name), data)
    assert isinstance(result, DecodedFrame), result
    assert result.counter == (counter if codec.is_protected(name) else None)
    for key, value in signals.items():
        scale = codec.message(name).get_signal_by_name(key).scale
        assert abs(result.signals[key] - value) <= scale * (0.5 + 1e-6), key


@SETTINGS
@given(
    st.floats(-1.2, 1.2) | st.sampled_from([math.nan, math.inf, -math.inf, 1.0, -1.0]),
    st.floats(-1.2, 1.2),
    st.integers(0, 2),
)
def test_encode_range_check_agrees_with_cantools_strict(
    left: float, right: float, mode: int
) -> None:
    codec = default_codec()
    signals = {"Mode": mode, "LeftSpool": left, "RightSpool": right}
    try:
        reference = codec.message("ValveCommand").encode(
            {**signals, "Crc": 0, "Counter": 4}, strict=True
        )
    except Exception:  # noqa: BLE001 - any cantools refusal
        reference = None
    if reference is None:
        with pytest.raises(FrameEncodeError):
            codec.encode("ValveCommand", signals, 4)
    else:
        assert codec.encode("ValveCommand", signals, 4)[1:] == reference[1:]


# -- fuzzing the decoder --------------------------------------------------------------------


def _assert_accepted_frame_is_valid(codec: Codec, arbitration_id: int, data: bytes) -> None:
    name = codec.name_of(arbitration_id)
    assert name is not None
    message: Any = codec.message(name)
    assert len(data) == message.length
    if codec.is_protected(name):
        assert data[0] == frame_crc(codec.data_id(name) or 0, data)
    raw = message.decode(data, decode_choices=False)
    for signal in message.signals:
        assert signal.minimum - 1e-9 <= raw[signal.name] <= signal.maximum + 1e-9


@SETTINGS
@given(
    st.integers(-10, 0x800) | st.sampled_from(sorted(EXPECTED_IDS.values())),
    st.binary(max_size=8),
)
def test_decode_never_raises_on_random_frames(arbitration_id: int, data: bytes) -> None:
    codec = default_codec()
    result = codec.decode(arbitration_id, data)
    assert isinstance(result, DecodedFrame | Rejection)
    if isinstance(result, DecodedFrame):
        _assert_accepted_frame_is_valid(codec, arbitration_id, data)


@SETTINGS
@given(st.sampled_from(sorted(EXPECTED_IDS.values())), st.data())
def test_decode_accepts_random_payload_with_right_crc_iff_in_range(
    arbitration_id: int, draw: st.DataObject
) -> None:
    codec = default_codec()
    name = codec.name_of(arbitration_id)
    assert name is not None
    message: Any = codec.message(name)
    data = draw.draw(st.binary(min_size=message.length, max_size=message.length))
    if codec.is_protected(name):
        data = with_crc(codec, name, data)
        if data[1] & 0x0F == 15:  # not a Profile 1 counter: rejected before the values
            assert _reason(codec.decode(arbitration_id, data)) is RejectReason.BAD_COUNTER
            return
    raw = message.decode(data, decode_choices=False)
    in_range = all(
        s.minimum - 1e-9 <= raw[s.name] <= s.maximum + 1e-9
        and (not s.choices or raw[s.name] in s.choices)
        for s in message.signals
    )
    result = codec.decode(arbitration_id, data)
    assert isinstance(result, DecodedFrame) == in_range
    if not in_range:
        assert isinstance(result, Rejection) and result.reason is RejectReason.OUT_OF_RANGE


@pytest.mark.parametrize("bad", [None, "text", 3.5, [1, 2, 300], object()])
def test_decode_never_raises_on_bad_input_types(codec: Codec, bad: Any) -> None:
    result = codec.decode(0x110, bad)
    assert isinstance(result, Rejection)
    assert result.reason in (RejectReason.DECODE_ERROR, RejectReason.BAD_DLC)
    unhashable = codec.decode([1], b"")  # type: ignore[arg-type]
    assert isinstance(unhashable, Rejection) and unhashable.reason is RejectReason.DECODE_ERROR


# -- every rejection reason -----------------------------------------------------------------


def _reason(result: DecodedFrame | Rejection) -> RejectReason | None:
    return result.reason if isinstance(result, Rejection) else None


def test_reject_unknown_id(codec: Codec) -> None:
    assert _reason(codec.decode(0x7FF, b"\x00" * 8)) is RejectReason.UNKNOWN_ID
    assert _reason(codec.decode(0x111, b"\x00" * 6)) is RejectReason.UNKNOWN_ID


def test_reject_bad_dlc(codec: Codec) -> None:
    good = codec.encode("MotorSpeeds", {"LeftSpeed": 1.0, "RightSpeed": 1.0}, 0)
    assert _reason(codec.decode(0x110, good[:-1])) is RejectReason.BAD_DLC
    assert _reason(codec.decode(0x110, good + b"\x00")) is RejectReason.BAD_DLC
    assert _reason(codec.decode(0x110, b"")) is RejectReason.BAD_DLC


def test_reject_bad_crc(codec: Codec) -> None:
    good = codec.encode("MotorSpeeds", {"LeftSpeed": 1.0, "RightSpeed": 1.0}, 0)
    for index in range(len(good)):
        for bit in range(8):
            corrupted = bytearray(good)
            corrupted[index] ^= 1 << bit
            assert _reason(codec.decode(0x110, corrupted)) is RejectReason.BAD_CRC
    # Same payload, other message's data ID (ValveCommand also has DLC 6): CRC fails.
    assert _reason(codec.decode(0x100, good)) is RejectReason.BAD_CRC


def test_reject_out_of_range(codec: Codec) -> None:
    too_fast = raw_frame(codec, "MotorSpeeds", {"LeftSpeed": 30_001})  # 30.001 rad/s > 30
    result = codec.decode(0x110, too_fast)
    assert isinstance(result, Rejection) and result.reason is RejectReason.OUT_OF_RANGE
    assert "LeftSpeed" in result.detail and result.counter == 0
    state = raw_frame(codec, "ServiceStatus", {"State": 5})  # not in the value table
    assert _reason(codec.decode(0x210, state)) is RejectReason.OUT_OF_RANGE
    command = raw_frame(codec, "ServiceControl", {"Command": 0})
    assert _reason(codec.decode(0x200, command)) is RejectReason.OUT_OF_RANGE
    spool = raw_frame(codec, "ValveCommand", {"LeftSpool": -10_001})
    assert _reason(codec.decode(0x100, spool)) is RejectReason.OUT_OF_RANGE


FLOAT_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 32 Float: 6 A
 SG_ Crc : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Value : 16|32@1- (1,0) [-100|100] "m" B
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "E2EDataID" BO_ 32 4660;
SIG_VALTYPE_ 32 Value : 1;
"""


def test_reject_not_finite_float_signal(tmp_path: Path) -> None:
    path = tmp_path / "float.dbc"
    path.write_text(FLOAT_DBC)
    float_codec = Codec(path)
    good = float_codec.encode("Float", {"Value": 1.5}, 2)
    assert isinstance(float_codec.decode(32, good), DecodedFrame)
    with pytest.raises(FrameEncodeError):
        float_codec.encode("Float", {"Value": math.nan}, 2)
    message = float_codec.message("Float")
    for bad in (math.nan, math.inf, -math.inf):
        data = message.encode({"Crc": 0, "Counter": 2, "Value": bad}, strict=False)
        data = bytes((frame_crc(4660, data),)) + data[1:]
        assert _reason(float_codec.decode(32, data)) is RejectReason.NOT_FINITE
    data = message.encode({"Crc": 0, "Counter": 2, "Value": 101.0}, strict=False)
    data = bytes((frame_crc(4660, data),)) + data[1:]
    assert _reason(float_codec.decode(32, data)) is RejectReason.OUT_OF_RANGE


def test_reject_bad_frame_types(codec: Codec) -> None:
    data = codec.encode("MotorSpeeds", {"LeftSpeed": 0.0, "RightSpeed": 0.0}, 0)
    good = can.Message(arbitration_id=0x110, is_extended_id=False, data=data)
    assert isinstance(codec.decode_message(good), DecodedFrame)
    for msg in (
        can.Message(arbitration_id=0x110, is_extended_id=True, data=data),
        can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(arbitration_id=0x110, is_extended_id=False, is_error_frame=True),
        can.Message(arbitration_id=0x110, is_extended_id=False, is_fd=True, data=data),
    ):
        assert _reason(codec.decode_message(msg)) is RejectReason.BAD_FRAME


def test_reject_repeated_and_jumping_counter(codec: Codec) -> None:
    """Default max_delta_counter 2: one lost frame is OK_SOME_LOST (accepted), two lost are
    WRONG_SEQUENCE (rejected, resynced); each frame is counted in its E2E state."""
    rx = FrameValidator(codec)
    assert rx.max_delta_counter == DEFAULT_MAX_DELTA_COUNTER == 2

    def frame(counter: int) -> bytes:
        return codec.encode("MotorSpeeds", {"LeftSpeed": 0.5, "RightSpeed": 0.5}, counter)

    assert isinstance(rx.validate(0x110, frame(3)), DecodedFrame)
    assert _reason(rx.validate(0x110, frame(3))) is RejectReason.REPEATED_COUNTER
    assert isinstance(rx.validate(0x110, frame(4)), DecodedFrame)
    assert isinstance(rx.validate(0x110, frame(6)), DecodedFrame)  # 5 lost: the next is used
    assert _reason(rx.validate(0x110, frame(9))) is RejectReason.COUNTER_JUMP  # 7, 8 lost
    assert isinstance(rx.validate(0x110, frame(10)), DecodedFrame)  # resynced on 9
    stats = rx.stats["MotorSpeeds"]
    assert (stats.received, stats.accepted, stats.rejected_total, stats.lost) == (6, 4, 2, 1)
    assert stats.rejected == {RejectReason.REPEATED_COUNTER: 1, RejectReason.COUNTER_JUMP: 1}
    assert stats.e2e_counts() == {"ok": 3, "ok_some_lost": 1, "repeated": 1,
                                  "wrong_sequence": 1, "error": 0}
    strict = FrameValidator(codec, max_delta_counter=1)
    assert isinstance(strict.validate(0x110, frame(0)), DecodedFrame)
    assert _reason(strict.validate(0x110, frame(2))) is RejectReason.COUNTER_JUMP


def test_counter_15_and_crc_errors_count_as_e2e_error(codec: Codec) -> None:
    """A CRC-valid frame with counter 15 (never sent in Profile 1) is BAD_COUNTER, an E2E
    ERROR like a bad CRC or DLC; the sequence goes on from the last good counter."""
    rx = FrameValidator(codec)
    assert isinstance(rx.validate(0x110, raw_frame(codec, "MotorSpeeds", {}, 14)), DecodedFrame)
    fifteen = raw_frame(codec, "MotorSpeeds", {}, 15)
    assert _reason(codec.decode(0x110, fifteen)) is RejectReason.BAD_COUNTER
    assert _reason(rx.validate(0x110, fifteen)) is RejectReason.BAD_COUNTER
    bad_crc = bytes((fifteen[0] ^ 1,)) + fifteen[1:]
    assert _reason(rx.validate(0x110, bad_crc)) is RejectReason.BAD_CRC
    assert _reason(rx.validate(0x110, fifteen[:-1])) is RejectReason.BAD_DLC
    assert isinstance(rx.validate(0x110, raw_frame(codec, "MotorSpeeds", {}, 0)), DecodedFrame)
    stats = rx.stats["MotorSpeeds"]
    assert stats.e2e_counts() == {"ok": 2, "ok_some_lost": 0, "repeated": 0,
                                  "wrong_sequence": 0, "error": 3}
    assert stats.as_dict()["e2e_error"] == 3 and stats.as_dict()["rejected_bad_counter"] == 1
    assert rx.stats["ServiceStatus"].e2e == {} and "ServiceStatus" not in rx.protected


def test_every_reason_is_exercised() -> None:
    # The tests above trigger each of these on purpose; keep this list complete.
    exercised = {
        RejectReason.UNKNOWN_ID,
        RejectReason.BAD_FRAME,
        RejectReason.BAD_DLC,
        RejectReason.BAD_CRC,
        RejectReason.BAD_COUNTER,
        RejectReason.OUT_OF_RANGE,
        RejectReason.NOT_FINITE,
        RejectReason.REPEATED_COUNTER,
        RejectReason.COUNTER_JUMP,
        RejectReason.DECODE_ERROR,
    }
    assert exercised == set(RejectReason)


# -- encode errors --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "signals", "counter", "match"),
    [
        ("ValveCommand", {"Mode": 1, "LeftSpool": 1.01, "RightSpool": 0.0}, 0, "LeftSpool"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": math.nan, "RightSpool": 0.0}, 0, "nan"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": math.inf, "RightSpool": 0.0}, 0, "inf"),
        ("ValveCommand", {"Mode": 2, "LeftSpool": 0.0, "RightSpool": 0.0}, 0, "Mode"),
        ("ValveCommand", {"Mode": "FAST", "LeftSpool": 0.0, "RightSpool": 0.0}, 0, "FAST"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0.0}, 0, "missing"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0, "RightSpool": 0, "X": 1}, 0, "unexpected"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0, "RightSpool": 0, "Counter": 1}, 0, "Crc"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0.0, "RightSpool": 0.0}, 16, "counter"),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0.0, "RightSpool": 0.0}, None, "counter"),
        ("MotorSpeeds", {"LeftSpeed": -30.5, "RightSpeed": 0.0}, 0, "rad/s"),
        ("Attitude", {"Heading": 3.3, "YawRate": 0, "Pitch": 0, "Roll": 0}, 0, "Heading"),
        ("NoSuchMessage", {}, 0, "unknown message"),
    ],
)
def test_encode_errors_are_clear(
    codec: Codec, name: str, signals: dict[str, Any], counter: int | None, match: str
) -> None:
    with pytest.raises(FrameEncodeError, match=match):
        codec.encode(name, signals, counter)


def test_encode_message_builds_classic_can_message(codec: Codec) -> None:
    msg = codec.encode_message(
        "ValveCommand", {"Mode": 0, "LeftSpool": 0.0, "RightSpool": 0.0}, 1, timestamp=2.5
    )
    assert msg.arbitration_id == 0x100 and not msg.is_extended_id and msg.dlc == 6
    assert msg.timestamp == 2.5
    assert isinstance(FrameValidator(codec).validate_message(msg), DecodedFrame)


# -- counter monitor ------------------------------------------------------------------------


def test_counter_monitor_default_semantics() -> None:
    """Profile 1 counter 0..14 (delta mod 15), default max_delta 2."""
    monitor = CounterMonitor()
    assert monitor.max_delta == 2
    assert monitor.check(13) is CounterStatus.INITIAL  # first frame accepted
    assert monitor.check(14) is CounterStatus.OK
    assert monitor.check(0) is CounterStatus.OK  # wrap 14 -> 0
    assert monitor.check(0) is CounterStatus.REPEATED
    assert monitor.last == 0
    assert monitor.check(2) is CounterStatus.OK_SOME_LOST  # one lost frame: accepted
    assert monitor.lost == 1
    assert monitor.check(5) is CounterStatus.WRONG_SEQUENCE  # two lost: rejected
    assert monitor.check(6) is CounterStatus.OK  # resynced on 5
    assert monitor.check(5) is CounterStatus.WRONG_SEQUENCE  # going back is a jump of 14
    assert monitor.check(14) is CounterStatus.WRONG_SEQUENCE  # 5 -> 14: delta 9
    assert monitor.check(1) is CounterStatus.OK_SOME_LOST  # 14 -> 1 over the wrap: delta 2
    monitor.resync()
    assert monitor.check(9) is CounterStatus.INITIAL
    assert monitor.lost == 2
    assert all(s.accepted for s in (CounterStatus.INITIAL, CounterStatus.OK,
                                    CounterStatus.OK_SOME_LOST))
    assert not CounterStatus.REPEATED.accepted and not CounterStatus.WRONG_SEQUENCE.accepted
    assert CounterStatus.INITIAL.state is E2EState.OK
    assert CounterStatus.WRONG_SEQUENCE.state is E2EState.WRONG_SEQUENCE


def test_counter_monitor_max_delta_counts_lost_frames() -> None:
    monitor = CounterMonitor(max_delta=3)
    assert monitor.check(0) is CounterStatus.INITIAL
    assert monitor.check(3) is CounterStatus.OK_SOME_LOST  # two lost
    assert monitor.check(4) is CounterStatus.OK
    assert monitor.check(8) is CounterStatus.WRONG_SEQUENCE
    assert monitor.lost == 2
    one = CounterMonitor(max_delta=1)
    assert one.check(0) is CounterStatus.INITIAL
    assert one.check(2) is CounterStatus.WRONG_SEQUENCE


@pytest.mark.parametrize("max_delta", [0, 15, 16, -1])
def test_counter_monitor_rejects_bad_configuration(max_delta: int) -> None:
    with pytest.raises(ValueError):
        CounterMonitor(max_delta)
    with pytest.raises(ValueError):
        CounterMonitor().check(15)


@given(st.integers(0, COUNTER_MODULUS - 1), st.integers(1, 200))
def test_consecutive_counters_are_always_accepted(start: int, count: int) -> None:
    tx = TxCounter(start)
    monitor = CounterMonitor()
    assert all(monitor.check(tx.next()).accepted for _ in range(count))
    assert monitor.lost == 0


def test_tx_counter_wraps() -> None:
    tx = TxCounter(13)
    assert [tx.next() for _ in range(4)] == [13, 14, 0, 1]
    with pytest.raises(ValueError):
        TxCounter(15)


# -- validator ------------------------------------------------------------------------------


def test_validator_counts_and_follows_sequence_through_bad_values(codec: Codec) -> None:
    rx = FrameValidator(codec)
    ok = {"LeftSpeed": 1.0, "RightSpeed": 1.0}
    assert isinstance(rx.validate(0x110, codec.encode("MotorSpeeds", ok, 0)), DecodedFrame)
    bad_value = raw_frame(codec, "MotorSpeeds", {"LeftSpeed": 31_000}, counter=1)
    assert _reason(rx.validate(0x110, bad_value)) is RejectReason.OUT_OF_RANGE
    # The out-of-range frame had a valid CRC: its counter was followed, 2 is not a jump.
    assert isinstance(rx.validate(0x110, codec.encode("MotorSpeeds", ok, 2)), DecodedFrame)
    assert _reason(rx.validate(0x999, b"")) is RejectReason.UNKNOWN_ID
    assert rx.unknown.rejected == {RejectReason.UNKNOWN_ID: 1}
    flat = rx.stats["MotorSpeeds"].as_dict()
    assert flat["received"] == 3 and flat["accepted"] == 2 and flat["rejected_out_of_range"] == 1
    rx.reset_stats()
    assert rx.stats["MotorSpeeds"].received == 0 and rx.unknown.received == 0


def test_validator_follows_estop_counter_per_source(codec: Codec) -> None:
    rx = FrameValidator(codec)

    def estop(source: EStopSource, counter: int) -> DecodedFrame | Rejection:
        return rx.validate(0x010, codec.encode("EStop", {"Active": 1, "Source": source}, counter))

    assert isinstance(estop(EStopSource.HOST, 0), DecodedFrame)
    assert isinstance(estop(EStopSource.VEHICLE, 9), DecodedFrame)  # own sequence
    assert isinstance(estop(EStopSource.HOST, 1), DecodedFrame)
    assert isinstance(estop(EStopSource.VEHICLE, 10), DecodedFrame)
    assert _reason(estop(EStopSource.VEHICLE, 10)) is RejectReason.REPEATED_COUNTER


def test_validator_resync_and_max_delta(codec: Codec) -> None:
    rx = FrameValidator(codec, max_delta_counter=2)

    def frame(counter: int) -> bytes:
        return codec.encode("LoadPressures", {"LeftPressure": 1, "RightPressure": 2}, counter)

    assert isinstance(rx.validate(0x130, frame(0)), DecodedFrame)
    assert isinstance(rx.validate(0x130, frame(2)), DecodedFrame)  # one lost, accepted
    assert rx.stats["LoadPressures"].lost == 1
    rx.resync("LoadPressures")
    assert isinstance(rx.validate(0x130, frame(12)), DecodedFrame)  # accepted after resync
    with pytest.raises(ValueError):
        FrameValidator(codec, max_delta_counter=0)


# -- bus load -------------------------------------------------------------------------------


def test_worst_case_frame_bits_formula() -> None:
    # 47 + 8n + floor((34 + 8n - 1) / 4), Davis et al. 2007, 11-bit identifiers
    expected = [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert [worst_case_frame_bits(n) for n in range(9)] == expected
    with pytest.raises(ValueError):
        worst_case_frame_bits(9)


def test_bus_load_at_1_mbit_is_within_budget(codec: Codec) -> None:
    load = bus_load(codec.db, 1_000_000)
    assert load["load_pct"] <= 35.0
    assert load["load_pct_with_fast"] <= 35.0
    rows = {row["name"]: row for row in load["messages"]}
    # Hand-computed MotorSpeeds: DLC 6 -> 47 + 48 + floor(81 / 4) = 115 bits, 1000 frames/s
    # -> 115 000 bit/s = 11.5 % of 1 Mbit/s.
    speeds = rows["MotorSpeeds"]
    assert speeds["worst_case_bits"] == 115 and speeds["frames_per_s"] == 1000
    assert speeds["bits_per_s"] == pytest.approx(115_000)
    assert speeds["load_pct"] == pytest.approx(11.5)
    # Hand-computed total: 2 x 115 000 (1 kHz, DLC 6) + 135 x 200 (Attitude) + 115 x 100
    # (LoadPressures) + 85 x 10 (ServiceStatus) = 269 350 bit/s.
    assert load["total_bits_per_s"] == pytest.approx(269_350)
    assert load["load_pct"] == pytest.approx(26.935)
    # EStop repeating every 10 ms while active: + 75 x 100 bit/s.
    assert load["load_pct_with_fast"] == pytest.approx(27.685)
    assert load["event_driven"] == ["EStop", "ServiceControl"]
    assert "MotorSpeeds" in format_bus_load(load)


def test_bus_load_at_500_kbit_exceeds_budget(codec: Codec) -> None:
    load = bus_load(codec.db, 500_000)
    assert load["load_pct"] == pytest.approx(53.87)
    assert load["load_pct"] > 35.0  # documented: 1 kHz rates need 1 Mbit/s


def test_bus_load_of_the_loaded_file_matches(codec: Codec) -> None:
    fresh = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(fresh, cantools.database.can.Database)
    assert bus_load(fresh, 1e6) == bus_load(codec.db, 1e6)
