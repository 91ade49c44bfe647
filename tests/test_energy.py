"""The energy study (``sosmc energy``): its files and their metadata, the paired draws, the conditions run once,
the energy bookkeeping, determinism in the seed, divergence reported, and the one-line errors."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import sosmc
from sosmc.io.figures import caption
from sosmc.io.scenarios import builtin_path, load_scenario
from sosmc.io.tables import field_metadata
from sosmc.sim.loop import closed_loop
from sosmc.studies.energy import (CONDITIONS, DEFAULT_CURRENT, DEFAULT_SENSORS, RUNS_BOUND, TABLE_METRICS,
                                  condition_of, make_spec, record_run, run_energy, study_scenario)

from clihelp import assert_clean_error, invoke

SCN = "lawnmower_25x15"
T_FINAL = 2.0
ARGS = ("energy", SCN, "--conditions", "ideal,current", "--runs", 3, "--t-final", T_FINAL, "--seed", 5)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("energy") / "a"
    res = invoke(*ARGS, "--out", out)
    assert res.exit_code == 0, res.output
    return out, res.output


def read(out):
    return pd.read_parquet(out / "energy.parquet")


@pytest.mark.slow
def test_files_columns_and_metadata(study):
    out, text = study
    t = read(out)
    assert list(t.columns) == ["condition", "controller", "run", "failed", *TABLE_METRICS]
    # ideal: nothing random, one run per controller; current: the 3 draws per controller
    counts = t.groupby(["condition", "controller"]).size().to_dict()
    assert counts == {("current", "smc"): 3, ("current", "sosmc"): 3, ("ideal", "smc"): 1, ("ideal", "sosmc"): 1}
    assert not t["failed"].any()
    meta = field_metadata(out / "energy.parquet")
    assert meta["energy_Wh"]["units"] == "Wh" and meta["effort"]["units"] == "N2 s"
    assert meta["yaw_error_max_deg"]["units"] == "degree" and meta["condition"]["units"] == ""
    assert all(meta[c]["description"] for c in t.columns)
    s = json.loads((out / "summary.json").read_text())
    assert s["conditions"]["ideal"]["n"] == 1 and not s["conditions"]["ideal"]["random"]
    assert "n = 1" in s["conditions"]["ideal"]["note"] and s["conditions"]["current"]["n"] == 3
    # the study's documented defaults, since the lawn-mower scenario has no [current] or [sensors]
    assert s["assumed"]["current"]["velocity"] == list(DEFAULT_CURRENT.velocity)
    assert s["assumed"]["current"]["source"].startswith("assumed")
    assert s["assumed"]["sensors"]["pose_sigma"] == list(DEFAULT_SENSORS.pose_sigma)
    assert s["assumed"]["thrusters"]["battery_Wh"] == 4000.0 and s["assumed"]["thrusters"]["hotel_W"] == 150.0
    cur = t[(t["condition"] == "current") & (t["controller"] == "smc")]["energy_Wh"]
    st = s["statistics"]["current"]["smc"]["energy_Wh"]
    assert st["mean"] == pytest.approx(cur.mean(), rel=1e-12) and st["ci95"][0] < st["mean"] < st["ci95"][1]
    assert s["statistics"]["ideal"]["smc"]["energy_Wh"]["ci95"] == [None, None]
    # paired: Wh saved is the mean of the per-draw differences
    smc = t[(t["condition"] == "current") & (t["controller"] == "smc")].set_index("run")
    sos = t[(t["condition"] == "current") & (t["controller"] == "sosmc")].set_index("run")
    assert s["paired"]["current"]["energy_saved_Wh"]["mean"] == pytest.approx(
        (smc["energy_Wh"] - sos["energy_Wh"]).mean(), rel=1e-12)
    assert s["paired"]["current"]["endurance_added_min"]["mean"] == pytest.approx(
        60 * (sos["endurance_h"] - smc["endurance_h"]).mean(), rel=1e-12)
    eq27 = ((smc["effort"] - sos["effort"]) / smc["effort"] * 100).mean()
    assert s["paired"]["current"]["effort_improvement_pct"]["mean"] == pytest.approx(eq27, rel=1e-12)
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert figs == ["energy_bars.png", "thruster_power.png"]
    assert "endurance" in caption(out / "figures" / "energy_bars.png")
    assert "'current'" in caption(out / "figures" / "thruster_power.png")
    assert "ideal: nothing random, run once (n = 1)" in text and "Δ = SOSMC - SMC" in text


@pytest.mark.slow
def test_energy_bookkeeping(study):
    """energy = thrusters + hotel x duration; endurance = battery x duration / energy; saturation a share."""
    t = read(study[0])
    hotel_Wh = 150.0 * T_FINAL / 3600.0
    assert np.allclose(t["energy_Wh"], t["thruster_energy_Wh"] + hotel_Wh, rtol=1e-12)
    assert np.allclose(t["endurance_h"], 4000.0 * (T_FINAL / 3600.0) / t["energy_Wh"], rtol=1e-12)
    assert (t["thruster_energy_Wh"] > 0).all() and t["saturated_share"].between(0, 1).all()


@pytest.mark.slow
def test_ideal_equals_a_plain_metered_run(study):
    t = read(study[0])
    scn = load_scenario(SCN)
    for k in ("smc", "sosmc"):
        out = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller(k), scn.initial_state(),
                          dt=scn.dt, n_steps=int(round(T_FINAL / scn.dt)), record=False,
                          conditions=scn.conditions(actuation="ideal", meter=True))
        row = t[(t["condition"] == "ideal") & (t["controller"] == k)].iloc[0]
        for m in TABLE_METRICS:
            assert row[m] == pytest.approx(float(out.metrics[m]), rel=1e-9, abs=1e-12), (k, m)


@pytest.mark.slow
def test_draws_are_paired_and_follow_the_seed(study):
    """Run 0 of 'current' is the same current series for SMC and SOSMC, and another seed draws another one."""
    scn, _ = study_scenario(load_scenario(SCN))
    recs = {k: record_run(scn, k, "current", 5, t_final=T_FINAL, dt=scn.dt)[0] for k in ("smc", "sosmc")}
    assert np.array_equal(recs["smc"]["current"], recs["sosmc"]["current"])
    assert np.ptp(recs["smc"]["current"][:, 0]) > 0  # the Gauss-Markov current moves
    other = record_run(scn, "smc", "current", 6, t_final=T_FINAL, dt=scn.dt)[0]
    assert not np.allclose(other["current"], recs["smc"]["current"])
    t = read(study[0])
    cur = t[t["condition"] == "current"]
    assert cur.groupby("controller")["energy_Wh"].nunique().eq(3).all()  # each draw its own current


@pytest.mark.slow
def test_same_seed_same_table_and_another_seed_another(study, tmp_path):
    res = invoke(*ARGS, "--out", tmp_path / "b", "--no-figures")
    assert res.exit_code == 0, res.output
    pd.testing.assert_frame_equal(read(study[0]), read(tmp_path / "b"))
    assert not (tmp_path / "b" / "figures").exists()
    spec = make_spec(SCN, conditions="ideal,current", runs=3, seed=6, t_final=T_FINAL)
    run_energy(spec, tmp_path / "c", figures=False)
    a, c = read(study[0]), read(tmp_path / "c")
    ideal = a["condition"] == "ideal"
    pd.testing.assert_frame_equal(a[ideal], c[ideal])  # nothing random: the seed does not matter
    assert not np.allclose(a.loc[~ideal, "energy_Wh"], c.loc[~ideal, "energy_Wh"])


@pytest.mark.slow
def test_a_diverging_run_is_named_and_recorded(tmp_path):
    """A start pitching up through 89 deg diverges at once: the error names the condition and controller."""
    text = builtin_path(SCN).read_text().replace("from_reference = true",
                                                 "position = [0.0, 12.5, 50.0]\nattitude_deg = [0.0, 88.99, 0.0]")
    text = text.replace("nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "nu = [0.0, 0.0, 0.0, 0.0, 2.0, 0.0]")
    (tmp_path / "scn.toml").write_text(text)
    res = invoke("energy", tmp_path / "scn.toml", "--conditions", "ideal", "--t-final", T_FINAL, "--out",
                 tmp_path / "o", "--no-figures", "-c", "smc")
    assert_clean_error(res, "diverged", "ideal/SMC 1 of 1", "failed = true")
    t = read(tmp_path / "o")
    assert t["failed"].all() and t["energy_Wh"].isna().all()


def _no_thruster_vehicle(tmp_path) -> Path:
    text = (Path(sosmc.__file__).parent / "presets" / "auv150.toml").read_text()
    cut = text.index("# ---------------------------------------------------------------- thrusters")
    (tmp_path / "bare.toml").write_text(text[:cut])
    scn = builtin_path(SCN).read_text().replace('vehicle = "auv150"', 'vehicle = "bare.toml"')
    (tmp_path / "scn.toml").write_text(scn)
    return tmp_path / "scn.toml"


@pytest.mark.parametrize("args, needles", [
    (("--conditions", "ideal,storm"), ("unknown condition", "'storm'", "ideal, thrusters, current, noise, all")),
    (("--conditions", ","), ("--conditions is empty",)),
    (("--runs", 0), ("--runs must be 1 <= runs <=",)),
    (("--runs", RUNS_BOUND + 1), (f"<= {RUNS_BOUND}", "--seed")),
    (("--seed", -1), ("--seed", "0 <= seed < 2**63")),
    (("--seed", 2**63), ("--seed", "out of range")),
    (("--controller", "pid"), ("unknown --controller 'pid'",)),
    (("--t-final", -1), ("--t-final must be a finite number > 0",)),
    (("--t-final", 2.005), ("whole multiple",)),
    (("--dt", 0.03, "--t-final", 3, "--conditions", "noise"), ("sensors' sample period' = 0.1 must be a whole multiple of --dt = 0.03",)),
])
def test_bad_inputs_are_one_line_errors(tmp_path, args, needles):
    res = invoke("energy", SCN, "--out", tmp_path / "o", *args)
    assert_clean_error(res, *needles)
    assert not (tmp_path / "o").exists()  # refused before any work


def test_a_vehicle_without_thrusters_is_refused(tmp_path):
    res = invoke("energy", _no_thruster_vehicle(tmp_path), "--out", tmp_path / "o")
    assert_clean_error(res, "has no '[[thrusters]]'", "add a thruster layout")


def test_out_that_cannot_be_a_folder_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    assert_clean_error(invoke("energy", SCN, "--out", tmp_path / "file"), "exists and is not a folder")
    assert_clean_error(invoke("energy", SCN, "--out", tmp_path / "file" / "sub"), "is a file")


def test_conditions_are_the_documented_ones():
    """Every condition meters Wh; thrusters only where named; the current and noise only where named."""
    scn, origin = study_scenario(load_scenario(SCN))
    assert origin == {"current": "assumed (study default)", "sensors": "assumed (study default)"}
    want = {"ideal": ("ideal", False, False), "thrusters": ("thrusters", False, False),
            "current": ("ideal", True, False), "noise": ("ideal", False, True), "all": ("thrusters", True, True)}
    assert list(CONDITIONS) == list(want)
    for name, (act, cur, sen) in want.items():
        c = condition_of(scn, name)
        assert c.thrusters is not None and c.actuation == act
        assert (c.current is not None) == cur and (c.sensors is not None) == sen
    assert condition_of(scn, "current").current.known is False
    assert condition_of(scn, "noise").sensors.every == 10  # 10 Hz at the scenario's 0.01 s step


def test_a_study_without_figures_removes_an_earlier_studys_figures(tmp_path):
    """Run again with --no-figures into the same folder, the tables were new but the figures beside them were the
    earlier study's."""
    from sosmc.io.energy_figures import FIGURES

    out = tmp_path / "e"
    (out / "figures").mkdir(parents=True)
    for name in FIGURES:
        (out / "figures" / name).write_bytes(b"an earlier study's figure")
    (out / "figures" / "mine.png").write_bytes(b"the user's own file")
    run_energy(make_spec(SCN, conditions="ideal", runs=1, t_final=T_FINAL, controller="smc"), out, figures=False)
    assert (out / "energy.parquet").exists()
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["mine.png"]


def test_a_study_too_large_for_the_memory_is_refused_before_its_folder_is_made(tmp_path, monkeypatch):
    """--t-final 1e7 (1e9 steps) printed a log line, then the error, and left an empty --out behind."""
    monkeypatch.setattr("sosmc.sim.batch.available_memory", lambda: 16e9)  # a machine of 16 GB, whatever this one has
    out = tmp_path / "e"
    r = invoke("energy", SCN, "--t-final", "1e7", "--runs", "2", "--out", out)
    assert_clean_error(r, "GB of memory (1000000000 steps, a chunk of 1 run) but",
                       "is available; use a shorter --t-final or a larger --dt")
    assert not out.exists()
