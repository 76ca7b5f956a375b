"""The dashboard's zenoh side: telemetry subscribers and operator commands.

- :class:`ZenohFeed` subscribes with wildcards to ``wecs/*/telemetry/state``,
  ``wecs/*/status``, ``wecs/*/events`` and ``wecs/*/sim/truth``; each callback decodes the
  JSON payload and hands it to :meth:`FleetModel.ingest` (which only appends to bounded
  buffers under the model's lock), so a zenoh callback never blocks.
- :class:`Commander` sends the operator commands as zenoh queries (``session.get``) on
  ``wecs/<robot_id>/cmd/<command>`` with the JSON payload
  ``{"token", "value", "nonce", "time"}`` and reads the JSON reply
  ``{"accepted": bool, "reason": str}``. It blocks for at most ``timeout_s``: call it from
  a GUI callback thread, never from a zenoh callback.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import zenoh

from dashboard.model import TOPICS, FleetModel

log = logging.getLogger(__name__)

COMMANDS: Final = ("start", "stop", "reset", "estop", "controller", "scenario")
"""Commands the service answers under ``wecs/<robot_id>/cmd/``."""
COMMAND_TIMEOUT_S: Final = 2.0
"""How long a command waits for the service's reply, s."""


def decode_payload(payload: bytes) -> Any:
    """The JSON value in ``payload`` (UTF-8), or None if it is not valid JSON."""
    try:
        return json.loads(payload)
    except (UnicodeDecodeError, ValueError):
        return None


class ZenohFeed:
    """Wildcard subscriptions that feed a :class:`FleetModel` (see module docstring)."""

    def __init__(self, session: zenoh.Session, model: FleetModel, *,
                 prefix: str = "wecs", clock: Callable[[], float] = time.monotonic) -> None:
        """Subscribe on ``session`` at once (``prefix/*/<topic>`` for every topic)."""
        self.session = session
        self.model = model
        self.clock = clock
        self.received = 0
        """Samples received on every subscription."""
        self._subscribers = [
            session.declare_subscriber(f"{prefix}/*/{topic}", self._on_sample)
            for topic in TOPICS
        ]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: decode and file one sample (no blocking, never raises)."""
        try:
            self.received += 1
            message = decode_payload(sample.payload.to_bytes())
            self.model.ingest(str(sample.key_expr), message, self.clock())
        except Exception:  # noqa: BLE001 - a bad sample must not kill zenoh's thread
            log.exception("telemetry sample on %s could not be filed", sample.key_expr)

    def peers(self) -> int:
        """Number of zenoh peers and routers this session is connected to."""
        info = self.session.info
        return len(list(info.peers_zid())) + len(list(info.routers_zid()))

    def close(self) -> None:
        """Undeclare the subscriptions (the session is not closed: the caller owns it)."""
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception:  # noqa: BLE001 - closing twice or after the session
                pass
        self._subscribers.clear()


@dataclass(frozen=True)
class CommandResult:
    """The service's answer to one command."""

    accepted: bool
    reason: str


class Commander:
    """Operator commands as zenoh queries (see module docstring)."""

    def __init__(self, session: zenoh.Session, *, prefix: str = "wecs",
                 timeout_s: float = COMMAND_TIMEOUT_S) -> None:
        """Send on ``session`` under ``prefix/<robot_id>/cmd/``; wait ``timeout_s`` s at most."""
        self.session = session
        self.prefix = prefix
        self.timeout_s = timeout_s

    def send(self, robot_id: str, command: str, token: str,
             value: Any = None) -> CommandResult:
        """Send ``command`` (one of :data:`COMMANDS`) to ``robot_id``; return its reply.

        No reply within ``timeout_s`` gives ``accepted=False`` with the reason.
        """
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}; choose from {', '.join(COMMANDS)}")
        payload = json.dumps({"token": token, "value": value, "nonce": uuid.uuid4().hex,
                              "time": time.time()})
        key = f"{self.prefix}/{robot_id}/cmd/{command}"
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    return _result(reply.ok.payload.to_bytes())
                if reply.err is not None:
                    text = reply.err.payload.to_bytes().decode("utf-8", "replace")
                    return CommandResult(False, f"error reply: {text}")
        except Exception as exc:  # noqa: BLE001 - zenoh closed or unreachable
            return CommandResult(False, f"zenoh query failed: {exc}")
        return CommandResult(False, f"no reply from {robot_id} within {self.timeout_s:g} s "
                                    "(service down or zenoh unreachable)")


def _result(payload: bytes) -> CommandResult:
    """Parse a reply ``{"accepted": bool, "reason": str}``."""
    message = decode_payload(payload)
    if not isinstance(message, dict) or not isinstance(message.get("accepted"), bool):
        return CommandResult(False, f"malformed reply: {payload[:200]!r}")
    return CommandResult(message["accepted"], str(message.get("reason", "")))
