"""One simulation as a user asks for it: a scenario, its overrides, a validated plan and its run."""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
import os
from typing import NamedTuple

import numpy as np

from .._jax import jax, jnp
from ..errors import ConfigError, DivergenceError, SosmcError, out_of_memory
from ..io.conditions import actuation_of
from ..io.scenarios import Scenario, check_seed, load_scenario
from ..io.toml import check_seconds
from ..sim.batch import available_memory, gigabytes
from ..sim.feedforward import NUMERICS
from ..sim.loop import (FLOAT, Outcome, check_multiple, check_period, check_steps, closed_loop,
                        controller_has_rate, divergence_message, lookahead_grid, table_bytes, table_rows)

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
        """Write the run as a netCDF file, atomically; a path that cannot be written is a one-line SosmcError."""
        from ..io.files import output_file_ok
        from ..io.results import write_netcdf

        output_file_ok(path, "the netCDF file")
        try:
            write_netcdf(self.dataset, path)  # built inside the write, where Ctrl-C is held off
        except OSError as exc:
            raise SosmcError(f"cannot write the netCDF file '{path}': {exc.strerror or exc}; check the path and its "
                             "permissions") from None


class Plan(NamedTuple):
    """A simulation fully specified: the scenario with its overrides applied and the closed_loop call."""

    scenario: object
    controller: str
    costate: str | None
    args: tuple
    kwargs: dict

    def compile(self):
        """Compile ahead of time (the program for this plan's zeros, sosmc.sim.zeros); this fills the jit cache, so
        :func:`execute` then only runs."""
        return closed_loop.lower(*self.args, **self.kwargs).compile()


