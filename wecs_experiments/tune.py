"""``pid-tuned``: a documented, reproducible optimisation of the PID gains.

The paper's PID gains (k_P = 13, k_I = 8, k_D = 0.06) limit-cycle against our plant's
hydraulic mode (see docs/results.md). So that the comparison also carries a PID that
suits the plant, this module searches the six gains (speed loop k_P, k_I, k_D and
heading loop k_P, k_I, k_D) on the same built-in scenarios and the same metrics the
comparison reports:

    cost = Σ_scenarios [ mae_x_mm + mae_y_mm + 1000·mae_heading_rad + 10·settling_time_s ]

with unstable runs (``stable`` false) or runs that never settle costing ``PENALTY``.
The search is Nelder–Mead (scipy) on log₁₀ of the gains, started from the paper's gains
with the speed loop's k_P divided by 4 and k_I by 2 (the paper's values limit-cycle, so the
simplex would otherwise start on a plateau of penalties), with a fixed evaluation
budget; every run is deterministic for the scenario seeds, so the result is reproducible
bit for bit on the same platform. The result ships as ``wecs_service/tuned/pid_tuned.json``
and ``wecs-experiment --tune pid`` regenerates it.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control.laws import PIDGains
from wecs_service.scenario import Scenario

#: Cost of an unstable or never-settling run.
PENALTY = 1e4
#: Simulated length of each tuning run, s (shorter than the scenarios, same physics).
TUNE_DURATION_S = 12.0
#: Evaluation budget of the Nelder–Mead search.
MAX_EVALUATIONS = 80
#: Starting point (speed kp, ki, kd, heading kp, ki, kd).
START = (13.0 / 4.0, 8.0 / 2.0, 0.06, 13.0, 8.0, 0.06)
#: Where the tuned gains ship.
SHIPPED_PATH = Path(__file__).resolve().parent.parent / "wecs_service" / "tuned" / "pid_tuned.json"


def gains_from_vector(v: np.ndarray) -> dict[str, PIDGains]:
    """log₁₀-gain vector → speed/heading PID gains."""
    g = [float(10.0**x) for x in v]
    return {"speed": PIDGains(g[0], g[1], g[2]), "heading": PIDGains(g[3], g[4], g[5])}


def cost_of(metrics: dict[str, float | bool], duration_s: float) -> float:
    """The tuning cost of one run (see module docstring)."""
    settle = float(metrics["settling_time_s"])
    if not metrics["stable"] or not math.isfinite(settle):
        return PENALTY
    return (
        float(metrics["mae_x_mm"])
        + float(metrics["mae_y_mm"])
        + 1000.0 * float(metrics["mae_heading_rad"])
        + 10.0 * settle
    )


def tune_pid(
    scenarios: list[Scenario],
    *,
    progress: Callable[[int], None] | None = None,
    max_evaluations: int = MAX_EVALUATIONS,
    duration_s: float = TUNE_DURATION_S,
) -> dict[str, Any]:
    """Search the PID gains; return a JSON-able record of the result and the search."""
    history: list[dict[str, Any]] = []

    def cost(v: np.ndarray) -> float:
        tuned = gains_from_vector(v)
        total = 0.0
        for sc in scenarios:
            run = replace(sc, duration_s=duration_s)
            trace = run_direct(run, "pid-tuned", tuned=tuned)
            total += cost_of(compute_metrics(trace, sc.reference.start_time_s), duration_s)
        history.append({"log10_gains": [float(x) for x in v], "cost": total})
        if progress is not None:
            progress(1)
        return total

    x0 = np.log10(np.asarray(START))
    res = minimize(
        cost,
        x0,
        method="Nelder-Mead",
        options={"maxfev": max_evaluations, "xatol": 0.01, "fatol": 0.01,
                 "initial_simplex": _initial_simplex(x0)},
    )
    best = gains_from_vector(res.x)
    return {
        "method": "Nelder-Mead on log10 gains, scipy.optimize.minimize",
        "cost": "sum over scenarios of mae_x_mm + mae_y_mm + 1000*mae_heading_rad "
                "+ 10*settling_time_s; unstable or unsettled runs cost 1e4",
        "scenarios": [sc.name for sc in scenarios],
        "tune_duration_s": duration_s,
        "evaluations": len(history),
        "best_cost": float(res.fun),
        "start": list(START),
        "gains": {loop: asdict(g) for loop, g in best.items()},
    }


def _initial_simplex(x0: np.ndarray) -> np.ndarray:
    """x0 and one vertex per gain, half a decade up (log₁₀ step 0.5)."""
    pts = [x0]
    for i in range(len(x0)):
        v = x0.copy()
        v[i] += 0.5
        pts.append(v)
    return np.asarray(pts)


def write_tuned(result: dict[str, Any], path: str | os.PathLike[str] = SHIPPED_PATH) -> None:
    """Write the tuning result atomically (temp file + rename)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".pid_tuned.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    os.replace(tmp, target)
