"""Running (or continuing) a study in its output folder: ``DIR/chunks/``, ``runs.parquet``, ``summary.json``,
``figures/``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

from ..._version import __version__
from ...errors import ConfigError
from ...io.files import atomic_write_text
from ...io.montecarlo_figures import write_figures
from ...io.tables import write_parquet
from .cluster import run_chunks
from .draws import table_fields
from .spec import StudySpec
from .statistics import json_default, summarize

STUDY_FILE = "study.json"


def chunk_path(out: Path, chunk: int) -> Path:
    return out / "chunks" / f"chunk_{chunk:05d}.parquet"


def _prepare_out(out: Path, spec: StudySpec, resume: bool) -> list[int]:
    """Check (or write) the study file; return the chunks still to run."""
    study = out / "chunks" / STUDY_FILE
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out '{out}' exists and is not a folder; choose another --out")
    if study.exists():
        try:
            old = json.loads(study.read_text())
        except (OSError, ValueError):
            raise ConfigError(f"'{study}' is unreadable; delete '{out / 'chunks'}' to start the study afresh") from None
        if not resume:
            raise ConfigError(f"'{out}' already holds a study; pass --resume to continue it or choose another --out")
        if old.get("spec") != spec.to_dict():
            diff = sorted(k for k in spec.to_dict() if old.get("spec", {}).get(k) != spec.to_dict()[k])
            raise ConfigError(f"--resume: the study in '{out}' was started with other settings ({', '.join(diff)}); "
                              "repeat its options or choose another --out")
    else:
        atomic_write_text(study, json.dumps({"sosmc_version": __version__, "spec": spec.to_dict()}, indent=2) + "\n")
    return [c for c in range(spec.n_chunks) if not (resume and chunk_path(out, c).exists())]


def _write_chunk(out: Path, chunk: int, df, fields: dict) -> None:
    write_parquet(df, chunk_path(out, chunk), fields)


def run_study(spec: StudySpec, out: str | Path, *, resume: bool = False, scheduler: str | None = None,
              workers: int = 1, progress: Callable[[int, int], None] | None = None, figures: bool = True,
              max_chunks: int | None = None) -> dict:
    """Run (or continue) a study; write ``runs.parquet``, ``summary.json`` and the figures; return the summary.

    ``scheduler``: address of a running ``dask.distributed`` scheduler (each chunk becomes one
    task). Without it, ``workers = 1`` runs the chunks in this process and ``workers > 1``
    starts that many single-threaded worker processes on this machine (a Dask ``LocalCluster``;
    a compiled simulation loop runs on one core). ``progress(runs_done, runs_total)`` after
    each chunk. ``max_chunks`` stops after that many new chunks (an interrupted study, for tests).
    """
    import pandas as pd

    if workers < 1:
        raise ConfigError(f"--workers must be >= 1 (got {workers})")
    out = Path(out)
    todo = _prepare_out(out, spec, resume)
    if max_chunks is not None:
        todo = todo[:max_chunks]
    size = lambda c: min(spec.runs, (c + 1) * spec.chunk_size) - c * spec.chunk_size  # noqa: E731
    done = sum(size(c) for c in range(spec.n_chunks) if chunk_path(out, c).exists())
    tell = progress or (lambda _d, _t: None)
    tell(done, spec.runs)
    start = time.perf_counter()

    fields = table_fields(spec)

    def finished(c, df):
        nonlocal done
        _write_chunk(out, c, df, fields)
        done += len(df)
        tell(done, spec.runs)

    run_chunks(spec.to_dict(), todo, finished, scheduler=scheduler, workers=workers)
    wall = time.perf_counter() - start
    missing = [c for c in range(spec.n_chunks) if not chunk_path(out, c).exists()]
    if missing:
        return {"complete": False, "chunks_missing": len(missing)}
    table = pd.concat([pd.read_parquet(chunk_path(out, c)) for c in range(spec.n_chunks)], ignore_index=True)
    table = table.sort_values("run", kind="stable").reset_index(drop=True)
    write_parquet(table, out / "runs.parquet", fields)
    summary = summarize(table, spec)
    summary["wall_time_s"] = wall
    ran = sum(size(c) for c in todo)
    summary["runs_per_s"] = ran / wall if ran and wall > 0 else None
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False, default=json_default)
                      + "\n")
    if figures:
        write_figures(table, spec, out / "figures")
    summary["complete"] = True
    return summary
