"""The cores this process may use: the one count the library's thread pools are sized by.

A process may be given fewer cores than the machine has (``taskset``, a container's CPU set, a
batch scheduler's allocation), so the count is the process's CPU affinity, not ``os.cpu_count()``.
``SUBEDIT_CPU_THREADS`` sets the threads the library's pools use: a farm's local cluster gives
each of its workers its share of the cores this way, so N workers on N cores do not each start a
thread per core (docs/design.md section 5.11).
"""

from __future__ import annotations

import os

from .errors import InputError

#: The environment variable that sets the threads the library's pools use (1: one thread).
THREADS_VARIABLE = "SUBEDIT_CPU_THREADS"


def available() -> int:
    """The cores this process may run on (its CPU affinity where the platform has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def threads() -> int:
    """The threads a pool of the library uses: :func:`available`, unless ``SUBEDIT_CPU_THREADS`` is set
    (a value below 1 means one thread; one that is not a whole number is an :class:`InputError`)."""
    env = os.environ.get(THREADS_VARIABLE, "").strip()
    if not env:
        return available()
    try:
        return max(1, int(env))
    except ValueError:
        raise InputError(f"{THREADS_VARIABLE}={env!r}: not a whole number of threads") from None
