"""Zenoh telemetry that never blocks control: :class:`TelemetryPublisher`.

The control thread only appends to bounded queues (:class:`DropQueue`: ``deque.append``,
drop-oldest, counted); a publisher thread (:class:`SessionWorker`) owns the zenoh session,
batches what it finds every ``batch_period_s`` and puts it, JSON with encoding
``application/json`` (schema: :mod:`wecs_service.telemetry.schema`).

The session is opened in that thread. If it cannot be opened (no router on the endpoint,
bad port) a warning is logged and the open is retried every ``retry_period_s`` while the
control loop runs on; whatever is queued meanwhile is discarded and counted in
``telemetry_drops``. A client whose router goes away (``session.info.routers_zid()``
empty) counts what it would have sent as dropped too, with a warning; zenoh reconnects the
session by itself when the router returns, and publishing resumes.

Wiring in the service (what ``wecs-service`` does)::

    pub = TelemetryPublisher("wecs-1", make_config([], [], None))
    core.on_event = pub.push_event
    runtime = ServiceRuntime(bus, core, cycle_hook=pub.on_cycle)
    pub.start(); runtime.start()   ...   runtime.stop(); pub.stop()
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Final, Generic, NamedTuple, TypeVar

import zenoh

from wecs_service.protocol import Fault, MessageStats
from wecs_service.telemetry import schema
from wecs_service.telemetry.schema import CycleSample, ServiceEvent
from wecs_service.telemetry.zconfig import describe

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore

log = logging.getLogger(__name__)

T = TypeVar("T")
BATCH_PERIOD_S: Final = 0.01
"""State/truth batch period, s (100 Hz: the schema's ≥ 50 Hz with margin under load)."""
STATUS_PERIOD_S: Final = 0.2
"""Status period, s (5 Hz)."""
RETRY_PERIOD_S: Final = 1.0
"""Wait between two attempts to open the zenoh session, s."""
P99_WINDOW: Final = 1000
"""Cycle execution times the p99 is taken over (the last second at 1 kHz)."""


class DropQueue(Generic[T]):
    """A bounded FIFO for one producer thread and one consumer thread; never blocks.

    :meth:`push` drops the oldest item when full and counts it in :attr:`dropped`.
    ``deque.append``/``popleft`` are atomic in CPython, so no lock is taken.
    """

    def __init__(self, maxlen: int) -> None:
        """``maxlen`` ≥ 1 items."""
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen!r}")
        self._items: deque[T] = deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        """Items pushed out by newer ones (written by the producer only)."""

    def push(self, item: T) -> None:
        """Append ``item`` (producer thread); the oldest one goes if the queue is full."""
        if len(self._items) >= self.maxlen:
            self.dropped += 1
        self._items.append(item)

    def drain(self) -> list[T]:
        """Take everything queued now, oldest first (consumer thread)."""
        out: list[T] = []
        pop = self._items.popleft
        for _ in range(len(self._items)):
            try:
                out.append(pop())
            except IndexError:
                break
        return out


def _dumps(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()


class SessionWorker:
    """A thread that owns one zenoh session (opened with retries) and does periodic work.

    Subclasses implement :meth:`work` (called every ``period_s`` with the open session, or
    None while there is none; once more before the session closes). ``on_session`` callbacks
    run in the worker thread once per opened session (e.g. to declare queryables),
    ``on_close`` callbacks before it closes.
    """

    def __init__(self, conf: zenoh.Config, *, name: str, liveliness_key: str | None = None,
                 period_s: float = BATCH_PERIOD_S, retry_period_s: float = RETRY_PERIOD_S,
                 ) -> None:
        """``conf`` from :func:`~wecs_service.telemetry.zconfig.make_config`."""
        self.conf = conf
        self.name = name
        self.liveliness_key = liveliness_key
        self.period_s = period_s
        self.retry_period_s = retry_period_s
        self.on_session: list[Callable[[zenoh.Session], None]] = []
        self.on_close: list[Callable[[], None]] = []
        """Called in the worker thread before the session closes (e.g. undeclare the
        queryables, so no zenoh thread still holds a Python callback at interpreter exit)."""
        self.session: zenoh.Session | None = None
        self.open_failures = 0
        """Failed attempts to open the session."""
        self.put_errors = 0
        """Puts that raised (e.g. session closed under us)."""
        self.connected = threading.Event()
        """Set once a session is open."""
        self.outages = 0
        """Times a client session lost its router."""
        self._client = json.loads(conf.get_json("mode")) == "client"
        self._linked = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._token: Any = None

    def start(self) -> None:
        """Start the worker thread (returns at once; the session opens in the thread)."""
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Do a last :meth:`work`, drop the liveliness token, close the session, join."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _main(self) -> None:
        next_open = 0.0
        due = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.session is None and time.monotonic() >= next_open:
                    if not self._open():
                        next_open = time.monotonic() + self.retry_period_s
                self._work()
                due += self.period_s  # a fixed grid: the rate does not sag with the work
                now = time.monotonic()
                if due < now - self.period_s:
                    due = now  # fell behind (e.g. a long put): re-base, no burst
                self._stop.wait(max(0.0, due - now))
        finally:
            self._close()

    def _work(self) -> None:
        try:
            self.work(self._usable())
        except Exception:  # noqa: BLE001 - telemetry must outlive a bad sample
            log.exception("%s: publishing failed", self.name)

    def _usable(self) -> zenoh.Session | None:
        """The session if data put on it can reach anyone (a client needs its router)."""
        session = self.session
        if session is None or not self._client:
            return session
        linked = bool(list(session.info.routers_zid()))
        if linked != self._linked:
            self._linked = linked
            if not linked:
                self.outages += 1
                log.warning("%s: zenoh router unreachable (%s); telemetry dropped until "
                            "it returns", self.name, describe(self.conf))
            elif self.outages:
                log.info("%s: zenoh router back", self.name)
        return session if linked else None

    def _open(self) -> bool:
        try:
            session = zenoh.open(self.conf)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError and friends
            self.open_failures += 1
            level = logging.WARNING if self.open_failures in (1, 10) or \
                self.open_failures % 100 == 0 else logging.DEBUG
            log.log(level, "%s: cannot open zenoh session (%s; attempt %d, retrying every "
                    "%.1f s; telemetry dropped meanwhile): %s", self.name,
                    describe(self.conf), self.open_failures, self.retry_period_s,
                    str(exc).split(" at ")[0])
            return False
        self.session = session
        self._linked = True
        if self.liveliness_key is not None:
            self._token = session.liveliness().declare_token(self.liveliness_key)
        for hook in self.on_session:
            try:
                hook(session)
            except Exception:  # noqa: BLE001
                log.exception("%s: on_session hook failed", self.name)
        log.info("%s: zenoh session open (%s)", self.name, describe(self.conf))
        self.connected.set()
        return True

    def _close(self) -> None:
        self._work()  # the last of what is queued
        session, self.session = self.session, None
        if session is None:
            return
        for hook in self.on_close:
            try:
                hook()
            except Exception:  # noqa: BLE001
                log.exception("%s: on_close hook failed", self.name)
        try:
            if self._token is not None:
                self._token.undeclare()
            session.close()
        except Exception:  # noqa: BLE001 - closing a broken session
            log.debug("%s: error closing the zenoh session", self.name, exc_info=True)

    def put(self, session: zenoh.Session, key: str, payload: dict[str, Any]) -> bool:
        """Put ``payload`` as JSON on ``key``; False (counted) if zenoh raised."""
        try:
            session.put(key, _dumps(payload), encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.DROP)
        except Exception as exc:  # noqa: BLE001
            self.put_errors += 1
            if self.put_errors in (1, 10) or self.put_errors % 1000 == 0:
                log.warning("%s: put on %s failed (%d so far): %s", self.name, key,
                            self.put_errors, exc)
            return False
        return True

    def work(self, session: zenoh.Session | None) -> None:
        """Periodic work in the worker thread (override)."""



class StatusSnap(NamedTuple):
    """What the control thread copies for the status message (cheap, every few cycles)."""

    t: float
    state: str
    faults: int
    controller: str
    scenario: str
    cycles: int
    late: int
    overruns: int
    frames: dict[str, dict[str, Any]]


def _frame_counts(stats: MessageStats, protected: bool) -> dict[str, Any]:
    """One ``frames`` entry of the status: received, invalid and, for an E2E-protected
    message, the frames by E2E check state (``docs/telemetry.md``)."""
    entry: dict[str, Any] = {"received": stats.received, "invalid": stats.rejected_total}
    if protected:
        entry["e2e"] = stats.e2e_counts()
    return entry


class TelemetryPublisher(SessionWorker):
    """``telemetry/state`` batches, ``status`` and ``events`` of one service (see module)."""

    def __init__(self, robot_id: str, conf: zenoh.Config, *, max_samples: int = 4096,
                 max_events: int = 1024, batch_period_s: float = BATCH_PERIOD_S,
                 status_period_s: float = STATUS_PERIOD_S,
                 retry_period_s: float = RETRY_PERIOD_S, remote_control: bool = False,
                 status_every: int = 50) -> None:
        """Publish for ``robot_id``. ``max_samples``/``max_events``: queue bounds.
        ``status_every``: cycles between two status copies on the control thread."""
        self.robot_id = robot_id
        self.keys = {kind: schema.key(robot_id, topic) for kind, topic in schema.TOPICS.items()}
        super().__init__(conf, name=f"wecs-telemetry-{robot_id}",
                         liveliness_key=self.keys["alive_service"], period_s=batch_period_s,
                         retry_period_s=retry_period_s)
        self.samples: DropQueue[CycleSample] = DropQueue(max_samples)
        self.exec_times: DropQueue[float] = DropQueue(max_samples)
        self.events: DropQueue[ServiceEvent] = DropQueue(max_events)
        self.status_period_s = status_period_s
        self.status_every = max(1, status_every)
        self.remote_control = remote_control
        self.seq = 0
        """Sequence number of the last state batch put."""
        self.published = {"state": 0, "status": 0, "events": 0}
        """Messages put, per topic."""
        self.unsent = 0
        """Samples and events taken from the queues but not sent (no session, put failed)."""
        self._k = 0
        self._snap: StatusSnap | None = None
        self._prev_snap: StatusSnap | None = None
        self._window: deque[float] = deque(maxlen=P99_WINDOW)
        self._next_status = 0.0

    # -- producer side (control thread) ----------------------------------------------------

    def on_cycle(self, core: ServiceCore, t: float, exec_s: float) -> None:
        """The runtime's per-cycle hook: queue this cycle's sample (never blocks).

        ``exec_s``: execution time of the previous cycle, s (NaN if none).
        """
        self.samples.push(core.telemetry_sample())
        if exec_s == exec_s:
            self.exec_times.push(exec_s)
        self._k += 1
        if self._k >= self.status_every:
            self._k = 0
            stats = core.cycle_stats
            protected = core.validator.protected
            self._snap = StatusSnap(  # fault names are looked up later (Flag ops are slow)
                t, core.state.name, int(core.faults), core.controller_name,
                core.scenario.name, stats.count, stats.late, stats.overruns,
                {name: _frame_counts(s, name in protected)
                 for name, s in core.stats.items()})

    def push_event(self, event: ServiceEvent) -> None:
        """Queue an event (any thread; never blocks): ``core.on_event = pub.push_event``."""
        self.events.push(event)

    @property
    def drops(self) -> int:
        """Samples and events lost: pushed out of a full queue, or not sent."""
        return self.samples.dropped + self.events.dropped + self.unsent

    # -- consumer side (publisher thread) --------------------------------------------------

    def work(self, session: zenoh.Session | None) -> None:
        """Put the queued samples as one batch, the events, and the status when due."""
        rows = self.samples.drain()
        self._window.extend(self.exec_times.drain())
        events = self.events.drain()
        if session is None:
            self.unsent += len(rows) + len(events)
            return
        if rows:
            self.seq += 1
            batch = {"schema": schema.STATE_SCHEMA, "robot_id": self.robot_id,
                     "seq": self.seq, "wall_time": time.time(),
                     "samples": schema.columns(rows, schema.STATE_COLUMNS)}
            if self.put(session, self.keys["state"], batch):
                self.published["state"] += 1
            else:
                self.unsent += len(rows)
        for ev in events:
            message = {"schema": schema.EVENT_SCHEMA, "robot_id": self.robot_id, "t": ev.t,
                       "kind": ev.kind, "from": ev.old, "to": ev.new, "cause": ev.cause}
            if self.put(session, self.keys["events"], message):
                self.published["events"] += 1
            else:
                self.unsent += 1
        now = time.monotonic()
        if now >= self._next_status and self._snap is not None:
            self._next_status = now + self.status_period_s
            if self.put(session, self.keys["status"], self.status_message()):
                self.published["status"] += 1

    def status_message(self) -> dict[str, Any]:
        """The ``status`` payload from the latest control-thread copy (publisher thread)."""
        snap, prev = self._snap, self._prev_snap
        if snap is None:
            raise RuntimeError("no status copied yet")
        rate = None
        if prev is not None and snap.t > prev.t:
            rate = (snap.cycles - prev.cycles) / (snap.t - prev.t)
        if prev is None or snap.t - prev.t >= 1.0:
            self._prev_snap = snap
        p99 = None
        if self._window:
            ordered = sorted(self._window)
            p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)] * 1e6
        return {
            "schema": schema.STATUS_SCHEMA, "robot_id": self.robot_id, "t": snap.t,
            "wall_time": time.time(), "state": snap.state,
            "faults": [f.name or "" for f in Fault if f & snap.faults],
            "controller": snap.controller, "scenario": snap.scenario, "loop_rate_hz": rate,
            "cycle_time_us_p99": p99, "cycles": snap.cycles, "overruns": snap.overruns,
            "late_cycles": snap.late, "frames": snap.frames, "telemetry_drops": self.drops,
            "remote_control": self.remote_control,
        }
