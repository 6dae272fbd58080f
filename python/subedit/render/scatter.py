"""The scattering sum's host side (docs/design.md sections 5.3, 5.4 and 5.10): point records in grid
order, the hash grid, and the table of pair weights that later frames reuse.

``B(x_o) = sum_j W_oj E_j`` with ``W_oj = Rd(o, j) A_j / pi`` (the quadrature of
:mod:`subedit.render.quadrature`): the weights depend on the points and their profiles, never on
the lights. :class:`ScatterPass` therefore

* keeps one :class:`~subedit.render.kernels.ScatterPoint` record per SubEdit point, in the order of
  their hash-grid cells, so a cell's points lie together in memory and the neighbours a query walks
  are read from a few cache lines (:func:`grid_order`);
* runs :func:`~subedit.render.kernels.scatter_kernel` (profiles evaluated for every pair) the first
  time; the second time, when the table fits :func:`table_budget`, the same kernel also stores each
  pair's slot and weight; from then on :func:`~subedit.render.kernels.scatter_cached_kernel` sums
  the stored weights, a plain sparse gather, to the same bits.

A one-off render (review, a single frame) pays nothing for the table; a preview or a shot whose
points and materials do not change reads it from the third frame on. A caller that knows more
frames follow (``sequence``: a multi-frame render, a farm job) has the first run store the table,
sized by :func:`~subedit.render.kernels.scatter_count_kernel` (the same candidates, no profile
evaluated), and reads it from the second frame on: one evaluation of every pair fewer per shot.
New points or materials make a new pass (``DeviceScene`` builds one), so the table never outlives
what it was computed from.
"""

from __future__ import annotations

import os

import numpy as np

from ..kernels import tiling
from ..kernels.device import wp
from . import kernels

#: Hash-grid cells per axis (cells wrap: a larger scene only puts more points in one hash bucket).
GRID_DIM = 128

#: Bytes of one stored pair: its slot (int32) and weight (vec3 of float32).
PAIR_BYTES = 16

#: Largest share of the device's free memory (CUDA) or of the machine's available memory (CPU) the
#: pair table may take.
TABLE_SHARE = 0.25


def grid_order(position: np.ndarray, cell: float) -> np.ndarray:
    """The order of points by their grid cell (z, then y, then x; by index within a cell)."""
    c = np.floor(np.asarray(position, np.float64) / max(cell, 1e-30)).astype(np.int64)
    if not len(c):
        return np.zeros(0, np.int32)
    c -= c.min(axis=0)
    n = c.max(axis=0) + 1
    if float(n[0]) * float(n[1]) * float(n[2]) < 2.0**62:  # one key, one stable sort: 3-4x a lexsort
        return np.argsort((c[:, 2] * n[1] + c[:, 1]) * n[0] + c[:, 0], kind="stable").astype(np.int32)
    return np.lexsort((c[:, 0], c[:, 1], c[:, 2])).astype(np.int32)


def table_budget(device) -> int:
    """Bytes the pair table may take on ``device`` (:data:`TABLE_SHARE` of what is free)."""
    dev = wp.get_device(device)
    if dev.is_cuda:
        free = dev.free_memory
    else:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            free = 1 << 30
    return int(TABLE_SHARE * free)


