"""Monte Carlo on dask (wecs_experiments.mc_cluster, montecarlo.run_studies, --suite):
the same bytes on any cluster and chunking, existing schedulers, suites, interrupts.

The clusters here are on 127.0.0.1 (tcp) or in-process (inproc); none has a dashboard.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace

import psutil
import pytest
from distributed import Client, LocalCluster

from dashboard.launcher import free_port
from wecs_experiments import cli, mc_cluster, montecarlo
from wecs_service.scenario import load_scenario, suite_scenarios

CTRLS = ("smc", "smc-so")
N = 6


@pytest.fixture(scope="module")
def tcp_cluster() -> Iterator[LocalCluster]:
    """Two single-threaded workers (threads of this process) behind a tcp scheduler on
    127.0.0.1: an "existing cluster" for --scheduler."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://",
                      host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        yield cluster


def _outputs(run: montecarlo.StudyRun, out: pathlib.Path) -> tuple[bytes, bytes]:
    montecarlo.write_outputs(run, out, command="test", figures=False)
    return (out / "montecarlo.json").read_bytes(), (out / "robots.csv").read_bytes()


def test_same_bytes_whatever_the_cluster_and_the_chunking(tmp_path: pathlib.Path) -> None:
    sc = replace(load_scenario("curve"), duration_s=1.5)
    ref = montecarlo.run_studies([sc], N, CTRLS)  # in this process, one batch
    expected = _outputs(ref, tmp_path / "ref")
    seen = {}
    for workers, chunk in ((1, None), (2, 1), (2, 4), (1, 5)):
        with mc_cluster.open_client(workers=workers, processes=False) as cl:
            run = montecarlo.run_studies([sc], N, CTRLS, client=cl.client, chunk=chunk,
                                         cluster=cl.description)
        assert run.workers == workers
        assert run.tasks == len(montecarlo.chunk_ranges(N, run.chunk))
        seen[(workers, run.chunk)] = _outputs(run, tmp_path / f"w{workers}c{run.chunk}")
    assert len(seen) == 4  # four distinct chunkings, one of them the default
    for key, got in seen.items():
        assert got[0] == expected[0], f"montecarlo.json differs on {key}"
        assert got[1] == expected[1], f"robots.csv differs on {key}"
    doc = json.loads(expected[0])
    assert doc["n"] == N and list(doc["controllers"]) == list(CTRLS)


