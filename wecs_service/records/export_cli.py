"""``wecs-export``: a record directory as one MCAP file and/or CSV files.

Usage (``docs/recording.md``, "After the run")::

    wecs-export DIR --mcap run.mcap          # Foxglove, PlotJuggler, Rerun open it
    wecs-export DIR --csv run-csv/           # one CSV per channel
    wecs-export DIR --mcap run.mcap --csv run-csv/

``DIR`` is one record (``wecs-service --record DIR``): ``telemetry.jsonl`` and/or
``can.log``, rotated parts included. Channels and times:
:mod:`wecs_service.records.messages`; files: :mod:`wecs_service.records.writers`.

Exit status: 0 done (a record cut short by a kill is exported up to its last whole line,
with one ``warning:`` line on stderr saying where it stopped); 2 bad input (``DIR`` is not
a record, an output path that cannot be written), one line on stderr, nothing written;
1 a failure while writing (nothing half-written is left).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from wecs_service.cliargs import OneLineParser
from wecs_service.records.reader import NotARecord, load_record

PROG = "wecs-export"


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-export`` argument parser."""
    p = OneLineParser(
        prog=PROG, description="Export a WECS record directory (--record DIR) as "
        "MCAP (Foxglove, PlotJuggler, Rerun) or CSV: CAN frames decoded by the DBC, "
        "the telemetry samples and the events, each at its acquisition time.",
        epilog="Exit status: 0 ok (a cut record: what is whole, one warning line), "
               "1 write failure, 2 bad input.")
    p.add_argument("record", type=Path, metavar="DIR", help="a record directory")
    p.add_argument("--mcap", type=Path, metavar="FILE", help="write one MCAP file")
    p.add_argument("--csv", type=Path, metavar="OUTDIR",
                   help="write one CSV file per channel into OUTDIR (created)")
    return p


def check_outputs(mcap: Path | None, csv_dir: Path | None) -> str | None:
    """The problem with the output paths (one line), or None."""
    if mcap is None and csv_dir is None:
        return "nothing to do: give --mcap FILE and/or --csv OUTDIR"
    if mcap is not None:
        if mcap.is_dir():
            return f"--mcap {mcap}: is a directory"
        if not mcap.parent.resolve().is_dir():
            return f"--mcap {mcap}: no directory {mcap.parent}"
    if csv_dir is not None and csv_dir.exists() and not csv_dir.is_dir():
        return f"--csv {csv_dir}: is a file, not a directory"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``wecs-export``; return the exit status."""
    args = build_parser().parse_args(argv)
    problem = check_outputs(args.mcap, args.csv)
    if problem:
        sys.stderr.write(f"{PROG}: error: {problem}\n")
        return 2
    try:
        record = load_record(args.record)
    except NotARecord as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    from wecs_service.records.messages import record_messages
    from wecs_service.records.writers import write_csv, write_mcap

    export = record_messages(record.telemetry, record.frames, record.robot_ids())
    warning = record.warning()
    if warning:
        sys.stderr.write(f"{PROG}: warning: {args.record}: {warning}\n")
    try:
        if args.mcap is not None:
            write_mcap(export, args.mcap, metadata={"record": str(args.record.resolve())})
            sys.stdout.write(f"{args.mcap}: {len(export.messages)} messages on "
                             f"{len(export.channels)} channels\n")
        if args.csv is not None:
            files = write_csv(export, args.csv)
            sys.stdout.write(f"{args.csv}: {len(files)} CSV files\n")
    except OSError as exc:
        sys.stderr.write(f"{PROG}: error: cannot write: {exc.strerror or exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
