"""``wecs-dashboard``: the WECS web dashboard (viser), fed by zenoh telemetry.

Examples (see ``docs/dashboard.md``)::

    wecs-dashboard                                   # http://127.0.0.1:8080, client of
                                                     # tcp/127.0.0.1:7447
    wecs-dashboard --port 8090 --zenoh-connect tcp/10.0.0.5:7447
    wecs-dashboard --host 0.0.0.0                    # other machines: warned, use with care

The page binds to ``127.0.0.1`` unless ``--host`` says otherwise. zenoh scouting is always
off; endpoints are explicit (:mod:`wecs_service.telemetry.zconfig`). The page is served
even while zenoh cannot be opened (its router is not up yet): it shows "zenoh unreachable"
and the session is retried every 2 s. Exit status: 0 on SIGINT/SIGTERM or the end of
``--duration``, 2 for a bad argument or zenoh setting.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import warnings
from collections.abc import Sequence

import zenoh

from dashboard.app import Dashboard, is_loopback
from dashboard.model import FleetModel
from dashboard.zenoh_io import Commander, ZenohFeed
from wecs_service.cliargs import OneLineParser, handled_signals, sets_event
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.telemetry.zconfig import (
    ZenohConfigError,
    add_zenoh_args,
    config_from_args,
    describe,
)

PROG = "wecs-dashboard"
log = logging.getLogger("dashboard")


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-dashboard`` argument parser."""
    p = OneLineParser(
        prog=PROG, description="WECS dashboard: the robots on zenoh in 3D, live "
        "plots, metrics and operator controls in the browser.")
    add_web_args(p)
    add_zenoh_args(p)
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the parent process exits (used by wecs-demo)")
    add_log_level_arg(p, "INFO")
    return p


def add_web_args(parser: argparse.ArgumentParser) -> None:
    """``--host``, ``--port`` and the plot settings (shared with ``wecs-demo``)."""
    web = parser.add_argument_group("web page")
    web.add_argument("--host", default="127.0.0.1",
                     help="address to serve the page on (default 127.0.0.1; anything else "
                     "is reachable from other machines)")
    web.add_argument("--port", type=int, default=8080,
                     help="HTTP port (default 8080; the next free one if taken)")
    web.add_argument("--window", type=float, default=30.0, metavar="S",
                     help="plot window, s (default 30)")
    web.add_argument("--max-points", type=int, default=600, metavar="N",
                     help="points per plot at most (default 600)")


def warn_if_exposed_host(host: str, what: str = "the web page is served on") -> bool:
    """Log a WARNING naming ``host`` if it is not loopback (other machines reach the page,
    which can command the robot with the token); True if so."""
    if is_loopback(host):
        return False
    log.warning("%s %s: not loopback, reachable from other machines", what, host)
    return True


def watch_parent(stop: threading.Event, period_s: float = 1.0) -> None:
    """Set ``stop`` once the parent process is gone (this process was re-parented)."""
    parent = os.getppid()

    def run() -> None:
        while not stop.wait(period_s):
            if os.getppid() != parent:
                log.info("parent %d exited: stopping", parent)
                stop.set()

    threading.Thread(target=run, name="wecs-dashboard-parent", daemon=True).start()


class ZenohLink:
    """The dashboard's zenoh session, opened in the background until it succeeds.

    A zenoh client's ``open`` fails at once when its router is not up; the page is served
    anyway (with the "zenoh unreachable" banner) and the link retries every
    ``retry_s`` s. Once open, zenoh reconnects by itself.
    """

    def __init__(self, conf: zenoh.Config, model: FleetModel, app: Dashboard,
                 retry_s: float = 2.0) -> None:
        """Open ``conf`` for ``model`` and ``app`` (call :meth:`start`)."""
        self.conf, self.model, self.app, self.retry_s = conf, model, app, retry_s
        self.session: zenoh.Session | None = None
        self.feed: ZenohFeed | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wecs-dashboard-zenoh",
                                        daemon=True)

    def start(self) -> None:
        """Start opening in the background."""
        self._thread.start()

    def peers(self) -> int:
        """Connected zenoh peers and routers (0 while not open)."""
        return 0 if self.feed is None else self.feed.peers()

    def _run(self) -> None:
        warned = False
        while not self._stop.is_set():
            try:
                session = zenoh.open(self.conf)
            except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
                if not warned:
                    log.warning("cannot open zenoh (%s): %s; retrying every %g s",
                                describe(self.conf), exc, self.retry_s)
                    warned = True
                self._stop.wait(self.retry_s)
                continue
            self.session = session
            self.feed = ZenohFeed(session, self.model)
            self.app.commander = Commander(session)
            log.info("zenoh open: %s", describe(self.conf))
            return

    def close(self) -> None:
        """Stop retrying; undeclare and close the session."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self.feed is not None:
            self.feed.close()
        if self.session is not None:
            self.session.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the dashboard; return the exit status."""
    args = build_parser().parse_args(argv)
    try:
        setup_logging(log_level(args.log_level, "INFO"))
    except LogLevelError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    if args.duration is not None and not args.duration > 0:
        sys.stderr.write(f"{PROG}: error: --duration must be > 0\n")
        return 2
    try:
        conf = config_from_args(args)
    except ZenohConfigError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    warn_if_exposed_host(args.host)
    warnings.filterwarnings("ignore", message="Queued a GuiUpdateMessage on a closed")
    stop = threading.Event()
    with handled_signals(sets_event(stop, log)):
        model = FleetModel()
        app = Dashboard(model, None, host=args.host, port=args.port, window_s=args.window,
                        max_points=args.max_points)
        link = ZenohLink(conf, model, app)
        app.peers = link.peers
        link.start()
        if args.exit_with_parent:
            watch_parent(stop)
        with app:
            print(f"{PROG}: {app.url}  ({describe(conf)})", flush=True)
            stop.wait(args.duration)
        link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
