"""The paper comparison over 64 seeds: its medians stay where they were before issues 11
and 14 changed the controllers, the encoder and the noise streams.

One run's figures are one draw of the roadway and the sensor noise (docs/results.md, "How
much of the table is the draw"): a new noise stream, or any change that shifts when a
controller samples the noise, moves the noise-floor cells — the straight-line Y and the
heading, hundredths of a millimetre and ≈ 1e-4 rad — by tens of percent with nothing
changed in the behaviour. What a change must not move is the behaviour, and that is the
median over many draws. Here: the batch simulator in the paper's structure, the
built-in scenarios' own seed and seeds 1000…1062, and the medians of the cells that are
properties of the controllers — X of all four, the curve's Y, the settling time of
``pid-tuned`` and SMC-SO — against the same study at commit 89485c8 (the code before
issues 11 and 14), within the 5 % those issues allow.

SMC-SO's curve Y is the tightest: its observers lost the load-pressure input
(docs/guidance.md, "SMC-SO near inner-track standstill": the input made the law an
implicit loop through the valve that limit-cycled in tight turns), which moved the median
0.6723 → 0.7064 mm (+5.1 %); the reference yaw rate as a third speed-observer input
(``walking.SPEED_INPUT_SCALE``) brought it to 0.7031 mm (+4.6 %).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wecs_experiments.batch import simulate
from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import ControlSpec, load_scenario

SEEDS = 64
#: Medians over the 64 seeds at commit 89485c8 (the same study: ``simulate`` with these
#: seeds, ``[control] path_following = false``).
BEFORE: dict[tuple[str, str, str], float] = {
    ("step", "pid", "mae_x_mm"): 494.207056,
    ("step", "pid-tuned", "mae_x_mm"): 6.937086,
    ("step", "smc", "mae_x_mm"): 25.279987,
    ("step", "smc-so", "mae_x_mm"): 3.113264,
    ("step", "pid-tuned", "settling_time_s"): 0.192,
    ("step", "smc-so", "settling_time_s"): 0.147,
    ("curve", "pid", "mae_x_mm"): 499.921674,
    ("curve", "pid-tuned", "mae_x_mm"): 8.255322,
    ("curve", "smc", "mae_x_mm"): 46.78727,
    ("curve", "smc-so", "mae_x_mm"): 4.205348,
    ("curve", "pid", "mae_y_mm"): 47.156921,
    ("curve", "pid-tuned", "mae_y_mm"): 0.89471,
    ("curve", "smc", "mae_y_mm"): 14.545879,
    ("curve", "smc-so", "mae_y_mm"): 0.672277,
    ("curve", "pid-tuned", "settling_time_s"): 0.192,
    ("curve", "smc-so", "settling_time_s"): 0.148,
}


@pytest.fixture(scope="module")
def medians() -> dict[tuple[str, str, str], float]:
    out: dict[tuple[str, str, str], float] = {}
    for name in ("step", "curve"):
        sc = dataclasses.replace(load_scenario(name),
                                 control=ControlSpec(path_following=False))
        seeds = [sc.seed] + [1000 + i for i in range(SEEDS - 1)]
        res = simulate(sc, CONTROLLERS, SEEDS, seeds=seeds, threads=2)
        for ctrl in CONTROLLERS:
            for key, values in res.metrics[ctrl].items():
                out[(name, ctrl, key)] = float(np.median(values))
    return out


@pytest.mark.parametrize(("cell", "reference"), list(BEFORE.items()),
                         ids=lambda v: "/".join(v) if isinstance(v, tuple) else "")
def test_paper_medians_within_five_percent(medians: dict[tuple[str, str, str], float],
                                           cell: tuple[str, str, str],
                                           reference: float) -> None:
    assert medians[cell] == pytest.approx(reference, rel=0.05), (cell, medians[cell])
