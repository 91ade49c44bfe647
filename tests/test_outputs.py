"""Self-describing outputs: the netCDF files of ``run --out`` and ``optimal --out`` pass the CF-1.10 checker
(compliance-checker, offline: it ships the CF standard name table), every variable has UDUNITS units, the
values read back are the run's, the variables are compressed; Parquet tables carry units and descriptions."""

import json

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from typer.testing import CliRunner

import sosmc
from sosmc.cli import app
from sosmc.io.frontier import write_table
from sosmc.io.results import inputs, optimal_dataset, pose, velocity, write_netcdf
from sosmc.io.scenarios import load_scenario
from sosmc.io.tables import field_metadata, write_parquet
from sosmc.studies.frontier import COLUMNS
from sosmc.studies.montecarlo import chunk_path, draws, make_spec, run_study
from sosmc.studies.optimal.problem import OptimalResult, SolverReport

from realism_tables import REALISM

cf_units = pytest.importorskip("cf_units")

CASES = {"smc": "depth", "sosmc": "heading"}  # both controllers, two sets of free DOFs
T_FINAL = 2.0


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(the Run, the file ``sosmc run --out`` wrote with the same settings) per controller."""
    out = {}
    folder = tmp_path_factory.mktemp("runs")
    for ctrl, scn in CASES.items():
        path = folder / f"{ctrl}.nc"
        r = CliRunner().invoke(app, ["run", scn, "--controller", ctrl, "--t-final", str(T_FINAL), "--out", str(path)])
        assert r.exit_code == 0, r.output
        out[ctrl] = (sosmc.simulate(scn, ctrl, t_final=T_FINAL), path)
    return out


def cf_check(path, tmp_path) -> dict:
    """The compliance checker's cf:1.10 report of a file (its JSON)."""
    pytest.importorskip("compliance_checker")
    from compliance_checker.runner import CheckSuite, ComplianceChecker

    CheckSuite.load_all_available_checkers()
    report = tmp_path / f"{path.stem}_cf.json"
    ComplianceChecker.run_checker(str(path), ["cf:1.10"], 0, "normal", output_filename=str(report),
                                  output_format="json")
    return json.loads(report.read_text())["cf:1.10"]


def messages(rep, level):
    return [m for c in rep[f"{level}_priorities"] for m in c["msgs"]]


@pytest.mark.parametrize("ctrl", list(CASES))
def test_run_file_passes_the_cf_checker(runs, ctrl, tmp_path):
    rep = cf_check(runs[ctrl][1], tmp_path)
    assert rep["high_count"] == 0, messages(rep, "high")
    assert rep["medium_count"] == 0, messages(rep, "medium")
    assert rep["scored_points"] == rep["possible_points"]


@pytest.mark.parametrize("ctrl", list(CASES))
def test_every_variable_has_udunits_units_and_a_long_name(runs, ctrl):
    with xr.open_dataset(runs[ctrl][1], decode_times=False) as ds:
        assert ds.attrs["Conventions"] == "CF-1.10"
        for k in ("title", "institution", "source", "history", "references", "scenario_toml"):
            assert ds.attrs[k], k
        assert "SPEC" not in json.dumps({k: str(v) for k, v in ds.attrs.items()})
        for name, v in ds.variables.items():
            assert v.attrs.get("long_name"), name
            cf_units.Unit(v.attrs["units"])  # raises if UDUNITS cannot parse it
        # units that follow from the physics, not from a table lookup in the test
        assert cf_units.Unit(ds.u.units).is_convertible("m s-1") and cf_units.Unit(ds.q.units).is_convertible("s-1")
        assert cf_units.Unit(ds.theta.units).is_convertible("degree") and ds.z.units == "m"
        assert ds.f_X.units == "N" and ds.f_N.units == "N m" and ds.yaw_error.units == "degree"
        assert ds.psi.standard_name == "platform_yaw_fore_starboard"
        assert "dof" not in ds.dims and set(ds.dims) == {"time"}
        if ctrl == "sosmc":
            # P1 f-gradient: B' M^-T P1 is a force, so P1 of u is N kg = kg2 m s-2
            assert cf_units.Unit(ds.costate_u.units).is_convertible("kg2 m s-2")
            assert cf_units.Unit(ds.costate_x.units).is_convertible("kg2 m s-3")
        else:
            assert not any(k.startswith("costate") for k in ds.data_vars)
        # the paper's ideal run has no realism records, only its actuation setting
        assert not any(k.startswith(("thrust_", "power_", "current_", "measured_")) for k in ds.data_vars)
        assert ds.attrs["actuation"] == "ideal" and "current_velocity" not in ds.attrs


