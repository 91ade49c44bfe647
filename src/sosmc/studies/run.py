"""One simulation as a user asks for it: a scenario, its overrides, a validated plan and its run."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .._jax import jnp
from ..errors import ConfigError, DivergenceError
from ..io.scenarios import load_scenario
from ..sim.feedforward import NUMERICS
from ..sim.loop import Outcome, check_multiple, closed_loop, divergence_message

AUTHORS_DT = 0.1  # s, the fixed step of the authors' Simulink model (docs/numerics.md), used by numerics "authors"
from ..sim.metrics import scalar_metrics


class Run:
    """One simulated closed loop: its settings, metrics and (optionally) the recorded time series."""

    def __init__(self, scenario, controller: str, costate: str | None, uncertainty: str, seed: int,
                 dt: float, t_final: float, outcome: Outcome, record_every: int):
        self.scenario = scenario
        self.controller = controller
        self.costate = costate
        self.uncertainty = uncertainty
        self.seed = seed
        self.dt = dt
        self.t_final = t_final
        self.outcome = outcome
        self.record_every = record_every

        self.metrics = scalar_metrics(outcome.metrics)
        self.effort_input = np.asarray(outcome.metrics["effort_input"])
        veh = scenario.vehicle
        n = veh.n_free
        xf = jnp.asarray(outcome.x_final)
        self.final_nu = np.asarray(veh.expand(xf[:n]))
        self.final_eta = np.asarray(veh.expand(xf[n:]))

    def dataset(self):
        """The recorded time series as an xarray Dataset with units and every setting as attributes."""
        from ..io.results import run_dataset

        return run_dataset(self)

    def to_netcdf(self, path) -> None:
        from ..io.results import write_netcdf

        write_netcdf(self.dataset(), path)


class Plan(NamedTuple):
    """A simulation fully specified: the scenario with its overrides applied and the closed_loop call."""

    scenario: object
    controller: str
    costate: str | None
    args: tuple
    kwargs: dict

    def compile(self):
        """Compile ahead of time; this fills the jit cache, so :func:`execute` then only runs."""
        return closed_loop.lower(*self.args, **self.kwargs).compile()


def plan(scenario, controller: str = "sosmc", *, costate: str | None = None, uncertainty: str | None = None,
         seed: int | None = None, dt: float | None = None, t_final: float | None = None,
         record: bool = True, record_every: int = 1, numerics: str | None = None) -> Plan:
    """Validate a scenario and its overrides into a :class:`Plan` (arguments as for :func:`simulate`)."""

    scn = load_scenario(scenario) if isinstance(scenario, str) else scenario
    if numerics is not None:
        if numerics not in NUMERICS:
            raise ConfigError(f"unknown numerics '{numerics}'; choose one of {', '.join(NUMERICS)}")
        scn = scn.replace(numerics=numerics)
    if scn.numerics == "authors":
        if scn.control_dt is not None:
            raise ConfigError("numerics 'authors' evaluates the controller at every stage; remove 'control_dt'")
        if dt is None:
            dt = AUTHORS_DT  # docs/numerics.md: the authors' fixed step
    if dt is not None:
        if not (dt > 0 and math.isfinite(dt)):
            raise ConfigError(f"dt must be a finite number > 0 (got {dt})")
        scn = scn.replace(dt=float(dt))
    if t_final is not None:
        if not (t_final > 0 and math.isfinite(t_final)):
            raise ConfigError(f"t_final must be a finite number > 0 (got {t_final})")
        scn = scn.replace(t_final=float(t_final))
    check_multiple(scn.t_final, scn.dt, "t_final")
    if uncertainty is not None or seed is not None:
        scn = scn.replace(uncertainty=uncertainty or scn.uncertainty, seed=scn.seed if seed is None else int(seed))
    ctrl = scn.controller(controller, costate)
    control_every = 1
    if scn.control_dt is not None:
        check_multiple(scn.control_dt, scn.dt, "control_dt")
        control_every = int(round(scn.control_dt / scn.dt))
    n_steps = scn.n_steps
    if record and n_steps % record_every:
        raise ConfigError(f"record_every = {record_every} must divide the {n_steps} steps")
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl, scn.initial_state())
    kwargs = dict(dt=scn.dt, n_steps=n_steps, record_every=record_every, control_every=control_every, record=record,
                  numerics=scn.numerics)
    return Plan(scn, controller, ctrl.costate if controller == "sosmc" else None, args, kwargs)


def execute(p: Plan) -> Run:
    """Run a :class:`Plan`; a diverged run raises :class:`~sosmc.errors.DivergenceError`."""
    scn = p.scenario
    out = closed_loop(*p.args, **p.kwargs)
    if bool(out.failed):
        k = int(out.fail_step)
        raise DivergenceError(divergence_message(scn.vehicle, out.x_final, k * scn.dt))
    return Run(scn, p.controller, p.costate, scn.uncertainty, scn.seed, scn.dt, scn.t_final, out,
               p.kwargs["record_every"])


def simulate(scenario, controller: str = "sosmc", **options) -> Run:
    """Simulate a scenario (a :class:`~sosmc.io.scenarios.Scenario` or its name/path) with SMC or SOSMC.

    Options: ``costate`` (windowed|receding|none), ``uncertainty`` (none|reference|table2|random,
    with ``seed``), ``dt`` and ``t_final`` (s), ``record`` (keep the time series, default True)
    and ``record_every``. Raises :class:`~sosmc.errors.DivergenceError` when the state becomes
    non-finite or |theta| reaches 89 deg.
    """
    return execute(plan(scenario, controller, **options))
