"""The simulator's ground truth on zenoh: :class:`TruthPublisher` (``wecs/<id>/sim/truth``).

The node's tick thread calls :meth:`TruthPublisher.on_step` after every step (a
:class:`~vehicle_sim.node_runtime.NodeRuntime` ``on_step`` hook): it appends one
:class:`~wecs_service.telemetry.schema.TruthSample` to a bounded queue (drop-oldest,
counted) and never blocks; the publisher thread puts the samples every 20 ms as one
columnar JSON batch (schema ``wecs.sim.truth/2``, encoding ``application/json``; each
sample with its acquisition time ``time_ns``, Unix ns, read in :meth:`on_step`) and holds
the liveliness token ``wecs/<id>/alive/sim`` while its session is open.

The disturbance columns are the true lumped disturbance in the units of the speed
observer's F̂ (rad/s²)::

    disturbance_i = −T_ext,i / J,   J = J_m + (M/2)·(r/n_m)²/η

with T_ext,i the external load torque at motor i beyond the nominal model
(``Truth.load_torque_left/right``: roadway grade and step loads, N·m) and J the nominal
common-mode inertia the controller's model uses (docs/model.md, slip 4). The track resistances
(rolling, steering) are not in T_ext, so F̂ = d + (their share) + model error: compare
changes of F̂ with changes of the disturbance, not the absolute values.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

import zenoh

from vehicle_sim.params import PlantParams
from wecs_service.telemetry import schema
from wecs_service.telemetry.publisher import BATCH_PERIOD_S, DropQueue, SessionWorker
from wecs_service.telemetry.schema import TruthSample

if TYPE_CHECKING:
    from vehicle_sim.node import VehicleNode

log = logging.getLogger(__name__)

MAX_SAMPLES: Final = 4096
"""Truth samples queued at most (4 s at 1 kHz)."""


def common_mode_inertia(params: PlantParams) -> float:
    """Nominal common-mode inertia at one motor J_m + (M/2)(r/n_m)²/η, kg·m²."""
    k = params.track_per_motor
    return params.motor_inertia + 0.5 * params.mass * k * k / params.reducer_efficiency


class TruthPublisher(SessionWorker):
    """Batches of simulator truth for one robot (see the module docstring)."""

    def __init__(self, robot_id: str, conf: zenoh.Config, *, params: PlantParams | None = None,
                 max_samples: int = MAX_SAMPLES, batch_period_s: float = BATCH_PERIOD_S,
                 retry_period_s: float = 1.0, wall_ns: Callable[[], int] = time.time_ns,
                 ) -> None:
        """Publish under ``robot_id``; ``params``: the plant's (for J), default nominal.
        ``wall_ns``: the clock of the acquisition times, Unix ns (the service's too)."""
        self.robot_id = robot_id
        self.key = schema.key(robot_id, schema.TOPICS["truth"])
        super().__init__(conf, name=f"wecs-sim-truth-{robot_id}",
                         liveliness_key=schema.key(robot_id, schema.TOPICS["alive_sim"]),
                         period_s=batch_period_s, retry_period_s=retry_period_s)
        self.inv_inertia = 1.0 / common_mode_inertia(params or PlantParams())
        self.samples: DropQueue[tuple[TruthSample, int]] = DropQueue(max_samples)
        """Each step's truth with its acquisition time, Unix ns."""
        self.wall_ns = wall_ns
        self.published = 0
        """Batches put."""
        self.unsent = 0
        """Samples taken from the queue but not sent (no session, put failed)."""

    @property
    def drops(self) -> int:
        """Samples lost (queue overflow or not sent)."""
        return self.samples.dropped + self.unsent

    def on_step(self, node: VehicleNode, t: float) -> None:
        """Queue the node's truth at node time ``t`` s (tick thread; never blocks)."""
        tr = node.truth()
        inv_j = self.inv_inertia
        self.samples.push((TruthSample(
            t, tr.x_m, tr.y_m, tr.heading_rad, tr.speed_mps, tr.track_speed_left_mps,
            tr.track_speed_right_mps, -tr.load_torque_left * inv_j,
            -tr.load_torque_right * inv_j), self.wall_ns()))

    def work(self, session: zenoh.Session | None) -> None:
        """Put what is queued as one batch (publisher thread)."""
        timed = self.samples.drain()
        if not timed:
            return
        if session is None:
            self.unsent += len(timed)
            return
        rows = [row for row, _ in timed]
        samples = schema.columns(rows, schema.TRUTH_COLUMNS)
        samples[schema.TIME_COLUMN] = [ns for _, ns in timed]
        batch = {"schema": schema.TRUTH_SCHEMA, "robot_id": self.robot_id,
                 "wall_time": time.time(), "samples": samples}
        if self.put(session, self.key, batch):
            self.published += 1
        else:
            self.unsent += len(rows)
