"""Running (or continuing) a study in its output folder: ``DIR/chunks/``, ``runs.parquet``, ``summary.json``,
``figures/``."""

from __future__ import annotations

import itertools
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Callable

from ..._version import __version__
from ...errors import ConfigError
from ...io.files import atomic_write_text, json_text, make_output_folder, remove_made
from ...io.montecarlo_figures import write_figures
from ...io.tables import write_parquet
from ..extras import require
from .cluster import Timing, run_chunks
from .draws import table_fields
from .spec import STUDY_FILE, StudySpec
from .statistics import summarize

WARN_HOURS = 1.0  # a study estimated to take longer gets a warning
DEFAULT_MAX_HOURS = 24.0  # a study estimated to take longer is refused (run_study's max_hours, --max-hours)


def chunk_path(out: Path, chunk: int) -> Path:
    return out / "chunks" / f"chunk_{chunk:05d}.parquet"


def _chunk_ok(out: Path, spec: StudySpec, chunk: int, fields: dict) -> str | None:
    """None if chunk ``chunk``'s file holds its runs in the columns of ``fields``; otherwise why not."""
    import pandas as pd
    import pyarrow.parquet as pq

    lo = chunk * spec.chunk_size
    want = list(range(lo, min(spec.runs, lo + spec.chunk_size)))
    try:
        runs = pd.read_parquet(chunk_path(out, chunk), columns=["run"])["run"].tolist()
        unknown = [c for c in pq.read_schema(chunk_path(out, chunk)).names if c not in fields]
    except Exception as exc:  # a truncated or foreign file: pyarrow's ArrowInvalid, OSError, ...
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'unreadable'}"
    if unknown:  # written by an earlier sosmc whose table had other columns (e.g. 'mass', now 'd_mass')
        return f"its columns {', '.join(unknown[:3])} are not this version's table"
    return None if runs == want else f"holds runs other than {lo}..{want[-1]}"


class Chunks:
    """The chunks still to run, in order: 0 .. n-1 but ``done``, at most ``limit`` of them. Lazy: a study may
    have millions of chunks (it is refused after its first one if it cannot fit)."""

    def __init__(self, n: int, done: frozenset = frozenset(), limit: int | None = None):
        self.n, self.done, self.limit = n, done, limit

    def __len__(self) -> int:
        left = self.n - len(self.done)
        return left if self.limit is None else min(left, self.limit)

    def __iter__(self):
        return itertools.islice((c for c in range(self.n) if c not in self.done), self.limit)

    def first(self, limit: int) -> "Chunks":
        return Chunks(self.n, self.done, limit if self.limit is None else min(limit, self.limit))


def memory_needed(spec: StudySpec) -> tuple[int, float, float]:
    """(steps, bytes of the reference tables, bytes of one chunk's runs) a process running the study's chunks
    holds: a table per controller, kept for every chunk (:func:`sosmc.sim.loop.table_bytes`), and the chunk's
    working set (:func:`sosmc.sim.batch.run_bytes`)."""
    from ...io.scenarios import load_scenario
    from ...sim.batch import run_bytes
    from ...sim.feedforward import NUMERICS
    from ...sim.loop import controller_has_rate, table_bytes, table_rows

    scn = load_scenario(spec.scenario)
    veh, x0 = scn.vehicle, scn.initial_state()
    dt = spec.step or scn.dt
    n_steps = int(round((spec.t_final or scn.t_final) / dt))
    tables = 0.0
    if NUMERICS[spec.numerics].hold:
        for kind in spec.controllers:
            ctrl = scn.controller(kind, spec.costate)  # a receding costate's lookahead: rows past the end
            tables += table_bytes(veh.n_free, table_rows(ctrl, dt, n_steps, record=False),
                                  controller_has_rate(veh, ctrl, x0))
    return n_steps, tables, spec.chunk_size * run_bytes(veh.n_free, veh.B.shape[1], n_steps)


def check_memory(spec: StudySpec, processes: int = 1, available: float | None = None) -> None:
    """Refuse, before any work, a study whose :func:`memory_needed`, in each of ``processes`` processes on this
    machine, exceeds the memory ``available`` here (default: what the system reports), naming the fix."""
    from ..run import available_memory, gigabytes

    n_steps, tables, runs = memory_needed(spec)
    avail = available_memory() if available is None else available
    if avail is not None and processes * (tables + runs) > avail:
        fix = ["a shorter --t-final", "a larger --dt"] if tables >= runs else ["a smaller --chunk-size"]
        if tables >= runs and spec.costate == "receding":  # its reference is tabulated a horizon past the end
            fix = ["a shorter controller.horizon in the scenario"] + fix
        fix += ["fewer --workers"] if processes > 1 else []
        each = f" in each of {processes} worker processes" if processes > 1 else ""
        raise ConfigError(f"this study needs about {gigabytes(processes * (tables + runs))} of memory ({n_steps} "
                          f"steps: reference tables {gigabytes(tables)}, a chunk of {spec.chunk_size} runs "
                          f"{gigabytes(runs)}{each}) but {gigabytes(avail)} is available; use "
                          f"{', '.join(fix[:-1]) + ' or ' if len(fix) > 1 else ''}{fix[-1]}")


