"""A Monte Carlo study's settings: :class:`StudySpec` (what determines its table) and :func:`make_spec`."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from ...errors import ConfigError
from ...io.scenarios import SEED_LIMIT, check_seed, load_scenario
from ...io.toml import check_seconds
from ...io.uncertainty import random_bounds
from ...sim.feedforward import NUMERICS
from ...sim.loop import check_multiple, check_period, check_steps
from ..run import AUTHORS_DT

CONTROLLERS = ("smc", "sosmc")
MC_UNCERTAINTIES = ("random", "table2")

DEFAULT_CHUNK_SIZE = 250  # runs per chunk on the CPU (one compiled batch shape), fewer if the study is smaller
ACCELERATOR_CHUNK_SIZE = 1 << 16  # runs per chunk on a GPU, which is busy only with tens of thousands of runs at once
STUDY_FILE = "study.json"  # DIR/chunks/study.json: the spec of the study in DIR
SEED_BOUND = SEED_LIMIT  # seeds are 0 <= seed < SEED_BOUND (2**63): jax.random.PRNGKey takes an int64
RUNS_BOUND = 2**32  # runs are 1 <= runs <= RUNS_BOUND: fold_in folds the run index in as 32 bits


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """Everything that determines a study's table (written to ``DIR/chunks/study.json``).

    ``uncertainty``: ``random`` (docs/uncertainty.md: every ``reference`` coefficient times U[scale],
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
    chunk_size: int = DEFAULT_CHUNK_SIZE
    t_final: float | None = None
    dt: float | None = None
    numerics: str = "exact"

    @property
    def step(self) -> float | None:
        """The step the runs use when ``dt`` is not given: the scenario's, or the authors' 0.1 s with their numerics."""
        return self.dt if self.dt is not None else (AUTHORS_DT if self.numerics == "authors" else None)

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

    def realism(self) -> dict:
        """The realism settings its scenario applies to every run (``study.json`` and ``summary.json``)."""
        scn = load_scenario(self.scenario)
        return {"actuation": scn.actuation, "current": scn.current is not None, "sensors": scn.sensors is not None}

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.runs / self.chunk_size)

    def bounds(self):
        lo, hi = self.scale if self.uncertainty == "random" else (0.0, 0.0)
        return random_bounds(lo, hi, self.table2_scale)


def default_chunk_size() -> int:
    """Runs per chunk when none is asked for: :data:`DEFAULT_CHUNK_SIZE` on the CPU, :data:`ACCELERATOR_CHUNK_SIZE`
    where JAX computes on an accelerator."""
    from ...sim import batch  # (the batched engine, imported when a study is made)

    return ACCELERATOR_CHUNK_SIZE if batch.accelerated() else DEFAULT_CHUNK_SIZE


