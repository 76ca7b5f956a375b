"""Operator commands over zenoh queries: policy, token, replay, E-stop, no token leaks.

The service runs as in ``test_telemetry.py`` (virtual bus, test vehicle, its own zenoh
router on a free loopback port); an operator session sends the queries.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_telemetry import Collector, Service, free_endpoint, wait_for

from wecs_service.daemon import ServiceConfig, ServiceCore
from wecs_service.daemon.cli import main as service_main
from wecs_service.protocol import Fault, ServiceState
from wecs_service.telemetry import schema
from wecs_service.telemetry.commands import (
    TOKEN_ENV,
    CommandServer,
    RemotePolicy,
    ReplayGuard,
    TokenError,
    load_token,
)
from wecs_service.telemetry.zconfig import make_config

TOKEN = "s3cret-" + uuid.uuid4().hex
ROBOT = "test-1"


@pytest.fixture
def net() -> Iterator[tuple[zenoh.Session, zenoh.Session, str]]:
    """(router session, operator session, endpoint)."""
    endpoint = free_endpoint()
    router = zenoh.open(make_config([], [endpoint]))
    operator = zenoh.open(make_config([endpoint], []))
    yield router, operator, endpoint
    operator.close()
    router.close()


def ask(session: zenoh.Session, command: str, token: str | None = TOKEN,
        value: str | None = None, nonce: str | None = None, sent: float | None = None,
        robot: str = ROBOT) -> dict[str, Any]:
    """Send one command query; return the decoded reply (fails the test if none)."""
    querier = session.declare_querier(f"wecs/{robot}/cmd/{command}", timeout=5.0)
    try:
        # a service's queryable reaches this session through the router some time after
        # the service's session opened (longer on a loaded machine); a query sent before
        # would find no one to answer it
        wait_for(lambda: querier.matching_status.matching, 20.0)
        payload = {"token": token, "value": value, "nonce": nonce or uuid.uuid4().hex,
                   "time": time.time() if sent is None else sent}
        replies = list(querier.get(payload=json.dumps(payload)))
    finally:
        querier.undeclare()
    for reply in replies:
        assert reply.ok is not None
        assert str(reply.ok.encoding).startswith("application/json")
        message = json.loads(reply.ok.payload.to_bytes())
        assert schema.validate("reply", message) == []
        return dict(message)
    raise AssertionError(f"no reply to {command}")


def ready(svc: Service) -> None:
    assert svc.publisher is not None
    wait_for(svc.publisher.connected.is_set)
    wait_for(lambda: svc.core.state is ServiceState.READY)


def test_refused_without_allow_remote_control(net: Any) -> None:
    _, operator, endpoint = net
    with Service(endpoint, policy=RemotePolicy(allow=False)) as svc:
        ready(svc)
        for command, value in (("start", None), ("stop", None), ("reset", None),
                               ("controller", "smc"), ("scenario", "curve")):
            reply = ask(operator, command, value=value)
            assert reply == {"accepted": False, "reason": "remote control disabled"}
        assert svc.core.state is ServiceState.READY
        assert svc.core.controller_name == "smc-so" and svc.core.scenario.name == "step"


def test_refused_with_wrong_or_missing_token(net: Any) -> None:
    _, operator, endpoint = net
    with Service(endpoint, policy=RemotePolicy(True, TOKEN)) as svc:
        ready(svc)
        assert ask(operator, "start", token="wrong")["reason"] == "bad token"
        assert ask(operator, "start", token=None)["reason"] == "bad token"
        assert ask(operator, "start", token=TOKEN[:-1])["reason"] == "bad token"
        assert svc.core.state is ServiceState.READY


def test_accepted_with_the_right_token(net: Any) -> None:
    router, operator, endpoint = net
    events = Collector(router, "wecs/*/events")
    with Service(endpoint, policy=RemotePolicy(True, TOKEN)) as svc:
        ready(svc)
        assert ask(operator, "controller", value="smc") == {"accepted": True, "reason": "ok"}
        assert svc.core.controller_name == "smc"
        assert ask(operator, "scenario", value="curve")["accepted"]
        assert svc.core.scenario.name == "curve"
        assert not ask(operator, "scenario", value="/etc/passwd")["accepted"]
        assert not ask(operator, "controller", value="nonsense")["accepted"]
        assert ask(operator, "start")["accepted"]
        assert svc.core.state is ServiceState.RUNNING
        refused = ask(operator, "controller", value="pid")
        assert refused == {"accepted": False, "reason": "SELECT_CONTROLLER refused while "
                           "RUNNING"}
        assert ask(operator, "stop")["accepted"]
        assert svc.core.state is ServiceState.READY
        wait_for(lambda: len(events.of("events")) >= 10)
    seen = [(e["kind"], e["from"], e["to"], e["cause"]) for e in events.of("events")]
    assert ("state", "READY", "RUNNING", "START (remote)") in seen
    assert ("command", "remote", "start", "accepted") in seen
    assert ("command", "remote", "controller pid",
            "refused: SELECT_CONTROLLER refused while RUNNING") in seen


def test_estop_always_accepted_then_reset(net: Any) -> None:
    _, operator, endpoint = net
    with Service(endpoint, policy=RemotePolicy(allow=False)) as svc:
        ready(svc)
        assert ask(operator, "estop", token=None) == {"accepted": True, "reason": "ok"}
        assert svc.core.state is ServiceState.ESTOP
        assert svc.core.faults & Fault.ESTOP_OPERATOR
        assert ask(operator, "reset")["reason"] == "remote control disabled"
        assert svc.core.state is ServiceState.ESTOP
    with Service(endpoint, policy=RemotePolicy(True, TOKEN)) as svc:
        ready(svc)
        assert ask(operator, "start")["accepted"]
        assert ask(operator, "estop", token="wrong")["accepted"]  # even with a bad token
        assert svc.core.state is ServiceState.ESTOP
        time.sleep(svc.core.config.estop_release_s * 2)
        assert ask(operator, "reset")["accepted"]
        wait_for(lambda: svc.core.state is ServiceState.READY)


def test_replayed_nonce_and_stale_time_refused(net: Any) -> None:
    _, operator, endpoint = net
    with Service(endpoint, policy=RemotePolicy(True, TOKEN)) as svc:
        ready(svc)
        nonce = uuid.uuid4().hex
        assert ask(operator, "start", nonce=nonce)["accepted"]
        assert ask(operator, "stop", nonce=nonce) == {"accepted": False,
                                                      "reason": "replayed query"}
        assert svc.core.state is ServiceState.RUNNING
        assert ask(operator, "stop", sent=time.time() - 60)["reason"] == "replayed query"
        assert ask(operator, "stop", sent=time.time() + 60)["reason"] == "replayed query"
        assert svc.core.state is ServiceState.RUNNING
        assert ask(operator, "stop")["accepted"]


def test_token_never_logged_or_published(net: Any, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    router, operator, endpoint = net
    everything = Collector(router)
    replies: list[str] = []
    with Service(endpoint, policy=RemotePolicy(True, TOKEN)) as svc:
        ready(svc)
        for command, token in (("start", TOKEN), ("stop", "wrong"), ("stop", TOKEN),
                               ("estop", TOKEN), ("reset", TOKEN)):
            replies.append(json.dumps(ask(operator, command, token=token)))
        wait_for(lambda: len(everything.of("events")) >= 5)
        time.sleep(0.3)
    assert everything.raw and all(TOKEN.encode() not in raw for raw in everything.raw)
    assert all(TOKEN not in reply for reply in replies)
    assert TOKEN not in caplog.text
    assert "remote command" in caplog.text  # the commands were logged, without the token
    assert TOKEN not in repr(RemotePolicy(True, TOKEN))


# -- the pieces without zenoh ------------------------------------------------------------

def _server(policy: RemotePolicy, clock: list[float]) -> tuple[CommandServer, list[str]]:
    submitted: list[str] = []

    def submit(name: str, value: str | None) -> Future[str]:
        submitted.append(name)
        future: Future[str] = Future()
        future.set_result("")
        return future

    return CommandServer(ROBOT, submit, policy,
                         guard=ReplayGuard(clock=lambda: clock[0])), submitted


def _payload(**fields: Any) -> bytes:
    return json.dumps({"token": TOKEN, "value": None, "nonce": uuid.uuid4().hex,
                       "time": 1000.0, **fields}).encode()


def test_command_checks_in_order() -> None:
    clock = [1000.0]
    server, submitted = _server(RemotePolicy(True, TOKEN), clock)
    assert server.handle("estop", b"not json") == (True, "ok")
    assert server.handle("start", b"not json") == (False, "bad token")
    assert server.handle("start", _payload(nonce=None)) == (
        False, "bad request: bad value of 'nonce': None")
    assert server.handle("controller", _payload()) == (False, "controller needs a value")
    assert server.handle("start", _payload(time=1031.0)) == (False, "replayed query")
    assert server.handle("start", _payload(time=970.0)) == (True, "ok")
    assert server.handle("launch", _payload())[0] is False
    assert submitted == ["estop", "start"]


def test_replay_guard_forgets_old_nonces() -> None:
    clock = [0.0]
    guard = ReplayGuard(max_skew_s=30.0, max_nonces=3, clock=lambda: clock[0])
    assert guard.check("a", 0.0) and not guard.check("a", 0.0)
    for n in "bcd":
        assert guard.check(n, 0.0)
    assert guard.check("a", 0.0)  # pushed out by the bound: time still protects
    assert not guard.check("e", 31.0) and not guard.check("", 0.0)


def test_core_operator_estop_acts_at_once() -> None:
    core = ServiceCore(ServiceConfig())
    events: list[schema.ServiceEvent] = []
    core.on_event = events.append
    assert core.operator_command("estop", None, 0.5) == ""
    assert core.state is ServiceState.ESTOP
    assert [(e.kind, e.new) for e in events] == [("fault", "ESTOP_OPERATOR"),
                                                  ("state", "ESTOP")]
    assert core.operator_command("scenario", "curve", 0.6) == ""
    assert core.operator_command("fly", None, 0.7).startswith("unknown command")


def test_load_token(tmp_path: Path) -> None:
    file = tmp_path / "token"
    file.write_text(f"  {TOKEN}\nsecond line\n")
    assert load_token(str(file), env={}) == TOKEN
    assert load_token(None, env={TOKEN_ENV: TOKEN}) == TOKEN
    assert load_token(None, env={}) is None
    file.write_text("\n")
    with pytest.raises(TokenError) as info:
        load_token(str(file))
    with pytest.raises(TokenError):
        load_token(str(tmp_path / "missing"))
    with pytest.raises(TokenError):
        RemotePolicy(allow=True, token=None)
    assert TOKEN not in str(info.value)


def test_cli_remote_control_flags(tmp_path: Path, net: Any,
                                  capsys: pytest.CaptureFixture[str],
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    router, _, endpoint = net
    status = Collector(router, "wecs/*/status")
    channel = f"wecs-rc-{uuid.uuid4().hex}"
    base = ["--interface", "virtual", "--channel", channel, "--robot-id", "rc-1",
            "--zenoh-connect", endpoint]
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert service_main([*base, "--allow-remote-control"]) == 2  # no token anywhere
    assert "needs a token" in capsys.readouterr().err
    file = tmp_path / "token"
    file.write_text(TOKEN)
    assert service_main([*base, "--allow-remote-control", "--remote-token-file", str(file),
                         "--duration", "0.6"]) == 0
    wait_for(lambda: len(status.of("status")) > 0)
    assert status.of("status")[-1]["remote_control"] is True
    assert TOKEN not in capsys.readouterr().err