IDEAL_LOOP = {"actuation": "ideal", "current": False, "sensors": False}  # the paper's loop


def _realism_text(r: dict) -> str:
    parts = [f"actuation {r.get('actuation')}"] + [k for k in ("current", "sensors") if r.get(k)]
    return ", ".join(parts)


def _prepare_out(out: Path, spec: StudySpec, resume: bool, note: Callable[[str], None],
                 fields: dict) -> tuple[Chunks, bool]:
    """Check (or write) the study file; return the chunks still to run and whether the study file is new.

    With ``resume``, a chunk file that cannot be read (truncated, say) is recomputed, with a note: chunks are
    deterministic in the seed, so the recomputed one is what the damaged one held.
    """
    study = out / "chunks" / STUDY_FILE
    realism = spec.realism()
    if study.exists():
        try:
            old = json.loads(study.read_text())
        except (OSError, ValueError):
            raise ConfigError(f"'{study}' is unreadable; delete '{out / 'chunks'}' to start the study afresh") from None
        if not isinstance(old, dict) or not isinstance(old.get("spec"), dict):
            raise ConfigError(f"'{study}' is damaged (it holds no study settings); delete '{out / 'chunks'}' to start "
                              "the study afresh")
        if not resume:
            raise ConfigError(f"'{out}' already holds a study; pass --resume to continue it or choose another --out")
        if old.get("spec") != spec.to_dict():
            diff = sorted(k for k in spec.to_dict() if old.get("spec", {}).get(k) != spec.to_dict()[k])
            raise ConfigError(f"--resume: the study in '{out}' was started with other settings ({', '.join(diff)}); "
                              "repeat its options or choose another --out")
        if old.get("realism", IDEAL_LOOP) != realism:  # a study from before they applied ran the ideal loop
            raise ConfigError(f"--resume: the study in '{out}' was started under other realism settings "
                              f"({_realism_text(old.get('realism', IDEAL_LOOP))}; the scenario now has "
                              f"{_realism_text(realism)}); choose another --out")
        new = False
    else:
        if resume and any((out / "chunks").glob("chunk_*.parquet")):  # whose settings nothing records: not reused
            raise ConfigError(f"--resume: '{out / 'chunks'}' holds chunk files but no {STUDY_FILE}, so the settings "
                              f"they were run with are unknown; delete '{out / 'chunks'}' or choose another --out")
        if resume:
            note(f"--resume: '{out}' holds no study yet; starting it")
        atomic_write_text(study, json.dumps({"sosmc_version": __version__, "spec": spec.to_dict(), "realism": realism},
                                            indent=2) + "\n")
        new = True
    kept = set()
    if resume:
        for path in sorted((out / "chunks").glob("chunk_*.parquet")):
            m = re.fullmatch(r"chunk_(\d+)\.parquet", path.name)
            if not m or int(m.group(1)) >= spec.n_chunks:
                continue
            why = _chunk_ok(out, spec, int(m.group(1)), fields)
            if why is None:
                kept.add(int(m.group(1)))
            else:
                note(f"chunk file '{path}' is damaged ({why}); recomputing that chunk")
                path.unlink()
    todo = Chunks(spec.n_chunks, frozenset(kept))
    return todo, new


def _write_chunk(out: Path, chunk: int, df, fields: dict) -> None:
    write_parquet(df, chunk_path(out, chunk), fields)


def _duration(seconds: float) -> str:
    for unit, size, least in (("years", 365.25 * 86400, 2), ("days", 86400, 2), ("h", 3600, 1), ("min", 60, 1)):
        if seconds >= least * size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.2g} s"


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _estimate(spec: StudySpec, timing: Timing, chunks_left: int, elapsed: float, max_hours: float | None,
              note: Callable[[str], None]) -> None:
    """From the first chunk's timing: say how long the study takes, warn beyond WARN_HOURS, refuse beyond
    ``max_hours`` (a ConfigError)."""
    w = max(1, timing.workers)
    run_s = max(timing.wall_s - timing.compile_s, 0.0)  # a chunk on a worker that has compiled
    total = elapsed + math.ceil(chunks_left / w) * run_s
    how = (f"{spec.n_chunks} chunks of {spec.chunk_size} runs, {run_s:.3g} s each after {timing.compile_s:.3g} s "
           f"compiling, on {w} worker{'s' if w > 1 else ''}")
    if timing.loops:
        how += f"; loop: {' and '.join(timing.loops)}"
    if max_hours is not None and total > max_hours * 3600:
        raise _Refused(f"--runs {spec.runs} would take about {_duration(total)} ({how}), over --max-hours "
                       f"{max_hours:g}; lower --runs, add --workers, or raise --max-hours (nothing was kept)")
    if total > WARN_HOURS * 3600:
        note(f"warning: this study will take about {_duration(total)} ({how}); Ctrl-C stops it and --resume "
             "continues it")
    else:
        note(f"estimate: about {_duration(total)} in all ({how})")