@pytest.mark.parametrize("ctrl", list(CASES))
def test_values_read_back_are_the_runs(runs, ctrl):
    run, path = runs[ctrl]
    with xr.open_dataset(path, decode_times=False) as ds:
        np.testing.assert_allclose(pose(ds)[-1], run.final_eta, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(velocity(ds)[-1], run.final_nu, rtol=1e-12, atol=1e-15)
        assert ds.time.values[0] == 0.0 and ds.time.values[-1] == T_FINAL and ds.sizes["time"] == 201
        f = inputs(ds)
        assert f.shape == (201, len(run.scenario.vehicle.inputs))
        np.testing.assert_allclose(f, np.asarray(run.outcome.records["f"]), rtol=1e-14, atol=0)
        # the effort the run reports is the integral of the recorded inputs (held over each step)
        assert float((f[:-1] ** 2).sum() * run.dt) == pytest.approx(run.metrics["effort"], rel=1e-9)
        np.testing.assert_allclose(ds.path_error.values[-1],
                                   1e3 * np.linalg.norm(pose(ds)[-1, :3] - pose(ds, desired=True)[-1, :3]),
                                   rtol=1e-12)
        for k in ("x", "y", "z"):
            np.testing.assert_allclose(ds[f"{k}_error"].values, 1e3 * (ds[k].values - ds[f"{k}_d"].values),
                                       rtol=1e-12, atol=1e-12)
        assert ds.attrs["metric_effort"] == run.metrics["effort"] and ds.attrs["controller"] == ctrl


@pytest.mark.parametrize("ctrl", list(CASES))
def test_every_variable_is_compressed(runs, ctrl):
    with xr.open_dataset(runs[ctrl][1], decode_times=False) as ds:
        for name, v in ds.variables.items():
            assert v.encoding.get("zlib") and v.encoding.get("complevel") == 4, name


def test_scenario_toml_reloads_the_run_made(tmp_path, monkeypatch):
    """scenario_toml kept the scenario's own costate under --costate, and named its vehicle file relative to a
    folder the reader does not know; the vehicle's text was nowhere in the file."""
    from pathlib import Path

    import sosmc.io.scenarios as scenarios

    made = tmp_path / "made"
    made.mkdir()
    vehicle = (Path(scenarios.__file__).parent.parent / "presets" / "auv150.toml").read_text()
    vehicle = vehicle.replace("mass = 490.0", "mass = 495.0")
    assert "mass = 495.0" in vehicle
    (made / "heavy.toml").write_text(vehicle)
    (made / "scn.toml").write_text(load_scenario("heading").to_toml(vehicle="heavy.toml"))
    monkeypatch.chdir(made)
    r = CliRunner().invoke(app, ["run", "scn.toml", "--costate", "receding", "--t-final", "1", "--out", "run.nc"])
    assert r.exit_code == 0, r.output
    with xr.open_dataset(made / "run.nc", decode_times=False) as ds:
        attrs = dict(ds.attrs)
    assert attrs["vehicle_toml"] == vehicle
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "again.toml").write_text(attrs["scenario_toml"])
    monkeypatch.chdir(elsewhere)
    again = sosmc.simulate(load_scenario("again.toml"), "sosmc", t_final=1.0, record=False)
    assert again.costate == "receding" and float(again.scenario.vehicle.mass) == pytest.approx(495.0)
    assert again.metrics["effort"] == pytest.approx(attrs["metric_effort"], rel=1e-12)




