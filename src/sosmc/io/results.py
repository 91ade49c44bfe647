"""Runs and optima as labelled datasets (xarray) written to netCDF atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from .._jax import jnp
from .._version import __version__
from ..model.plant import excitation
from ..model.terms import ETA_NAMES, ETA_UNITS, NU_NAMES, NU_UNITS
from ..sim.metrics import METRICS, error_series
from .files import atomic_write


def run_dataset(run) -> xr.Dataset:
    """Time series of one run: state, reference, errors, forces f, f1/f2/f3, sigma and (SOSMC) the costate."""
    rec = run.outcome.records
    if rec is None:
        raise ValueError("this run was simulated with record=False; simulate again with record=True")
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
    free_names = [NU_NAMES[i] for i in veh.free]
    d = eta[:, :3] - eta_d[:, :3]
    e_path = error_series(veh, x, rec["eta_d"])[0]
    e_yaw = np.angle(np.exp(1j * (eta[:, 5] - eta_d[:, 5])))  # signed, wrapped to +-180 deg
    unc = scn.plant_uncertainty()
    e = np.asarray(excitation(unc, jnp.asarray(t)))
    payload = float(np.asarray(unc.payload)[0]) * e + float(np.asarray(unc.d_mass)) * e

    def var(data, dims, units, long_name):
        return xr.Variable(dims, data, attrs={"units": units, "long_name": long_name})

    data_vars = {
        "nu": var(nu, ("time", "dof"), "m/s | rad/s", "body velocity nu = [u v w p q r]"),
        "eta": var(eta, ("time", "dof"), "m | rad", "NED pose eta = [x y z phi theta psi]"),
        "nu_d": var(nu_d, ("time", "dof"), "m/s | rad/s", "desired body velocity"),
        "eta_d": var(eta_d, ("time", "dof"), "m | rad", "desired pose"),
        "path_error": var(1e3 * e_path, ("time",), "mm", "path error |p - p_d|"),
        "position_error": var(1e3 * d, ("time", "axis"), "mm", "p - p_d"),
        "yaw_error": var(np.degrees(e_yaw), ("time",), "deg", "psi - psi_d, wrapped to +-180"),
        "f": var(np.asarray(rec["f"]), ("time", "input"), "N | N m", "applied input f (held over each step)"),
        "f1": var(np.asarray(rec["f1"]), ("time", "input"), "N | N m", "SMC feed-forward part (Eq. 17)"),
        "f2": var(np.asarray(rec["f2"]), ("time", "input"), "N | N m", "SMC stabilising part (Eq. 18)"),
        "f3": var(np.asarray(rec["f3"]), ("time", "input"), "N | N m", "SMC switching part (Eq. 19)"),
        "sigma": var(np.asarray(rec["sigma"]), ("time", "surface"), "mixed", "sliding variable (Eq. 4)"),
        "payload": var(payload, ("time",), "kg", "plant mass increase (Fig. 3)"),
    }
    if run.controller == "sosmc":
        data_vars["costate"] = var(np.asarray(rec["P"]), ("time", "state"), "mixed",
                                   "costate P = [P1; P2] used by SOSMC (Eq. 24)")
    coords = {
        "time": ("time", t, {"units": "s"}),
        "dof": ("dof", list(NU_NAMES)),
        "pose": ("dof", list(ETA_NAMES)),
        "axis": ("axis", ["x", "y", "z"]),
        "input": ("input", list(veh.inputs)),
        "surface": ("surface", free_names),
        "state": ("state", [f"P_{k}" for k in free_names] + [f"P_{ETA_NAMES[i]}" for i in veh.free]),
    }
    g = scn.gains
    attrs = {
        "title": f"sosmc run: {scn.name} with {run.controller.upper()}",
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
        "lambda": np.asarray(g.lam), "delta": np.asarray(g.delta), "gamma": g.gamma,
        "S1": json.dumps(np.asarray(g.S1).tolist()), "S2": json.dumps(np.asarray(g.S2).tolist()),
        "Q": json.dumps(np.asarray(g.Q).tolist()), "U": json.dumps(np.asarray(g.U).tolist()),
        "window": g.window, "horizon": g.horizon, "prediction_dt": g.prediction_dt, "surface": g.surface,
        "scenario_toml": scn.to_toml(),
        "nu_units": " ".join(NU_UNITS), "eta_units": " ".join(ETA_UNITS),
    }
    for k, (unit, _) in METRICS.items():
        attrs[f"metric_{k}"] = run.metrics[k]
        attrs[f"metric_{k}_units"] = unit
    return xr.Dataset(data_vars, coords=coords, attrs=attrs)


def write_netcdf(ds: xr.Dataset, path) -> None:
    """Write a dataset to netCDF-4 through a temporary file, so an existing file is never half-written."""
    atomic_write(Path(path), lambda p: ds.to_netcdf(p, engine="netcdf4"))


def optimal_dataset(res, scn) -> xr.Dataset:
    """The optimum (:class:`sosmc.studies.optimal.OptimalResult` of ``scn``) as an xarray Dataset: nominal
    trajectory, reference, force history, convergence attributes."""
    veh = scn.vehicle
    n = veh.n_free
    names = [NU_NAMES[i] for i in veh.free] + [ETA_NAMES[i] for i in veh.free]
    tc = np.arange(res.F.shape[0]) * res.control_dt
    rep = res.report
    attrs = dict(
        scenario=res.scenario, q_scale=res.q_scale, u_scale=res.u_scale, dt=res.dt, control_dt=res.control_dt,
        J=rep.J, J_smc_history=rep.J0, J_smc_closed_loop=res.J_smc_closed_loop, grad_norm=rep.grad_norm,
        grad_norm0=rep.grad_norm0, iterations=rep.iterations, evaluations=rep.evaluations, wall_s=rep.wall_s,
        converged=int(rep.converged), solver_message=rep.message, method=rep.method, newton_decrement=rep.decrement,
        grad_norm_v=rep.grad_norm_v, model="nominal (docs/model.md), RK4, f held per control step",
        **{f"nominal_{k}": v for k, v in res.nominal_metrics.items()},
        **({f"closed_loop_{k}": v for k, v in (res.closed_loop_metrics or {}).items()}),
    )
    ds = xr.Dataset(
        dict(
            x=(("time", "state"), res.x), x_d=(("time", "state"), res.xd),
            f=(("control_time", "input"), res.F, dict(units="N or N m", long_name="optimal force history")),
            f_smc=(("control_time", "input"), res.F_smc, dict(long_name="SMC force history (start)")),
        ),
        coords=dict(time=("time", res.t, dict(units="s")), control_time=("control_time", tc, dict(units="s")),
                    state=names, input=list(veh.inputs)),
        attrs=attrs,
    )
    del n
    return ds
