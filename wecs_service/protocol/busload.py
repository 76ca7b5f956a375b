"""Worst-case CAN bus load of a DBC, from its ``GenMsgCycleTime`` attributes.

Worst-case length of a classic CAN data frame with an 11-bit identifier and ``n`` data bytes,
bit stuffing included (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: Refuted, revisited and revised", Real-Time Systems 35(3):239-272,
2007, Sect. 3, with g = 34 for 11-bit identifiers)::

    C(n) = 47 + 8 n + floor((34 + 8 n - 1) / 4)    bits

34 + 8n bits of the frame are subject to stuffing (at worst one stuff bit per 4 after the
first); 13 bits (CRC delimiter, ACK, EOF, and the 3-bit interframe space) are not. A frame
with 8 bytes is thus at most 135 bits, 0.135 ms at 1 Mbit/s.

Event-driven messages (``GenMsgCycleTime`` 0) are listed but not counted in the periodic
load; ``load_pct_with_fast`` adds those that repeat at ``GenMsgCycleTimeFast`` while active
(``EStop``), i.e. the load during an emergency stop.
"""

from __future__ import annotations

from typing import TypedDict

from cantools.database.can import Database, Message


class MessageLoad(TypedDict):
    """Bus load of one message."""

    name: str
    frame_id: int
    dlc: int
    cycle_time_ms: int
    """``GenMsgCycleTime``, ms; 0 = event-driven."""
    fast_cycle_time_ms: int
    """``GenMsgCycleTimeFast``, ms, repetition while active; 0 = none."""
    frames_per_s: float
    worst_case_bits: int
    bits_per_s: float
    load_pct: float


class BusLoad(TypedDict):
    """Bus load of a whole DBC at one bit rate."""

    bitrate: float
    """Bit rate, bit/s."""
    messages: list[MessageLoad]
    event_driven: list[str]
    """Messages with no cycle time (not in ``total_bits_per_s``)."""
    total_bits_per_s: float
    load_pct: float
    """Periodic load, % of the bit rate."""
    load_pct_with_fast: float
    """Periodic load plus event messages repeating at their fast cycle time, %."""


def worst_case_frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic 11-bit-ID data frame with ``dlc`` bytes (incl. IFS)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC is 0..8, got {dlc}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def _fast_cycle_ms(message: Message) -> int:
    dbc = message.dbc
    attribute = None if dbc is None else dbc.attributes.get("GenMsgCycleTimeFast")
    return 0 if attribute is None else int(attribute.value)


def bus_load(db: Database, bitrate: float) -> BusLoad:
    """Worst-case load of every message of ``db`` at ``bitrate`` bit/s, and the total."""
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    rows: list[MessageLoad] = []
    event: list[str] = []
    total = 0.0
    fast_extra = 0.0
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        cycle = message.cycle_time or 0
        fast = _fast_cycle_ms(message)
        bits = worst_case_frame_bits(message.length)
        rate = 1000.0 / cycle if cycle > 0 else 0.0
        bps = bits * rate
        if cycle > 0:
            total += bps
        else:
            event.append(message.name)
            if fast > 0:
                fast_extra += bits * 1000.0 / fast
        rows.append(
            MessageLoad(
                name=message.name,
                frame_id=message.frame_id,
                dlc=message.length,
                cycle_time_ms=cycle,
                fast_cycle_time_ms=fast,
                frames_per_s=rate,
                worst_case_bits=bits,
                bits_per_s=bps,
                load_pct=100.0 * bps / bitrate,
            )
        )
    return BusLoad(
        bitrate=bitrate,
        messages=rows,
        event_driven=event,
        total_bits_per_s=total,
        load_pct=100.0 * total / bitrate,
        load_pct_with_fast=100.0 * (total + fast_extra) / bitrate,
    )


def format_bus_load(load: BusLoad) -> str:
    """Render ``load`` as a Markdown table (for reports and ``docs/protocol.md``)."""
    lines = [
        f"Bus load at {load['bitrate'] / 1000:g} kbit/s (worst case, bit stuffing included)",
        "",
        "| message | ID | DLC | period ms | frames/s | bits/frame | bit/s | load % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in load["messages"]:
        period = str(row["cycle_time_ms"]) if row["cycle_time_ms"] else "event"
        if row["fast_cycle_time_ms"]:
            period += f" ({row['fast_cycle_time_ms']} while active)"
        lines.append(
            f"| {row['name']} | 0x{row['frame_id']:03X} | {row['dlc']} | {period} "
            f"| {row['frames_per_s']:g} | {row['worst_case_bits']} | {row['bits_per_s']:g} "
            f"| {row['load_pct']:.2f} |"
        )
    lines += [
        "",
        f"Periodic total: {load['total_bits_per_s']:g} bit/s = {load['load_pct']:.2f} %; "
        f"with active-repetition of event messages: {load['load_pct_with_fast']:.2f} %. "
        f"Event-driven (not in the total): {', '.join(load['event_driven']) or 'none'}.",
    ]
    return "\n".join(lines)
