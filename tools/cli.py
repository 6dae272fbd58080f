"""What every verb shares: the error convention, exit codes, JSON output, option flags, and the
process-wide settings (native output, Warp's log level) that keep ``--json`` stdout clean."""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import functools
import inspect
import json
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

#: Exit codes of every verb (also listed in ``subedit --help`` and the README).
EXIT_OK = 0
EXIT_FINDINGS = 1
EXIT_FAILED = 1  # farm: some frames or captures failed after their retries
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = """exit codes:
  0    success (check: no findings)
  1    check: the stage has findings; farm: frames or captures failed (they are named)
  2    unusable input, bad arguments or environment (missing, unreadable or read-only files, a full
       disk, not enough memory, a USD error): one line on stderr names the file or prim
  3    internal error (a bug): one line on stderr; rerun with --debug for the traceback and report it
  130  interrupted"""


def fail(verb: str, message: str) -> int:
    """Print the one-line error for unusable input and return exit code 2."""
    print(f"subedit {verb}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def one_line(text: str, limit: int = 400) -> str:
    """``text`` on one line (USD's multi-line errors), cut at ``limit`` characters."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def failure(exc: BaseException, flags: dict[str, str]) -> tuple[int, str]:
    """The exit code and one-line message for any exception that reached the top of a verb.

    The library's errors and the environment's (files, memory, USD) are the user's to fix: exit 2,
    named by file where the exception knows it. Anything else is a bug: exit 3.
    """
    from subedit.errors import SubEditError

    if isinstance(exc, SubEditError):
        return EXIT_BAD_INPUT, one_line(error_message(exc, flags))
    if isinstance(exc, OSError):
        where = exc.filename if exc.filename is not None else ""
        why = exc.strerror or str(exc) or type(exc).__name__
        return EXIT_BAD_INPUT, one_line(f"{where}: {why}" if where else why)
    if isinstance(exc, MemoryError):
        return EXIT_BAD_INPUT, f"not enough memory for this input ({one_line(exc) or 'MemoryError'})"
    if isinstance(exc, RecursionError):
        return EXIT_BAD_INPUT, "input nested too deeply to read"
    if _is_usd_error(exc):
        from subedit.usd.stage_io import usd_reason  # USD is loaded: it raised this

        return EXIT_BAD_INPUT, "USD: " + usd_reason(exc, 400)
    if isinstance(exc, UnicodeError):
        return EXIT_BAD_INPUT, f"not UTF-8 text ({one_line(exc)})"
    return EXIT_INTERNAL, (f"internal error {type(exc).__name__}: {one_line(exc, 200)} "
                           "(rerun with --debug for the traceback, and please report it)")


def _is_usd_error(exc: BaseException) -> bool:
    """Whether ``exc`` is USD's error; a process that never imported USD cannot have raised one (the
    benchmarks that run on GPU machines without usd-core share :func:`failure`)."""
    tf = sys.modules.get("pxr.Tf")
    return tf is not None and isinstance(exc, tf.ErrorException)


def option_defaults(source: type | Callable) -> dict[str, object]:
    """The defaults written in ``source``: an options dataclass's fields, or a function's keywords."""
    if dataclasses.is_dataclass(source):
        return {f.name: f.default for f in dataclasses.fields(source) if f.default is not dataclasses.MISSING}
    return {name: p.default for name, p in inspect.signature(source).parameters.items() if p.default is not p.empty}


def shown(value: object) -> str:
    """A default as help text writes it: ``24``, ``0.01``, ``1e-4``, ``cpu``."""
    if not isinstance(value, float):
        return str(value)
    fixed = f"{value:.15g}"
    mantissa, _, exponent = f"{value:.14e}".partition("e")
    scientific = f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
    return min(fixed, scientific, key=len)  # the first, fixed, on a tie


def add_option(parser: argparse.ArgumentParser, source: type | Callable, name: str, help: str, *,
               flag: str | None = None, **kwargs) -> argparse.Action:
    """Add the flag of option ``name`` of ``source`` (see :func:`option_defaults`), usdrecord-style.

    The flag is ``--name`` with dashes unless ``flag`` is given, its dest ``name`` unless given; its
    default is the one ``source`` writes and, unless given, so is its type; ``{default}`` in
    ``help`` shows the default. The library stays the one place a default is written.
    """
    default = option_defaults(source)[name]
    if default is not None and not isinstance(default, bool):
        kwargs.setdefault("type", type(default))
    kwargs.setdefault("dest", name)
    return parser.add_argument(flag or "--" + name.replace("_", "-"), default=default,
                               help=help.format(default=shown(default)), **kwargs)


def option_flags(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each optional argument's ``dest`` and its long flag (``lam``: ``--lambda``), to name options in errors."""
    # argparse has no public accessor for a parser's arguments; _actions is what its help formatter reads.
    return {action.dest: max(action.option_strings, key=len) for action in parser._actions if action.option_strings}


