"""Bus sniffer for ``test_crossprocess.py``: record and decode every frame, independently.

Run *inside the test's network namespace* only (udp_multicast)::

    python tests/crossprocess_sniffer.py --channel 239.74.163.2 --out frames.jsonl

Prints ``ready`` on stdout once the bus is open and captures every frame until SIGTERM/SIGINT
or ``--max-duration``; then (so that decoding does not load the machine during the run)
writes one JSON line per frame: ``t`` (the socket's receive timestamp, s),
``id``, ``name``, ``signals`` (decoded with cantools and the DBC, physical values),
``counter`` and ``crc_ok``. The E2E CRC is checked here from the DBC's ``E2EDataID``
attribute by the ``autosar-e2e`` package's AUTOSAR E2E Profile 1 check (not the project's
codec), so the test cross-checks the protocol implementation. ``ServiceStatus``'s one-bit
fault signals are also given as the ``Faults`` word (signal at frame bit 8 + k = word bit k).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from types import FrameType

import can
import cantools
import e2e.p01

DBC = Path(__file__).resolve().parent.parent / "wecs_service" / "wecs.dbc"


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--channel", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--max-duration", type=float, default=30.0)
    args = parser.parse_args()
    db = cantools.database.load_file(str(DBC), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    data_ids: dict[int, int] = {}
    for m in db.messages:
        attr = m.dbc.attributes.get("E2EDataID") if m.dbc is not None else None
        if attr is not None and int(attr.value):
            data_ids[m.frame_id] = int(attr.value)
    stop = False

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    end = time.monotonic() + args.max_duration
    raw: list[tuple[float, int, bytes]] = []
    with can.Bus(interface="udp_multicast", channel=args.channel) as bus:
        print("ready", flush=True)
        while not stop and time.monotonic() < end:
            msg = bus.recv(timeout=0.1)
            if msg is not None:  # keep the capture loop light: decode after the run
                raw.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
    with open(args.out, "w", encoding="utf-8") as out:
        for t, frame_id, data in raw:
            record: dict[str, object] = {"t": t, "id": frame_id}
            try:
                message = db.get_message_by_frame_id(frame_id)
                record["name"] = message.name
                signals = dict(message.decode(data, decode_choices=False, scaling=True))
                if frame_id in data_ids:  # protected: Crc over the data ID + bytes 1..DLC-1
                    record["crc_ok"] = e2e.p01.e2e_p01_check(
                        bytearray(data), data_ids[frame_id],
                        data_id_mode=e2e.p01.E2E_P01_DATAID_BOTH)
                    signals.pop("Crc")
                    record["counter"] = signals.pop("Counter")
                if message.name == "ServiceStatus":
                    signals["Faults"] = sum(int(signals[s.name]) << (s.start - 8)
                                            for s in message.signals if s.start >= 8)
                record["signals"] = signals
            except Exception as exc:  # noqa: BLE001 -- record undecodable frames too
                record["error"] = repr(exc)
            out.write(json.dumps(record) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
