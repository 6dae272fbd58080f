"""How every benchmark script ends, as the ``subedit`` verbs do (tools/cli.py): unusable input (a
missing capture or shot, a bad option's value, a full disk) is one line on stderr and exit code 2,
a bug one line and exit code 3, Ctrl-C exit code 130; ``--debug`` lets the traceback through.

Each script ends with ``sys.exit(exits.run(main))``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout's tools/, installed or not

from tools.cli import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, failure, one_line  # noqa: E402


class CommandFailed(Exception):
    """A command the benchmark runs failed: ``what`` it was, its exit code, and its stderr (the last line,
    the tools' one-line error, is what the script reports; the exit code is the script's, or 1 for a
    command killed by a signal)."""

    def __init__(self, what: str, returncode: int, stderr: str) -> None:
        lines = [line for line in (stderr or "").splitlines() if line.strip()]
        super().__init__(one_line(f"{what} failed (exit code {returncode}): {lines[-1] if lines else 'no message'}"))
        self.returncode = returncode if returncode > 0 else EXIT_FAILED  # killed by a signal: negative


def run(main: Callable[..., int | None], *args, **kwargs) -> int:
    """``main(*args, **kwargs)``'s exit code, or the code and one line on stderr for the exception it raised."""
    script = f"benchmarks/{Path(sys.argv[0]).name}"
    debug = "--debug" in sys.argv
    if debug:
        sys.argv.remove("--debug")  # the script's own parser does not know it
    try:
        return main(*args, **kwargs) or EXIT_OK
    except KeyboardInterrupt:
        print(f"{script}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit:
        raise  # argparse's own exits (--help, usage errors)
    except BaseException as exc:
        if debug:
            raise
        # A failed command's own exit code: 2 when its input was unusable, 3 for its bug.
        code, message = (exc.returncode, str(exc)) if isinstance(exc, CommandFailed) else failure(exc, {})
        print(f"{script}: error: {message}", file=sys.stderr)
        return code
