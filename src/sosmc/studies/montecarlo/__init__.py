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
:mod:`.cluster` (where the chunks run; its ``SCHEDULER_TIMEOUT_S``, ``NO_WORKER_TIMEOUT_S`` and
``SCHEDULER_LOST_TIMEOUT_S`` are the ones read), :mod:`.statistics` (summary.json), :mod:`.study` (the
output folder, resume, the time estimate, the whole study).

A study never hangs and never leaves a traceback: the output folder is checked writable before any work;
the first chunk to finish times the study (a one-line estimate, a warning beyond ``WARN_HOURS``, a refusal
beyond ``max_hours``/``--max-hours``); a lost Dask worker or scheduler stops it in one line that points to
``--resume``; a start that fails before a chunk is saved leaves nothing behind; a damaged chunk file met on
``--resume`` is recomputed. Seeds are ``0 <= seed < SEED_BOUND`` (2**63). The Dask parts need the
``sosmc[dask]`` extra and the Parquet tables ``sosmc[parquet]`` (:mod:`sosmc.studies.extras`).
"""

from .cluster import NO_WORKER_TIMEOUT_S, SCHEDULER_LOST_TIMEOUT_S, SCHEDULER_TIMEOUT_S, run_chunks
from .draws import draws, run_chunk
from .spec import (ACCELERATOR_CHUNK_SIZE, CONTROLLERS, DEFAULT_CHUNK_SIZE, MC_UNCERTAINTIES, RUNS_BOUND, SEED_BOUND,
                   STUDY_FILE, StudySpec, default_chunk_size, make_spec, started_chunk_size)
from .statistics import describe, summarize
from .study import DEFAULT_MAX_HOURS, WARN_HOURS, chunk_path, run_study

__all__ = [
    "ACCELERATOR_CHUNK_SIZE", "CONTROLLERS", "DEFAULT_CHUNK_SIZE", "DEFAULT_MAX_HOURS", "MC_UNCERTAINTIES",
    "NO_WORKER_TIMEOUT_S",
    "RUNS_BOUND", "SCHEDULER_LOST_TIMEOUT_S", "SCHEDULER_TIMEOUT_S", "SEED_BOUND", "STUDY_FILE", "StudySpec",
    "WARN_HOURS", "chunk_path", "default_chunk_size", "describe", "draws", "make_spec", "run_chunk", "run_chunks",
    "run_study", "started_chunk_size", "summarize",
]