class _Refused(ConfigError):
    """A study refused for its estimated time."""


def run_study(spec: StudySpec, out: str | Path, *, resume: bool = False, scheduler: str | None = None,
              workers: int = 1, progress: Callable[[int, int], None] | None = None, figures: bool = True,
              max_chunks: int | None = None, max_hours: float | None = DEFAULT_MAX_HOURS,
              note: Callable[[str], None] | None = None) -> dict:
    """Run (or continue) a study; write ``runs.parquet``, ``summary.json`` and the figures; return the summary.

    ``scheduler``: address of a running ``dask.distributed`` scheduler (each chunk becomes one
    task). Without it, ``workers = 1`` runs the chunks in this process and ``workers > 1``
    starts that many single-threaded worker processes on this machine (a Dask ``LocalCluster``;
    a compiled simulation loop runs on one core). ``progress(runs_done, runs_total)`` after
    each chunk. ``max_chunks`` stops after that many new chunks (an interrupted study, for tests).

    Before any work the output folder is checked writable (and the extras installed). The first chunk
    to finish times the study (its compile time apart): ``note`` gets a one-line estimate (a warning
    beyond :data:`WARN_HOURS`), and a study estimated beyond ``max_hours`` (None: no limit) is refused.
    A study that fails or is refused before it has saved a chunk leaves nothing behind, so the same
    command can simply be run again; one that fails later continues with ``resume``. ``note`` (default:
    stderr) also hears of a damaged chunk file found on ``resume``, which is recomputed.
    """
    import pandas as pd

    if workers < 1:
        raise ConfigError(f"--workers must be >= 1 (got {workers})")
    if max_hours is not None and not max_hours > 0:
        raise ConfigError(f"--max-hours must be > 0 (got {max_hours:g})")
    require("pyarrow", "sosmc montecarlo (its Parquet tables)")
    if scheduler or workers > 1:
        require("distributed", "--scheduler" if scheduler else f"--workers {workers}")
    say = note or _stderr
    out = Path(out)
    if scheduler is None:  # on a cluster the workers' memory counts, which this machine cannot see
        check_memory(spec, workers)
    made = make_output_folder(out, inside=("chunks",))
    fields = table_fields(spec)
    try:
        todo, new = _prepare_out(out, spec, resume, say, fields)
    except BaseException:
        remove_made(made)
        raise
    if max_chunks is not None:
        todo = todo.first(max_chunks)
    size = lambda c: min(spec.runs, (c + 1) * spec.chunk_size) - c * spec.chunk_size  # noqa: E731
    done = sum(size(c) for c in todo.done)
    tell = progress or (lambda _d, _t: None)
    tell(done, spec.runs)
    start = time.perf_counter()
    written: list[int] = []
    ran = 0

    def finished(c, df, timing: Timing):
        nonlocal done, ran
        _write_chunk(out, c, df, fields)
        written.append(c)
        done += len(df)
        ran += len(df)
        tell(done, spec.runs)
        if len(written) == 1 and len(todo) > 1:
            _estimate(spec, timing, len(todo) - 1, time.perf_counter() - start, max_hours, say)

    try:
        run_chunks(spec.to_dict(), todo, finished, scheduler=scheduler, workers=workers)
    except BaseException as exc:
        if new and (isinstance(exc, _Refused) or not written):  # nothing worth resuming: leave no trace
            for c in written:
                chunk_path(out, c).unlink(missing_ok=True)
            (out / "chunks" / STUDY_FILE).unlink(missing_ok=True)
            remove_made(made)
        raise
    wall = time.perf_counter() - start
    missing = [c for c in range(spec.n_chunks) if not chunk_path(out, c).exists()]
    if missing:
        return {"complete": False, "chunks_missing": len(missing)}
    table = pd.concat([pd.read_parquet(chunk_path(out, c)) for c in range(spec.n_chunks)], ignore_index=True)
    table = table.sort_values("run", kind="stable").reset_index(drop=True)
    write_parquet(table, out / "runs.parquet", fields)
    summary = summarize(table, spec)
    summary["wall_time_s"] = wall
    summary["runs_per_s"] = ran / wall if ran and wall > 0 else None
    atomic_write_text(out / "summary.json", json_text(summary))
    if figures:
        write_figures(table, spec, out / "figures")
    summary["complete"] = True
    return summary
