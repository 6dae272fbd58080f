"""What every verb shares: the error convention, exit codes, JSON output and option flags."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

#: Exit codes of every verb (also listed in ``subedit --help`` and the README).
EXIT_OK = 0
EXIT_FINDINGS = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = """exit codes:
  0    success (check: no findings)
  1    check: the stage has findings
  2    unusable input or bad arguments: one line on stderr names the file or prim
  130  interrupted"""


def fail(verb: str, message: str) -> int:
    """Print the one-line error for unusable input and return exit code 2."""
    print(f"subedit {verb}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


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
    ``--json`` pipelines stay clean.
    """
    bar = tqdm(desc=description, unit=unit, disable=None if enabled else True, file=sys.stderr, leave=False)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()
