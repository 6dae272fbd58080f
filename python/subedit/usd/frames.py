"""Frame lists and per-frame output paths for ``subedit render``, following ``usdrecord``.

``--frames`` takes usdrecord's syntax: comma-separated FrameSpecs, each parsed by
``UsdUtils.TimeCodeRange.CreateFromFrameSpec`` (``101``, ``101:110``, ``101:110x2``,
``110:101x-1``, ``1.5:2.5x0.25``). Output paths carry one frame token: a usdrecord placeholder
of hashes (``####`` or ``####.##``; the whole placeholder is the zero-padded field width, the
hashes after the dot the decimal places, as in ``UsdAppUtils.framesArgs``, which the usd-core
wheels do not ship, hence the reimplementation) or a printf integer (``%d``, ``%4d``, ``%04d``).
A pattern has at most one token; any ``#`` in it, directories included, is part of one.

Where usdrecord only compares the placeholder's decimals with the FrameSpecs' strides, a frame
here must be shown exactly by the token (``####`` refuses frame 1.5 instead of rounding it onto
frame 2's file).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from pxr import Tf, Usd, UsdUtils

from ..errors import InputError
from .stage_io import usd_reason

#: The frame value of ``Usd.TimeCode.Default()`` (NaN): ``Usd.TimeCode(DEFAULT_TIME).IsDefault()``.
DEFAULT_TIME = Usd.TimeCode.Default().GetValue()
#: Most frames one ``--frames`` may ask for: a typo like ``1:1e9`` fails at once, not out of memory.
MAX_FRAMES = 100_000
#: Decimal places frames are rounded to: ``TimeCodeRange`` steps in binary floating point
#: (``0:1x0.1`` yields 0.30000000000000004), and the user meant the decimal frame they typed.
FRAME_DECIMALS = 9

_HASH_TOKEN = re.compile(r"#+(?:\.#+)?")
_PRINTF_TOKEN = re.compile(r"%0?\d*d")


def is_default_time(frame: float) -> bool:
    """Whether ``frame`` stands for ``Usd.TimeCode.Default()`` (see :data:`DEFAULT_TIME`)."""
    return math.isnan(frame)


def _frame_range(spec: str, part: str) -> UsdUtils.TimeCodeRange:
    where = f"frame spec {part!r}" + (f" in {spec!r}" if part != spec else "")
    try:
        time_range = UsdUtils.TimeCodeRange.CreateFromFrameSpec(part)
    except Tf.ErrorException as exc:
        raise InputError(f"invalid {where}: {usd_reason(exc)}") from exc
    if not part:
        raise InputError(f"invalid {where}: empty (use e.g. 101, 101:110 or 101:110x2)")
    if not time_range.IsValid():
        raise InputError(f"invalid {where}")
    start, end = time_range.startTimeCode.GetValue(), time_range.endTimeCode.GetValue()
    # USD accepts 'inf' as a frame, and iterating that range never ends.
    if not (math.isfinite(start) and math.isfinite(end)):
        raise InputError(f"invalid {where}: frames must be finite")
    return time_range


def parse_frames(spec: str | None, default: float | None = None) -> list[float]:
    """Frames of a usdrecord ``--frames`` spec, in the given order, duplicates dropped.

    Without a spec the result is ``[default]``; the caller passes the stage's start time code
    (usdrecord's choice) or None for ``[DEFAULT_TIME]``, i.e. render ``Usd.TimeCode.Default()``.
    """
    if spec is None:
        return [DEFAULT_TIME if default is None else float(default)]
    frames: list[float] = []
    seen: set[float] = set()
    for part in spec.split(","):
        part = part.strip()  # "101, 105" reads naturally; USD itself rejects the blank
        time_range = _frame_range(spec, part)
        start, end = time_range.startTimeCode.GetValue(), time_range.endTimeCode.GetValue()
        count = math.floor(abs(end - start) / abs(time_range.stride) + 1e-9) + 1
        if len(frames) + count > MAX_FRAMES:
            raise InputError(f"frame spec {spec!r} asks for more than {MAX_FRAMES} frames")
        for time_code in time_range:
            frame = round(time_code.GetValue(), FRAME_DECIMALS) + 0.0  # + 0.0: -0.0 becomes 0.0
            if frame not in seen:
                seen.add(frame)
                frames.append(frame)
    return frames


def _tokens(pattern: str) -> list[re.Match]:
    """The frame tokens of an output pattern, in order of position."""
    return sorted([*_HASH_TOKEN.finditer(pattern), *_PRINTF_TOKEN.finditer(pattern)], key=lambda m: m.start())


def has_frame_token(pattern: str) -> bool:
    """Whether an output pattern has a frame token (``#`` placeholder or ``%d``-style)."""
    return bool(_tokens(pattern))


def _single_token(pattern: str) -> re.Match | None:
    tokens = _tokens(pattern)
    if len(tokens) > 1:
        raise InputError(f"{pattern} has more than one frame token ({', '.join(t.group() for t in tokens)}); "
                         "use exactly one, e.g. #### or %04d")
    return tokens[0] if tokens else None


def _decimals_needed(frame: float) -> int:
    """Fewest decimal places that show ``frame`` exactly (up to :data:`FRAME_DECIMALS`)."""
    for places in range(FRAME_DECIMALS + 1):
        if abs(round(frame, places) - frame) <= 0.5 * 10.0 ** -FRAME_DECIMALS:
            return places
    return FRAME_DECIMALS


def _show(frame: float) -> str:
    """A frame as the user would write it: 101, 101.5, 0.25."""
    return f"{frame:.{_decimals_needed(frame)}f}"


def expand_output(pattern: str, frame: float) -> str:
    """``pattern`` with its frame token replaced by ``frame``; a pattern without a token is returned as is."""
    token = _single_token(pattern)
    if token is None:
        return pattern
    text = token.group()
    if is_default_time(frame):
        raise InputError(f"{pattern} has a frame token ({text}) but the frame is the default time code; "
                         "ask for frames explicitly")
    needed = _decimals_needed(frame)
    if text.startswith("#"):
        places = len(text.partition(".")[2])
        if needed > places:
            raise InputError(f"{pattern}: the frame token {text} cannot show frame {_show(frame)} exactly; "
                             f"use {needed} decimal place(s), e.g. ####.{'#' * needed}")
        value = f"{frame:0{len(text)}.{places}f}"  # usdrecord's '{frame:0W.Pf}', W the whole placeholder
    else:
        if needed:
            raise InputError(f"{pattern}: {text} needs whole frames, not {_show(frame)}; "
                             f"use a # token with decimals, e.g. ####.{'#' * needed}")
        value = text % round(frame)
    return pattern[:token.start()] + value + pattern[token.end():]


def check_output_pattern(pattern: str, frames: Iterable[float]) -> list[str]:
    """Check an output pattern against the frames to render; return the output path of each frame.

    :class:`InputError` when several frames share a pattern without a token, when the pattern has
    more than one token, or when a token cannot show a frame exactly.
    """
    frames = list(frames)
    token = _single_token(pattern)
    if token is None and len(frames) > 1:
        raise InputError(f"{pattern} has no frame token (# or %04d) but {len(frames)} frames were asked for")
    paths = [expand_output(pattern, frame) for frame in frames]
    first: dict[str, float] = {}
    for frame, path in zip(frames, paths, strict=True):
        if path in first and token is not None:
            raise InputError(f"{pattern}: frames {_show(first[path])} and {_show(frame)} would both write {path}")
        first.setdefault(path, frame)
    return paths
