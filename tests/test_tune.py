"""sosmc tune: the tuned delta honours its bounds in a fresh simulation; impossible bounds say so."""

import numpy as np
import pytest
from typer.testing import CliRunner

import sosmc
from sosmc.cli import app
from sosmc.errors import SosmcError
from sosmc.io.scenarios import load_scenario
from sosmc.studies.tune import tune

from realism_tables import REALISM


def _short():
    return load_scenario("heading").replace(t_final=10.0)


def test_tuned_delta_meets_bounds_on_fresh_simulation(tmp_path):
    scn = _short()
    paper = sosmc.simulate(scn, "sosmc", record=False).metrics
    E = paper["path_error_avg_mm"]
    P = 1.05 * paper["path_error_max_mm"]
    tr = tune(scn, path_error_mm=E, peak_path_error_mm=P, dt=0.05, population=10, generations=3)
    path = tmp_path / "tuned.toml"
    tr.scenario.write(path)
    fresh = sosmc.simulate(load_scenario(str(path)), "sosmc", record=False).metrics  # as `sosmc run` would
    assert fresh["path_error_avg_mm"] <= E
    assert fresh["path_error_max_mm"] <= P
    assert np.isclose(fresh["effort"], tr.tuned["effort"], rtol=1e-12)
    # the paper's delta is itself feasible (E is its own error), so the tuned one cannot be worse
    assert fresh["effort"] <= paper["effort"] * (1 + 1e-9)
    written = load_scenario(str(path)).gains.delta
    assert written[3] == 0.0 and np.allclose(np.asarray(written)[[0, 1, 2, 4, 5]], tr.delta)


def test_robust_bounds_hold_on_every_plant():
    scn = _short()
    smc = sosmc.simulate(scn, "smc", record=False).metrics
    E = 1.5 * smc["path_error_avg_mm"]
    tr = tune(scn, path_error_mm=E, robust=2, dt=0.05, population=8, generations=2)
    for seed in (1, 2):
        m = sosmc.simulate(tr.scenario, "sosmc", uncertainty="random", seed=seed, record=False).metrics
        assert m["path_error_avg_mm"] <= E
    assert sosmc.simulate(tr.scenario, "sosmc", record=False).metrics["path_error_avg_mm"] <= E




def test_the_search_runs_the_scenarios_current_and_sensors(tmp_path):
    """The search simulated the ideal loop while its check ran the scenario's current and sensors, so a delta
    that met the bound in the search failed the check: the search's metrics are the single run's."""
    from sosmc.studies.tune import evaluate

    path = tmp_path / "noisy.toml"
    path.write_text(load_scenario("heading").replace(t_final=4.0).to_toml() + REALISM)
    scn = load_scenario(str(path))
    delta = np.asarray(scn.controller("sosmc").delta)
    searched = evaluate(scn, np.stack([delta]), [scn.plant_uncertainty()], dt=scn.dt)
    fresh = sosmc.simulate(scn, "sosmc", record=False).metrics
    ideal = sosmc.simulate(scn.replace(current=None, sensors=None), "sosmc", record=False).metrics
    for key in ("effort", "path_error_avg_mm", "yaw_error_max_deg"):
        assert searched[key][0, 0] == pytest.approx(fresh[key], rel=1e-9), key
    assert abs(fresh["effort"] - ideal["effort"]) > 1e-3 * ideal["effort"]  # the current and noise do count


def test_sensors_that_do_not_fit_the_search_step_name_it(tmp_path):
    from sosmc.errors import ConfigError
    from sosmc.studies.tune import evaluate

    path = tmp_path / "fast_sensors.toml"
    path.write_text(load_scenario("heading").to_toml() + REALISM.replace("dt = 0.05", "dt = 0.02"))
    scn = load_scenario(str(path))
    with pytest.raises(ConfigError, match=r"^at the search's step --dt = 0.05: .*choose a --dt that fits"):
        evaluate(scn, np.stack([np.asarray(scn.controller("sosmc").delta)]), [scn.plant_uncertainty()], dt=0.05)


def test_impossible_bound_is_reported():
    scn = _short()
    with pytest.raises(SosmcError, match="no delta"):
        tune(scn, path_error_mm=1e-3, dt=0.05, population=6, generations=1)


def test_a_step_that_does_not_divide_the_run_names_the_option(tmp_path):
    """The search's step is --dt; the message named the scenario's dt, which the user had not changed."""
    from clihelp import assert_clean_error, invoke

    assert_clean_error(invoke("tune", "heading", "--path-error-mm", "40", "--dt", "0.07", "--out",
                              tmp_path / "t.toml"), "whole multiple of --dt = 0.07")


def test_cli_tune_bad_input_exit_2(tmp_path):
    r = CliRunner().invoke(app, ["tune", "heading", "--path-error-mm", "-1", "--out", str(tmp_path / "t.toml")])
    assert r.exit_code == 2 and "must be > 0" in r.output
    r = CliRunner().invoke(app, ["tune", "heading", "--path-error-mm", "5", "--out", str(tmp_path / "t.txt")])
    assert r.exit_code == 2 and ".toml" in r.output
    r = CliRunner().invoke(app, ["optimal", "nosuch"])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = CliRunner().invoke(app, ["frontier", "heading", "--q-scales", "a,b"])
    assert r.exit_code == 2
