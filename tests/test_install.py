"""The base install is the service: build the wheel, install it without extras into a fresh
venv, and run ``wecs-service --help`` and a lockstep service cycle there.

The wheel is built by pip (``pip wheel``, the build backend of pyproject.toml in an
isolated build environment); the fresh venv installs it with its base dependencies only
(pip takes them from its cache or the package index). Nothing of the repository is on that
venv's path: the commands run from an empty directory.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXTRAS_ONLY = ("viser", "matplotlib", "scipy", "tqdm", "pytest", "hypothesis", "mcap", "dask",
               "foxglove-sdk", "python-can-remote")
"""Distributions that only the extras bring: none may be in the base install."""
STEP_S = 600
"""Bound on each step (build, install), s."""

# Runs in the fresh venv: the service core on a python-can virtual bus, fed valid sensor
# frames by a second handle on the same channel, 300 cycles of 1 ms in simulated time.
LOCKSTEP = r"""
import json, sys, uuid
import can
from wecs_service.daemon import ServiceConfig, ServiceCore
from wecs_service.protocol import TxCounter, ValveMode, default_codec

codec = default_codec()
channel = f"wecs-install-{uuid.uuid4().hex}"
core = ServiceCore(ServiceConfig(controller="smc-so", scenario="step", autostart=True))
with can.Bus(interface="virtual", channel=channel) as service, \
        can.Bus(interface="virtual", channel=channel) as vehicle:
    counters = {name: TxCounter() for name in ("MotorSpeeds", "Attitude", "LoadPressures")}
    sensors = {"MotorSpeeds": {"LeftSpeed": 0.0, "RightSpeed": 0.0},
               "Attitude": {"Heading": 0.0, "YawRate": 0.0, "Pitch": 0.0, "Roll": 0.0},
               "LoadPressures": {"LeftPressure": 3.0, "RightPressure": 3.0}}
    valves = []
    for k in range(300):
        t = k * 1e-3
        for name, signals in sensors.items():
            vehicle.send(codec.encode_message(name, signals, counters[name].next(), t))
        while (msg := service.recv(timeout=0.0)) is not None:
            core.on_message(msg, t)
        for msg in core.cycle(t):
            service.send(msg)
        while (msg := vehicle.recv(timeout=0.0)) is not None:
            frame = codec.decode_message(msg)
            if getattr(frame, "name", None) == "ValveCommand":
                valves.append(frame.signals["Mode"])
print(json.dumps({
    "state": core.state.name, "cycles": core.cycle_stats.count,
    "valve_commands": len(valves), "active": sum(v == ValveMode.ACTIVE for v in valves),
    "rejected": sum(s.rejected_total for s in core.stats.values()),
    "foreign": sorted(m for m in sys.modules
                      if m.split(".")[0] in ("vehicle_sim", "dashboard", "wecs_experiments")),
    "wecs_service": sys.modules["wecs_service"].__file__,
}))
"""


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=STEP_S,
                            check=False)
    assert result.returncode == 0, f"{cmd}: {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


def test_base_install_runs_the_service(tmp_path: Path) -> None:
    wheels, env_dir, work = tmp_path / "wheels", tmp_path / "venv", tmp_path / "work"
    work.mkdir()
    # a copy of the sources: the build writes build/ and *.egg-info beside them
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "out", "*.egg-info", "__pycache__", ".*_cache",
        ".hypothesis", "test-artifacts", "*.png"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels),
          str(source)], cwd=work)
    (wheel,) = wheels.glob("wecs-*.whl")
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python, bin_dir = env_dir / "bin" / "python", env_dir / "bin"
    _run([str(python), "-m", "pip", "install", "--quiet", str(wheel)], cwd=work)

    installed = _run([str(python), "-m", "pip", "list", "--format=json"], cwd=work)
    names = {d["name"].lower() for d in json.loads(installed.stdout)}
    assert {"wecs", "numpy", "python-can", "cantools", "eclipse-zenoh", "numba"} <= names
    assert not names & set(EXTRAS_ONLY), names & set(EXTRAS_ONLY)

    helped = _run([str(bin_dir / "wecs-service"), "--help"], cwd=work)
    assert helped.stdout.startswith("usage: wecs-service")
    assert "--machine KEY=VALUE" in helped.stdout and "-i INTERFACE, --interface" in helped.stdout

    ran = _run([str(python), "-c", LOCKSTEP], cwd=work)
    summary = json.loads(ran.stdout.strip().splitlines()[-1])
    assert summary["wecs_service"].startswith(str(env_dir))  # the installed copy, not the tree
    assert summary["foreign"] == []
    assert summary["cycles"] == summary["valve_commands"] == 300
    assert summary["state"] == "RUNNING" and summary["active"] > 250
    assert summary["rejected"] == 0
