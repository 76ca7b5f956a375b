"""Live telemetry for Foxglove: zenoh → a Foxglove WebSocket server (``foxglove-sdk``).

:class:`FoxgloveBridge` turns WECS payloads (``docs/telemetry.md``) into messages on
Foxglove channels of one :class:`foxglove.Context`, created when a robot first shows up;
the command line (``wecs-foxglove``) serves that context with ``foxglove.start_server``
on loopback and feeds the bridge from a zenoh subscriber thread (:class:`ZenohFeed`). Per
robot ``<id>``:

- ``/wecs/<id>/pose`` — ``foxglove.FrameTransform`` (the SDK's schema, protobuf), parent
  frame ``world`` (the roadway frame: x forward at the start, y left, z up, m), child frame
  ``<id>``: translation (x, y, 0), rotation φ about z. From sim truth (the last sample of
  each batch) when the robot has any, else from the reference pose of the state samples;
- ``/wecs/<id>/plot/<name>`` — the dashboard's plot series as JSON channels (JSON Schema,
  units in the descriptions), one message per ``decimate``-th sample (default every 10th:
  100 Hz of the 1 kHz samples), each with ``t`` and ``time_ns``: ``speeds`` (ω and ω_ref
  left/right, rad/s), ``heading`` (φ, φ_ref, rad), ``valves`` (u, 1), ``observer`` (F̂,
  rad/s²), ``reference`` (x_ref, y_ref m, speed_ref m/s), ``truth`` (sim truth: pose,
  speeds, true disturbance);
- ``/wecs/<id>/status`` and ``/wecs/<id>/events`` — the payloads as they come.

Every message is logged at its acquisition time ``time_ns`` (schema version 2; the
arrival time for version-1 payloads). The tracking-error plot of the dashboard needs the
clock alignment of its model and is not bridged.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any, Final

import foxglove
import zenoh
from foxglove.channels import FrameTransformChannel
from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

from wecs_service.records.messages import UNITS
from wecs_service.telemetry import schema
from wecs_service.telemetry.zconfig import describe

log = logging.getLogger(__name__)

PLOTS: Final = {
    "speeds": ("omega_left", "omega_ref_left", "omega_right", "omega_ref_right"),
    "heading": ("heading", "heading_ref"),
    "valves": ("u_left", "u_right"),
    "observer": ("f_hat_left", "f_hat_right", "f_hat_heading"),
    "reference": ("x_ref", "y_ref", "speed_ref"),
}
"""Plot channels from ``telemetry/state``: name → columns."""
TRUTH_PLOT: Final = ("x", "y", "heading", "speed", "track_speed_left", "track_speed_right",
                     "disturbance_left", "disturbance_right")
"""Columns of the ``truth`` plot channel (``sim/truth``)."""
WORLD_FRAME: Final = "world"
DECIMATE: Final = 10
"""Every this many samples one plot message (1 kHz → 100 Hz)."""
SUBSCRIPTIONS: Final = ("wecs/*/telemetry/state", "wecs/*/sim/truth", "wecs/*/status",
                        "wecs/*/events")


def plot_schema(name: str, columns: Sequence[str]) -> dict[str, Any]:
    """The JSON Schema of a plot channel."""
    props: dict[str, Any] = {
        "t": {"type": "number", "description": "run time of the publisher, s"},
        "time_ns": {"type": "integer", "description": "acquisition time, Unix ns"}}
    for c in columns:
        props[c] = {"type": ["number", "null"], "description": UNITS.get(c, "")}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"WECS plot {name} (docs/telemetry.md)", "type": "object",
            "properties": props}


def _payload_schema(title: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"WECS {title} (docs/telemetry.md)", "type": "object"}


def heading_quaternion(heading: float) -> Quaternion:
    """The rotation by ``heading`` rad about +z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(heading / 2.0), w=math.cos(heading / 2.0))


