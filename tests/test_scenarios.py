"""The paper's scenarios end where the paper says, and the metrics are what §8 defines."""

import dataclasses
import importlib.resources
import json
import re

import numpy as np
import pytest

import sosmc
from sosmc.sim.metrics import effort_improvement
from sosmc.errors import ConfigError
from sosmc.io.scenarios import PAPER_SCENARIOS, builtin_names, builtin_path, load_scenario, scenario_from_dict
from sosmc.io.results import inputs, pose, velocity
import tomllib

def _trapezoid_mean(y):
    return float((y.sum() - 0.5 * (y[0] + y[-1])) / (len(y) - 1))


def metrics_from_series(t, pos, pos_d, psi, psi_d, f, nu_act) -> dict[str, float]:
    """The metrics (docs/metrics.md) recomputed from recorded samples in plain NumPy, independently of the package
    (f held over each step; the last sample's f is not integrated)."""
    h = np.diff(t)
    d = pos - pos_d
    e_path = np.sqrt((d**2).sum(-1))
    e_yaw = np.abs(np.angle(np.exp(1j * (psi - psi_d))))
    return {
        "effort": float(((f[:-1] ** 2).sum(-1) * h).sum()),
        "path_error_max_mm": 1e3 * float(e_path.max()),
        "path_error_avg_mm": 1e3 * _trapezoid_mean(e_path),
        "x_error_avg_mm": 1e3 * _trapezoid_mean(np.abs(d[:, 0])),
        "yaw_error_max_deg": float(np.degrees(e_yaw.max())),
        "yaw_error_avg_deg": float(np.degrees(_trapezoid_mean(e_yaw))),
        "mechanical_work_J": float((np.abs((f[:-1] * nu_act[:-1]).sum(-1)) * h).sum()),
    }



def test_depth_reaches_27_m_at_75_m_with_20_deg_pitch(paper_runs):
    for c in ("smc", "sosmc"):
        eta = paper_runs["depth", c].final_eta
        assert eta[0] == pytest.approx(75.0, abs=0.05)
        assert eta[2] == pytest.approx(27.0, abs=0.05)
        # the unknown extra restoring moment (docs/uncertainty.md) leaves a steady pitch lag of a couple of degrees
        assert np.degrees(eta[4]) == pytest.approx(20.0, abs=2.5)


def test_depth_on_the_nominal_plant_settles_exactly():
    r = sosmc.simulate("depth", "smc", uncertainty="none", record=False)
    np.testing.assert_allclose(r.final_eta, [75.0, 0, 27.0, 0, np.radians(20), 0], atol=1e-4)


def test_heading_reaches_the_published_end_state(paper_runs):
    for c in ("smc", "sosmc"):
        eta = paper_runs["heading", c].final_eta
        assert eta[0] == pytest.approx(7.5, abs=0.02)
        assert eta[1] == pytest.approx(4.32, abs=0.02)
        assert np.degrees(eta[5]) == pytest.approx(30.0, abs=0.1)


def test_sosmc_saves_effort_on_depth_and_heading(paper_runs):
    for name in ("depth", "heading"):
        e_smc, e_sos = (paper_runs[name, c].metrics["effort"] for c in ("smc", "sosmc"))
        assert effort_improvement(e_smc, e_sos) > 0


@pytest.mark.parametrize("name,improvement,x_avg", [("depth", 4.90, (5.72, 10.48)), ("heading", 12.82, (13.76, 22.47))])
def test_reproduction_matches_the_readme_table(paper_runs, name, improvement, x_avg):
    """A regression pin: the numbers the README and report publish (RK4, h = 0.01 s) must not drift."""
    smc, sos = paper_runs[name, "smc"], paper_runs[name, "sosmc"]
    assert effort_improvement(smc.metrics["effort"], sos.metrics["effort"]) == pytest.approx(improvement, abs=0.01)
    assert (smc.metrics["x_error_avg_mm"], sos.metrics["x_error_avg_mm"]) == pytest.approx(x_avg, abs=0.01)


def test_in_loop_metrics_equal_the_metrics_of_the_recorded_series():
    r = sosmc.simulate("heading", "sosmc")
    ds = r.dataset()
    veh = r.scenario.vehicle
    t = ds.time.values
    eta, eta_d = pose(ds), pose(ds, desired=True)
    nu_act = velocity(ds)[:, list(veh.free)] @ np.asarray(veh.B_r)
    ref = metrics_from_series(t, eta[:, :3], eta_d[:, :3], eta[:, 5], eta_d[:, 5], inputs(ds), nu_act)
    for k, v in ref.items():
        assert r.metrics[k] == pytest.approx(v, rel=1e-9, abs=1e-9), k
    assert float(np.asarray(r.outcome.metrics["effort_input"]).sum()) == pytest.approx(r.metrics["effort"], rel=1e-12)