def plan(scenario, controller: str = "sosmc", *, costate: str | None = None, uncertainty: str | None = None,
         seed: int | None = None, dt: float | None = None, t_final: float | None = None,
         record: bool = True, record_every: int = 1, numerics: str | None = None,
         actuation: str | None = None, names: dict[str, str] | None = None) -> Plan:
    """Validate a scenario and its overrides into a :class:`Plan` (arguments as for :func:`simulate`). The
    overrides are applied unchecked (``dataclasses.replace``) and checked here, each under its name: the
    argument's, or what ``names`` calls it (the command line: ``{"t_final": "--t-final", "dt": "--dt"}``)."""
    name = {k: (names or {}).get(k, k) if v is not None else k for k, v in (("dt", dt), ("t_final", t_final))}

    if isinstance(scenario, (str, os.PathLike)):
        scn = load_scenario(os.fspath(scenario))
    elif isinstance(scenario, Scenario):
        scn = scenario
    else:
        raise ConfigError(f"the scenario must be a Scenario, a built-in scenario's name or a .toml path (got "
                          f"{type(scenario).__name__}); see sosmc.builtin_names()")
    if numerics is not None:
        if numerics not in NUMERICS:
            raise ConfigError(f"unknown numerics '{numerics}'; choose one of {', '.join(NUMERICS)}")
        scn = dataclasses.replace(scn, numerics=numerics)
    if scn.numerics != "exact" and (scn.actuation != "ideal" or scn.current is not None or scn.sensors is not None):
        raise ConfigError("thrusters, '[current]' and '[sensors]' run with numerics 'exact' (a held control) only")
    if scn.numerics == "authors":
        if scn.control_dt is not None:
            raise ConfigError("numerics 'authors' evaluates the controller at every stage; remove 'control_dt'")
        if dt is None:
            dt = AUTHORS_DT  # docs/numerics.md: the authors' fixed step
    if dt is not None:
        scn = dataclasses.replace(scn, dt=check_seconds(dt, name["dt"]))
    if t_final is not None:
        scn = dataclasses.replace(scn, t_final=check_seconds(t_final, name["t_final"]))
    check_multiple(scn.t_final, scn.dt, name["t_final"], step_name=name["dt"])
    check_steps(scn.t_final, scn.dt, name["t_final"], name["dt"])
    if seed is not None:
        seed = check_seed(seed, "seed")
    if uncertainty is not None or seed is not None:
        scn = dataclasses.replace(scn, uncertainty=scn.uncertainty if uncertainty is None else uncertainty,
                                  seed=scn.seed if seed is None else seed)
    if actuation is not None:  # before the controller: the NMPC takes its force box from the thrusters
        scn = dataclasses.replace(scn, actuation=actuation_of(actuation, scn.thrusters, scn.vehicle_spec))
    ctrl = scn.controller(controller, costate)
    if costate is not None and controller != "sosmc":  # after the controller: an unknown name is named first
        raise ConfigError(f"--costate applies to SOSMC only; leave it out for -c {controller} (or run -c sosmc)")
    control_every = 1
    control_dt = scn.control_dt if scn.control_dt is not None else getattr(ctrl, "control_dt", None)
    if control_dt is not None:  # the scenario's, else the controller's own (NMPC: its step)
        check_multiple(control_dt, scn.dt, "control_dt")
        check_period(control_dt, scn.t_final, "control_dt")
        control_every = int(round(control_dt / scn.dt))
    if scn.sensors is not None:
        check_period(scn.sensors.dt, scn.t_final, "sensors.dt")
    n_steps = scn.n_steps
    if isinstance(record_every, (bool, np.bool_)) or not isinstance(record_every, (int, np.integer)) or record_every < 1:
        raise ConfigError(f"record_every must be a whole number >= 1 (got {record_every!r})")
    record_every = int(record_every)
    if record and n_steps % record_every:
        raise ConfigError(f"record_every = {record_every} must divide the {n_steps} steps")
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl, scn.initial_state())
    if seed is not None and scn.uncertainty != "random":  # after the uncertainty's name is checked
        raise ConfigError(f"--seed draws the 'random' uncertainty, but this run's is '{scn.uncertainty}'; add "
                          "--uncertainty random or leave --seed out")
    conditions = scn.conditions()
    if conditions is not None and scn.numerics != "exact":
        raise ConfigError("thrusters, '[current]' and '[sensors]' run with numerics 'exact' (a held control) only")
    kwargs = dict(dt=scn.dt, n_steps=n_steps, record_every=record_every, control_every=control_every, record=record,
                  numerics=scn.numerics, conditions=conditions)
    return Plan(scn, controller, ctrl.costate if controller == "sosmc" else None, args, kwargs)


RECORD_COPIES = 2  # the records on the device, then their NumPy/xarray copy for the netCDF file


