"""Operator commands over zenoh: :class:`CommandServer` (queryables ``wecs/<id>/cmd/*``).

Protocol (``docs/telemetry.md``): a query on ``wecs/<robot_id>/cmd/<command>``
(``start``, ``stop``, ``reset``, ``estop``, ``controller``, ``scenario``) with the JSON
payload ``{"token": str, "value": str|null, "nonce": str, "time": float}`` gets one JSON
reply ``{"accepted": bool, "reason": str}`` (encoding ``application/json``).

Checks, in this order:

1. ``estop`` is always accepted (no token, no replay check): stopping must never be harder
   than it has to be. It raises an EStop of source OPERATOR, acted on in the next cycle.
2. Remote control must be enabled (``--allow-remote-control``): else "remote control
   disabled".
3. The token must equal the configured one (``--remote-token-file`` or
   ``$WECS_REMOTE_TOKEN``), compared with :func:`hmac.compare_digest`: else "bad token".
4. Replay: a nonce seen before, or a ``time`` more than :data:`MAX_SKEW_S` from this
   machine's clock, is refused with "replayed query".
5. The command goes to the control thread (:meth:`ServiceRuntime.submit_command`); its
   answer (e.g. "START refused in INIT") is the reply.

The token is never logged, published or echoed; replies name the check that failed only.
Every command is also reported as an ``events`` message of kind ``command``.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import zenoh

from wecs_service.errors import WecsError
from wecs_service.telemetry import schema
from wecs_service.telemetry.publisher import TelemetryPublisher
from wecs_service.telemetry.schema import COMMANDS, VALUE_COMMANDS, ServiceEvent

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore
    from wecs_service.daemon.runtime import ServiceRuntime

log = logging.getLogger(__name__)

TOKEN_ENV: Final = "WECS_REMOTE_TOKEN"
"""Environment variable holding the remote-control token (if no token file is given)."""
MAX_SKEW_S: Final = 30.0
"""A query's ``time`` may differ from the local clock by this much at most, s."""
MAX_NONCES: Final = 10_000
"""Nonces remembered (those older than the skew window are forgotten first)."""
REPLY_TIMEOUT_S: Final = 1.0
"""How long a query waits for the control thread's answer, s."""
POLL_S: Final = 0.005
"""Period at which the command thread polls the queryables' channels, s."""


class TokenError(WecsError, ValueError):
    """The token file cannot be read or is empty."""


def load_token(token_file: str | None = None, env: Mapping[str, str] | None = None,
               ) -> str | None:
    """The remote-control token: the file's first line stripped, else ``$WECS_REMOTE_TOKEN``.

    None if neither is set. Raises :class:`TokenError` (without the token) if the file
    cannot be read or is empty.
    """
    env = os.environ if env is None else env
    if token_file is not None:
        try:
            text = Path(token_file).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise TokenError(f"cannot read remote token file {token_file}: "
                             f"{getattr(exc, 'strerror', None) or type(exc).__name__}") from None
        token = text.strip().splitlines()[0].strip() if text.strip() else ""
        if not token:
            raise TokenError(f"remote token file {token_file} is empty")
        return token
    return env.get(TOKEN_ENV) or None


@dataclass(frozen=True)
class RemotePolicy:
    """Who may command: ``allow`` (``--allow-remote-control``) and the token (hidden)."""

    allow: bool = False
    token: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.allow and not self.token:
            raise TokenError("--allow-remote-control needs a token (--remote-token-file "
                             f"FILE or ${TOKEN_ENV})")


class ReplayGuard:
    """Refuses a nonce seen before and a time outside ±``max_skew_s`` of ``clock()``."""

    def __init__(self, max_skew_s: float = MAX_SKEW_S, max_nonces: int = MAX_NONCES,
                 clock: Callable[[], float] = time.time) -> None:
        """``clock``: the local wall clock, unix s."""
        self.max_skew_s = max_skew_s
        self.max_nonces = max_nonces
        self.clock = clock
        self._seen: OrderedDict[str, float] = OrderedDict()
        self._lock = threading.Lock()

    def check(self, nonce: str, sent: float) -> bool:
        """True (and the nonce remembered) if the query is fresh; False if replayed/stale."""
        now = self.clock()
        if not nonce or not abs(now - sent) <= self.max_skew_s:
            return False
        with self._lock:
            while self._seen and (len(self._seen) >= self.max_nonces or
                                  next(iter(self._seen.values())) < now - 2 * self.max_skew_s):
                self._seen.popitem(last=False)
            if nonce in self._seen:
                return False
            self._seen[nonce] = now
        return True


Submit = Callable[[str, str | None], "Future[str]"]