class ScatterPass:
    """Step 3 over the SubEdit points ``subset`` (scene indices) of a device scene (module notes).

    ``surface`` and ``profiles`` are the scene's records, ``cutoff`` the gather radius in ranges,
    ``max_range_mm`` the largest scaled range. ``queries``: the points (scene indices, within
    ``subset``) where B is computed, gathering from all of ``subset`` (a culled camera's visible
    points, docs/design.md section 5.9); None: every point of ``subset``. ``cache`` False always
    evaluates the profiles (no table), as an animated scene would every frame; ``sequence`` stores
    the table in the first run (module notes).
    """

    def __init__(self, surface: kernels.Surface, profiles: kernels.Profiles, subset: np.ndarray,
                 position: np.ndarray, cutoff: float, max_range_mm: float, mm_per_unit: float, device,
                 cache: bool = True, sequence: bool = False, queries: np.ndarray | None = None):
        self.dev = wp.get_device(device)
        self.mm_per_unit = float(mm_per_unit)
        self.log_shape = profiles.log_shape
        self.cache = cache
        self.sequence = sequence
        self.calls = 0
        self.table: tuple[wp.array, wp.array, wp.array] | None = None  # offsets, slots, weights
        self._first_pairs: wp.array | None = None
        count = len(position)
        # Gather radii and self terms of every point (scene order), then the records in grid order.
        radius = wp.zeros(count, dtype=wp.float32, device=self.dev)
        wp.launch(kernels.point_radius, dim=count, inputs=[profiles, cutoff, self.mm_per_unit], outputs=[radius],
                  device=self.dev)
        self_energy = wp.zeros(count, dtype=wp.vec3, device=self.dev)
        wp.launch(kernels.self_energy_kernel, dim=count, inputs=[surface, profiles, self.mm_per_unit],
                  outputs=[self_energy], device=self.dev)
        self.cell = float(cutoff * max_range_mm / self.mm_per_unit)
        order = np.asarray(subset, np.int32)[grid_order(position[subset], self.cell)]
        self.size = len(order)
        self.scene_index = wp.array(order, dtype=wp.int32, device=self.dev)
        self.points = wp.empty(self.size, dtype=kernels.ScatterPoint, device=self.dev)
        self.self_weight = wp.empty(self.size, dtype=wp.vec3, device=self.dev)
        self.radius = wp.empty(self.size, dtype=wp.float32, device=self.dev)
        wp.launch(kernels.scatter_points_kernel, dim=self.size,
                  inputs=[surface, profiles, radius, self_energy, self.scene_index, self.mm_per_unit],
                  outputs=[self.points, self.self_weight, self.radius], device=self.dev)
        self.grid_points = wp.array(np.ascontiguousarray(position[order], np.float32), dtype=wp.vec3, device=self.dev)
        self.grid = wp.HashGrid(GRID_DIM, GRID_DIM, GRID_DIM, device=self.dev)
        self.grid.build(self.grid_points, self.cell)
        slots = wp.empty(self.size, dtype=wp.int32, device=self.dev)
        wp.launch(kernels.grid_slots_kernel, dim=self.size, inputs=[self.grid.id], outputs=[slots], device=self.dev)
        slots = slots.numpy()
        if queries is not None:
            slots = slots[np.isin(order[slots], queries)]
        self.queries = wp.array(slots, dtype=wp.int32, device=self.dev)
        self.query_points = order[slots]  # the queries' scene indices, in query order
        self._none_i = wp.zeros(1, dtype=wp.int32, device=self.dev)
        self._none_v = wp.zeros(1, dtype=wp.vec3, device=self.dev)

    @property
    def table_bytes(self) -> int:
        """Bytes of the stored pair table (0 before it is built)."""
        return 0 if self.table is None else int(self.table[1].shape[0]) * PAIR_BYTES

    def run(self, e: wp.array, out: wp.array, pairs: wp.array) -> None:
        """B at the subset's points into ``out`` and their pair counts into ``pairs`` (scene order),
        from the irradiance ``e`` (scene order)."""
        e_grid = wp.empty(self.size, dtype=wp.vec3, device=self.dev)
        wp.launch(kernels.gather_vec3, dim=self.size, inputs=[e, self.scene_index], outputs=[e_grid], device=self.dev)
        if self.table is not None:
            offsets, slots, weights = self.table
            tiling.launch(kernels.scatter_cached_kernel, len(self.query_points),
                          inputs=[offsets, slots, weights, self.scene_index, e_grid, self.queries],
                          outputs=[out, pairs], device=self.dev)
        else:
            offsets, slots, weights = self._none_i, self._none_i, self._none_v
            # CUDA queries every point with the cell's radius: one cell's lanes then walk the same candidates.
            cell = self.cell if self.dev.is_cuda else 0.0
            counts = None
            if self.cache and self._first_pairs is not None:
                counts = self._first_pairs.numpy()[self.query_points]  # scene order to query order
            elif self.cache and self.sequence and self.calls == 0:
                counted = wp.empty(len(self.query_points), dtype=wp.int32, device=self.dev)
                tiling.launch(kernels.scatter_count_kernel, len(self.query_points),
                              inputs=[self.grid.id, self.points, self.radius, cell, self.queries], outputs=[counted],
                              device=self.dev)
                counts = counted.numpy()
            if counts is not None:
                table = self._allocate_table(counts)
                if table is not None:
                    offsets, slots, weights = self.table = table
                self._first_pairs = None
            tiling.launch(kernels.scatter_kernel, len(self.query_points),
                          inputs=[self.grid.id, self.points, self.log_shape, self.self_weight, self.radius,
                                  self.scene_index, e_grid, self.mm_per_unit, cell, offsets, self.queries],
                          outputs=[out, pairs, slots, weights], device=self.dev)
            if self.calls == 0 and self.cache and self.table is None:
                self._first_pairs = wp.clone(pairs)  # the table's sizes: the caller owns ``pairs``
        self.calls += 1

    def _allocate_table(self, counts: np.ndarray):
        """Offsets and empty slot and weight arrays for ``counts`` pairs per query (query order), or None
        when the table would take more than :func:`table_budget`."""
        offsets = np.concatenate([[0], np.cumsum(counts.astype(np.int64))])
        total = int(offsets[-1])
        if total >= 2**31 or total * PAIR_BYTES > table_budget(self.dev):
            self.cache = False
            return None
        return (wp.array(offsets.astype(np.int32), dtype=wp.int32, device=self.dev),
                wp.empty(max(total, 1), dtype=wp.int32, device=self.dev),
                wp.empty(max(total, 1), dtype=wp.vec3, device=self.dev))
