"""Streaming ingest of a capture into the :class:`~subedit.model.stencil.StencilTensor`.

:func:`ingest` streams the images, ``rd[i, k, c] = Rd(x_i, x_i + d_k)`` over the fixed stencil of
offsets ``d_k`` with ``|d_k| h <= rs``, plus a validity mask. A pool of threads (a few:
:data:`DECODING_THREADS`) decodes the images ahead of the caller; OpenImageIO and numpy release the
GIL for most of an image's work, not all of it. When no pixel is a beam twice, the thread that
decoded an image also stores its windows, whole rows of the tensor that no other image writes
(:class:`_ImageStore`); otherwise the calling thread adds the encoded windows of many images at
once, repeats in rounds (docs/design.md section 2.10). Peak memory is the tensor plus a few padded
images and windows per thread (and one batch's windows with repeats)."""

from __future__ import annotations

import math
import os
import threading
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace
from typing import TypeVar

import numpy as np

from .. import cores
from ..errors import InputError
from ..io import limits, textures
from ..model.material import CHANNELS
from ..model.stencil import StencilTensor, stencil_offsets, stencil_radii
from .format import (
    MANIFEST_FILE,
    CaptureManifest,
    capture_folder,
    read_capture_channels,
    read_dark_frame,
    read_manifest,
)

#: Ingest counts repeats per entry in one byte: no pixel may be a beam in more images than this.
MAX_REPEATS = 255
#: Entries per chunk of ingest's final in-place pass and per accumulation batch: at most this many
#: (temporaries near 20 MB), at most a sixteenth of the tensor (so they stay small beside it), and at
#: least :data:`MIN_CHUNK_ENTRIES` (or one image's windows, for a batch).
MAX_CHUNK_ENTRIES = 1 << 20
MIN_CHUNK_ENTRIES = 1 << 15
#: Images each decoding thread works ahead of the accumulation (bounds the decoded images held).
READ_AHEAD = 2
#: Most decoding threads by default. Each image holds the GIL for part of its read and store (its open,
#: the binding's calls, a dozen numpy calls on small arrays), so past a few threads they queue for it: on
#: a 16-core H100 machine ingest of a 110² capture took 1.06 / 0.93 / 1.42 s on 1 / 4 / 16 threads and
#: only reading its images 0.91 / 0.46 / 0.63 s (docs/benchmarks.md, "The whole fit on this CPU, re-measured").
DECODING_THREADS = 4
#: Tasks per decoding thread when every image is queued at once (``map_images(ahead=None)``): each task
#: decodes and stores a run of consecutive images, so the caller takes one list of results a task instead
#: of one future an image. A future's hand-off between threads cost 40-90 us an image on a 2-core CPU
#: (the store of a 110² capture alone: 0.15 s in a loop, 0.22-0.30 s through a pool of one thread), and
#: the caller's wake-ups queue for the GIL with the decoding threads (docs/benchmarks.md, ingest).
TASKS_PER_THREAD = 8
# Per-sample reason codes; a higher code wins when an entry is invalid in every repeat, so the
# reason an entry is counted under does not depend on the order of the images.
VALID, NON_POSITIVE, SATURATED, NON_FINITE = 0, 1, 2, 3

Progress = Callable[[int, int], None]
T = TypeVar("T")