def memory_estimate(p: Plan) -> dict:
    """Bytes a :class:`Plan` needs at its peak: the tabulated reference and the records (see the constants).

    The loop tabulates the reference at every step (and x_d at the half steps between when the controller has a
    continuous state, for its RK4) and, with ``record``, stacks ~(4n + 3m + 2n + 1) floats per record.
    """
    veh, ctrl, x0 = p.args[0], p.args[3], p.args[4]
    kw = p.kwargs
    n, m = veh.n_free, veh.B.shape[1]
    n_steps, every = kw["n_steps"], kw["record_every"]
    num = NUMERICS[kw["numerics"]] if isinstance(kw["numerics"], str) else kw["numerics"]
    has_rate = controller_has_rate(veh, ctrl, x0)
    look_steps, look_h, stride = lookahead_grid(ctrl, kw["dt"])  # a lookahead on the step grid: rows of the table
    look = look_steps * stride
    rows = table_rows(ctrl, kw["dt"], n_steps, every, kw["record"]) if num.hold else 0
    table = table_bytes(n, rows, has_rate)
    records = 0.0
    if kw["record"]:
        fields = 2 * n + 2 * n + 4 * m + n + 2 * n + 1  # x, eta_d + nu_d, f f1 f2 f3, sigma, P, effort_cum
        records = (n_steps // every + 1) * fields * FLOAT * RECORD_COPIES
    return dict(table=table, records=records, total=table + records, n_steps=n_steps,
                n_records=n_steps // every + 1 if kw["record"] else 0, look_rows=look if num.hold else 0,
                lookahead_s=look_steps * look_h)


def check_memory(p: Plan, available: float | None = None) -> dict:
    """Refuse a :class:`Plan` whose estimated peak memory exceeds the memory available, naming the fix."""
    est = memory_estimate(p)
    avail = available_memory() if available is None else available
    if avail is not None and est["total"] > avail:
        scn = p.scenario
        fix = []
        room = avail - est["table"]
        if est["records"] > 0 and room > 0:
            every = math.ceil(est["records"] / room)
            fix.append(f"--record-every N (N >= {every}, dividing the {est['n_steps']} steps)")
        fix += ["a shorter --t-final", f"a larger --dt (now {scn.dt:g} s)"]
        if est["look_rows"] > est["n_steps"]:  # the controller's lookahead, tabulated past the end, is most of it
            fix = [f"a shorter controller horizon (now {est['lookahead_s']:g} s, tabulated {est['look_rows']} steps "
                   "past the end)"] + fix
        parts = f"reference table {gigabytes(est['table'])}"
        if est["records"]:
            parts += f", {est['n_records']} records {gigabytes(est['records'])}"
        raise SosmcError(
            f"this run needs about {gigabytes(est['total'])} of memory ({est['n_steps']} steps: {parts}) but "
            f"{gigabytes(avail)} is "
            f"available; use {', '.join(fix[:-1])} or {fix[-1]}")
    return est


def _xla_failure(exc: Exception, p: Plan) -> SosmcError:
    """A failure inside XLA as one line: out of memory names the fix, anything else its first line."""
    text = str(exc)
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    if out_of_memory(exc):
        est = memory_estimate(p)
        return SosmcError(f"the computation ran out of memory ({est['n_steps']} steps, about {gigabytes(est['total'])} "
                          "estimated); use --record-every N, a shorter --t-final or a larger --dt")
    return SosmcError(f"the computation failed inside XLA ({first[:300]}); try a smaller dt or milder gains, "
                      "and report it if it persists")


def execute(p: Plan) -> Run:
    """Run a :class:`Plan`; a diverged run raises :class:`~sosmc.errors.DivergenceError`, a run that does not
    fit in memory (or fails inside XLA) a one-line :class:`~sosmc.errors.SosmcError`."""
    scn = p.scenario
    check_memory(p)
    try:
        out = closed_loop(*p.args, **p.kwargs)
        failed = bool(out.failed)
    except jax.errors.JaxRuntimeError as exc:
        raise _xla_failure(exc, p) from None
    if failed:
        k = int(out.fail_step)
        raise DivergenceError(divergence_message(scn.vehicle, out.x_final, k * scn.dt, scn.dt))
    return Run(scn, p.controller, p.costate, scn.uncertainty, scn.seed, scn.dt, scn.t_final, out,
               p.kwargs["record_every"])


def simulate(scenario, controller: str = "sosmc", **options) -> Run:
    """Simulate a scenario (a :class:`~sosmc.io.scenarios.Scenario` or its name/path) with SMC, SOSMC or PID.

    Options: ``costate`` (windowed|receding|none), ``uncertainty`` (none|reference|table2|random,
    with ``seed``), ``dt`` and ``t_final`` (s), ``record`` (keep the time series, default True),
    ``record_every`` and ``actuation`` (ideal|thrusters, default the scenario's; its ``[current]`` and
    ``[sensors]`` apply too, docs/realism.md). Raises :class:`~sosmc.errors.DivergenceError` when the state becomes
    non-finite or |theta| reaches 89 deg.
    """
    names = list(inspect.signature(plan).parameters)[2:]  # plan's options, after the scenario and the controller
    unknown = sorted(set(options) - set(names))
    if unknown:
        close = difflib.get_close_matches(unknown[0], names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else "; see help(sosmc.simulate)"
        raise ConfigError(f"unknown option '{unknown[0]}' of simulate{hint}")
    return execute(plan(scenario, controller, **options))
