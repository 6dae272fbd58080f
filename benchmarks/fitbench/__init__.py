"""The fitting benchmark's parts; ``benchmarks/fit.py`` is its command line.

* :mod:`fitbench.common`: the run context, captures (Monte Carlo, in-model, crops), timed fits and
  solver-level helpers (the normal system, errors, residuals, PCG memory traffic);
* :mod:`fitbench.report`: fixed-width tables, JSON records and matplotlib charts;
* :mod:`fitbench.table1`: our Table 1 next to the paper's;
* :mod:`fitbench.speed`: speed against accuracy (segments, CG / PCG / scipy lsqr sweeps);
* :mod:`fitbench.stability`: noise, missing pairs and the known failure cases;
* :mod:`fitbench.stages`: the whole fit and the ``subedit fit`` command, stage by stage.

Importing the package puts the working tree's ``python/`` first on ``sys.path``, so the
benchmark measures the checkout, not whatever copy of the package the virtualenv last installed;
``$SUBEDIT_BENCH_PYTHON`` names another library folder instead (e.g. an older checkout's
``python/``, to measure before and after a change with the same script).
"""

import os
import sys
from pathlib import Path

LIBRARY = os.environ.get("SUBEDIT_BENCH_PYTHON") or str(Path(__file__).resolve().parents[2] / "python")
sys.path.insert(0, LIBRARY)