def test_suite_on_an_existing_scheduler(tcp_cluster: LocalCluster, tmp_path: pathlib.Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    address = tcp_cluster.scheduler_address
    assert address.startswith("tcp://127.0.0.1:")
    common = ["--monte-carlo", "4", "--duration", "1", "--controllers", ",".join(CTRLS),
              "--scheduler", address, "--no-figures", "--quiet"]
    out = tmp_path / "suite"
    rc = cli.main([*common, "--suite", "step,curve", "--chunk", "3", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    run = json.loads((out / "run.json").read_text())
    assert (run["cluster"], run["workers"], run["chunk"], run["tasks"]) == (address, 2, 3, 4)
    assert run["scenarios"] == ["step", "curve"]
    suite = json.loads((out / "suite.json").read_text())
    assert list(suite["scenarios"]) == ["step", "curve"]
    report = (out / "report.md").read_text()
    for name in ("step", "curve"):
        per = json.loads((out / name / "montecarlo.json").read_text())
        assert suite["scenarios"][name] == per
        assert not (out / name / "run.json").exists()
        for ctrl in CTRLS:
            assert f"| [{name}]({name}/report.md) | `{ctrl}` |" in report
        # the suite's study of a scenario is that scenario's study alone
        single = tmp_path / f"single-{name}"
        assert cli.main([*common, "--scenario", name, "--out", str(single)]) == 0
        assert (single / "montecarlo.json").read_bytes() == \
            (out / name / "montecarlo.json").read_bytes()
    assert "written:" in capsys.readouterr().out


def test_suite_sources(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "b.toml").write_text("")
    (tmp_path / "a.toml").write_text("")
    (tmp_path / "notes.txt").write_text("")
    files = [str(tmp_path / "a.toml"), str(tmp_path / "b.toml")]
    assert cli.suite_sources(str(tmp_path)) == files
    assert cli.suite_sources(" step, curve ,") == ["step", "curve"]
    assert cli.suite_sources("") == suite_scenarios()  # the roadway suite
    assert len(suite_scenarios()) >= 2

    def missing() -> list[str]:
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr(cli, "suite_scenarios", missing)
    with pytest.raises(cli.UsageError, match="no suite directory"):
        cli.suite_sources("")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(cli.UsageError, match="no \\*.toml scenario files"):
        cli.suite_sources(str(empty))


def test_dashboard_needs_bokeh(monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "bokeh" else real(name, *a))
    out = tmp_path / "never"
    rc = cli.main(["--monte-carlo", "2", "--scenario", "step", "--dask-dashboard",
                   "--out", str(out), "--quiet"])
    assert rc == 2 and not out.exists()
    assert "--dask-dashboard needs the bokeh package" in capsys.readouterr().err


def test_unreachable_scheduler_is_one_line(tmp_path: pathlib.Path,
                                           monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()  # a loopback port nobody listens on
    monkeypatch.setattr(mc_cluster, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "never"
    rc = cli.main(["--monte-carlo", "2", "--scenario", "step", "--scheduler",
                   f"tcp://127.0.0.1:{port}", "--out", str(out), "--quiet"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 1 and not out.exists()
    assert err[-1].startswith("wecs-experiment: error: cannot reach the dask scheduler at "
                              f"tcp://127.0.0.1:{port}")


def test_interrupt_cancels_the_tasks(tcp_cluster: LocalCluster) -> None:
    sc = replace(load_scenario("step"), duration_s=1.0)
    calls = []

    def progress(k: int) -> None:
        calls.append(k)
        raise KeyboardInterrupt

    with Client(tcp_cluster, set_as_default=False) as client:
        with pytest.raises(KeyboardInterrupt):
            montecarlo.run_studies([sc], 40, ("smc",), client=client, chunk=1,
                                   progress=progress)
        assert calls == [1]
        # the scheduler forgets every cancelled task (none left running or queued)
        client.sync(_wait_no_tasks, client)


async def _wait_no_tasks(client: Client) -> None:
    import asyncio

    for _ in range(200):
        left = await client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
        if left == 0:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"{left} tasks still on the scheduler after the interrupt")


def test_write_outputs_all_or_nothing(tmp_path: pathlib.Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    sc = replace(load_scenario("step"), duration_s=1.0)
    run = montecarlo.run_studies([sc], 2, ("smc",))
    out = tmp_path / "mc"
    out.mkdir()
    (out / "mine.txt").write_text("kept")
    (out / "montecarlo.json").write_text("old")

    def boom(*_: object) -> list[pathlib.Path]:
        raise KeyboardInterrupt

    monkeypatch.setattr(montecarlo, "plot_boxes", boom)
    with pytest.raises(KeyboardInterrupt):
        montecarlo.write_outputs(run, out, command="test", figures=True)
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt", "montecarlo.json"]
    assert (out / "montecarlo.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc"]  # no staging left
    with pytest.raises(KeyboardInterrupt):
        montecarlo.write_outputs(run, tmp_path / "new", command="test", figures=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc"]
    written = montecarlo.write_outputs(run, out, command="test", figures=False)
    assert {p.name for p in written} == {"montecarlo.json", "run.json", "robots.csv",
                                         "report.md"}
    assert (out / "mine.txt").read_text() == "kept"
    assert json.loads((out / "montecarlo.json").read_text())["n"] == 2


def test_a_stop_dropped_by_a_finalizer_is_raised_at_the_next_check(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A signal that lands while a finalizer runs (a dask Future's ``__del__`` when the
    collector releases it, seen in CI): the handler's KeyboardInterrupt is printed and
    dropped by Python, so the run must raise it at its next check (after each task,
    before writing), or it goes on to the end and writes its outputs (exit 0 for a
    SIGTERM)."""
    dropped: list[object] = []
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    stop = cli._StopRequest()
    stop.check()  # no signal yet: nothing

    class Finalized:
        def __del__(self) -> None:
            stop.handler(signal.SIGTERM, None)

    obj = Finalized()
    del obj  # the handler's KeyboardInterrupt goes to sys.unraisablehook, not to us
    assert len(dropped) == 1
    assert stop.signals == [signal.SIGTERM]
    with pytest.raises(KeyboardInterrupt):
        stop.check()


@pytest.mark.parametrize(("signum", "group", "code", "said"), [
    (signal.SIGINT, True, 130, "interrupted"), (signal.SIGTERM, False, 143, "terminated")])
def test_ctrl_c_on_a_local_cluster_writes_nothing(tmp_path: pathlib.Path, signum: int,
                                                  group: bool, code: int, said: str) -> None:
    """SIGINT to the whole process group (a terminal's Ctrl-C), or SIGTERM to the command
    (``kill``), while the tasks run: exit 130 / 143, no output directory, the worker
    processes gone. While it runs, every listening socket of the command and its workers
    is on 127.0.0.1, none on dask's 8787."""
    out = tmp_path / "mc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "wecs_experiments.cli", "--monte-carlo", "2000", "--scenario",
         "curve", "--duration", "3", "--controllers", "smc", "--workers", "2", "--chunk", "1",
         "--no-figures", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # as a shell's background job starts it (`make test &`): SIGINT ignored, which the
        # command overrides with its own handler
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert proc.stderr is not None
    try:
        buf = b""
        while re.search(rb"\| *[1-9][0-9]*/2000 ", buf) is None:  # a first task is done
            chunk = os.read(proc.stderr.fileno(), 4096)
            assert chunk, f"ended before the first task: {buf.decode(errors='replace')}"
            buf += chunk
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 2  # the workers
        pids = {proc.pid, *(c.pid for c in children)}
        listening = [c.laddr for c in psutil.net_connections(kind="inet")
                     if c.pid in pids and c.status == psutil.CONN_LISTEN]
        assert len(listening) >= 1 + 2 * 2  # scheduler (+ its HTTP), nannies, workers
        assert all(a.ip == "127.0.0.1" and a.port != 8787 for a in listening), listening
        if group:
            os.killpg(proc.pid, signum)
        else:
            os.kill(proc.pid, signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code, err.decode(errors="replace")
    assert f"wecs-experiment: {said}" in err.decode()
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive
