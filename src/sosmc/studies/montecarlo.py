"""Monte Carlo robustness study: N random plants, SMC and SOSMC on the same draws (SPEC §3 ``random``, §8).

Run ``i`` of a study with seed ``s`` uses the plant ``draw_random(fold_in(PRNGKey(s), i))``,
so a run's plant depends only on (seed, i): the same seed gives the same table whatever
the chunking, the scheduler or an interruption. Chunks of runs are simulated with the
batched engine (:mod:`sosmc.sim.batch`), in-process or on a Dask cluster, and each finished
chunk is written atomically to ``DIR/chunks/`` so ``--resume`` continues a study.

Outputs: ``DIR/runs.parquet`` (one row per run: draw parameters, every metric of each
controller, diverged flags and divergence times), ``DIR/summary.json`` (statistics) and
``DIR/figures/*.png``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from .._jax import jnp
from .._version import __version__
from ..errors import ConfigError, SosmcError
from ..sim.metrics import METRICS
from ..model.plant import Uncertainty, draw_random
from ..io.uncertainty import random_bounds
from ..io.files import atomic_write, atomic_write_text
from ..sim.loop import check_multiple
from ..io.scenarios import load_scenario

CONTROLLERS = ("smc", "sosmc")
MC_UNCERTAINTIES = ("random", "table2")
STUDY_FILE = "study.json"
SCHEDULER_TIMEOUT_S = 20  # seconds to reach a --scheduler before giving up
_NU = ("u", "v", "w", "p", "q", "r")
_XYZ = ("x", "y", "z")
# draw parameter -> component labels (the Uncertainty fields draw_random sets)
_PARAM_LABELS = {
    "payload": _NU, "d_quad": _NU, "d_restoring": None, "d_coriolis": "coriolis",
    "d_mass": None, "d_r_G": _XYZ, "d_inertia": _XYZ, "d_added_mass": _NU,
}


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """Everything that determines a study's table (written to ``DIR/chunks/study.json``).

    ``uncertainty``: ``random`` (SPEC §3: every ``reference`` coefficient times U[scale],
    every Table 2 deviation times U[-table2_scale, table2_scale]) or ``table2`` (only the
    Table 2 deviations, the ``reference`` terms off).
    """

    scenario: str
    runs: int
    seed: int = 0
    controllers: tuple[str, ...] = CONTROLLERS
    costate: str | None = None
    uncertainty: str = "random"
    scale: tuple[float, float] = (0.0, 2.0)
    table2_scale: float = 1.0
    chunk_size: int = 250
    t_final: float | None = None
    dt: float | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["controllers"] = list(self.controllers)
        d["scale"] = list(self.scale)
        return d

    @staticmethod
    def from_dict(d: dict) -> "StudySpec":
        d = dict(d)
        d["controllers"] = tuple(d["controllers"])
        d["scale"] = tuple(d["scale"])
        return StudySpec(**d)

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.runs / self.chunk_size)

    def bounds(self):
        lo, hi = self.scale if self.uncertainty == "random" else (0.0, 0.0)
        return random_bounds(lo, hi, self.table2_scale)


def make_spec(scenario: str, runs: int, *, seed: int = 0, controller: str = "both", costate: str | None = None,
              uncertainty: str = "random", scale: tuple[float, float] | None = None,
              table2_scale: float | None = None, chunk_size: int | None = None, t_final: float | None = None,
              dt: float | None = None) -> StudySpec:
    """Validate the study's settings; every error names the option and the fix."""
    if runs is None or int(runs) < 1:
        raise ConfigError(f"--runs must be >= 1 (got {runs})")
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0 (got {seed})")
    if controller not in ("smc", "sosmc", "both"):
        raise ConfigError(f"unknown --controller '{controller}'; choose smc, sosmc or both")
    if uncertainty not in MC_UNCERTAINTIES:
        raise ConfigError(f"--uncertainty '{uncertainty}' cannot be drawn at random; choose random or table2")
    if chunk_size is not None and chunk_size < 1:
        raise ConfigError(f"--chunk-size must be >= 1 (got {chunk_size})")
    for value, name in ((t_final, "--t-final"), (dt, "--dt")):
        if value is not None and not value > 0:
            raise ConfigError(f"{name} must be > 0 (got {value:g})")
    scn = load_scenario(scenario)
    scn.controller("sosmc", costate)  # validates the costate mode
    check_multiple(t_final or scn.t_final, dt or scn.dt, "t_final")
    if scale is None or table2_scale is None:
        from ..io.toml import Table
        from ..io.uncertainty import _preset_sets

        rnd = Table(_preset_sets()["random"], "random")
        scale = tuple(scale if scale is not None else rnd.vector("scale", 2))
        table2_scale = table2_scale if table2_scale is not None else rnd.number("table2_scale", nonnegative=True)
    random_bounds(*scale, table2_scale)  # validates the bounds
    runs = int(runs)
    chunk = int(chunk_size) if chunk_size is not None else min(runs, 250)
    return StudySpec(
        scenario=scenario, runs=runs, seed=int(seed),
        controllers=CONTROLLERS if controller == "both" else (controller,), costate=costate,
        uncertainty=uncertainty, scale=(float(scale[0]), float(scale[1])), table2_scale=float(table2_scale),
        chunk_size=chunk, t_final=None if t_final is None else float(t_final), dt=None if dt is None else float(dt),
    )


