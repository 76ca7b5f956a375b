"""Fixtures shared by the test modules.

``netns``: the private network namespace in which the cross-process tests run python-can's
``udp_multicast`` bus (``tests/test_crossprocess.py``, ``tests/test_record.py``): it holds
nothing but ``lo`` (multicast on, a route for 224.0.0.0/4), so no packet can leave the
machine. Creating it needs root (``ip netns add``); without, the test fails with the
reason.
"""

from __future__ import annotations

import os
import subprocess
import uuid
from collections.abc import Iterator

import pytest
import zenoh

from dashboard.launcher import free_port
from wecs_service.protocol import Codec, default_codec
from wecs_service.telemetry.zconfig import make_config


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def netns() -> Iterator[str]:
    """A fresh network namespace with only ``lo``, multicast on; deleted afterwards."""
    name = f"wecs-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    made = _ip("netns", "add", name)
    assert made.returncode == 0, f"ip netns add (needs root): {made.stderr.strip()}"
    try:
        for cmd in (["link", "set", "lo", "up"], ["link", "set", "lo", "multicast", "on"],
                    ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            done = _ip("netns", "exec", name, "ip", *cmd)
            assert done.returncode == 0, f"ip {' '.join(cmd)}: {done.stderr}"
        links = _ip("netns", "exec", name, "ip", "-o", "link").stdout.splitlines()
        assert len(links) == 1 and ": lo:" in links[0], links  # nothing but lo
        yield name
    finally:
        _ip("netns", "delete", name)


@pytest.fixture(scope="module")
def codec() -> Codec:
    """The codec of the shipped DBC (wecs_service/wecs.dbc)."""
    return default_codec()


@pytest.fixture(scope="session")
def compiled_kernels() -> None:
    """Compile (or load) the numba kernels the service and the vehicle run, once, before
    a test starts them as real-time processes: on a fresh clone the first process to need
    a kernel compiles it for seconds (README, "How fast"), which the demo's watchdogs and
    the browser test's time budget would take for a stall. The processes then load the
    cache this writes."""
    from vehicle_sim.params import PlantParams
    from vehicle_sim.vehicle import Vehicle
    from wecs_experiments import metrics
    from wecs_service.control import guidance, observer_kernel
    from wecs_service.control.nominal import NominalModel
    from wecs_service.control.walking import WalkingController
    from wecs_service.scenario import load_scenario

    observer_kernel.load()
    guidance.load()
    WalkingController("smc-so", NominalModel.from_params(PlantParams()))  # the law kernels
    metrics.load()  # the dashboard's running metrics
    vehicle = Vehicle(load_scenario("curve"))
    for _ in range(3):
        vehicle.step(1.0, 1.0, 1e-3)


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    """A zenoh router on a free loopback port: (session, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(make_config([], [endpoint]))
    yield session, endpoint
    session.close()