def error_message(exc: Exception, flags: dict[str, str]) -> str:
    """The library's message for the user: an option the library names by its field is named by its flag."""
    from subedit.errors import OptionError

    if isinstance(exc, OptionError) and exc.option in flags:
        return exc.renamed(flags[exc.option])
    return str(exc)


def print_json(value) -> None:
    """Machine-readable output for pipelines (``--json``): one JSON document on stdout."""
    json.dump(value, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")


@contextmanager
def progress_bar(description: str, unit: str, enabled: bool = True) -> Iterator[Callable[[int, int], None]]:
    """A ``progress(done, total)`` callback for the library, drawn with tqdm on stderr.

    The bar shows only on an interactive terminal (tqdm's ``disable=None``), so logs and
    ``--json`` pipelines stay clean. tqdm is imported only for a bar that shows: its package
    reads its version through ``importlib.metadata``, a tenth of a second of every command's start-up.
    """
    if not enabled or (hasattr(sys.stderr, "isatty") and not sys.stderr.isatty()):  # tqdm's own test
        yield lambda done, total: None
        return
    from tqdm import tqdm

    bar = tqdm(desc=description, unit=unit, file=sys.stderr, leave=False)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


@contextmanager
def native_output_to(fd: int, target: int) -> Iterator[None]:
    """Point file descriptor ``fd`` at ``target`` for the block: what native code writes there moves too.

    Python's and C's stdio buffers are flushed on both sides of the switch, so output written
    before the block does not land inside it, nor the block's after it.
    """
    libc = ctypes.CDLL(None)

    def flush() -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        libc.fflush(None)

    flush()
    saved = os.dup(fd)
    try:
        os.dup2(target, fd)
        yield
    finally:
        flush()
        os.dup2(saved, fd)
        os.close(saved)


@contextmanager
def native_stdout_to_stderr() -> Iterator[None]:
    """What native code prints to stdout (MeshLab's filters: "Non Manifold Vertices") goes to stderr,
    so stdout holds only the verb's own output (``--json``)."""
    with native_output_to(1, 2):
        yield


@contextmanager
def quiet_warp(device: str) -> Iterator[None]:
    """Warp initialised for a verb: its info lines (init banner, module loads) off stdout, which
    ``--json`` owns, and on ``cpu`` the "no CUDA driver" notice of GPU-less nodes discarded (a
    ``cuda`` request keeps it: it says why that device is missing)."""
    import warp as wp

    level = wp.config.log_level
    wp.config.log_level = wp.LOG_WARNING
    try:
        if device == "cpu":
            with open(os.devnull, "w") as null, native_output_to(2, null.fileno()):
                wp.init()
        else:
            wp.init()
        yield
    finally:
        wp.config.log_level = level


def uses_warp(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """A verb's ``run`` inside :func:`quiet_warp` for its ``--device``."""
    @functools.wraps(run)
    def quiet_run(args: argparse.Namespace) -> int:
        with quiet_warp(args.device):
            return run(args)
    return quiet_run
