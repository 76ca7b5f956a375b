"""Bus load of the DBC's messages at their cycle times (split from
tests/test_protocol.py, whose helpers it uses).
"""

from __future__ import annotations

import cantools
import pytest

from wecs_service.protocol import (
    DBC_PATH,
    Codec,
    bus_load,
    format_bus_load,
    worst_case_frame_bits,
)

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
