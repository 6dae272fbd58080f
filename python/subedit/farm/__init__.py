"""Farm rendering and fitting on Dask distributed, and Open Job Description export (docs/design.md section 5.7).

Layer 6, above :mod:`subedit.render`: may import every lower layer, and ``distributed`` and
``openjd`` (the only subpackage that does).

* :mod:`~subedit.farm.keys` -- render keys: the stage's layers and referenced files, the frame, the options
* :mod:`~subedit.farm.tasks` -- what a worker runs: chunks of frames with a kept render session
* :mod:`~subedit.farm.jobs` -- planning, submitting, retrying and reporting a job; output folder locks
* :mod:`~subedit.farm.cluster` -- a scheduler's client, or a local cluster (CPU or one worker per GPU)
* :mod:`~subedit.farm.preload` -- the Dask worker preload: the renderer imported, Warp initialised
* :mod:`~subedit.farm.fitting` -- many captures fitted, one task each
* :mod:`~subedit.farm.openjd` -- job templates (``jobtemplate-2023-09``) whose tasks run ``subedit render``
"""
