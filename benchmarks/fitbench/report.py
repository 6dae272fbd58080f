"""Output of the fitting benchmark: fixed-width tables, JSON records, and matplotlib charts
(pyplot imported on first use, with the Agg backend)."""

from __future__ import annotations

import json
import platform
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .common import Context


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence], notes: Sequence[str] = ()) -> None:
    """A plain fixed-width table with a title and optional notes below."""
    cells = [[str(h) for h in headers]] + [[format_cell(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    line = "  ".join("-" * w for w in widths)
    print(f"\n{title}")
    for j, row in enumerate(cells):
        aligned = (c.rjust(w) if j and i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True)))
        print("  ".join(aligned))
        if j == 0:
            print(line)
    for note in notes:
        print(f"  {note}")


def format_cell(value) -> str:
    """Cells: floats to 4 significant digits, triples as a/b/c, None as '-'."""
    if value is None:
        return "-"
    if isinstance(value, (float, np.floating)):
        return f"{value:.4g}"
    if isinstance(value, tuple):
        return "/".join(f"{v:.3f}" for v in value)
    return str(value)


def to_json(value):
    """JSON-ready copies of numpy scalars, arrays, tuples and paths."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def save_json(ctx: Context, name: str, figures: dict) -> Path:
    """Write ``figures`` with the machine's description to ``OUT/name.json``."""
    path = ctx.out / f"{name}.json"
    record = {"benchmark": name, "device": ctx.device, "device_name": ctx.device_name, "host": platform.node(),
              "python": platform.python_version(), "seed": ctx.seed, **figures}
    path.write_text(json.dumps(to_json(record), indent=2))
    print(f"\nwrote {path}")
    return path


def pyplot():
    """matplotlib's pyplot on the Agg backend, imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Save and close a figure; print where it went."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    print(f"wrote {path}")
    return path


def error_map_figure(path: Path, error_map: np.ndarray, title: str,
                     decorate: Callable | None = None) -> Path:
    """An error map as an image with a colour bar (unmeasured points, -1, left blank)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 5))
    shown = np.ma.masked_less(error_map, 0.0)
    image = ax.imshow(shown, cmap="magma", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="relative error e_i")
    ax.set_title(title)
    ax.set_xlabel("x (pixels)")
    ax.set_ylabel("y (pixels)")
    if decorate:
        decorate(ax)
    return save_figure(fig, path)