def started_chunk_size(out: str | Path) -> int | None:
    """The chunk size of the study already in the folder ``out``; None if there is none (or its file is unreadable)."""
    try:
        size = json.loads((Path(out) / "chunks" / STUDY_FILE).read_text())["spec"]["chunk_size"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return size if type(size) is int and size >= 1 else None


def make_spec(scenario: str, runs: int, *, seed: int = StudySpec.seed, controller: str = "both",
              costate: str | None = None, uncertainty: str = StudySpec.uncertainty, scale: tuple[float, float] | None = None,
              table2_scale: float | None = None, chunk_size: int | None = None, t_final: float | None = None,
              dt: float | None = None, numerics: str | None = None, resume_from: str | Path | None = None) -> StudySpec:
    """Validate the study's settings; every error names the option and the fix.

    ``chunk_size`` None: the chunks of the study already in the folder ``resume_from``, if there is one (a study
    continues in the chunks it started with, on whatever device); else :func:`default_chunk_size` runs per chunk
    (or ``runs``, if fewer).
    """
    if runs is None or int(runs) < 1:
        raise ConfigError(f"--runs must be >= 1 (got {runs})")
    if int(runs) > RUNS_BOUND:
        raise ConfigError(f"--runs must be <= 2**32 = {RUNS_BOUND} (got {runs}): the run index is folded into "
                          "the seed's key as 32 bits; split the study over several --seed values")
    seed = check_seed(seed, "--seed")
    if controller not in ("smc", "sosmc", "both"):
        raise ConfigError(f"unknown --controller '{controller}'; choose smc, sosmc or both")
    if uncertainty not in MC_UNCERTAINTIES:
        raise ConfigError(f"--uncertainty '{uncertainty}' cannot be drawn at random; choose random or table2")
    if uncertainty == "table2" and scale is not None:
        raise ConfigError("--scale bounds the factor on the 'reference' coefficients, which --uncertainty table2 does "
                          "not draw (only the Table 2 deviations, bounded by --table2-scale); leave out --scale or use "
                          "--uncertainty random")
    if chunk_size is not None and chunk_size < 1:
        raise ConfigError(f"--chunk-size must be >= 1 (got {chunk_size})")
    check_seconds(t_final, "--t-final")
    check_seconds(dt, "--dt")
    scn = load_scenario(scenario)
    scn.controller("sosmc", costate)  # validates the costate mode
    if costate is not None and controller == "smc":
        raise ConfigError("--costate applies to SOSMC only; leave it out for --controller smc (or use sosmc or both)")
    numerics = scn.numerics if numerics is None else numerics
    if numerics not in NUMERICS:
        raise ConfigError(f"unknown --numerics '{numerics}'; choose one of {', '.join(NUMERICS)}")
    if numerics == "authors" and scn.control_dt is not None:
        raise ConfigError("numerics 'authors' evaluates the controller at every stage; the scenario's control_dt "
                          "cannot apply")
    step = dt or (AUTHORS_DT if numerics == "authors" else scn.dt)
    step_name = "--dt" if dt else "dt"
    check_multiple(t_final or scn.t_final, step, "--t-final" if t_final else "t_final", step_name=step_name)
    check_steps(t_final or scn.t_final, step, "--t-final" if t_final else "t_final", step_name)
    if scn.control_dt is not None:
        check_multiple(scn.control_dt, step, "control_dt", step_name=step_name)
        check_period(scn.control_dt, t_final or scn.t_final, "control_dt")
    if scn.realism():
        if numerics != "exact":
            raise ConfigError(f"the scenario's {', '.join(scn.realism())} run with numerics 'exact' (a held "
                              "control) only; leave out --numerics authors")
        try:  # validates them at the study's step (the thrusters' lag, the sensors' period)
            scn.replace(dt=step).conditions()
        except ConfigError as exc:
            raise ConfigError(f"at the study's step {step_name} = {step:g}: {exc}") from None
    if scale is not None and not 0.0 <= float(scale[0]) <= float(scale[1]) < math.inf:
        raise ConfigError(f"--scale LO HI must satisfy 0 <= LO <= HI, both finite (got {float(scale[0]):g} "
                          f"{float(scale[1]):g})")
    if table2_scale is not None and not 0 <= table2_scale < math.inf:
        raise ConfigError(f"--table2-scale must be a finite number >= 0 (got {table2_scale:g})")
    if scale is None or table2_scale is None:
        from ...io.toml import Table
        from ...io.uncertainty import _preset_sets

        rnd = Table(_preset_sets()["random"], "random")
        scale = tuple(scale if scale is not None else rnd.vector("scale", 2))
        table2_scale = table2_scale if table2_scale is not None else rnd.number("table2_scale", nonnegative=True)
    random_bounds(*scale, table2_scale)  # validates the bounds
    runs = int(runs)
    if chunk_size is None and resume_from is not None:
        chunk_size = started_chunk_size(resume_from)
    chunk = int(chunk_size) if chunk_size is not None else min(runs, default_chunk_size())
    return StudySpec(
        scenario=scenario, runs=runs, seed=int(seed),
        controllers=CONTROLLERS if controller == "both" else (controller,), costate=costate,
        uncertainty=uncertainty, scale=(float(scale[0]), float(scale[1])), table2_scale=float(table2_scale),
        chunk_size=chunk, t_final=None if t_final is None else float(t_final), dt=None if dt is None else float(dt),
        numerics=numerics,
    )
