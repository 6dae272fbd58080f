"""The one core count every thread pool of the library is sized by (subedit.cores)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from subedit import cores
from subedit.errors import InputError
from subedit.model import profile


@pytest.fixture
def sixteen_cores(monkeypatch):
    """A process allowed on 16 cores, with no SUBEDIT_CPU_THREADS of its own."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    monkeypatch.delenv(cores.THREADS_VARIABLE, raising=False)


def test_the_count_is_the_affinity_and_the_variable_overrides_it(sixteen_cores, monkeypatch):
    assert cores.available() == cores.threads() == 16
    monkeypatch.setenv(cores.THREADS_VARIABLE, " 3 ")
    assert (cores.available(), cores.threads()) == (16, 3)
    monkeypatch.setenv(cores.THREADS_VARIABLE, "0")
    assert cores.threads() == 1  # 0 or less: one thread
    monkeypatch.setenv(cores.THREADS_VARIABLE, "two")
    with pytest.raises(InputError, match="SUBEDIT_CPU_THREADS='two': not a whole number"):
        cores.threads()


def test_the_decoding_threads_keep_to_a_workers_share(sixteen_cores, monkeypatch):
    """A farm worker given 2 of 16 cores decodes a capture on 2 threads, not on DECODING_THREADS."""
    import subedit.capture  # noqa: F401  (the package's name ``ingest`` is the function)

    ingest_module = sys.modules["subedit.capture.ingest"]
    assert ingest_module.decoding_threads() == ingest_module.DECODING_THREADS
    monkeypatch.setenv(cores.THREADS_VARIABLE, "2")
    assert ingest_module.decoding_threads() == 2
    assert ingest_module.decoding_threads(6) == 6  # a count asked for is kept


@pytest.mark.parametrize("threads", ["1", "3"])
def test_the_normalisers_are_the_same_on_any_number_of_threads(threads, monkeypatch):
    """Hallucination's normalisers split rows over cores.threads() bands; each shape's integral is its own."""
    from subedit.edit import hallucinate

    monkeypatch.setenv(cores.THREADS_VARIABLE, threads)
    shape = np.random.default_rng(7).uniform(0.1, 1.0, (5, 4, 3, 5))
    np.testing.assert_array_equal(hallucinate.normalisers(shape), profile.shape_integral(shape))
