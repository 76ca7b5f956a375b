"""The ``dask.distributed`` cluster a Monte Carlo study runs on (docs/montecarlo.md).

:func:`open_client` yields a ``distributed.Client``: either on a new ``LocalCluster`` —
worker *processes* of one thread each (the batch kernels hold the GIL only to start a
block, but one process per core keeps each worker's numba and numpy state its own),
every socket on 127.0.0.1, no dashboard unless asked for — or connected to an existing
scheduler at ``tcp://HOST:PORT``, whose workers must have this package installed (they
import ``wecs_experiments.montecarlo.run_chunk``). Leaving the block closes the client
and, for a local cluster, stops its workers and scheduler, also on Ctrl-C: the local
workers ignore SIGINT (:func:`dask_setup`, run in each as a dask preload), so a
terminal's Ctrl-C, which reaches the whole process group, interrupts only this process,
which cancels the tasks and closes the cluster in order.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from distributed import Client

#: Loopback: the local cluster's scheduler, workers, nannies and (if asked) dashboard.
LOCAL_HOST = "127.0.0.1"
#: The dashboard's port when ``--dask-dashboard`` gives none.
DEFAULT_DASHBOARD_PORT = 8787
#: How long to wait for an existing scheduler to answer, s.
CONNECT_TIMEOUT_S = 10.0
_ADDRESS = re.compile(r"tcp://(?P<host>[A-Za-z0-9._-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})")


class ClusterError(ValueError):
    """A cluster option that cannot work (one line)."""


def machine_cores() -> int:
    """The cores this process may run on (the local cluster's default worker count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def check_scheduler_address(text: str) -> str:
    """``tcp://HOST:PORT`` with 1 ≤ PORT ≤ 65535, else :class:`ClusterError`."""
    m = _ADDRESS.fullmatch(text)
    if m is None or not 1 <= int(m["port"]) <= 65535:
        raise ClusterError(f"--scheduler must be tcp://HOST:PORT (PORT 1..65535), got {text!r}")
    return text


def check_dashboard_available() -> None:
    """The dashboard needs bokeh, which is not a dependency: say so before starting."""
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        raise ClusterError("--dask-dashboard needs the bokeh package "
                           "(pip install 'bokeh>=3.1'), which is not installed")


def dask_setup(worker: object) -> None:
    """Dask preload of the local cluster's workers: ignore SIGINT (see the module
    docstring); in a worker thread of this process (``processes=False``) nothing."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class Cluster:
    """An open client and what it runs on."""

    client: Client
    #: ``"LocalCluster(K processes × 1 thread, 127.0.0.1)"`` or the scheduler address
    description: str
    #: opening it took, s
    startup_s: float
    #: the dashboard's link, if one was started
    dashboard: str | None = None


@contextlib.contextmanager
def open_client(*, scheduler: str | None = None, workers: int | None = None,
                dashboard_port: int | None = None, processes: bool = True) -> Iterator[Cluster]:
    """A client on an existing scheduler (``scheduler``) or on a new local cluster of
    ``workers`` single-threaded workers (default: :func:`machine_cores`) on 127.0.0.1,
    with a dashboard on 127.0.0.1:``dashboard_port`` if given. processes False: the
    workers are threads of this process (tests; the tasks and their results still go
    through the scheduler and tcp on 127.0.0.1, serialised)."""
    import dask
    from distributed import Client, LocalCluster

    start = time.perf_counter()
    if scheduler is not None:
        if workers is not None or dashboard_port is not None:
            raise ClusterError("--workers and --dask-dashboard apply to the local cluster, "
                               "not with --scheduler")
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise OSError(f"cannot reach the dask scheduler at {scheduler} "
                          f"({type(exc).__name__}: {' '.join(str(exc).split())})") from exc
        with client:
            yield Cluster(client, scheduler, time.perf_counter() - start)
        return
    k = machine_cores() if workers is None else workers
    if k <= 0:
        raise ClusterError(f"--workers must be >= 1, got {k}")
    dash = None if dashboard_port is None else f"{LOCAL_HOST}:{dashboard_port}"
    # The workers' statistical profiler (a thread sampling every 10 ms) feeds only the
    # dashboard: off without one. The scheduler serves HTTP (health, metrics) even without
    # a dashboard, by default on port 8787: without one, on a free loopback port.
    http = {} if dash is not None else {"dashboard_address": f"{LOCAL_HOST}:0"}
    with dask.config.set({"distributed.worker.profile.enabled": dash is not None}), \
            LocalCluster(n_workers=k, threads_per_worker=1, processes=processes,
                         protocol="tcp://", host=LOCAL_HOST, dashboard_address=dash,
                         worker_dashboard_address=None, preload=[__name__],
                         scheduler_kwargs=http, silence_logs=logging.ERROR) as cluster, \
            Client(cluster, set_as_default=False) as client:
        kind = ("process" if k == 1 else "processes") if processes else \
            ("thread" if k == 1 else "threads")
        yield Cluster(client, f"LocalCluster({k} {kind} × 1 thread, {LOCAL_HOST})",
                      time.perf_counter() - start,
                      client.dashboard_link if dash is not None else None)