class CommandServer:
    """The six operator queryables of one service (see the module docstring)."""

    def __init__(self, robot_id: str, submit: Submit, policy: RemotePolicy, *,
                 on_event: Callable[[ServiceEvent], None] | None = None,
                 service_time: Callable[[], float] = lambda: 0.0,
                 guard: ReplayGuard | None = None,
                 reply_timeout_s: float = REPLY_TIMEOUT_S) -> None:
        """``submit(name, value)`` hands a command to the control thread
        (``runtime.submit_command``); ``on_event`` gets a ``command`` event per query;
        ``service_time()`` gives the events' ``t`` (``runtime.now``)."""
        self.robot_id = robot_id
        self.submit = submit
        self.policy = policy
        self.on_event = on_event
        self.service_time = service_time
        self.guard = guard if guard is not None else ReplayGuard()
        self.reply_timeout_s = reply_timeout_s
        self.counts = {"accepted": 0, "refused": 0}
        self._queryables: list[tuple[str, str, Any]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def attach(self, session: zenoh.Session) -> None:
        """Declare the queryables on ``session`` and start serving them (an
        ``on_session`` hook of the publisher).

        The queryables use channels polled by a thread of this server every
        :data:`POLL_S`, not Python callbacks: zenoh runs each Python callback in a thread of
        its own that can still be inside zenoh when the interpreter exits (seen to abort
        the process when the router had just gone away); this thread is joined by
        :meth:`close`.
        """
        self.close()
        for command in COMMANDS:
            key = schema.key(self.robot_id, f"cmd/{command}")
            queryable = session.declare_queryable(key, zenoh.handlers.RingChannel(16))
            self._queryables.append((command, key, queryable))
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, daemon=True,
                                        name=f"wecs-commands-{self.robot_id}")
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            idle = True
            for command, key, queryable in self._queryables:
                try:
                    query = queryable.try_recv()
                except Exception:  # noqa: BLE001 - undeclared under us
                    continue
                if query is not None:
                    idle = False
                    try:
                        with query:  # leaving it finalises the query: the reply is complete
                            self._on_query(query, command, key)
                    except Exception:  # noqa: BLE001 - keep serving the other commands
                        log.exception("remote command %s failed", command)
            if idle:
                self._stop.wait(POLL_S)

    def _on_query(self, query: zenoh.Query, command: str, key: str) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        accepted, reason = self.handle(command, payload)
        try:
            query.reply(key, json.dumps({"accepted": accepted, "reason": reason}),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001 - the querier may be gone
            log.warning("could not reply to a %s query", command)

    def handle(self, command: str, payload: bytes) -> tuple[bool, str]:
        """Check and execute one query; return ``(accepted, reason)`` (never raises)."""
        reason = self._check(command, payload)
        value: str | None = None
        if not reason:
            value = _value(payload) if command in VALUE_COMMANDS else None
            reason = self._execute(command, value)
        accepted = not reason
        self.counts["accepted" if accepted else "refused"] += 1
        text = command if value is None else f"{command} {value}"
        cause = "accepted" if accepted else f"refused: {reason}"
        log.log(logging.WARNING if command == "estop" or not accepted else logging.INFO,
                "remote command %s %s", text, cause)
        if self.on_event is not None:
            self.on_event(ServiceEvent(self.service_time(), "command", "remote", text, cause))
        return accepted, reason or "ok"

    def _check(self, command: str, payload: bytes) -> str:
        """Why the query may not be executed ("" if it may)."""
        if command not in COMMANDS:
            return f"unknown command {command!r}"
        if command == "estop":
            return ""
        if not self.policy.allow:
            return "remote control disabled"
        try:
            message = json.loads(payload)
        except (UnicodeDecodeError, ValueError):
            message = None
        token = message.get("token") if isinstance(message, dict) else None
        expected = self.policy.token
        if not isinstance(token, str) or expected is None or not hmac.compare_digest(
                token.encode("utf-8"), expected.encode("utf-8")):
            return "bad token"
        assert isinstance(message, dict)
        problems = schema.validate("command", message)
        if problems:
            return "bad request: " + "; ".join(problems)
        if not self.guard.check(message["nonce"], float(message["time"])):
            return "replayed query"
        if command in VALUE_COMMANDS and not message.get("value"):
            return f"{command} needs a value"
        return ""

    def _execute(self, command: str, value: str | None) -> str:
        if command == "scenario" and value not in _builtin_scenarios():
            return f"unknown scenario {value!r} (remote: built-in names only)"
        future = self.submit(command, value)
        try:
            return future.result(timeout=self.reply_timeout_s)
        except FutureTimeout:
            return "service did not answer in time"

    def close(self) -> None:
        """Stop serving (join the thread) and undeclare the queryables."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for _, _, queryable in self._queryables:
            try:
                queryable.undeclare()
            except Exception:  # noqa: BLE001 - session already closed
                pass
        self._queryables.clear()


def _value(payload: bytes) -> str | None:
    message = json.loads(payload)
    value = message.get("value")
    return str(value) if value is not None else None


def _builtin_scenarios() -> list[str]:
    from wecs_service.scenario import builtin_scenarios

    return builtin_scenarios()


def wire_service(runtime: ServiceRuntime, conf: zenoh.Config, policy: RemotePolicy, *,
                 core: ServiceCore | None = None, **publisher_kwargs: Any,
                 ) -> tuple[TelemetryPublisher, CommandServer]:
    """Connect telemetry and remote control to a (not yet started) runtime.

    Sets ``runtime.cycle_hook`` and ``core.on_event`` (``core`` defaults to
    ``runtime.core``), and declares the command queryables whenever the publisher's session
    opens. The caller starts the publisher (:meth:`TelemetryPublisher.start`) and stops it
    after the runtime.
    """
    core = runtime.core if core is None else core
    publisher = TelemetryPublisher(core.config.robot_id, conf, remote_control=policy.allow,
                                   **publisher_kwargs)
    runtime.cycle_hook = publisher.on_cycle
    core.on_event = publisher.push_event
    server = CommandServer(core.config.robot_id,
                           lambda name, value: runtime.submit_command(name, value), policy,
                           on_event=publisher.push_event, service_time=lambda: runtime.now())
    publisher.on_session.append(server.attach)
    publisher.on_close.append(server.close)
    return publisher, server