# --------------------------------------------------------------------------- the draws
def draws(spec: StudySpec, start: int, count: int) -> Uncertainty:
    """The plants of runs start .. start+count-1 (batched; run i from fold_in(PRNGKey(seed), i))."""
    base = jax.random.PRNGKey(spec.seed)
    bounds = spec.bounds()
    idx = jnp.arange(start, start + count)
    return jax.vmap(lambda i: draw_random(jax.random.fold_in(base, i), bounds))(idx)


def _param_columns(spec: StudySpec):
    """(column name, field, flat index) of every drawn parameter whose bound is not zero."""
    b = spec.bounds()
    cols = []
    for field, labels in _PARAM_LABELS.items():
        from_reference = field in ("payload", "d_quad", "d_restoring", "d_coriolis")
        if (b.hi if from_reference else b.table2_scale) == 0:
            continue  # not drawn: identically zero
        base = np.asarray(getattr(b.reference if from_reference else b.table2, field))
        flat = base.reshape(-1)
        name = field[2:] if field.startswith("d_") else field
        for j in np.flatnonzero(flat):
            if labels is None:
                col = name
            elif labels == "coriolis":
                r, c, k = np.unravel_index(j, base.shape)
                col = f"coriolis_{_NU[r]}{_NU[c]}_{_NU[k]}"
            else:
                col = f"{name}_{labels[j]}"
            cols.append((col, field, int(j)))
    return cols


# --------------------------------------------------------------------------- one chunk
def run_chunk(spec_dict: dict, chunk: int):
    """Simulate chunk ``chunk`` of a study and return its rows (a pandas DataFrame); runs on any worker."""
    import pandas as pd

    from ..sim.batch import simulate_batch

    spec = StudySpec.from_dict(spec_dict)
    scn = load_scenario(spec.scenario)
    dt = spec.dt or scn.dt
    t_final = spec.t_final or scn.t_final
    n_steps = int(round(t_final / dt))
    lo = chunk * spec.chunk_size
    hi = min(spec.runs, lo + spec.chunk_size)
    unc = draws(spec, lo, spec.chunk_size)  # always a full chunk: one compiled shape for every chunk
    rows: dict[str, np.ndarray] = {"run": np.arange(lo, hi), "seed": np.full(hi - lo, spec.seed)}
    for col, field, j in _param_columns(spec):
        rows[col] = np.asarray(getattr(unc, field)).reshape(spec.chunk_size, -1)[: hi - lo, j]
    control_every = 1 if scn.control_dt is None else int(round(scn.control_dt / dt))
    veh = scn.vehicle
    for kind in spec.controllers:
        ctrl = scn.controller(kind, spec.costate)
        res = simulate_batch(veh, unc, scn.reference, ctrl, scn.initial_state(), dt=dt, n_steps=n_steps,
                             batched=("unc",), chunk_size=spec.chunk_size, control_every=control_every)
        for key in METRICS:
            rows[f"{kind}_{key}"] = np.asarray(res.metrics[key])[: hi - lo]
        eff = np.asarray(res.metrics["effort_input"])[: hi - lo]
        for i, name in enumerate(veh.inputs):
            rows[f"{kind}_effort_{name}"] = eff[:, i]
        failed = np.asarray(res.failed)[: hi - lo]
        rows[f"{kind}_diverged"] = failed
        rows[f"{kind}_divergence_time_s"] = np.where(failed, np.asarray(res.fail_step)[: hi - lo] * dt, np.nan)
    if set(CONTROLLERS) <= set(spec.controllers):
        e0, e1 = rows["smc_effort"], rows["sosmc_effort"]
        rows["effort_improvement_pct"] = (e0 - e1) / e0 * 100.0  # Eq. 27; NaN where either diverged
    rows["diverged"] = np.any([rows[f"{k}_diverged"] for k in spec.controllers], axis=0)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- the study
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


def _write_chunk(out: Path, chunk: int, df) -> None:
    atomic_write(chunk_path(out, chunk), lambda p: df.to_parquet(p, index=False))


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
    sd = spec.to_dict()

    def finished(c, df):
        nonlocal done
        _write_chunk(out, c, df)
        done += len(df)
        tell(done, spec.runs)

    cluster = None
    if not scheduler and workers > 1 and len(todo) > 1:
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=min(workers, len(todo)), threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)  # any free port: studies can run side by side
        scheduler = cluster.scheduler_address
    if scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError:  # pragma: no cover - dask[distributed] is a dependency
            raise SosmcError("--scheduler needs dask.distributed; pip install 'dask[distributed]'") from None
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            if cluster is not None:
                cluster.close()
            raise SosmcError(f"cannot reach the Dask scheduler at '{scheduler}' ({exc}); check --scheduler") from None
        try:
            futures = {client.submit(run_chunk, sd, c, pure=False): c for c in todo}
            for fut in as_completed(futures):
                try:
                    df = fut.result()
                except SosmcError:
                    raise
                except Exception as exc:  # a worker without sosmc, out of memory, killed, ...
                    raise SosmcError(f"a Dask worker failed on chunk {futures[fut]} ({type(exc).__name__}: {exc}); "
                                     "check that the workers have sosmc installed, then rerun with --resume") from None
                finished(futures[fut], df)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    else:
        for c in todo:
            finished(c, run_chunk(sd, c))
    wall = time.perf_counter() - start
    missing = [c for c in range(spec.n_chunks) if not chunk_path(out, c).exists()]
    if missing:
        return {"complete": False, "chunks_missing": len(missing)}
    table = pd.concat([pd.read_parquet(chunk_path(out, c)) for c in range(spec.n_chunks)], ignore_index=True)
    table = table.sort_values("run", kind="stable").reset_index(drop=True)
    atomic_write(out / "runs.parquet", lambda p: table.to_parquet(p, index=False))
    summary = summarize(table, spec)
    summary["wall_time_s"] = wall
    ran = sum(size(c) for c in todo)
    summary["runs_per_s"] = ran / wall if ran and wall > 0 else None
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False, default=_json_default)
                      + "\n")
    if figures:
        write_figures(table, spec, out / "figures")
    summary["complete"] = True
    return summary


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


