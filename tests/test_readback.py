"""The camera pass's image on the host (subedit.render.readback; docs/design.md section 5.8), on ``cpu``.

A kept array may go to a later frame only when nothing can still read the frame it held: these
tests hold views the way a caller and a frame writer do and check that no array is lent twice. A
GPU's copy into the kept arrays is the one part they cannot run here: the last test compares it with
a fresh copy where CUDA is available (CI has no GPU; the GPU runs call it).
"""

from __future__ import annotations

import gc
import threading
import types

import numpy as np
import pytest
from subedit.kernels.device import wp
from subedit.render import passes, readback


def device_arrays(count: int = 6, seed: int = 0) -> tuple[wp.array, wp.array]:
    rng = np.random.default_rng(seed)
    rgb = wp.array(rng.random((count, 3), dtype=np.float32), dtype=wp.vec3, device="cpu")
    alpha = wp.array(rng.random(count, dtype=np.float32), dtype=wp.float32, device="cpu")
    return rgb, alpha


def test_the_image_of_cpu_arrays_is_a_view_of_them():
    pool = readback.HostImages()
    rgb, alpha = device_arrays()
    image = pool.image(rgb, alpha, 3, 2)
    assert isinstance(image, passes.Image)
    assert image.rgb.shape == (2, 3, 3) and image.alpha.shape == (2, 3)
    assert np.shares_memory(image.rgb, rgb.numpy()) and np.shares_memory(image.alpha, alpha.numpy())
    assert pool.allocated == 0


def test_an_array_comes_back_only_when_its_last_view_is_gone():
    pool = readback.HostImages()
    rgb, _ = device_arrays()
    array, view = pool.lend(rgb)
    assert view.shape == (6, 3) and view.dtype == np.float32
    assert view.ctypes.data == array.ptr
    held = view.reshape(2, 3, 3)[..., :2]  # a writer's slice: its base chain holds the loan
    del view
    gc.collect()
    assert pool.waiting() == 0
    other, view2 = pool.lend(rgb)  # the first is still read: a new array
    assert other is not array and pool.allocated == 2
    del held
    gc.collect()
    assert pool.waiting() == 1
    again, view3 = pool.lend(rgb)
    assert again is array and pool.allocated == 2
    del view2, view3


def test_frames_held_by_their_caller_never_share_an_array():
    pool = readback.HostImages()
    rgb, _ = device_arrays()
    views = [pool.lend(rgb)[1] for _ in range(4)]  # a caller keeping every frame
    pointers = {v.ctypes.data for v in views}
    assert len(pointers) == 4 and pool.allocated == 4


def test_at_most_keep_arrays_wait_for_later_frames():
    pool = readback.HostImages(keep=2)
    rgb, _ = device_arrays()
    views = [pool.lend(rgb)[1] for _ in range(4)]
    del views
    gc.collect()
    assert pool.waiting() == 2


def test_arrays_of_other_shapes_are_not_mixed():
    pool = readback.HostImages()
    rgb, alpha = device_arrays()
    small, _ = device_arrays(count=4)
    for like in (rgb, alpha, small):
        pool.lend(like)  # each view dropped at once: its array waits
    gc.collect()
    assert pool.waiting() == 3
    for like in (rgb, alpha, small):
        array, view = pool.lend(like)
        assert array.shape == like.shape and array.dtype == like.dtype
    assert pool.allocated == 3


@pytest.mark.parametrize("threads", [1, 4])
def test_views_dropped_on_other_threads_return_their_arrays(threads):
    pool = readback.HostImages(keep=8)
    rgb, _ = device_arrays()
    views = [pool.lend(rgb)[1] for _ in range(8)]
    parts = [views[i::threads] for i in range(threads)]
    del views

    def drop(part: list) -> None:  # a writer thread finishing its frames
        part.clear()

    workers = [threading.Thread(target=drop, args=(part,)) for part in parts]
    del parts
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    gc.collect()
    assert pool.waiting() == 8


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a GPU (CI has none; the GPU runs call it)")
def test_gpu_images_are_copied_exactly_and_a_held_frame_is_never_overwritten():
    pool = readback.HostImages()
    width, height = 64, 48
    held = None
    for seed in range(4):
        rgb, alpha = (wp.clone(a, device="cuda:0") for a in device_arrays(width * height, seed))
        image = pool.image(rgb, alpha, width, height)
        fresh = passes.Image.from_device(rgb, alpha, width, height)
        assert np.array_equal(image.rgb, fresh.rgb) and np.array_equal(image.alpha, fresh.alpha)
        if seed == 0:
            held, first = image, fresh  # the caller keeps frame 0; the others are dropped
        del image
    gc.collect()
    assert np.array_equal(held.rgb, first.rgb) and np.array_equal(held.alpha, first.alpha)
    assert pool.allocated == 4  # frame 0's pair, and one pair reused by frames 1-3


def test_a_refused_page_lock_falls_back_to_a_pageable_array(monkeypatch):
    """Where the driver will not lock more memory, the kept array is an ordinary host array, not an error."""
    empty = readback.wp.empty
    asked = []

    def refusing(*args, pinned=False, **kwargs):
        asked.append(pinned)
        if pinned:
            raise RuntimeError("Failed to allocate 72 bytes on device 'cpu'")
        return empty(*args, pinned=pinned, **kwargs)

    monkeypatch.setattr(readback.wp, "empty", refusing)
    rgb, _ = device_arrays()
    gpu_like = types.SimpleNamespace(shape=rgb.shape, dtype=rgb.dtype, capacity=rgb.capacity,
                                     device=types.SimpleNamespace(is_cuda=True))
    array, view = readback.HostImages().lend(gpu_like)
    assert asked == [True, False] and not array.pinned and view.shape == (6, 3)
