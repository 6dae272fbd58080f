"""A process killed at its k-th publishing rename: the driver of the tests that a kill at any point of a
publication leaves the old output whole (docs/design.md section 6.5).

:func:`killed_at_rename` runs Python source in a fresh interpreter whose ``io.atomic`` renames are
counted; at the k-th counted rename, before it happens, the process leaves with ``os._exit(137)``
(the code of a SIGKILL: no ``finally``, no cleanup, no buffered write flushed). A rename is counted
when it publishes: its target is not a temporary (``.NAME.XXXX.tmp``, :func:`io.atomic.temporary_sibling`),
not inside a temporary folder and not inside a staging folder (:data:`io.atomic.STAGING_PREFIX`), so
renames that only assemble an output aside do not count. Where strace can trace, tests kill at the
system call instead (a real SIGKILL); this is the portable fallback and the in-process counter.
"""

from __future__ import annotations

import os
import subprocess
import sys

#: Exit code of a process killed at a rename (what a shell reports for SIGKILL).
KILLED = 137

_PRELUDE = """
import os, sys
from subedit.io import atomic
_kill_at, _calls, _real = int(os.environ["SUBEDIT_KILL_AT"]), [0], atomic.rename
def _published(dst):
    name, folder = os.path.basename(dst), os.path.basename(os.path.dirname(dst))
    return ".tmp" not in name and ".tmp" not in folder and atomic.STAGING_PREFIX not in str(dst)
def _rename(src, dst):
    if _published(os.fspath(dst)):
        _calls[0] += 1
        if _calls[0] == _kill_at:
            os._exit(137)
    _real(src, dst)
atomic.rename = _rename
"""

#: Source that runs the ``subedit`` command line with the arguments given (``sys.argv[1:]``).
SUBEDIT = "from subedit_tools.main import main\nsys.exit(main(sys.argv[1:]))\n"


def killed_at_rename(k: int, code: str, *args: str, env: dict | None = None) -> int:
    """Run ``code`` (Python source; ``sys.argv[1:]`` are ``args``) killed at its ``k``-th publishing
    rename (module notes); its exit code: :data:`KILLED`, or what it exited with when it made fewer."""
    environment = {**(env if env is not None else os.environ), "SUBEDIT_KILL_AT": str(int(k))}
    return subprocess.run([sys.executable, "-c", _PRELUDE + code, *map(str, args)], env=environment,
                          capture_output=True).returncode