@pytest.mark.slow
def test_lawnmower_trades_accuracy_for_effort():
    smc = sosmc.simulate("lawnmower_25x15", "smc", record=False)
    sos = sosmc.simulate("lawnmower_25x15", "sosmc", record=False)
    assert effort_improvement(smc.metrics["effort"], sos.metrics["effort"]) > 0
    assert sos.metrics["path_error_avg_mm"] >= smc.metrics["path_error_avg_mm"]
    assert 20.0 < smc.metrics["path_error_max_mm"] < 1000.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lawnmower_20x10", "lawnmower_30x20"])
def test_other_lawnmower_sizes_trade_accuracy_for_effort(name):
    smc = sosmc.simulate(name, "smc", record=False)
    sos = sosmc.simulate(name, "sosmc", record=False)
    assert effort_improvement(smc.metrics["effort"], sos.metrics["effort"]) > 0
    assert sos.metrics["path_error_avg_mm"] >= smc.metrics["path_error_avg_mm"]


def test_builtin_scenarios_are_the_paper_ones():
    assert set(PAPER_SCENARIOS) <= set(builtin_names())
    lm = load_scenario("lawnmower_20x10")
    np.testing.assert_allclose(np.asarray(lm.reference.params), [20.0, 10.0, 50.0])
    assert load_scenario("heading").gains.lam == (1.0, 1.0, 8.0, 1.0, 3.0, 1.0)


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_builtin_scenario_file_round_trips(name, tmp_path):
    scn = load_scenario(name)
    path = tmp_path / f"{name}.toml"
    scn.write(path)
    again = load_scenario(str(path))
    assert again.to_dict() == scn.to_dict()
    assert tomllib.loads(path.read_text()) == scn.to_dict()
    x0a, x0b = np.asarray(scn.initial_state()), np.asarray(again.initial_state())
    np.testing.assert_array_equal(x0a, x0b)
    ca, cb = scn.controller("sosmc"), again.controller("sosmc")
    for field in ("S1", "S2", "lam", "delta", "Q", "U"):
        np.testing.assert_array_equal(np.asarray(getattr(ca, field)), np.asarray(getattr(cb, field)))
    json.dumps(scn.paper)


def test_user_vehicle_file_is_used(tmp_path):
    import importlib.resources as res

    text = (res.files("sosmc") / "presets" / "auv150.toml").read_text().replace("mass = 490.0", "mass = 600.0")
    (tmp_path / "heavy.toml").write_text(text.replace('name = "auv150"', 'name = "heavy"'))
    doc = tomllib.loads((res.files("sosmc") / "scenarios" / "heading.toml").read_text())
    doc["vehicle"] = "heavy.toml"
    scn = scenario_from_dict(doc, source=str(tmp_path / "s.toml"), base=tmp_path)
    assert scn.vehicle.name == "heavy"
    assert float(scn.vehicle.M[0, 0]) == pytest.approx(649.0)


def test_a_scenario_written_elsewhere_still_finds_its_vehicle_file(tmp_path):
    """A scenario whose vehicle is a file relative to it (``vehicle = "veh/myauv.toml"``), written into another
    folder (as ``sosmc tune --out sub/t.toml`` does), names the file relative to its new place, so it loads."""
    import importlib.resources as res

    (tmp_path / "veh").mkdir()
    (tmp_path / "veh" / "myauv.toml").write_text((res.files("sosmc") / "presets" / "auv150.toml").read_text())
    text = (res.files("sosmc") / "scenarios" / "heading.toml").read_text()
    (tmp_path / "h.toml").write_text(text.replace('vehicle = "auv150"', 'vehicle = "veh/myauv.toml"'))
    scn = load_scenario(str(tmp_path / "h.toml"))
    (tmp_path / "sub").mkdir()
    scn.write(tmp_path / "sub" / "t.toml")
    assert tomllib.loads((tmp_path / "sub" / "t.toml").read_text())["vehicle"] == "../veh/myauv.toml"
    again = load_scenario(str(tmp_path / "sub" / "t.toml"))
    assert again.vehicle_file == scn.vehicle_file == str((tmp_path / "veh" / "myauv.toml").resolve())
    assert again.to_dict() | {"vehicle": None} == scn.to_dict() | {"vehicle": None}


def test_a_misspelt_required_table_is_named_as_the_likely_typo(tmp_path):
    """'[referenc]' gave only "missing required field 'reference'": the misspelt table was not mentioned."""
    path = tmp_path / "typo.toml"
    path.write_text(load_scenario("depth").to_toml().replace("[reference]", "[referenc]"))
    with pytest.raises(ConfigError, match=r"missing required field 'reference' \('referenc' is not a field: a "
                                          r"misspelling\?\)"):
        load_scenario(str(path))