def test_realism_records_are_written_cf_compliant(tmp_path):
    """Thrusters, a current and sensors (docs/realism.md): their records and settings in a CF-1.10 file."""
    scn_path = tmp_path / "noisy.toml"
    scn_path.write_text(load_scenario("depth").to_toml() + REALISM)
    path = tmp_path / "noisy.nc"
    r = CliRunner().invoke(app, ["run", str(scn_path), "-c", "smc", "--actuation", "thrusters", "--t-final",
                                 str(T_FINAL), "--out", str(path)])
    assert r.exit_code == 0, r.output
    rep = cf_check(path, tmp_path)
    assert rep["high_count"] == 0 and rep["medium_count"] == 0, messages(rep, "high") + messages(rep, "medium")
    run = sosmc.simulate(load_scenario(str(scn_path)), "smc", actuation="thrusters", t_final=T_FINAL)
    rec = run.outcome.records
    thr = run.scenario.thrusters
    with xr.open_dataset(path, decode_times=False) as ds:
        for j, name in enumerate(thr.names):
            assert ds[f"thrust_{name}"].units == "N" and ds[f"power_{name}"].units == "W"
            np.testing.assert_array_equal(ds[f"thrust_{name}"].values, np.asarray(rec["thrust"])[:, j])
            np.testing.assert_array_equal(ds[f"power_{name}"].values, np.asarray(rec["power"])[:, j])
        for k, axis in enumerate(("north", "east", "down")):
            assert ds[f"current_{axis}"].units == "m s-1"
            np.testing.assert_array_equal(ds[f"current_{axis}"].values, np.asarray(rec["current"])[:, k])
        assert ds.current_north.standard_name == "northward_sea_water_velocity"
        n = run.scenario.vehicle.n_free
        meas = np.asarray(rec["measured"])
        np.testing.assert_array_equal(ds.measured_u.values, meas[:, 0])
        np.testing.assert_array_equal(ds.measured_psi.values, meas[:, n + run.scenario.vehicle.free.index(5)])
        assert np.all(ds.measured_phi.values == 0)  # roll is locked
        assert ds.measured_theta.units == ds.theta.units and ds.measured_w.units == ds.w.units
        # the sensors sample every 5 steps and hold: 5 equal measurements, then a new one
        assert np.all(np.diff(ds.measured_x.values[:5]) == 0) and ds.measured_x.values[5] != ds.measured_x.values[4]
        assert ds.attrs["actuation"] == "thrusters" and ds.attrs["thrusters"].split() == list(thr.names)
        assert list(ds.attrs["current_velocity"]) == [0.2, 0.1, 0.0] and ds.attrs["current_seed"] == 3
        assert ds.attrs["sensors_dt"] == 0.05 and ds.attrs["sensors_seed"] == 4
        assert ds.attrs["metric_thruster_energy_Wh"] == run.metrics["thruster_energy_Wh"]
        assert ds.attrs["metric_thruster_energy_Wh_units"] == "Wh"