def _finite(*values: Any) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class FoxgloveBridge:
    """WECS payloads → Foxglove channels of ``context`` (see the module docstring).

    :meth:`handle` is called from one thread (the zenoh feed's).
    """

    def __init__(self, context: foxglove.Context, *, decimate: int = DECIMATE,
                 clock_ns: Any = time.time_ns) -> None:
        """``decimate`` ≥ 1; ``clock_ns``: the time of version-1 payloads, Unix ns."""
        if decimate < 1:
            raise ValueError(f"decimate must be >= 1, got {decimate!r}")
        self.context = context
        self.decimate = decimate
        self.clock_ns = clock_ns
        self.json_channels: dict[str, foxglove.Channel] = {}
        self.pose_channels: dict[str, FrameTransformChannel] = {}
        self.logged: Counter[str] = Counter()
        """Messages logged per topic."""
        self.ignored = 0
        """Payloads not understood."""
        self._has_truth: set[str] = set()
        self._k: Counter[str] = Counter()

    def _json(self, topic: str, schema_name: str, json_schema: dict[str, Any],
              ) -> foxglove.Channel:
        channel = self.json_channels.get(topic)
        if channel is None:
            channel = foxglove.Channel(
                topic, message_encoding="json", context=self.context,
                schema=foxglove.Schema(name=schema_name, encoding="jsonschema",
                                       data=json.dumps(json_schema).encode()))
            self.json_channels[topic] = channel
        return channel

    def _log(self, channel: foxglove.Channel, message: dict[str, Any], when: int) -> None:
        channel.log(message, log_time=when)
        self.logged[channel.topic()] += 1

    def _pose(self, robot_id: str, x: float, y: float, heading: float, when: int) -> None:
        topic = f"/wecs/{robot_id}/pose"
        channel = self.pose_channels.get(topic)
        if channel is None:
            channel = self.pose_channels[topic] = FrameTransformChannel(topic,
                                                                        context=self.context)
        channel.log(FrameTransform(
            timestamp=Timestamp(when // 1_000_000_000, when % 1_000_000_000),
            parent_frame_id=WORLD_FRAME, child_frame_id=robot_id,
            translation=Vector3(x=float(x), y=float(y), z=0.0),
            rotation=heading_quaternion(float(heading))), log_time=when)
        self.logged[topic] += 1

    def handle(self, key: str, payload: Any) -> None:
        """Take one decoded payload from ``key`` (never raises on bad input; counted)."""
        parts = key.split("/", 2)
        if len(parts) != 3 or parts[0] != schema.KEY_PREFIX or not isinstance(payload, dict):
            self.ignored += 1
            return
        robot_id, topic = parts[1], parts[2]
        try:
            if topic == "telemetry/state":
                self._samples(robot_id, payload["samples"], truth=False)
            elif topic == "sim/truth":
                self._samples(robot_id, payload["samples"], truth=True)
            elif topic in ("status", "events"):
                when = payload.get(schema.TIME_COLUMN)
                when = when if isinstance(when, int) else self.clock_ns()
                name = "wecs.status" if topic == "status" else "wecs.event"
                channel = self._json(f"/wecs/{robot_id}/{topic}", name, _payload_schema(topic))
                self._log(channel, payload, when)
            else:
                self.ignored += 1
        except (KeyError, TypeError, ValueError, IndexError):
            self.ignored += 1

    def _times(self, samples: Mapping[str, Any], n: int) -> list[int]:
        stamps = samples.get(schema.TIME_COLUMN)
        if isinstance(stamps, list) and len(stamps) == n:
            return [int(v) for v in stamps]
        now = self.clock_ns()
        t = samples["t"]
        return [now - round((float(t[-1]) - float(v)) * 1e9) for v in t]

    def _samples(self, robot_id: str, samples: Mapping[str, Any], *, truth: bool) -> None:
        t = samples["t"]
        n = len(t)
        if n == 0:
            return
        times = self._times(samples, n)
        plots = {"truth": TRUTH_PLOT} if truth else PLOTS
        stream = f"{robot_id}/{'truth' if truth else 'state'}"
        channels = {name: self._json(f"/wecs/{robot_id}/plot/{name}",
                                     f"wecs.plot.{name}", plot_schema(name, cols))
                    for name, cols in plots.items()}
        k0 = self._k[stream]
        self._k[stream] = k0 + n
        for i in range(n):
            if (k0 + i) % self.decimate:
                continue
            for name, cols in plots.items():
                message = {"t": t[i], "time_ns": times[i]}
                message.update({c: samples[c][i] for c in cols if c in samples})
                self._log(channels[name], message, times[i])
        last = n - 1
        if truth:
            self._has_truth.add(robot_id)
            x, y, h = samples["x"][last], samples["y"][last], samples["heading"][last]
        elif robot_id not in self._has_truth:
            x, y, h = (samples["x_ref"][last], samples["y_ref"][last],
                       samples["heading_ref"][last])
        else:
            return
        if _finite(x, y, h):
            self._pose(robot_id, x, y, h, times[last])


class ZenohFeed:
    """A thread: open zenoh (retrying), subscribe to the WECS topics, feed the bridge.

    Samples go through zenoh ring channels (no Python callbacks in zenoh's threads, as the
    service's command server does: ``docs/telemetry.md``), polled every ``poll_s``.
    """

    def __init__(self, conf: zenoh.Config, bridge: FoxgloveBridge, *, retry_s: float = 2.0,
                 poll_s: float = 0.005, capacity: int = 1024) -> None:
        """Feed ``bridge`` from ``conf`` (call :meth:`start`)."""
        self.conf, self.bridge = conf, bridge
        self.retry_s, self.poll_s, self.capacity = retry_s, poll_s, capacity
        self.connected = threading.Event()
        self.received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wecs-foxglove-zenoh",
                                        daemon=True)

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def stop(self) -> None:
        """Undeclare, close the session, join."""
        self._stop.set()
        self._thread.join(timeout=10.0)

    def _open(self) -> zenoh.Session | None:
        warned = False
        while not self._stop.is_set():
            try:
                return zenoh.open(self.conf)
            except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
                if not warned:
                    log.warning("cannot open zenoh (%s): %s; retrying every %g s",
                                describe(self.conf), exc, self.retry_s)
                    warned = True
                self._stop.wait(self.retry_s)
        return None

    def _run(self) -> None:
        session = self._open()
        if session is None:
            return
        subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(self.capacity))
                for k in SUBSCRIPTIONS]
        self.connected.set()
        log.info("zenoh open: %s", describe(self.conf))
        try:
            while not self._stop.is_set():
                idle = True
                for sub in subs:
                    while (sample := sub.try_recv()) is not None:
                        idle = False
                        self.received += 1
                        try:
                            payload = json.loads(sample.payload.to_bytes())
                        except ValueError:
                            self.bridge.ignored += 1
                            continue
                        self.bridge.handle(str(sample.key_expr), payload)
                if idle:
                    self._stop.wait(self.poll_s)
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