def test_a_written_scenario_keeps_its_angles_as_given():
    """tune wrote 'yaw_deg = 29.999999999999996' for the heading step's 30 deg (the degree-radian round trip)."""
    for name, key, given in (("heading", "yaw_deg", 30.0), ("depth", "pitch_deg", 20.0)):
        scn = load_scenario(name)
        assert tomllib.loads(scn.to_toml())["reference"][key] == given
        assert scenario_from_dict(tomllib.loads(scn.to_toml()), name).reference.params[2] == scn.reference.params[2]


def test_replace_checks_the_changed_scenario_as_its_file_would_be():
    """A scenario changed in Python is refused where the same values in its file would be, under the file's key."""
    scn = load_scenario("depth")
    assert scn.replace(dt=0.02).dt == 0.02 and scn.replace(name="other").name == "other"
    for changes, needle in [
        (dict(nu0=(0.0, 0.0, 0.0)), "Scenario.replace(nu0): 'initial.nu' must have 6 entries"),
        (dict(seed=-1), "Scenario.replace(seed): 'seed' = -1 is out of range"),
        (dict(t_final=-1.0), "'t_final' must be > 0"),
        (dict(dt=0.07), "must be a whole multiple of dt"),
        (dict(dt="fast"), "'dt' must be a number"),
        (dict(numerics="magic"), "'numerics' = 'magic' is unknown"),
        (dict(attitude0_deg=(0.0, 0.0, 720.0)), "roll and yaw must be within +-180 deg"),
        (dict(gains=dataclasses.replace(scn.gains, delta=(1.5,) * 6)), "'controller.delta'"),
        (dict(tfinal=3.0), "Scenario.replace: unknown field 'tfinal'; did you mean 't_final'?"),
        (dict(vehicle=None), "Scenario.replace(vehicle): got a value of type NoneType, but the field holds Vehicle"),
        (dict(thrusters=5), "Scenario.replace(thrusters): got a value of type int, but the field holds Thrusters or"),
    ]:
        with pytest.raises(ConfigError, match=re.escape(needle)):
            scn.replace(**changes)
    # gains as the file reads them: a scalar S1 (I times it) is its matrix, as simulate needs (a TypeError there)
    assert np.array_equal(scn.replace(gains=dataclasses.replace(scn.gains, S1=2.0)).gains.S1, 2.0 * np.eye(6))


def test_an_initial_pose_beside_a_start_on_the_reference_is_refused_not_dropped(tmp_path):
    """A lawn-mower run starts on the reference pose: an initial attitude given to it was silently unused."""
    scn = load_scenario("lawnmower_25x15")
    assert scn.position0 is None
    with pytest.raises(ConfigError, match=re.escape("Scenario.replace(attitude0_deg): the scenario starts on the "
                                                    "reference pose")):
        scn.replace(attitude0_deg=(0.0, 0.0, 10.0))
    moved = scn.replace(position0=(1.0, 2.0, 3.0), attitude0_deg=(0.0, 0.0, 10.0))
    eta0 = np.asarray(moved.vehicle.expand(moved.initial_state()[moved.vehicle.n_free:]))
    assert np.allclose(eta0, [1.0, 2.0, 3.0, 0.0, 0.0, np.radians(10.0)])
    text = scn.to_toml()
    for key, line in (("attitude_deg", "attitude_deg = [0.0, 0.0, 10.0]"), ("position", "position = [1.0, 0.0, 0.0]")):
        path = tmp_path / f"{key}.toml"
        path.write_text(text.replace("from_reference = true", f"from_reference = true\n{line}"))
        with pytest.raises(ConfigError, match=re.escape(f"'initial.{key}' is not used with 'initial.from_reference' "
                                                        "= true")):
            load_scenario(str(path))


@pytest.mark.parametrize("name,why", [("x/../../../escaped", "has '/'"), ("a\x00b", "has '\\x00'"),
                                      ("..", "is '..'"), ("  ", "is empty"), ("n" * 101, "is longer than 100")])
def test_a_name_that_is_not_a_plain_file_name_is_refused(tmp_path, name, why):
    """frontier wrote frontier_<name>.png: a name with '/' and '..' put the figure outside --out."""
    text = builtin_path("heading").read_text().replace('name = "heading"', f"name = {json.dumps(name)}")
    path = tmp_path / "named.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(f"'name' = {name!r} {why}")):
        load_scenario(str(path))
    with pytest.raises(ConfigError, match=re.escape(f"Scenario.replace(name): 'name' = {name!r} {why}")):
        load_scenario("heading").replace(name=name)
    assert load_scenario("heading").replace(name="heading 2.b_c-d").name == "heading 2.b_c-d"