def test_optimum_file_passes_the_cf_checker(tmp_path):
    """The optimum's dataset (same writer as ``optimal --out``) on a small synthetic optimum."""
    scn = load_scenario("depth")
    veh = scn.vehicle
    rng = np.random.default_rng(0)
    n, m, K = veh.n_free, len(veh.inputs), 20
    rep = SolverReport(J0=2.0, J=1.0, grad_norm0=3.0, grad_norm=1e-9, iterations=4, evaluations=9, wall_s=0.1,
                       converged=True, message="ok", decrement=1e-14, method="ddp")
    res = OptimalResult(scenario="depth", q_scale=1.0, u_scale=1.0, dt=0.1, control_dt=0.1,
                        t=np.arange(K + 1) * 0.1, x=rng.normal(size=(K + 1, 2 * n)), xd=rng.normal(size=(K + 1, 2 * n)),
                        F=rng.normal(size=(K, m)), F_smc=rng.normal(size=(K, m)), report=rep, J_smc_closed_loop=2.5,
                        nominal_metrics={"effort": 1.0}, closed_loop_metrics={"effort": 1.1})
    path = tmp_path / "opt.nc"
    write_netcdf(optimal_dataset(res, scn), path)
    cf = cf_check(path, tmp_path)
    assert cf["high_count"] == 0 and cf["medium_count"] == 0, messages(cf, "high") + messages(cf, "medium")
    with xr.open_dataset(path, decode_times=False) as ds:
        assert "SPEC" not in ds.attrs["model"]
        np.testing.assert_array_equal(inputs(ds, "f"), res.F)
        np.testing.assert_array_equal(inputs(ds, "f_smc"), res.F_smc)
        np.testing.assert_array_equal(pose(ds)[:, list(veh.free)], res.x[:, n:])
        np.testing.assert_array_equal(velocity(ds, desired=True)[:, list(veh.free)], res.xd[:, :n])


def _described(path):
    meta = field_metadata(path)
    cols = pq_columns(path)
    assert set(meta) == set(cols)
    for c in cols:
        assert meta[c].get("description"), c
        assert "units" in meta[c], c
        if meta[c]["units"]:  # "" marks a text column
            cf_units.Unit(meta[c]["units"])
    return meta


def pq_columns(path):
    import pyarrow.parquet as pq

    return pq.read_schema(path).names


def test_montecarlo_tables_carry_units_and_descriptions(tmp_path):
    spec = make_spec("lawnmower_25x15", runs=3, seed=1, chunk_size=2, t_final=0.3)
    run_study(spec, tmp_path / "mc", figures=False)
    for path in (tmp_path / "mc" / "runs.parquet", chunk_path(tmp_path / "mc", 0), chunk_path(tmp_path / "mc", 1)):
        meta = _described(path)
        assert meta["d_mass"]["units"] == "kg" and meta["smc_effort_N"]["units"] == "N2 m2 s"
        assert meta["smc_effort_X"]["units"] == "N2 s" and meta["sosmc_yaw_error_max_deg"]["units"] == "degree"
        assert meta["payload_u"]["units"] == "kg" and meta["d_inertia_z"]["units"] == "kg m2"
    t = pd.read_parquet(tmp_path / "mc" / "runs.parquet")
    assert "mass" not in t
    # d_mass is the drawn rigid-body mass deviation of each run (kg, within Table 2's +-20 kg)
    np.testing.assert_array_equal(t["d_mass"].values, np.asarray(draws(spec, 0, 3).d_mass))
    assert (np.abs(t["d_mass"]) <= 20.0).all() and t["d_mass"].nunique() == 3
    # a quadratic drag coefficient times a speed squared is a force; a Coriolis coefficient times two speeds too
    meta = field_metadata(tmp_path / "mc" / "runs.parquet")
    assert cf_units.Unit(meta["d_quad_u"]["units"]).is_convertible("N s2 m-2")
    assert cf_units.Unit(meta["d_coriolis_uq_w"]["units"]) * cf_units.Unit("rad s-1") * cf_units.Unit("m s-1") \
        == cf_units.Unit("N")


def test_frontier_table_carries_units_and_descriptions(tmp_path):
    class Res:
        table = pd.DataFrame([{c: 1.0 for c in COLUMNS} | dict(scenario="depth", family="smc", plant="scenario",
                                                              failed=False, efficiency_gap=1.5)])

    write_table([Res], tmp_path / "f.parquet")
    meta = _described(tmp_path / "f.parquet")
    assert meta["effort"]["units"] == "N2 s" and meta["family"]["units"] == ""
    assert pd.read_parquet(tmp_path / "f.parquet").equals(Res.table)


def test_a_column_without_a_description_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unlisted"):
        write_parquet(pd.DataFrame({"a": [1.0], "unlisted": [2.0]}), tmp_path / "x.parquet", {"a": ("m", "a length")})
    assert not (tmp_path / "x.parquet").exists()
