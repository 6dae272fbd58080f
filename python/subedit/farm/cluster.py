"""Where a farm job runs: a scheduler started with Dask's own CLI, or a cluster on this machine.

``dask scheduler`` on one machine and ``dask worker tcp://HOST:8786`` on each render node make a
farm; :func:`connect` with its address submits to it. Without an address a local cluster is
started for the job and shut down after it: ``workers`` worker processes of one thread each
(Warp runs a CPU launch on one thread, so one worker per core), or with ``gpus`` one worker per
GPU, each owning its card through ``CUDA_VISIBLE_DEVICES`` and offering the resource ``GPU=1``.
Local workers preload :mod:`subedit.farm.preload` (the renderer imported and Warp initialised as the
worker starts, not in its first task); a farm's ``dask worker`` should name it with ``--preload``.
"""

from __future__ import annotations

import logging
import os
import signal
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

from .. import cores
from ..errors import InputError

#: The interface a local cluster listens on: this machine only.
LOCALHOST = "127.0.0.1"
#: Log level of a local cluster's scheduler and workers, whose stderr is the command's. Their errors
#: reach the client as task errors and lost workers, which the command reports in its own lines; what
#: they would log besides is shutdown noise, e.g. a worker's heartbeat cut off by a Ctrl-C that closed
#: the scheduler first (a traceback after "subedit farm: interrupted").
LOCAL_LOG_LEVEL = logging.CRITICAL
#: Seconds to wait for a scheduler to answer.
CONNECT_TIMEOUT = 10.0
#: Seconds to wait for a job's first worker (a local cluster's workers import the toolkit first).
WORKER_TIMEOUT = 60.0
#: What every local worker preloads (and what ``dask worker --preload`` should name on a farm).
PRELOAD = "subedit.farm.preload"
#: Dask settings of a local cluster, which has no dashboard to feed: no statistical profiler sampling
#: each worker's task thread every 10 ms, and the event loops' watchdog tick and system monitor at
#: 1 s and 5 s instead of 20 ms and 0.5 s. On two cores with both workers busy these periodic
#: callbacks took their CPU from the renders: the client's loop (which also runs the scheduler) from
#: 6.1 to 2.4 % of a core, each worker's main thread from 5.3 to 3.3 % (docs/design.md section 5.7).
#: Memory limits are unchanged. A farm's own scheduler and workers keep the settings they are given.
LOCAL_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s",
                "distributed.admin.system-monitor.interval": "5s"}


def default_workers(gpu: bool) -> int:
    """Local workers when none are asked for: one per core on the CPU, one GPU worker otherwise (the
    command line asks Warp how many GPUs there are)."""
    return 1 if gpu else cores.available()


def local_cluster(workers: int, gpu: bool = False):
    """A cluster on this machine (module notes, :data:`LOCAL_CONFIG`); the caller closes it."""
    import dask
    from distributed import LocalCluster

    if workers < 1:
        raise InputError(f"--workers must be at least 1, not {workers}")
    # The scheduler reads the settings as it starts; each worker process is given them as it spawns.
    with warnings.catch_warnings(), dask.config.set(LOCAL_CONFIG):
        # The scheduler's HTTP server (health routes, even without a dashboard) tries port 8787 first
        # and warns on stderr when another process holds it; any free port serves a local job.
        warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
        if not gpu:
            # The cores are shared out: each worker's CPU launches run on its share of them
            # (kernels.tiling), so N workers on N cores do not each start a thread per core. A
            # SUBEDIT_CPU_THREADS already set is the user's and is inherited as it is.
            share = max(1, cores.available() // workers)
            threads = os.environ.get(cores.THREADS_VARIABLE, "").strip() or str(share)
            return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                host=LOCALHOST, silence_logs=LOCAL_LOG_LEVEL, env={cores.THREADS_VARIABLE: threads},
                                preload=[PRELOAD])
        return _gpu_cluster(workers)


def _gpu_cluster(workers: int):
    """One GPU worker per card (module notes)."""
    from distributed import Nanny, Scheduler, SpecCluster

    spec = {f"gpu-{i}": {"cls": Nanny, "options": {"nthreads": 1, "resources": {"GPU": 1}, "host": LOCALHOST,
                                                    "env": {"CUDA_VISIBLE_DEVICES": str(i)},
                                                    "preload": [PRELOAD], "silence_logs": LOCAL_LOG_LEVEL}}
            for i in range(workers)}
    scheduler = {"cls": Scheduler, "options": {"dashboard_address": None, "host": LOCALHOST}}
    return SpecCluster(workers=spec, scheduler=scheduler, silence_logs=LOCAL_LOG_LEVEL)


@contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, gpu: bool = False) -> Iterator:
    """A Dask ``Client`` of ``scheduler`` (an address such as ``tcp://farm:8786``), else of a local cluster
    of ``workers`` workers; an unreachable scheduler, or one with no worker (no GPU worker for ``gpu``),
    is an :class:`InputError`."""
    from distributed import Client

    if scheduler is not None and workers is not None:
        raise InputError("give --scheduler or --workers, not both")
    cluster = None
    try:
        if scheduler is None:
            cluster = local_cluster(workers or default_workers(gpu), gpu)
            address = cluster
        else:
            address = scheduler
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"{scheduler}: cannot reach the Dask scheduler ({error_line(exc)})") from None
        with client:
            _check_workers(client, scheduler, gpu)
            if cluster is not None:
                client.run(_ignore_interrupts)
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def _ignore_interrupts() -> None:
    """Run on a local cluster's worker processes (on their main thread): a Ctrl-C reaches the whole
    process group, and it is the client's to handle, by shutting the cluster down."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _check_workers(client, scheduler: str | None, gpu: bool) -> None:
    try:
        client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
    except TimeoutError:
        raise InputError(f"{scheduler or 'local cluster'}: no Dask worker joined within {WORKER_TIMEOUT:g} s "
                         "(start one with: dask worker SCHEDULER_ADDRESS)") from None
    if gpu:
        workers = client.scheduler_info().get("workers", {}).values()
        if not any(w.get("resources", {}).get("GPU", 0) >= 1 for w in workers):
            raise InputError(f"{scheduler or 'local cluster'}: no worker offers the resource GPU, which "
                             "--device cuda tasks ask for (start GPU workers with: dask worker SCHEDULER_ADDRESS "
                             "--nthreads 1 --resources GPU=1, one per GPU with CUDA_VISIBLE_DEVICES)")


def error_line(exc: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(exc).split()) or type(exc).__name__
