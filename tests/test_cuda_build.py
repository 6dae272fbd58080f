"""The fit's kernels compile for CUDA on a machine without a GPU (docs/design.md section 2.5).

CI has no GPU, so a kernel whose CUDA path alone is broken (a CUDA-only branch, a type that the CPU's
C++ accepts and NVRTC does not) would otherwise first fail on the farm. Warp compiles a module ahead
of time for an architecture through NVRTC, which its wheel ships: here for the H100's sm_90, as PTX.
"""

from __future__ import annotations

from subedit.fit import solver
from subedit.kernels.device import wp


def test_the_fit_kernels_compile_for_cuda(tmp_path):
    files = wp.compile_aot_module(solver, arch=90, module_dir=tmp_path, use_ptx=True)
    ptx = [f for f in files if str(f).endswith(".ptx")]
    assert ptx, files
    text = ptx[0].read_text()
    for kernel in ("poisson_step", "normal_product", "ring_profiles", "model_error", "poisson_targets"):
        assert f"{kernel}_" in text and ".entry" in text, kernel
