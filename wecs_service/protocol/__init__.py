"""The WECS CAN protocol: ``wecs.dbc`` plus E2E protection, codec, validation, bus load.

Pure code, no bus I/O. Typical use::

    from wecs_service.protocol import FrameValidator, TxCounter, default_codec

    codec = default_codec()
    counter = TxCounter()
    data = codec.encode("ValveCommand",
                        {"Mode": 1, "LeftSpool": 0.25, "RightSpool": 0.25}, counter.next())
    rx = FrameValidator(codec)
    frame = rx.validate(codec.frame_id("ValveCommand"), data)   # DecodedFrame | Rejection

See ``docs/protocol.md`` for the message table and the E2E rules (AUTOSAR E2E Profile 1).
"""

from wecs_service.protocol.busload import (
    BusLoad,
    MessageLoad,
    bus_load,
    format_bus_load,
    worst_case_frame_bits,
)
from wecs_service.protocol.codec import DBC_PATH, Codec, default_codec
from wecs_service.protocol.e2e import (
    COUNTER_MODULUS,
    CRC8_CHECK,
    DEFAULT_MAX_DELTA_COUNTER,
    CounterMonitor,
    CounterStatus,
    E2EState,
    TxCounter,
    crc8_sae_j1850,
    frame_crc,
)
from wecs_service.protocol.enums import (
    ESTOP_FAULT,
    FAULT_SIGNALS,
    ControllerId,
    EStopSource,
    Fault,
    ServiceCommand,
    ServiceState,
    ValveMode,
    fault_signals,
    faults_of,
)
from wecs_service.protocol.frames import (
    DecodedFrame,
    FrameEncodeError,
    ProtocolConfigError,
    Rejection,
    RejectReason,
    SignalValue,
)
from wecs_service.protocol.validator import FrameValidator, MessageStats

__all__ = [
    "COUNTER_MODULUS",
    "CRC8_CHECK",
    "DBC_PATH",
    "DEFAULT_MAX_DELTA_COUNTER",
    "ESTOP_FAULT",
    "FAULT_SIGNALS",
    "BusLoad",
    "Codec",
    "ControllerId",
    "CounterMonitor",
    "CounterStatus",
    "DecodedFrame",
    "E2EState",
    "EStopSource",
    "Fault",
    "FrameEncodeError",
    "FrameValidator",
    "MessageLoad",
    "MessageStats",
    "ProtocolConfigError",
    "RejectReason",
    "Rejection",
    "ServiceCommand",
    "ServiceState",
    "SignalValue",
    "TxCounter",
    "ValveMode",
    "bus_load",
    "crc8_sae_j1850",
    "default_codec",
    "fault_signals",
    "faults_of",
    "format_bus_load",
    "frame_crc",
    "worst_case_frame_bits",
]
