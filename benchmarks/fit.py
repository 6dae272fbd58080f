"""Fitting benchmark: our Table 1, speed against accuracy, and where the method fails.

Sub-commands (each prints tables, writes ``NAME.json`` and charts into ``--out``, default
``build/bench``):

* ``table1``: Monte Carlo captures of the library's procedural samples at the paper's Table 1
  sizes (times ``--scale``), fitted: solve, ingest, post-processing and write times, raw and
  SubEdit sizes, relative errors of the stored material and of the fitted profiles, and the
  Monte Carlo noise floor of the photon count; the paper's own figures alongside.
* ``speed``: on one capture, fit time and error against segments; error against iterations and
  time for plain CG, block-Jacobi PCG and the scipy lsqr baseline; PCG's speed-up at equal error
  (chart ``speed_accuracy.png``); the effective memory bandwidth of one PCG iteration.
* ``stability``: error against log-normal noise and against missing pairs, with and without the
  regulariser, on in-model captures; error maps of the blocking-wall and jade samples
  (``stability.png``, ``error_blocking_wall.png``, ``error_jade.png``).
* ``stages``: the whole fit of one capture, stage by stage (read, ingest, prep, solve, post, write,
  folder to layer) and the ``subedit fit`` command's wall time (``stages_NAME_W.json`` and ``.png``;
  ``benchmarks/fitbench/stages.py``, issue 16); ``--kernels`` also profiles one fit by Warp kernel
  (launches, the sum of their walls) with the PCG iterations of every solve.
* ``storage``: in-model captures with log-normal noise, fitted once per way of storing the shapes
  (sampled, projected, lattice on the fit's n + 1 knots; projected on 2n + 1 and 4n + 1; the default,
  which chooses m): the fitted profiles' error against each stored material's, and the host time of
  the storage (issue 15; docs/design.md section 2.8).
* ``all``: everything at the given scale (not ``stages`` or ``storage``).

Examples (the defaults, scale 1.0 and 4000 photons, are sized for a GPU)::

    python benchmarks/fit.py table1 --materials yellow-wax,two-material --scale 0.25 --photons 500
    python benchmarks/fit.py speed --scale 0.3
    python benchmarks/fit.py all --device cuda
    python benchmarks/fit.py stages --material jade --device cuda --photons 1000
    python benchmarks/fit.py stages --material yellow-wax --in-model --scale 0.364 --repeats 1 --no-command --kernels
    python benchmarks/fit.py storage --material yellow-wax --scale 0.2

Timings use ``time.perf_counter``; Warp kernels are compiled and loaded by a tiny warm-up fit
and simulation before anything is timed. Nothing here imports USD (GPU nodes have no usd-core);
matplotlib is imported only when a chart is drawn, with the Agg backend.

The benchmark's parts are the package ``benchmarks/fitbench/`` (shared helpers, output, one
module per sub-command, the command line).
"""

import sys

from fitbench.cli import main

if __name__ == "__main__":
    import exits

    sys.exit(exits.run(main, description=__doc__.splitlines()[0]))
