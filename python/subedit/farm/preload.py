"""A Dask worker preload: the renderer imported and Warp initialised when the worker starts
(docs/design.md section 5.7).

``dask worker tcp://HOST:8786 --preload subedit.farm.preload`` (a local cluster passes it itself).
Dask imports this module while it builds the worker and calls :func:`dask_setup` before the worker
registers with the scheduler, so the toolkit's imports (USD, Warp, OpenImageIO, OpenColorIO: about
a second per process) and ``wp.init`` are paid once per worker process at start, not by the first
task of every job that worker runs. A worker offering the resource ``GPU`` initialises Warp as a
``cuda`` job would, any other as a ``cpu`` one (section 5.7: what each says on stderr).

Kernels are not loaded here: with a cold kernel cache that is a compilation of minutes, which the
first task pays as it always has, and Dask's start-up timeouts do not.
"""

from __future__ import annotations

from . import fitting, tasks  # noqa: F401  (fitting: imported for ``farm fit`` tasks)


def dask_setup(worker) -> None:
    """Initialise Warp in ``worker``'s process, the way its tasks' device will want it."""
    gpu = worker.state.total_resources.get("GPU", 0) >= 1
    tasks.warm_worker("cuda" if gpu else "cpu")