def exit_pixels(beams: np.ndarray, offsets: np.ndarray, width: int, height: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point rows ``(B,)`` of the beams, flat exit pixels ``(B, K)`` (0 where outside) and the inside mask."""
    ex = beams[:, None, 0].astype(np.intp) + offsets[None, :, 0]
    ey = beams[:, None, 1].astype(np.intp) + offsets[None, :, 1]
    inside = (ex >= 0) & (ex < width) & (ey >= 0) & (ey < height)
    exits = np.where(inside, ey * width + ex, 0)
    rows = beams[:, 1].astype(np.intp) * width + beams[:, 0]
    return rows, exits, inside


def window_steps(offsets: np.ndarray, padded_width: int, channels: int) -> np.ndarray:
    """Flat index steps ``(K, C)`` of offset ``d_k``, channel ``c`` in interleaved padded images ``(H', W', C)``.

    ``intp``, the index type ``np.take`` works in (narrower indices would be converted per call).
    """
    step = (offsets[:, 1].astype(np.intp) * padded_width + offsets[:, 0]) * channels
    return step[:, None] + np.arange(channels, dtype=np.intp)[None, :]


def window_index(beams: np.ndarray, steps: np.ndarray, padded_width: int, pad: int) -> np.ndarray:
    """Flat indices ``(B, K, C)`` of the beams' exit samples in interleaved images padded by ``pad`` a side.

    With ``pad >= max |d|`` every exit lies in the padded image, so no inside test is needed: the
    index is the beam's own plus a fixed step per offset and channel (:func:`window_steps`), one
    addition per window entry.
    """
    base = ((beams[:, 1].astype(np.intp) + pad) * padded_width + (beams[:, 0] + pad)) * steps.shape[1]
    # (B, 1) + (1, K C): a contiguous inner loop of K C additions rather than K loops of C.
    return (base[:, None] + steps.reshape(1, -1)).reshape(len(beams), *steps.shape)


def padded_planes(width: int, height: int, pad: int, fill: float) -> np.ndarray:
    """An interleaved float32 image ``(H + 2 pad, W + 2 pad, 3)`` whose border of ``pad`` holds ``fill``."""
    return np.full((height + 2 * pad, width + 2 * pad, len(CHANNELS)), fill, dtype=np.float32)


def padded_encoder(width: int, height: int, pad: int, dark: np.ndarray | None, saturation: float | None
                   ) -> Callable[..., np.ndarray]:
    """``raw (H, W, C) -> (H + 2 pad, W + 2 pad, C)``: :func:`encode_samples` inside a border of 0.

    An exit outside the sample reads 0 from the border, which changes no sum, so the windows are
    gathered without a mask (:func:`window_index`). Interleaved, as the decoded images are, so
    every pass is contiguous; ``out`` (a padded image with a border of 0) is reused when given.
    """
    def encode(raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        planes = padded_planes(width, height, pad, 0.0) if out is None else out
        encode_samples(raw, dark, saturation, out=planes[pad:pad + height, pad:pad + width])
        return planes
    return encode


def classify_samples(raw: np.ndarray, dark: np.ndarray | None, saturation: float | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Dark-subtracted values and per-sample reason codes (0 valid) of ``(..., 3)`` samples, both ``(N, 3)``.

    ``raw`` is an ``(H, W, 3)`` image or samples gathered from images, ``dark`` the matching dark
    samples. Saturation is judged on the stored value, before the dark frame is subtracted (the
    sensor clips what it records); a non-finite value wins over saturation, saturation over ``<= 0``.
    """
    values = raw if dark is None else raw - dark
    codes = np.zeros(values.shape, dtype=np.uint8)
    with np.errstate(invalid="ignore"):
        codes[values <= 0] = NON_POSITIVE
        if saturation is not None:
            codes[raw >= saturation] = SATURATED
    codes[~np.isfinite(values)] = NON_FINITE
    return values.reshape(-1, 3), codes.reshape(-1, 3)


def encode_samples(raw: np.ndarray, dark: np.ndarray | None, saturation: float | None,
                   out: np.ndarray | None = None) -> np.ndarray:
    """Samples ``(..., 3)`` as one float32 array: the dark-subtracted value where valid (> 0), else ``-code``.

    The codes and their precedence are :func:`classify_samples`'s; carrying them in the value
    itself lets ingest gather and add one array instead of two. ``out`` (float32, ``raw``'s
    shape, e.g. the inside of a padded image) receives the result when given.
    """
    values = raw if dark is None else raw - dark
    out = np.empty(values.shape, dtype=np.float32) if out is None else out
    with np.errstate(invalid="ignore"):
        # max(v, 0) - [max(v, 0) == 0] is v where v > 0 and -1 = -NON_POSITIVE where not, exactly; two passes
        # instead of np.where, whose per-sample branch is several times slower on noisy images.
        np.maximum(values, np.float32(0), out=out)
        np.subtract(out, out == 0, out=out)
        if saturation is not None:
            out[raw >= saturation] = -SATURATED
    if not np.isfinite(np.add.reduce(values, axis=None)):  # a finite sum: every sample is finite
        out[~np.isfinite(values)] = -NON_FINITE
    return out


def _add_windows(rd: np.ndarray, counts: np.ndarray, rows: np.ndarray, g: np.ndarray, fresh: bool) -> None:
    """Add encoded beam windows ``g`` ``(B, K, 3)`` (:func:`encode_samples`, 0 outside) into ``rd`` and ``counts``.

    While an entry has no valid sample yet its ``rd`` holds ``-code`` of the strongest reason
    seen so far (valid samples are > 0), so no separate reason array is needed; the first valid
    sample overwrites it. ``rows`` must have no repeats (the caller splits repeats into rounds);
    ``fresh`` says that none of them has been written yet.
    """
    good = g > 0
    if fresh:
        # No sample yet in these rows (the usual case: each pixel is a beam in one image): no
        # read-back of the sums, the first sample or its reason code is written as it is.
        rd[rows] = g
        counts[rows] = good
        return
    acc, n = rd[rows], counts[rows]
    first = n == 0
    # A first invalid sample keeps the stronger reason (the more negative code; 0 outside changes nothing).
    acc = np.where(good, np.where(first, g, acc + g), np.where(first, np.minimum(g, acc), acc))
    rd[rows] = acc
    counts[rows] = n + good


def repeat_rounds(rows: np.ndarray) -> list[np.ndarray]:
    """Indices of ``rows`` split into rounds without repeats: round ``r`` holds each row's ``r``-th occurrence.

    Occurrences keep their order, so a pixel that is a beam in several images of a batch is added
    image after image, exactly as one image at a time would (the same float sums, bit for bit).
    """
    order = np.argsort(rows, kind="stable")
    ranked = rows[order]
    starts = np.flatnonzero(np.r_[True, ranked[1:] != ranked[:-1]])
    rank = np.empty(len(rows), dtype=np.intp)
    rank[order] = np.arange(len(rows)) - np.repeat(starts, np.diff(np.r_[starts, len(rows)]))
    if len(rows) == 0 or rank.max() == 0:
        return [np.arange(len(rows))]
    return [np.flatnonzero(rank == r) for r in range(int(rank.max()) + 1)]


def _store(rd: np.ndarray, valid: np.ndarray, zero: np.ndarray, rows: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Write encoded windows ``g`` ``(N, K, 3)`` of rows sampled once in the whole capture as final entries.

    The entry is its one sample, so the value, the validity and the ``zero`` mask are made from the
    windows while they are in cache and the tensor needs no final pass; the same results as
    :func:`_finish`. Returns the entries written by reason, ``(4,)`` indexed by code (:data:`VALID`...).
    """
    good = g > 0
    valid.view(np.bool_)[rows] = good
    no_signal = g == -NON_POSITIVE
    zero[rows] = no_signal
    written = np.zeros(NON_FINITE + 1, dtype=np.int64)
    written[[VALID, NON_POSITIVE]] = np.count_nonzero(good), np.count_nonzero(no_signal)
    if g.min(initial=0.0) < -NON_POSITIVE:  # saturated or non-finite samples: rare, counted only when present
        written[[SATURATED, NON_FINITE]] = np.count_nonzero(g == -SATURATED), np.count_nonzero(g == -NON_FINITE)
    np.maximum(g, 0.0, out=g)
    rd[rows] = g
    return written


class _ImageStore:
    """Stores one image's windows straight into the tensor, in the thread that decoded it (no repeats).

    When no pixel is a beam twice, each image's windows are whole rows of the tensor that no other
    image writes, so the decoding threads store them concurrently. Each thread keeps its own padded
    image and window buffers (allocated once). The image goes, dark-subtracted and with -0 made +0,
    into a border of NaN: an exit outside the sample reads NaN, which every comparison below
    rejects, so its entry is 0, invalid and not ``zero`` without an inside mask; a saturated sample
    (judged on the raw value, before the dark frame) is made NaN too. The classification is
    :func:`classify_samples`'s, written out for finite values; an image with a non-finite value
    (rare) is encoded (:func:`encode_samples`) and stored by :func:`_store` instead. The entries
    are bit for bit those of the encoded path. The valid and ``zero`` entries are counted once, on
    the finished masks (:func:`_count_written`); an image reports only its saturated and
    non-finite entries.
    """

    def __init__(self, tensor: tuple[np.ndarray, np.ndarray, np.ndarray], manifest: CaptureManifest,
                 offsets: np.ndarray, dark: np.ndarray | None) -> None:
        self.rd, self.valid, self.zero = tensor
        self.dark, self.saturation = dark, manifest.saturation
        self.width, self.height = manifest.width, manifest.height
        self.offsets = offsets
        self.pad = int(np.abs(offsets).max(initial=0))
        self.padded_width = self.width + 2 * self.pad
        # Each beam's window is one np.take of fixed indices from the flat padded image, starting at the
        # beam's lowest exit: a constant index array that stays in cache, no per-image index.
        steps = window_steps(offsets, self.padded_width, len(CHANNELS)).reshape(-1)
        self.lowest, self.num_offsets = int(steps.min(initial=0)), len(offsets)
        self.steps = steps - self.lowest
        self.most = max(len(image.beams) for image in manifest.images)
        # Every beam's tensor row and window start, once for the capture; image j's are a slice.
        self.beams = manifest.all_beams().astype(np.intp)
        self.rows = self.beams[:, 1] * self.width + self.beams[:, 0]
        flat = (self.beams[:, 1] + self.pad) * self.padded_width + self.beams[:, 0] + self.pad
        self.starts = (flat * len(CHANNELS) + self.lowest).tolist()
        self.first = np.cumsum([0] + [len(image.beams) for image in manifest.images]).tolist()
        self.encode = padded_encoder(self.width, self.height, self.pad, dark, self.saturation)
        # fmax against an array of zeros: against a scalar numpy 2.4 runs several times slower.
        self.zeros = np.zeros((self.most, self.num_offsets, len(CHANNELS)), np.float32)
        self.local = threading.local()

    def _buffers(self) -> SimpleNamespace:
        """This thread's padded image and window buffers."""
        buffers = getattr(self.local, "buffers", None)
        if buffers is None:
            shape = (self.most, self.num_offsets, len(CHANNELS))
            buffers = self.local.buffers = SimpleNamespace(
                values=padded_planes(self.width, self.height, self.pad, np.nan), coded=None,
                clipped=np.empty((self.height, self.width, len(CHANNELS)), bool) if self.saturation is not None
                else None, windows=np.empty(shape, np.float32), good=np.empty(shape, bool),
                no_signal=np.empty(shape, bool))
        return buffers

    def _take(self, planes: np.ndarray, starts: list[int], out: np.ndarray) -> np.ndarray:
        """The windows ``(B, K, 3)`` of beams whose lowest exits lie at ``starts`` in ``planes``, into ``out``."""
        flat, windows, steps = planes.reshape(-1), out.reshape(len(starts), -1), self.steps
        for b, start in enumerate(starts):
            flat[start:].take(steps, out=windows[b], mode="wrap")  # in range by construction; "wrap" checks least
        return out

    def _outside(self, j: int) -> int:
        """Entries of image ``j``'s windows whose exits lie outside the sample."""
        beams = self.beams[self.first[j]:self.first[j + 1]]
        _, _, inside = exit_pixels(beams, self.offsets, self.width, self.height)
        return (inside.size - int(np.count_nonzero(inside))) * len(CHANNELS)

    def __call__(self, j: int, raw: np.ndarray) -> np.ndarray:
        """Store image ``j``'s windows; its saturated and non-finite entries, ``(4,)`` indexed by code."""
        b, pad, h, w = self._buffers(), self.pad, self.height, self.width
        rows, starts = self.rows[self.first[j]:self.first[j + 1]], self.starts[self.first[j]:self.first[j + 1]]
        n = len(rows)
        inside = b.values[pad:pad + h, pad:pad + w]
        # + 0 turns -0 into +0 (round to nearest) and changes nothing else, so fmax below never meets -0.
        if self.dark is None:
            np.add(raw, np.float32(0), out=inside)
            finite = np.isfinite(raw).all()  # contiguous: faster than the padded copy's
        else:
            np.subtract(raw, self.dark, out=inside)
            np.add(inside, np.float32(0), out=inside)
            finite = np.isfinite(inside).all()
        written = np.zeros(NON_FINITE + 1, dtype=np.int64)
        g = b.windows[:n]
        if not finite:
            written[[SATURATED, NON_FINITE]] = _store(self.rd, self.valid, self.zero, rows, self._take(
                self.encode(raw, out=self._coded(b)), starts, g))[[SATURATED, NON_FINITE]]
            return written
        clipped = False
        if self.saturation is not None:
            np.greater_equal(raw, self.saturation, out=b.clipped)
            clipped = b.clipped.any()
            if clipped:  # saturation wins over <= 0: NaN, rejected by both comparisons
                inside[b.clipped] = np.nan
        self._take(b.values, starts, g)
        good, no_signal = np.greater(g, 0.0, out=b.good[:n]), np.less_equal(g, 0.0, out=b.no_signal[:n])
        if clipped:
            written[SATURATED] = g.size - self._outside(j) - np.count_nonzero(good) - np.count_nonzero(no_signal)
        np.fmax(g, self.zeros[:n], out=g)  # NaN (outside, saturated) and v <= 0 to +0
        self.rd[rows] = g
        self.valid.view(np.bool_)[rows] = good
        self.zero[rows] = no_signal
        return written

    def _coded(self, b: SimpleNamespace) -> np.ndarray:
        """This thread's zero-bordered plane for :func:`encode_samples`."""
        if b.coded is None:
            b.coded = padded_planes(self.width, self.height, self.pad, 0.0)
        return b.coded


def _count_written(written: np.ndarray, valid: np.ndarray, zero: np.ndarray) -> np.ndarray:
    """Reason tallies of a directly stored tensor from ``written``'s saturated and non-finite entries and the masks.

    An entry is valid, ``zero``, saturated, non-finite, or else never written (outside the sample or
    not captured; counted under :data:`VALID`, as :func:`_finish` does).
    """
    tallies = written.copy()
    tallies[NON_POSITIVE] = np.count_nonzero(zero)
    tallies[VALID] = valid.size - np.count_nonzero(valid) - tallies[NON_POSITIVE:].sum()
    return tallies


def _accumulate(rd: np.ndarray, counts: np.ndarray, seen: np.ndarray, rows: np.ndarray, g: np.ndarray) -> None:
    """Add a batch's encoded windows ``g`` ``(N, K, 3)`` of point rows ``rows`` ``(N,)`` into the running sums.

    One update per round of :func:`repeat_rounds` (one round unless a pixel is a beam in two
    images of the batch); ``seen`` ``(m,)`` marks the rows written so far, and is updated.
    """
    for chosen in repeat_rounds(rows):
        picked = rows[chosen]
        _add_windows(rd, counts, picked, g[chosen], fresh=not seen[picked].any())
        seen[picked] = True


def _finish(rd: np.ndarray, counts: np.ndarray, zero: np.ndarray) -> np.ndarray:
    """Turn sums into averages and reason codes into zeros, in place, in chunks; return reason tallies.

    ``zero`` is set where every sample of an entry was ``<= 0`` (a measurement of no signal). An
    entry with a valid sample has a positive sum, so a code ``-c`` can only be an entry without one.
    """
    tallies = np.zeros(NON_FINITE + 1, dtype=np.int64)
    per_row = rd.shape[1] * rd.shape[2]
    step = max(1, chunk_entries(rd.size) // max(per_row, 1))
    for start in range(0, len(rd), step):
        r, n = rd[start:start + step], counts[start:start + step]
        z = zero[start:start + step]
        np.equal(r, -NON_POSITIVE, out=z)
        coded = [int(np.count_nonzero(z)), int(np.count_nonzero(r == -SATURATED)),
                 int(np.count_nonzero(r == -NON_FINITE))]
        tallies[[NON_POSITIVE, SATURATED, NON_FINITE]] += coded
        tallies[VALID] += n.size - int(np.count_nonzero(n)) - sum(coded)   # never written: outside the sample
        np.maximum(r, 0.0, out=r)
        np.divide(r, n, out=r, where=n > 1)
    return tallies


def chunk_entries(tensor_entries: int) -> int:
    """Entries per batch or chunk for a tensor of ``tensor_entries`` (see :data:`MAX_CHUNK_ENTRIES`)."""
    return max(MIN_CHUNK_ENTRIES, min(MAX_CHUNK_ENTRIES, tensor_entries // 16))


def decoding_threads(threads: int | None = None) -> int:
    """Decoding threads for ``threads``; None: :func:`subedit.cores.threads` (the cores this process may
    run on, or ``SUBEDIT_CPU_THREADS``), at most :data:`DECODING_THREADS`."""
    if threads is not None:
        return max(1, int(threads))
    return min(cores.threads(), DECODING_THREADS)


def read_images(manifest: CaptureManifest, threads: int | None = None,
                transform: Callable[[np.ndarray], T] | None = None) -> Iterator[np.ndarray | T]:
    """The capture's images ``(H, W, 3)`` in manifest order, decoded by ``threads`` threads a few images ahead.

    ``threads`` defaults to :func:`decoding_threads`; 1 decodes in this thread. ``transform``, when
    given, is applied to each image in its decoding thread (numpy, like OpenImageIO, releases the
    GIL) and its results are yielded instead. A read error is raised here, for the image it names,
    in manifest order.
    """
    yield from map_images(manifest, (lambda j, raw: np.ascontiguousarray(raw)) if transform is None
                          else (lambda j, raw: transform(raw)), threads)


def map_images(manifest: CaptureManifest, work: Callable[[int, np.ndarray], T], threads: int | None = None,
               ahead: int | None = READ_AHEAD) -> Iterator[T]:
    """``work(j, image j)`` for every image of the capture, in decoding threads; results in manifest order.

    See :func:`read_images`. Image ``j`` comes from :func:`~subedit.capture.format.read_capture_channels`
    (a view of its decoded pixels where it can be); ``work`` runs in the thread that decoded it, at
    most ``ahead x threads`` images ahead of the caller, which bounds the results held.
    ``ahead=None`` queues every image at once, for work whose results are small (the direct
    store's tallies): no thread then waits for the caller to take the oldest result before it may
    start the next image, and the images go in runs of consecutive ones, :data:`TASKS_PER_THREAD`
    runs a thread (:func:`_map_runs`). A failure is raised for its image, in manifest order, after
    the results of the images before it, and the images not yet started are dropped.
    """
    folder, width, height = capture_folder(manifest), manifest.width, manifest.height
    paths = [folder / image.file for image in manifest.images]
    threads = decoding_threads(threads)

    def load(j: int) -> T:
        return work(j, read_capture_channels(paths[j], width, height))

    if threads == 1:
        yield from (load(j) for j in range(len(paths)))
        return
    # The pool decodes images side by side, each on its own thread (one_thread_per_image).
    with textures.one_thread_per_image(), \
            ThreadPoolExecutor(max_workers=threads, thread_name_prefix="subedit-ingest") as pool:
        if ahead is None:
            yield from _map_runs(pool, load, len(paths), threads)
            return
        in_flight = threads * max(1, int(ahead))
        pending: deque = deque()
        upcoming = iter(range(len(paths)))
        try:
            for j in upcoming:
                pending.append(pool.submit(load, j))
                if len(pending) >= in_flight:
                    break
            while pending:
                result = pending.popleft().result()
                j = next(upcoming, None)
                if j is not None:
                    pending.append(pool.submit(load, j))
                yield result
        finally:
            for future in pending:
                future.cancel()


def run_length(count: int, threads: int) -> int:
    """Images per run of :func:`_map_runs`: :data:`TASKS_PER_THREAD` runs a thread, at least one image."""
    return max(1, math.ceil(count / (max(1, threads) * TASKS_PER_THREAD)))


def _map_runs(pool: ThreadPoolExecutor, load: Callable[[int], T], count: int, threads: int) -> Iterator[T]:
    """``load(j)`` for ``j`` in ``range(count)``, in runs of consecutive ``j`` queued at once on ``pool``;
    results in order. A run stops at its first failure, which is raised after the results before it."""
    size = run_length(count, threads)

    def run(first: int) -> tuple[list[T], BaseException | None]:
        done = []
        for j in range(first, min(first + size, count)):
            try:
                done.append(load(j))
            except BaseException as exc:  # raised by the caller, in order, after the images before it
                return done, exc
        return done, None

    runs = [pool.submit(run, first) for first in range(0, count, size)]
    try:
        for future in runs:
            done, failed = future.result()
            yield from done
            if failed is not None:
                raise failed
    finally:
        for future in runs:
            future.cancel()  # not yet started: dropped


def _batches(manifest: CaptureManifest, offsets: np.ndarray, max_beams: int, windows: np.ndarray,
             threads: int | None, progress: Progress | None, dark: np.ndarray | None
             ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(beams (N, 2), encoded windows (N, K, 3))`` of whole images, about ``max_beams`` beams a batch.

    Each image is encoded and padded (:func:`padded_encoder`) in its decoding thread; here its
    windows are gathered with one ``np.take`` of single samples straight into the reused buffer
    ``windows`` (``mode="clip"``, as the indices are in range by construction and ``"raise"``
    would buffer the output), and the image is dropped. The windows are valid until the next
    batch is asked for. ``progress(done, total)`` is called as each image is decoded.
    """
    width, height = manifest.width, manifest.height
    pad = int(np.abs(offsets).max(initial=0))
    encode = padded_encoder(width, height, pad, dark, manifest.saturation)
    steps = window_steps(offsets, width + 2 * pad, windows.shape[-1])
    beams: list[np.ndarray] = []
    count = 0
    for j, planes in enumerate(read_images(manifest, threads, encode)):
        image_beams = manifest.images[j].beams
        index = window_index(image_beams, steps, width + 2 * pad, pad)
        np.take(planes.reshape(-1), index, out=windows[count:count + len(image_beams)], mode="clip")
        beams.append(image_beams)
        count += len(image_beams)
        if progress is not None:
            progress(j + 1, len(manifest.images))
        if count >= max_beams or j + 1 == len(manifest.images):
            yield np.concatenate(beams), windows[:count]
            beams, count = [], 0


def _counts_to_mask(counts: np.ndarray) -> np.ndarray:
    """The validity mask, made in place from the counts (no second full-size array)."""
    np.minimum(counts, 1, out=counts)
    return counts.view(np.bool_)


def _coverage(manifest: CaptureManifest) -> np.ndarray:
    """How many images each point is a beam in, ``(m,)``; more than :data:`MAX_REPEATS` is refused."""
    beams = manifest.all_beams().astype(np.int64)
    repeats = np.bincount(beams[:, 1] * manifest.width + beams[:, 0], minlength=manifest.num_points)
    if repeats.max(initial=0) > MAX_REPEATS:
        i = int(np.argmax(repeats))
        where = capture_folder(manifest) / MANIFEST_FILE
        raise InputError(f"{where}: pixel ({i % manifest.width}, {i // manifest.width}) "
                         f"is a beam in {repeats[i]} images; ingest averages at most {MAX_REPEATS} repeats")
    return repeats


def tally_invalid(tallies: np.ndarray, captured: np.ndarray, num_offsets: int) -> dict[str, int]:
    """Reason tallies by name; never-written entries are "not_captured" rows or else "outside"."""
    not_captured = int((~captured).sum()) * num_offsets * len(CHANNELS)
    return {"outside": int(tallies[VALID]) - not_captured, "non_finite": int(tallies[NON_FINITE]),
            "non_positive": int(tallies[NON_POSITIVE]), "saturated": int(tallies[SATURATED]),
            "not_captured": not_captured}


def _ingest_repeats(manifest: CaptureManifest, offsets: np.ndarray, tensor: tuple[np.ndarray, np.ndarray, np.ndarray],
                    threads: int | None, progress: Progress | None, dark: np.ndarray | None) -> np.ndarray:
    """Accumulate a capture where some pixel is a beam in several images into zeroed ``(rd, counts, zero)``.

    The batches of :func:`_batches`, split into rounds of :func:`repeat_rounds`, then the final
    pass (:func:`_finish`); returns the reason tallies.
    """
    rd, counts, zero = tensor
    max_beams = max(1, chunk_entries(rd.size) // (len(offsets) * len(CHANNELS)))
    most = max((len(image.beams) for image in manifest.images), default=0)
    windows = np.empty((max_beams + most, len(offsets), len(CHANNELS)), dtype=np.float32)
    seen = np.zeros(manifest.num_points, dtype=bool)
    for beams, g in _batches(manifest, offsets, max_beams, windows, threads, progress, dark):
        _accumulate(rd, counts, seen, beams[:, 1].astype(np.intp) * manifest.width + beams[:, 0], g)
    return _finish(rd, counts, zero)


def ingest(capture: str | os.PathLike | CaptureManifest, progress: Progress | None = None,
           threads: int | None = None) -> StencilTensor:
    """Stream a capture's images into a :class:`StencilTensor`; ``progress(done, total)`` as images are read.

    ``rd[i, k]`` is the value at exit pixel ``x_i + d_k`` (minus the dark frame) in the images
    where pixel ``i`` is a beam, averaged over those where the sample is valid. ``threads``
    decode the images (default :func:`decoding_threads`; the result does not depend on it). Peak
    memory is the tensor (float32 sums plus one byte of count per entry, which becomes the mask in
    place, and one byte per entry of the ``zero`` mask: entries measured as ``<= 0``) plus a few
    padded images and windows per decoding thread, and with repeated beams one batch of windows
    (at most a sixteenth of the tensor's entries, see :func:`chunk_entries`).
    """
    manifest = capture if isinstance(capture, CaptureManifest) else read_manifest(capture)
    folder = capture_folder(manifest)
    width, height, rs, pitch = manifest.width, manifest.height, manifest.max_radius_mm, manifest.pixel_pitch_mm
    # Before anything is allocated: ~pi (rs / h)^2 offsets per point, 3 channels of float32 sums and uint8 counts.
    limits.check_image_size(width, height, 1, str(folder / MANIFEST_FILE))
    limits.check_allocation(manifest.num_points * (math.pi * (rs / pitch + 1) ** 2) * len(CHANNELS) * 5,
                            f"{folder / MANIFEST_FILE}: the stencil tensor of {width}x{height} points within {rs:g} mm")
    offsets = stencil_offsets(rs, pitch)
    coverage = _coverage(manifest)
    captured = coverage > 0
    dark = read_dark_frame(manifest)
    rd = np.zeros((manifest.num_points, len(offsets), len(CHANNELS)), dtype=np.float32)
    counts = np.zeros(rd.shape, dtype=np.uint8)
    zero = np.zeros(rd.shape, dtype=bool)
    if coverage.max(initial=0) > 1:
        tallies = _ingest_repeats(manifest, offsets, (rd, counts, zero), threads, progress, dark)
        valid = _counts_to_mask(counts)
    else:
        # Each pixel a beam in one image (the usual capture): the decoding threads store the rows.
        written = np.zeros(NON_FINITE + 1, dtype=np.int64)
        store = _ImageStore((rd, counts, zero), manifest, offsets, dark)
        for j, counted in enumerate(map_images(manifest, store, threads, ahead=None)):
            written += counted
            if progress is not None:
                progress(j + 1, len(manifest.images))
        tallies = _count_written(written, counts.view(np.bool_), zero)
        valid = counts.view(np.bool_)  # the counts are 0 or 1 here: already the mask
    return StencilTensor(width=width, height=height, pixel_pitch_mm=pitch, max_radius_mm=rs, offsets=offsets,
                         radii_mm=stencil_radii(offsets, rs, pitch), rd=rd, valid=valid,
                         captured=captured, invalid_counts=tally_invalid(tallies, captured, len(offsets)), zero=zero)