def test_a_vehicle_file_named_without_a_suffix_is_found_beside_the_scenario(tmp_path, monkeypatch):
    """vehicle = "myveh" (a file, no .toml) was looked up where sosmc ran, not beside the scenario file."""
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "myveh").write_text(importlib.resources.files("sosmc").joinpath("presets/auv150.toml").read_text())
    (sub / "s.toml").write_text(builtin_path("heading").read_text().replace('vehicle = "auv150"', 'vehicle = "myveh"'))
    for where in (tmp_path, sub):
        monkeypatch.chdir(where)
        assert load_scenario(str(sub / "s.toml")).vehicle_file == str((sub / "myveh").resolve())
    (tmp_path / "t.toml").write_text((sub / "s.toml").read_text())  # no myveh beside it, one where sosmc runs
    monkeypatch.chdir(sub)
    with pytest.raises(ConfigError, match="unknown vehicle 'myveh' .no preset, and no file of that name beside the "
                                          "scenario in "):
        load_scenario(str(tmp_path / "t.toml"))


def test_a_yaw_series_longer_than_the_table_can_afford_is_refused(tmp_path):
    text = sosmc.load_scenario("lawnmower_25x15").to_toml()
    assert "terms = 100" in text
    path = tmp_path / "long.toml"
    path.write_text(text.replace("terms = 100", "terms = 10000000000"))
    with pytest.raises(ConfigError, match=r"'reference.terms' = 1e\+10 terms; use at most 100000"):
        load_scenario(str(path))
    path.write_text(text.replace("terms = 100", "terms = 100000"))
    assert load_scenario(str(path)).reference.yaw_coeffs.shape == (100_000,)


def test_one_number_stands_for_every_entry_of_a_per_dof_list_and_not_for_a_point(tmp_path):
    """initial.position = 5 started the run at (5, 5, 5): a lone number was spread over every list."""
    text = builtin_path("heading").read_text()
    spread = tmp_path / "spread.toml"
    spread.write_text(text.replace("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = 2.0"))
    assert np.array_equal(load_scenario(str(spread)).gains.lam, np.full(6, 2.0))
    for line, key in (("position = [0.0, 0.0, 0.0]", "initial.position"),
                      ("attitude_deg = [0.0, 0.0, 0.0]", "initial.attitude_deg")):
        path = tmp_path / "point.toml"
        path.write_text(text.replace(line, f"{key.split('.')[1]} = 5"))
        with pytest.raises(ConfigError, match=re.escape(f"'{key}' must be a list of 3 numbers (got the single "
                                                        "number 5); write every entry, e.g. [5, 5, 5]")):
            load_scenario(str(path))


@pytest.mark.parametrize("content", ["", "# a comment only\n", "\ufeff\n"])
def test_an_empty_scenario_file_is_named_as_empty_not_as_missing_its_first_field(tmp_path, content):
    path = tmp_path / "empty.toml"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(ConfigError, match=re.escape(f"scenario file '{path}' is empty (it holds no fields)")):
        load_scenario(str(path))


@pytest.mark.parametrize("line,needle", [
    ("tyop_key = [1, 2]", "unknown key 'paper.tyop_key'"),
    ('effort_improvement_pct = "x"', "'paper.effort_improvement_pct' must be a number (got 'x')"),
    ("effort_improvement_pct = nan", "'paper.effort_improvement_pct' must be finite"),
    ("x_error_avg_mm = [1.0]", "'paper.x_error_avg_mm' must have 2 entries (got 1)"),
])
def test_the_published_values_are_checked_as_every_other_table(tmp_path, line, needle):
    """[paper] was read as it stood: an unknown key, a text or a pair of one reached the report unchecked."""
    text = builtin_path("heading").read_text()
    path = tmp_path / "paper.toml"
    path.write_text(text[:text.index("[paper]")] + f"[paper]\n{line}\n")
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_scenario(str(path))
    assert load_scenario("lawnmower_25x15").paper["path_error_max_mm"] == [241.0, 131.8]


@pytest.mark.parametrize("spec", [".", "sub"])
def test_a_vehicle_that_names_a_folder_is_named_as_a_folder(tmp_path, spec):
    """vehicle = "." was "unknown vehicle '.' (no preset, and no file of that name ...)"."""
    (tmp_path / "sub").mkdir()
    path = tmp_path / "s.toml"
    path.write_text(builtin_path("heading").read_text().replace('vehicle = "auv150"', f'vehicle = "{spec}"'))
    with pytest.raises(ConfigError, match=re.escape(f"vehicle file '{(tmp_path / spec).resolve()}' is a folder; give "
                                                    "the path of a .toml file")):
        load_scenario(str(path))