# --------------------------------------------------------------------------- statistics
def describe(values) -> dict:
    """Mean, standard deviation, 5/50/95th percentiles and the 95 % confidence interval of the mean
    (Student t) of the finite values; ``n`` counts them. Undefined entries are None."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "p5": None, "p50": None, "p95": None, "ci95": [None, None]}
    mean = float(v.mean())
    std = float(v.std(ddof=1)) if n > 1 else 0.0
    p5, p50, p95 = (float(x) for x in np.percentile(v, [5, 50, 95]))
    if n > 1:
        from scipy.stats import t as student_t

        half = float(student_t.ppf(0.975, n - 1) * std / math.sqrt(n))
        ci = [mean - half, mean + half]
    else:
        ci = [None, None]
    return {"n": n, "mean": mean, "std": std, "p5": p5, "p50": p50, "p95": p95, "ci95": ci}


def summarize(table, spec: StudySpec) -> dict:
    """summary.json: statistics of the improvement (Eq. 27) and every metric per controller, over the runs
    that did not diverge, and the fraction of runs that diverged."""
    s: dict = {"sosmc_version": __version__, "settings": spec.to_dict(), "runs": int(len(table)),
               "fraction_diverged": {}, "statistics": {}}
    for k in spec.controllers:
        s["fraction_diverged"][k] = float(table[f"{k}_diverged"].mean())
    s["fraction_diverged"]["any"] = float(table["diverged"].mean())
    if "effort_improvement_pct" in table:
        s["statistics"]["effort_improvement_pct"] = describe(table["effort_improvement_pct"])
    for k in spec.controllers:
        s["statistics"][k] = {m: describe(table[f"{k}_{m}"]) for m in METRICS}
    return s


# --------------------------------------------------------------------------- figures
COLORS = {"smc": "tab:red", "sosmc": "tab:blue"}


def write_figures(table, spec: StudySpec, folder: Path) -> list[Path]:
    """Histograms of the improvement and of the errors; SMC vs SOSMC scatter of effort against path error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    files = []

    def save(fig, name):
        path = folder / name
        atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=110))
        plt.close(fig)
        files.append(path)

    ok = ~table["diverged"].to_numpy()
    if "effort_improvement_pct" in table:
        fig, ax = plt.subplots(figsize=(6, 4))
        v = table["effort_improvement_pct"].to_numpy()[ok]
        ax.hist(v[np.isfinite(v)], bins=40, color="tab:purple")
        ax.set_xlabel("effort improvement (Eq. 27) [%]")
        ax.set_ylabel("runs")
        ax.set_title(f"{spec.scenario}: {ok.sum()} of {len(table)} runs ({spec.uncertainty} plants)")
        fig.tight_layout()
        save(fig, "improvement_hist.png")
    keys = ["path_error_max_mm", "path_error_avg_mm", "yaw_error_max_deg", "yaw_error_avg_deg"]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5))
    for ax, key in zip(axes.ravel(), keys):
        vals = {k: table[f"{k}_{key}"].to_numpy() for k in spec.controllers}
        vals = {k: v[np.isfinite(v)] for k, v in vals.items()}
        every = np.concatenate(list(vals.values()))
        edges = np.histogram_bin_edges(every, bins=60) if every.size else 10  # shared bins: comparable bars
        for k, v in vals.items():
            if v.size:
                ax.hist(v, bins=edges, alpha=0.6, color=COLORS[k], label=k.upper())
        ax.set_xlabel(f"{key.rsplit('_', 1)[0].replace('_', ' ')} [{METRICS[key][0]}]")
        ax.legend()
    fig.suptitle(f"{spec.scenario}: tracking errors over {len(table)} plants")
    fig.tight_layout()
    save(fig, "errors_hist.png")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for k in spec.controllers:
        ax.scatter(table[f"{k}_path_error_avg_mm"], table[f"{k}_effort"], s=6, alpha=0.6, color=COLORS[k],
                   label=k.upper())
    ax.set_xlabel("average path error [mm]")
    ax.set_ylabel("effort [N^2 s]")
    ax.legend()
    ax.set_title(f"{spec.scenario}: effort against path error, per run")
    fig.tight_layout()
    save(fig, "effort_vs_path_error.png")
    return files
