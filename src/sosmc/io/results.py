"""Runs and optima as self-describing datasets (xarray) written to compressed netCDF-4 atomically.

The files follow the CF conventions (CF-1.10): one variable per quantity and component, each with a
UDUNITS ``units``, a ``long_name`` and, where the CF standard name table has one, a ``standard_name``;
global attributes ``Conventions``, ``title``, ``institution``, ``source``, ``history``, ``references``
and ``comment`` beside the run's settings. Variables (a run; ``<i>`` is an input name, e.g. ``X``):

- ``u v w p q r``: body velocity (m s-1, rad s-1); ``x y z phi theta psi``: NED position (m) and Euler
  angles (rad); ``u_d`` ... ``psi_d``: the reference. A locked DOF holds 0.
- ``path_error`` (mm), ``x_error y_error z_error`` (mm), ``yaw_error`` (degree, wrapped to +-180).
- ``f_<i>``, ``f1_<i>``, ``f2_<i>``, ``f3_<i>``: the controller's input and its three SMC parts (N for an input
  acting on a translational DOF, else N m); ``sigma_<dof>`` sliding variable; ``costate_<state>``
  (SOSMC); ``payload`` (kg).
- With thrusters, a current or sensors (docs/realism.md), when the run has them: ``thrust_<t>`` (N) and
  ``power_<t>`` (W, electrical) of each thruster ``<t>``; ``current_north current_east current_down``
  (m s-1, the NED water velocity); ``measured_u`` ... ``measured_psi``: the state the controller saw.

``time`` is the simulated time in seconds from the start of the run. CF requires a time coordinate's
units to name a reference date ("seconds since ..."); a simulation has none, so the placeholder
1970-01-01 00:00:00 stands for t = 0. In memory (``Run.dataset()``) ``time`` holds seconds; read a
file with ``xarray.open_dataset(path, decode_times=False)`` to get seconds back (without it, xarray
decodes the times to dates from the placeholder).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import re
from pathlib import Path

import numpy as np
import xarray as xr

from .._jax import jnp
from .._version import __version__
from ..errors import ConfigError
from ..model.plant import excitation
from ..sim.metrics import ENERGY_METRICS, METRICS, error_series
from .files import atomic_write
from .tables import udunits

CONVENTIONS = "CF-1.10"
TIME_UNITS = "seconds since 1970-01-01 00:00:00"
TIME_COMMENT = ("simulated time from the start of the run in seconds; the reference date is a placeholder for "
                "t = 0, which CF requires of a time coordinate (the simulation has no calendar date): read the "
                "file with xarray.open_dataset(path, decode_times=False) to get seconds")
REFERENCES = ("M. Sarkar, S. Nandy, S.R.K. Vadali, S. Roy, S.N. Shome, Modelling and simulation of a robust "
              "energy efficient AUV controller, Mathematics and Computers in Simulation")
INSTITUTION = "not applicable: a simulation made with the open-source sosmc package"
COMPRESSION = {"zlib": True, "complevel": 4}

# per DOF: (name, long name, units, CF standard name or None). Body velocities and rates have no CF
# standard name (CF's platform_surge_rate etc. are along the horizontal, not the body axes).
VELOCITY = (
    ("u", "surge velocity (along the body x axis, forward)", "m s-1", None),
    ("v", "sway velocity (along the body y axis, starboard)", "m s-1", None),
    ("w", "heave velocity (along the body z axis, down)", "m s-1", None),
    ("p", "roll rate (about the body x axis)", "rad s-1", None),
    ("q", "pitch rate (about the body y axis)", "rad s-1", None),
    ("r", "yaw rate (about the body z axis)", "rad s-1", None),
)
POSE = (
    ("x", "north position in the NED frame", "m", None),
    ("y", "east position in the NED frame", "m", None),
    ("z", "down position in the NED frame (depth below its origin)", "m", None),
    ("phi", "roll angle (zyx Euler angles from NED), positive starboard down", "rad", "platform_roll_starboard_down"),
    ("theta", "pitch angle (zyx Euler angles from NED), positive bow up", "rad", "platform_pitch_fore_up"),
    ("psi", "yaw angle from north (zyx Euler angles from NED), positive bow to starboard", "rad",
     "platform_yaw_fore_starboard"),
)
_INPUT_LONG = {"X": "surge force", "Y": "sway force", "Z": "heave force", "K": "roll moment", "M": "pitch moment",
               "N": "yaw moment"}
_PARTS = {
    "f": "controller's input {i} (held over each control step; with thrusters, the command they are allocated)",
    "f1": "SMC feed-forward part of input {i} (Eq. 17)",
    "f2": "SMC stabilising part of input {i} (Eq. 18)",
    "f3": "SMC switching part of input {i} (Eq. 19)",
    "f_smc": "input {i} of the SMC closed loop the optimisation started from",
}
# H = f'Uf/2 + (x - x_d)'Q(x - x_d)/2 + P'x' counted in N2 (U, Q plain numbers on SI values), so the
# costate P_i = dH/dx_i' has the units N2 s / [x_i].
COSTATE_COMMENT = ("P = [P1; P2] of the Hamiltonian H = f'Uf/2 + (x - x_d)'Q(x - x_d)/2 + P'x' (Eq. 24), "
                   "integrated on the free DOFs; H is counted in N2 (the weights U and Q as plain numbers on "
                   "SI values), so P_i = dH/d(x_i') has the units N2 s divided by the units of x_i")
SIGMA_COMMENT = ("row of sigma = S1 (nu - nu_d) + S2 (eta - eta_d) (Eq. 4); in the DOF's velocity units, exact "
                 "for diagonal gains S1 (plain numbers) and S2 (s-1): a non-diagonal S1 or S2 mixes DOFs")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", name)


def input_keys(veh) -> list[str]:
    """The variable suffix of each input (its name with characters other than letters, digits and _ as _)."""
    keys = [_safe(n) for n in veh.inputs]
    if len(set(keys)) != len(keys):
        keys = [f"{k}_{j}" for j, k in enumerate(keys)]
    return keys


def input_units(veh) -> list[str]:
    """"N" for an input that acts on a translational DOF (a force, maybe off-centre), else "N m" (a moment)."""
    B = np.asarray(veh.B)
    return ["N" if np.any(B[:3, j] != 0) else "N m" for j in range(B.shape[1])]


def _var(dims, data, units, long_name, standard_name=None, **extra):
    attrs = {"long_name": long_name, "units": units}
    if standard_name:
        attrs["standard_name"] = standard_name
    attrs.update(extra)
    return xr.Variable(dims, np.asarray(data, dtype=float), attrs=attrs)


def _time(t, dim="time", long_name="time"):
    return xr.Variable((dim,), np.asarray(t, dtype=float),
                       attrs={"standard_name": "time", "long_name": long_name, "units": TIME_UNITS,
                              "calendar": "standard", "axis": "T", "comment": TIME_COMMENT})


def _state_vars(nu, eta, dims=("time",), suffix="", what=""):
    """One variable per DOF of the (T, 6) velocity and pose; ``suffix`` "_d" for the reference."""
    out = {}
    for k, (name, long_name, units, std) in enumerate(VELOCITY):
        out[name + suffix] = _var(dims, nu[:, k], units, what + long_name, None if suffix else std)
    for k, (name, long_name, units, std) in enumerate(POSE):
        out[name + suffix] = _var(dims, eta[:, k], units, what + long_name, None if suffix else std)
    return out


def _input_vars(veh, part, F, dims=("time",), text=None):
    """One variable ``<part>_<input>`` per input; ``text`` (default: the part's) names it, with {i} the input."""
    out = {}
    for j, (key, name, units) in enumerate(zip(input_keys(veh), veh.inputs, input_units(veh))):
        label = f"{name} ({_INPUT_LONG[name]})" if name in _INPUT_LONG else name
        out[f"{part}_{key}"] = _var(dims, F[:, j], units, (text or _PARTS[part]).format(i=label), input=name)
    return out


def _history(what: str) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return f"{now} sosmc {__version__}: {what}"


def _cf_attrs(title: str, what: str, comment: str) -> dict:
    return {"Conventions": CONVENTIONS, "title": title, "institution": INSTITUTION,
            "source": f"sosmc {__version__}: 6-DOF AUV (Fossen model) closed-loop simulation in JAX float64",
            "history": _history(what), "references": REFERENCES, "comment": comment}


def run_dataset(run) -> xr.Dataset:
    """Time series of one run: state, reference, errors, inputs f, f1/f2/f3, sigma and (SOSMC) the costate."""
    rec = run.outcome.records
    if rec is None:
        raise ConfigError("this run was simulated with record=False; simulate again with record=True")
    scn = run.scenario
    veh = scn.vehicle
    n = veh.n_free
    x = np.asarray(rec["x"])
    N = x.shape[0]
    t = np.arange(N) * run.dt * run.record_every
    t[-1] = run.t_final
    full = lambda a: np.asarray(veh.expand(jnp.asarray(a)))  # noqa: E731
    nu, eta = full(x[:, :n]), full(x[:, n:])
    eta_d, nu_d = full(rec["eta_d"]), full(rec["nu_d"])
    d = eta[:, :3] - eta_d[:, :3]
    e_path = error_series(veh, x, rec["eta_d"])[0]
    e_yaw = np.angle(np.exp(1j * (eta[:, 5] - eta_d[:, 5])))  # signed, wrapped to +-180 deg
    unc = scn.plant_uncertainty()
    e = np.asarray(excitation(unc, jnp.asarray(t)))
    payload = float(np.asarray(unc.payload)[0]) * e + float(np.asarray(unc.d_mass)) * e

    T = ("time",)
    data_vars = {**_state_vars(nu, eta), **_state_vars(nu_d, eta_d, suffix="_d", what="desired ")}
    data_vars["path_error"] = _var(T, 1e3 * e_path, "mm", "path error |p - p_d| (p = [x y z])")
    for k, a in enumerate("xyz"):
        data_vars[f"{a}_error"] = _var(T, 1e3 * d[:, k], "mm", f"position error {a} - {a}_d")
    data_vars["yaw_error"] = _var(T, np.degrees(e_yaw), "degree", "yaw error psi - psi_d, wrapped to +-180 degree")
    for part in ("f", "f1", "f2", "f3"):
        data_vars.update(_input_vars(veh, part, np.asarray(rec[part])))
    sigma = np.asarray(rec["sigma"])
    for k, i in enumerate(veh.free):
        name, long_name, units, _ = VELOCITY[i]
        data_vars[f"sigma_{name}"] = _var(T, sigma[:, k], units, f"sliding variable of {long_name.split(' (')[0]}",
                                          comment=SIGMA_COMMENT)
    if run.controller == "sosmc":
        P = np.asarray(rec["P"])
        # P1 (of the velocities, N2 s2 per unit) in columns 0..n-1, P2 (of the pose, N2 s per unit) in n..2n-1
        for block, dofs, per_s, part in ((0, VELOCITY, "N2 s2", "P1"), (n, POSE, "N2 s", "P2")):
            for k, i in enumerate(veh.free):
                name, long_name, _, _ = dofs[i]
                data_vars[f"costate_{name}"] = _var(
                    T, P[:, block + k], f"{per_s} {'m-1' if i < 3 else 'rad-1'}",
                    f"costate {part} of {long_name.split(' (')[0]} (SOSMC)", comment=COSTATE_COMMENT)
    data_vars["payload"] = _var(T, payload, "kg", "increase of the plant's mass over the nominal vehicle's")
    data_vars.update(_realism_vars(run, rec))

    g = scn.gains
    attrs = _cf_attrs(
        f"sosmc run: {scn.name} with {run.controller.upper()}",
        f"simulated scenario {scn.name} with {run.controller}",
        "closed-loop simulation of an AUV tracking a reference; the controller uses the nominal vehicle, the "
        "plant adds the scenario's uncertainty; every setting is in the attributes (scenario_toml reloads it)")
    attrs.update({
        "sosmc_version": __version__,
        "scenario": scn.name,
        "scenario_description": scn.description,
        "vehicle": veh.name,
        "controller": run.controller,
        "costate": run.costate or "n/a",
        "numerics": scn.numerics,
        "uncertainty": run.uncertainty,
        "seed": run.seed,
        "dt": run.dt,
        "t_final": run.t_final,
        "record_every": run.record_every,
        "inputs": " ".join(input_keys(veh)),
        "free_dofs": " ".join(VELOCITY[i][0] for i in veh.free),
        "lambda": np.asarray(g.lam), "delta": np.asarray(g.delta), "gamma": g.gamma,
        "S1": json.dumps(np.asarray(g.S1).tolist()), "S2": json.dumps(np.asarray(g.S2).tolist()),
        "Q": json.dumps(np.asarray(g.Q).tolist()), "U": json.dumps(np.asarray(g.U).tolist()),
        "window": g.window, "horizon": g.horizon, "prediction_dt": g.prediction_dt, "surface": g.surface,
        "scenario_toml": _scenario_toml(scn, run),
    })
    if scn.vehicle_text is not None:
        attrs["vehicle_toml"] = scn.vehicle_text
    attrs.update(_realism_attrs(scn, rec))
    for k, (unit, _) in {**METRICS, **ENERGY_METRICS}.items():
        if k in run.metrics:
            attrs[f"metric_{k}"] = run.metrics[k]
            attrs[f"metric_{k}_units"] = udunits(unit)
    return xr.Dataset(data_vars, coords={"time": _time(t)}, attrs=attrs)


def _scenario_toml(scn, run) -> str:
    """The scenario as run: the costate the run used, and a vehicle file named by its absolute path (its text
    is the attribute ``vehicle_toml``)."""
    if run.costate is not None and run.costate != scn.gains.costate:
        scn = scn.replace(gains=dataclasses.replace(scn.gains, costate=run.costate))
    return scn.to_toml(vehicle=scn.vehicle_file)


THRUST_COMMENT = {
    "thrusters": "the thruster's state at the start of each step: it follows the allocated command through its "
                 "first-order lag and rate limit, within its limits (docs/realism.md)",
    "ideal": "actuation is ideal (B f): the least-norm allocation of f without limits, only metered for its "
             "electrical power (docs/realism.md)",
}
_CURRENT = (("north", "northward_sea_water_velocity"), ("east", "eastward_sea_water_velocity"), ("down", None))


def thruster_keys(names) -> list[str]:
    """The variable suffix of each thruster (its name with characters other than letters, digits and _ as _)."""
    keys = [_safe(n) for n in names]
    if len(set(keys)) != len(keys):
        keys = [f"{k}_{j}" for j, k in enumerate(keys)]
    return keys


def _realism_vars(run, rec) -> dict:
    """The records of thrusters, current and sensors (docs/realism.md), where the run has them."""
    scn = run.scenario
    veh = scn.vehicle
    T = ("time",)
    out = {}
    if "thrust" in rec and scn.thrusters is not None:
        thrust, pw = np.asarray(rec["thrust"]), np.asarray(rec["power"])
        comment = THRUST_COMMENT[scn.actuation]
        for j, (key, name) in enumerate(zip(thruster_keys(scn.thrusters.names), scn.thrusters.names)):
            out[f"thrust_{key}"] = _var(T, thrust[:, j], "N", f"thrust of thruster {name} (along its direction)",
                                        thruster=name, comment=comment)
            out[f"power_{key}"] = _var(T, pw[:, j], "W", f"electrical power of thruster {name}", thruster=name,
                                       comment="momentum theory |T|^(3/2) / (efficiency sqrt(2 rho A)) or the "
                                               "thruster's tabulated power curve, at the recorded thrust")
    if "current" in rec:
        v = np.asarray(rec["current"])
        for k, (axis, std) in enumerate(_CURRENT):
            out[f"current_{axis}"] = _var(T, v[:, k], "m s-1", f"ocean current velocity, {axis} component (NED: the "
                                          "water's velocity over ground, held over each step)", std)
    if "measured" in rec:
        m = np.asarray(rec["measured"])
        n = veh.n_free
        full = lambda a: np.asarray(veh.expand(jnp.asarray(a)))  # noqa: E731
        nu, eta = full(m[:, :n]), full(m[:, n:])
        for k, (name, long_name, units, _) in enumerate(VELOCITY):
            out[f"measured_{name}"] = _var(T, nu[:, k], units, f"measured {long_name}, as the controller saw it")
        for k, (name, long_name, units, _) in enumerate(POSE):
            out[f"measured_{name}"] = _var(T, eta[:, k], units, f"measured {long_name}, as the controller saw it")
    return out


def _realism_attrs(scn, rec) -> dict:
    """The realism settings as global attributes: actuation always, the thrusters, current and sensors when used."""
    attrs = {"actuation": scn.actuation}
    if "thrust" in rec and scn.thrusters is not None:
        thr = scn.thrusters
        attrs.update({"thrusters": " ".join(thr.names), "thruster_forward_N": np.asarray(thr.forward),
                      "thruster_reverse_N": np.asarray(thr.reverse),
                      "thruster_time_constant_s": np.asarray(thr.time_constant),
                      "hotel_power_W": float(thr.hotel), "battery_Wh": float(thr.capacity)})
    if "current" in rec and scn.current is not None:
        c = scn.current
        attrs.update({"current_velocity": np.asarray(c.velocity, dtype=float), "current_speed_sigma": c.speed_sigma,
                      "current_speed_tau": c.speed_tau, "current_direction_sigma_deg": c.direction_sigma_deg,
                      "current_direction_tau": c.direction_tau, "current_known": "true" if c.known else "false",
                      "current_seed": c.seed})
    if "measured" in rec and scn.sensors is not None:
        sn = scn.sensors
        attrs.update({"sensors_dt": sn.dt, "sensors_velocity_sigma": np.asarray(sn.velocity_sigma, dtype=float),
                      "sensors_pose_sigma": np.asarray(sn.pose_sigma, dtype=float), "sensors_seed": sn.seed})
    return attrs


def pose(ds: xr.Dataset, desired: bool = False) -> np.ndarray:
    """The (T, 6) pose [x y z phi theta psi] (or the reference's, ``desired``) of a run or optimum dataset."""
    s = "_d" if desired else ""
    return np.stack([ds[p[0] + s].values for p in POSE], axis=-1)


def velocity(ds: xr.Dataset, desired: bool = False) -> np.ndarray:
    """The (T, 6) body velocity [u v w p q r] (or the reference's, ``desired``) of a run or optimum dataset."""
    s = "_d" if desired else ""
    return np.stack([ds[v[0] + s].values for v in VELOCITY], axis=-1)


def inputs(ds: xr.Dataset, part: str = "f") -> np.ndarray:
    """The (T, m) history of ``part`` (f, f1, f2, f3; f_smc in an optimum) over the inputs, in their order."""
    return np.stack([ds[f"{part}_{k}"].values for k in ds.attrs["inputs"].split()], axis=-1)


def write_netcdf(ds, path) -> None:
    """Write a dataset (or a function making it) to netCDF-4 (zlib level 4 on every variable) through a temporary
    file, so an existing file is never half-written; Ctrl-C waits for the write (io.files.interrupts_held)."""

    def write(p):
        data = ds() if callable(ds) else ds
        encoding = {k: dict(COMPRESSION) for k in data.data_vars}
        encoding.update({k: {**COMPRESSION, "_FillValue": None} for k in data.coords})  # CF: no fill on coordinates
        data.to_netcdf(p, engine="netcdf4", encoding=encoding)

    atomic_write(Path(path), write)


def optimal_dataset(res, scn) -> xr.Dataset:
    """The optimum (:class:`sosmc.studies.optimal.OptimalResult` of ``scn``) as an xarray Dataset: trajectory of
    the nominal vehicle under the optimal inputs, the reference, the input histories, the solver's convergence."""
    veh = scn.vehicle
    n = veh.n_free
    full = lambda a: np.asarray(veh.expand(jnp.asarray(a)))  # noqa: E731
    x, xd = np.asarray(res.x), np.asarray(res.xd)
    tc = np.arange(res.F.shape[0]) * res.control_dt
    rep = res.report
    C = ("control_time",)
    data_vars = {**_state_vars(full(x[:, :n]), full(x[:, n:]), what="optimal trajectory: "),
                 **_state_vars(full(xd[:, :n]), full(xd[:, n:]), suffix="_d", what="desired ")}
    data_vars.update(_input_vars(veh, "f", np.asarray(res.F), C, text="optimal input {i} (held over each control step)"))
    data_vars.update(_input_vars(veh, "f_smc", np.asarray(res.F_smc), C))
    attrs = _cf_attrs(
        f"sosmc optimum: {res.scenario}",
        f"solved the open-loop optimum of scenario {res.scenario}",
        "the input history minimising J = integral of (f'Uf + (x - x_d)'Q(x - x_d))/2 dt on the nominal vehicle "
        "(no uncertainty), integrated by RK4 with the input held over each control step")
    attrs.update(dict(
        sosmc_version=__version__, scenario=res.scenario, vehicle=veh.name, inputs=" ".join(input_keys(veh)),
        free_dofs=" ".join(VELOCITY[i][0] for i in veh.free),
        q_scale=res.q_scale, u_scale=res.u_scale, dt=res.dt, control_dt=res.control_dt,
        J=rep.J, J_smc_history=rep.J0, J_smc_closed_loop=res.J_smc_closed_loop, J_units="N2 s",
        grad_norm=rep.grad_norm, grad_norm0=rep.grad_norm0, grad_norm_units="N s",
        iterations=rep.iterations, evaluations=rep.evaluations, wall_s=rep.wall_s,
        converged=int(rep.converged), solver_message=rep.message, method=rep.method, newton_decrement=rep.decrement,
        grad_norm_v=rep.grad_norm_v,
        model="nominal vehicle (no plant uncertainty), RK4 at dt, input held over each control step",
        **{f"nominal_{k}": v for k, v in res.nominal_metrics.items()},
        **({f"closed_loop_{k}": v for k, v in (res.closed_loop_metrics or {}).items()}),
    ))
    return xr.Dataset(data_vars, coords={"time": _time(res.t), "control_time": _time(tc, "control_time", "start of each control step")},
                      attrs=attrs)
