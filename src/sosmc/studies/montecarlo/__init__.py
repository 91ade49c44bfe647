"""Monte Carlo robustness study: N random plants, SMC and SOSMC on the same draws (docs/uncertainty.md ``random``, docs/metrics.md).

Run ``i`` of a study with seed ``s`` uses the plant ``draw_random(fold_in(PRNGKey(s), i))``,
so a run's plant depends only on (seed, i): the same seed gives the same table whatever
the chunking, the scheduler or an interruption. Chunks of runs are simulated with the
batched engine (:mod:`sosmc.sim.batch`), in-process or on a Dask cluster, and each finished
chunk is written atomically to ``DIR/chunks/`` so ``--resume`` continues a study.

Outputs: ``DIR/runs.parquet`` (one row per run: draw parameters, every metric of each
controller, diverged flags and divergence times), ``DIR/summary.json`` (statistics) and
``DIR/figures/*.png`` (:mod:`sosmc.io.montecarlo_figures`).

Modules: :mod:`.spec` (the settings), :mod:`.draws` (the plants and one chunk's table),
:mod:`.cluster` (where the chunks run; its ``SCHEDULER_TIMEOUT_S`` is the one read),
:mod:`.statistics` (summary.json), :mod:`.study` (the output folder, resume, the whole study).
"""

from .cluster import SCHEDULER_TIMEOUT_S, run_chunks
from .draws import draws, run_chunk
from .spec import CONTROLLERS, DEFAULT_CHUNK_SIZE, MC_UNCERTAINTIES, StudySpec, make_spec
from .statistics import describe, summarize
from .study import STUDY_FILE, chunk_path, run_study

__all__ = [
    "CONTROLLERS", "DEFAULT_CHUNK_SIZE", "MC_UNCERTAINTIES", "SCHEDULER_TIMEOUT_S", "STUDY_FILE", "StudySpec",
    "chunk_path", "describe", "draws", "make_spec", "run_chunk", "run_chunks", "run_study", "summarize",
]
