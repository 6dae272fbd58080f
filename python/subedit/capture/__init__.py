"""Captures of a flat sample (``docs/capture-format.md``): format, writer, ingest, export, synthesis.

Layer 3: may import :mod:`subedit.model`, :mod:`subedit.io` and :mod:`subedit.errors`.

* :mod:`~subedit.capture.format` -- the manifest and its images, read and validated
* :mod:`~subedit.capture.beams` -- beam patterns and the ``2 rs`` image planner
* :mod:`~subedit.capture.writer` -- :class:`CaptureWriter`, published whole when complete
* :mod:`~subedit.capture.ingest` -- streaming ingest into the :class:`~subedit.model.stencil.StencilTensor`
* :mod:`~subedit.capture.export` -- crops and downsampled copies
* :mod:`~subedit.capture.synthesis` -- captures a material predicts, with a camera noise model
"""

from .beams import DEFAULT_BEAMS, as_beams, beam_pattern, check_beams, conflicting_pairs, image_spacing, plan_images
from .export import box_filter, crop_capture, downsample_capture, isolated_beams
from .format import (
    FORMAT,
    MANIFEST_FILE,
    VERSION,
    CaptureImage,
    CaptureManifest,
    read_capture_image,
    read_dark_frame,
    read_manifest,
)
from .ingest import classify_samples, ingest
from .synthesis import NoiseModel, exact_stencil, generate_capture, material_bssrdf_window
from .writer import CaptureWriter, write_capture

__all__ = [
    "DEFAULT_BEAMS", "FORMAT", "MANIFEST_FILE", "VERSION", "CaptureImage", "CaptureManifest", "CaptureWriter",
    "NoiseModel", "as_beams", "beam_pattern", "box_filter", "check_beams", "classify_samples", "conflicting_pairs",
    "crop_capture", "downsample_capture", "exact_stencil", "generate_capture", "image_spacing", "ingest",
    "isolated_beams", "material_bssrdf_window", "plan_images", "read_capture_image", "read_dark_frame",
    "read_manifest", "write_capture",
]
