"""CI rerun of the two built-in scenarios (shortened), every controller, against the
bounds stated in docs/results.md ("CI bounds").

The bounds are about twice what the shortened runs measure, so they catch a regression,
not noise; the ordering check guards the comparison's main finding (SMC-SO has the
smallest mean absolute X error, and beats SMC and the paper's PID on X and Y — but for
Y on the straight, which is sensor noise, against SMC).
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import pytest

from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import ControlSpec, load_scenario

#: shortened durations, s: the step run still sees the step load at 10 s
DURATIONS = {"step": 12.0, "curve": 10.0}

#: (scenario, controller) → upper bounds; None = not bounded (the paper's PID limit-cycles
#: against the hydraulic mode and never settles — docs/results.md)
BOUNDS: dict[tuple[str, str], dict[str, float | None]] = {
    ("step", "pid"): {"settling_time_s": None, "mae_x_mm": 600.0, "mae_y_mm": 0.1,
                      "mae_heading_rad": 1e-3},
    ("step", "pid-tuned"): {"settling_time_s": 0.4, "mae_x_mm": 12.0, "mae_y_mm": 0.05,
                            "mae_heading_rad": 5e-4},
    ("step", "smc"): {"settling_time_s": 0.4, "mae_x_mm": 35.0, "mae_y_mm": 0.05,
                      "mae_heading_rad": 5e-4},
    ("step", "smc-so"): {"settling_time_s": 0.3, "mae_x_mm": 5.0, "mae_y_mm": 0.05,
                         "mae_heading_rad": 5e-4},
    ("curve", "pid"): {"settling_time_s": None, "mae_x_mm": 500.0, "mae_y_mm": 20.0,
                       "mae_heading_rad": 0.01},
    ("curve", "pid-tuned"): {"settling_time_s": 0.4, "mae_x_mm": 12.0, "mae_y_mm": 1.0,
                             "mae_heading_rad": 1e-3},
    ("curve", "smc"): {"settling_time_s": 6.0, "mae_x_mm": 70.0, "mae_y_mm": 20.0,
                       "mae_heading_rad": 0.02},
    ("curve", "smc-so"): {"settling_time_s": 0.3, "mae_x_mm": 7.0, "mae_y_mm": 0.5,
                          "mae_heading_rad": 1e-3},
}


@cache
def _metrics(scenario_name: str, controller: str) -> dict[str, float | bool]:
    sc = load_scenario(scenario_name)
    # the paper's comparison: the paper's structure (path following is tests/test_guidance.py's)
    sc = replace(sc, duration_s=DURATIONS[scenario_name],
                 control=ControlSpec(path_following=False))
    trace = run_direct(sc, controller)
    return compute_metrics(trace, sc.reference.start_time_s)


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("scenario_name", sorted(DURATIONS))
def test_controller_stable_and_within_bounds(scenario_name: str, controller: str) -> None:
    m = _metrics(scenario_name, controller)
    assert m["stable"] is True
    for key, bound in BOUNDS[(scenario_name, controller)].items():
        value = float(m[key])
        if bound is None:
            continue
        assert math.isfinite(value) and value <= bound, (key, value, bound)


@pytest.mark.parametrize("scenario_name", sorted(DURATIONS))
def test_smc_so_leads_on_position_error(scenario_name: str) -> None:
    so = _metrics(scenario_name, "smc-so")
    for other in ("pid", "pid-tuned", "smc"):
        assert so["mae_x_mm"] < _metrics(scenario_name, other)["mae_x_mm"], other
    for other in ("pid", "smc"):
        o = _metrics(scenario_name, other)
        # the targets: ≥ 35 % below PID, ≥ 10 % below SMC on X and Y
        need = 0.65 if other == "pid" else 0.90
        assert so["mae_x_mm"] <= need * float(o["mae_x_mm"]), other
        if scenario_name == "step" and other == "smc":
            # on the straight, Y is the heading sensor's noise walked sideways (0.02–0.04
            # mm): over 32 seeds SMC-SO's step Y is 0.92× SMC's on average and ≥ 10 %
            # below it in 59 % of the seeds (docs/results.md), so one seed cannot show the
            # 10 % lead either way; X (the speed loops, the paper's claim) is checked above
            continue
        assert so["mae_y_mm"] <= need * float(o["mae_y_mm"]), other
