"""Fit performance (issue 16, docs/design.md section 2.10): the fast preparation and post-processing
give what the straightforward formulas they replace give, and the whole fit the same material."""

from __future__ import annotations

import numpy as np
import pytest
from subedit import capture, fit
from subedit.fit import fitting, solver
from subedit.model import analytic


@pytest.fixture(scope="module")
def tensor(tmp_path_factory):
    """A 14 x 12 veined wax at 0.25 mm, rs = 1 mm (K = 49), with shot noise: zeros, floors and repeats."""
    weight = analytic.marble_pattern(12, 14, seed=2)
    material = analytic.blended_material(weight, analytic.YELLOW_WAX, analytic.BLUE_WAX, max_radius=1.0,
                                         pixel_pitch=0.25, segments=8)
    folder = tmp_path_factory.mktemp("paths") / "cap"
    capture.generate_capture(material, folder, noise=capture.NoiseModel(photons=200), seed=4)
    return capture.ingest(folder)


# The formulas the fast paths replaced, kept here as the reference.

def reference_targets(tensor) -> np.ndarray:
    valid = tensor.valid
    return np.where(valid, 2.0 * np.log(np.where(valid, tensor.rd, 1.0)), 0.0).astype(np.float32)


def reference_floor_fraction(rd, observed, floor) -> float:
    return float((observed & (rd <= floor * (1 + 1e-6))).sum() / max(observed.sum(), 1))


def test_preparation_equals_the_reference_formulas(tensor):
    assert tensor.zero.any() and tensor.valid.any()
    np.testing.assert_array_equal(fitting.log_targets(tensor), reference_targets(tensor))       # same float32 ops
    observed = tensor.observed()
    floor = fitting.noise_floor(tensor)
    # The float32 comparison against the rounded-down limit counts exactly the float64 one's pairs,
    # including a value placed exactly on the limit and one just above it.
    rd = np.where(observed, tensor.rd, np.float32(0.0))
    limit = floor * (1 + 1e-6)
    rd[0, 0] = np.float32(limit)
    rd[0, 1] = np.nextafter(np.float32(limit), np.float32(np.inf))
    assert fitting.at_floor_fraction(rd, observed, floor) == reference_floor_fraction(rd, observed, floor)
    assert 0 < fitting.at_floor_fraction(rd, observed, floor) < 1


def test_device_support_counts_equal_the_host_loop(tensor):
    options = fit.FitOptions(segments=8)
    stencil = solver.build_stencil(tensor.offsets, tensor.radii_mm, tensor.max_radius_mm, options.segments)
    y = fitting.log_targets(tensor)
    system = solver.NormalSystem(y, fitting.pair_weights(tensor, "uniform"), stencil, tensor.width, tensor.height,
                                 options.lam, "cpu", mean_weight=1.0)
    node_r, node_w = fitting.pixel_nodes(tensor, "pixel")
    observed = tensor.observed()
    forward = solver.ForwardModel(system, tensor.rd, observed, node_r, node_w)
    np.testing.assert_array_equal(forward.point_support(), fitting.pair_support(tensor, observed))
    np.testing.assert_array_equal(forward.point_support(forward.upload_mask(tensor.valid)),
                                  fitting.pair_support(tensor))


def test_the_fast_fit_gives_the_reference_material(tensor, monkeypatch):
    """The whole fit, with every replaced helper swapped back for its reference formula, stores the same
    material: the same float32 operations in the same order, so equal to float32 rounding (in practice
    bit for bit; 1e-6 relative allows a reordered sum)."""
    options = fit.FitOptions(segments=8, outer_iters=3)
    fast = fit.fit_tensor(tensor, options)
    with monkeypatch.context() as patch:
        patch.setattr(fitting, "log_targets", reference_targets)
        patch.setattr(fitting, "at_floor_fraction", reference_floor_fraction)
        patch.setattr(solver.ForwardModel, "point_support",
                      lambda self, mask=None: fitting.pair_support(tensor, tensor.observed()))
        slow = fit.fit_tensor(tensor, options)
    assert fast.outer_iterations == slow.outer_iterations and fast.iterations == slow.iterations
    for name in ("albedo", "range", "shape"):
        np.testing.assert_allclose(getattr(fast.material, name), getattr(slow.material, name), rtol=1e-6, atol=0)
    np.testing.assert_allclose(fast.error_map, slow.error_map, rtol=1e-6, atol=1e-9)
    assert fast.floor_fraction == slow.floor_fraction and fast.filled == slow.filled
    assert fast.noise_floor == slow.noise_floor
