"""Kernel launches over tiles run on every CPU core (docs/design.md section 5.11).

Warp runs a CPU launch on one thread. Its CPU kernels are entered through ``ctypes``, which releases
the GIL for the call, so launches of disjoint sub-ranges from a pool of Python threads run on all
cores at once: :func:`launch` splits a 1-D launch into :data:`TILES_PER_CORE` tiles per core, each
a launch of the same kernel with its ``first`` index (the kernel's last input, ``tid + first`` the
item it computes). Every item is computed by the same code from the same inputs whatever the
tiling, and each writes only its own outputs, so the result is bitwise the same as one launch and
does not depend on the number of threads or on which thread ran which tile. On CUDA, and for
launches too small to pay for the threads, it is one ordinary launch with ``first = 0``.

:func:`map_blocks` runs host array work (numpy, which releases the GIL in its loops) over blocks
of items on the same pool, with the same guarantee when each block writes only its own items, on at
most :data:`HOST_THREADS` of its threads at once (:func:`host_workers`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from .. import cores
from .device import wp

#: Tiles per worker thread: small enough that an uneven tile (shadowed points, background pixels)
#: does not leave a core idle at the end, large enough that the ~30 us per launch stays negligible.
TILES_PER_CORE = 4

#: Launches below this many items run as one (a tile's launch overhead would outweigh the work).
MIN_TILED = 4096

#: Threads that run :func:`map_blocks`' host array work at once. Its numpy calls are short (a block of a
#: few thousand profiles' float64 arrays), so each thread takes the GIL back between them, and beyond a
#: few threads they mostly wait for it: the fit's stored material took 0.30 s on one thread of this
#: 2-core CPU, 0.21 s on two and 0.55 s on sixteen; 0.42 s on all sixteen cores of an H200's host
#: (docs/benchmarks.md, "Host work on a few threads").
HOST_THREADS = 4

_pool: tuple[int, ThreadPoolExecutor] | None = None  # (threads, pool), made on the first tiled launch
_pool_lock = threading.Lock()


def cpu_workers() -> int:
    """The threads a tiled CPU launch uses: :func:`subedit.cores.threads` (the cores this process may run
    on; ``SUBEDIT_CPU_THREADS`` overrides, 1 turns tiling off)."""
    return cores.threads()


def host_workers() -> int:
    """The threads :func:`map_blocks` uses by default: :func:`cpu_workers`, at most :data:`HOST_THREADS`."""
    return min(cpu_workers(), HOST_THREADS)


def _executor(workers: int) -> ThreadPoolExecutor:
    """The shared pool of ``workers`` threads (a new one when the count changes)."""
    global _pool
    with _pool_lock:
        if _pool is None or _pool[0] != workers:
            if _pool is not None:
                _pool[1].shutdown(wait=False)  # a launch still using it finishes its tiles
            _pool = (workers, ThreadPoolExecutor(max_workers=workers, thread_name_prefix="subedit-tile"))
        return _pool[1]


def tiles(count: int, workers: int, min_items: int | None = None) -> list[tuple[int, int]]:
    """``(first, size)`` of the tiles of ``count`` items for ``workers`` threads (one tile when untiled:
    one thread, or fewer than ``min_items`` items, default :data:`MIN_TILED`)."""
    small = count < (MIN_TILED if min_items is None else min_items)
    n = 1 if workers <= 1 or small else min(count, workers * TILES_PER_CORE)
    edges = [count * k // n for k in range(n + 1)]
    return [(edges[k], edges[k + 1] - edges[k]) for k in range(n) if edges[k + 1] > edges[k]]


def launch(kernel, dim: int, inputs: list, outputs: list, device=None, workers: int | None = None,
           min_items: int | None = None) -> None:
    """``wp.launch(kernel, dim, inputs + [first], outputs)`` over tiles run concurrently on a CPU
    device (module notes); one launch on CUDA. ``workers`` defaults to :func:`cpu_workers`;
    ``min_items`` (default :data:`MIN_TILED`) is the smallest launch worth tiling, lower for items of
    much work (a point's whole stencil), higher for items of a few operations."""
    dev = wp.get_device(device)
    if dev.is_cuda:
        wp.launch(kernel, dim=dim, inputs=[*inputs, 0], outputs=outputs, device=dev)
        return
    workers = cpu_workers() if workers is None else workers
    parts = tiles(int(dim), workers, min_items)
    if len(parts) <= 1:
        if dim > 0:
            wp.launch(kernel, dim=dim, inputs=[*inputs, 0], outputs=outputs, device=dev)
        return
    # Load (and if need be compile) the module on this thread first: the tiles then only launch.
    wp.load_module(kernel.module, device=dev)
    pool = _executor(workers)
    futures = [pool.submit(wp.launch, kernel, dim=size, inputs=[*inputs, first], outputs=outputs, device=dev)
               for first, size in parts]
    for f in futures:
        f.result()  # re-raise a tile's error here


def map_blocks(work: Callable[[slice], None], count: int, block: int, workers: int | None = None) -> None:
    """``work(items)`` for each slice of ``block`` consecutive items of ``count``, run concurrently by
    ``workers`` threads (default :func:`host_workers`) of the same pool as :func:`launch` (host array
    work: numpy releases the GIL in its loops). Each call must write only its own items' outputs and
    launch no tiled kernel (the pool's threads would wait on themselves); the result then does not
    depend on the threads. One thread, or one block, runs on the caller's. A block's error is raised
    here; the blocks not yet started are then skipped."""
    blocks = [slice(start, min(start + block, count)) for start in range(0, count, block)]
    workers = min(host_workers() if workers is None else workers, len(blocks))
    if workers <= 1:
        for items in blocks:
            work(items)
        return
    pending, lock, failed = iter(blocks), threading.Lock(), threading.Event()

    def drain() -> None:  # one thread's share: the next block not yet taken, until none is left
        while not failed.is_set():
            with lock:
                items = next(pending, None)
            if items is None:
                return
            try:
                work(items)
            except BaseException:
                failed.set()
                raise

    # The pool keeps launch()'s size (a new size would make a new pool); only ``workers`` of it run here.
    pool = _executor(max(workers, cpu_workers()))
    futures = [pool.submit(drain) for _ in range(workers)]
    for f in futures:
        f.result()  # re-raise a block's error here
