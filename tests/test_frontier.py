"""Frontier sweeps: vmapped sweeps equal single runs, RMS from records, the gap interpolation, outputs."""

import numpy as np
import pandas as pd
import pytest

import sosmc
from sosmc.studies.frontier import delta_sweep, efficiency_gap, figure, frontier, write_table
from sosmc.io.scenarios import load_scenario
from sosmc.io.tables import field_metadata


def test_delta_sweep_matches_single_runs():
    # 6 s at dt = 0.05 s, delta x (0, 1) windowed: the sweep test_frontier_outputs runs, one compilation
    scn = load_scenario("heading").replace(t_final=6.0)
    rows = delta_sweep(scn, (0.0, 1.0), "windowed", dt=0.05)
    smc = sosmc.simulate(scn, "smc", dt=0.05, record=True)
    sos = sosmc.simulate(scn, "sosmc", dt=0.05, record=True)
    assert np.isclose(rows[0]["effort"], smc.metrics["effort"], rtol=1e-10)
    assert np.isclose(rows[1]["effort"], sos.metrics["effort"], rtol=1e-10)
    assert np.isclose(rows[1]["path_error_avg_mm"], sos.metrics["path_error_avg_mm"], rtol=1e-9)
    assert np.isclose(rows[1]["path_error_max_mm"], sos.metrics["path_error_max_mm"], rtol=1e-9)
    # RMS computed from the records independently here
    x = np.asarray(sos.outcome.records["x"])
    ed = np.asarray(sos.outcome.records["eta_d"])
    e = np.linalg.norm(x[:, 5:8] - ed[:, :3], axis=1)
    rms = 1e3 * np.sqrt(np.trapezoid(e**2) / (len(e) - 1))
    assert np.isclose(rows[1]["path_error_rms_mm"], rms, rtol=1e-9)


def test_frontier_rejects_unknown_optimum_method_before_sweeping():
    from sosmc.errors import ConfigError

    with pytest.raises(ConfigError, match="lbfgs"):
        frontier(load_scenario("heading"), opt_method="newton")


def test_a_frontier_study_refuses_before_sweeping(tmp_path, monkeypatch):
    """A scenario given twice, or delta scales that take delta to 1 (a step reversing the force), are refused
    before any sweep; so is an --out the command cannot write in (it ran the sweeps first, then failed)."""
    import sosmc.studies.frontier as fr
    from sosmc.errors import ConfigError

    from clihelp import assert_clean_error, invoke

    monkeypatch.setattr(fr, "frontier", lambda *a, **k: pytest.fail("a sweep ran"))
    with pytest.raises(ConfigError, match="'heading' is given 2 times"):
        fr.frontier_study(["heading", "heading"], tmp_path / "a")
    with pytest.raises(ConfigError, match="delta must stay below 1"):
        fr.frontier_study(["heading"], tmp_path / "b", delta_scales=(0.0, 50.0))
    (tmp_path / "afile").write_text("")
    assert_clean_error(invoke("frontier", "heading", "--out", tmp_path / "afile" / "sub"), "is a file")
    # thrusters, a current or sensors: the optimum compared with is the ideal loop's (the sweeps ignored them)
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(load_scenario("heading").to_toml() + "\n[current]\nvelocity = [0.2, 0.1, 0.0]\n")
    with pytest.raises(ConfigError, match=r"has \[current\], but the frontier compares with the optimum"):
        fr.frontier_study([str(noisy)], tmp_path / "c")
    monkeypatch.undo()
    with pytest.raises(ConfigError, match=r"has \[current\], but the frontier compares with the optimum"):
        fr.frontier(load_scenario(str(noisy)))
    from sosmc.studies.optimal import optimal

    with pytest.raises(ConfigError, match=r"has \[current\], but the optimum is the ideal loop's"):
        optimal(load_scenario(str(noisy)))


def test_a_frontier_summary_is_strict_json_with_null_for_a_gap_that_is_n_a():
    import json

    from sosmc.io.files import json_text

    text = json_text({"heading": {"gaps": {"smc": np.float64("nan"), "sosmc": 1.25, "pid": float("inf")}}})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c}")) == {
        "heading": {"gaps": {"smc": None, "sosmc": 1.25, "pid": None}}}


def test_efficiency_gap_interpolation():
    r = [10.0, 100.0]
    e = [1000.0, 10.0]
    # log-log: E(31.62) = 100
    assert np.isclose(efficiency_gap(200.0, 10**1.5, r, e), 2.0)
    assert np.isnan(efficiency_gap(200.0, 5.0, r, e))      # outside: no extrapolation
    assert np.isnan(efficiency_gap(200.0, 500.0, r, e))


@pytest.mark.slow
def test_frontier_outputs(tmp_path):
    scn = load_scenario("heading").replace(t_final=6.0)
    res = frontier(scn, dt=0.05, delta_scales=(0.0, 1.0), lambda_scales=(1.0,), costates=("windowed",),
                   q_scales=(1.0, 1e4), opt_maxiter=40)
    fams = set(res.table.family)
    assert {"smc", "sosmc_windowed", "optimal", "optimal_nominal"} <= fams
    opt = res.table[res.table.family == "optimal"]
    assert (opt.J <= opt.J_smc).all()
    # every optimum on the frontier is a converged one (DDP, Newton decrement at the rounding level of J),
    # stationary by the exact adjoint in the SMC-stabilised coordinates
    assert opt.converged.all() and (opt.method == "ddp").all()
    assert (opt.grad_norm_v < 1e-6 * opt.grad_norm_v0).all()
    # more weight on the state gives a more accurate optimum
    assert opt.sort_values("scale").path_error_rms_mm.is_monotonic_decreasing
    assert [o.q_scale for o in res.optima] == [1.0, 1e4]  # reported from the smallest Q up (solved downward)
    figure(res, tmp_path / "f.png")
    write_table([res], tmp_path / "t.parquet")
    assert (tmp_path / "f.png").stat().st_size > 1000
    back = pd.read_parquet(tmp_path / "t.parquet")
    assert len(back) == len(res.table)
    meta = field_metadata(tmp_path / "t.parquet")  # every column of a real frontier described
    assert set(meta) == set(back.columns) and all(m["description"] and "units" in m for m in meta.values())


def test_the_command_names_the_files_it_wrote(tmp_path, monkeypatch):
    """It printed 'wrote DIR/frontier_*.png', a pattern, and left out the tuned scenario files."""
    import sosmc.cli.frontier as cli_frontier
    from sosmc.studies.frontier import FrontierStudy

    from clihelp import invoke

    files = [tmp_path / "frontier_heading.png", tmp_path / "heading_tuned.toml", tmp_path / "frontier.parquet",
             tmp_path / "report.md", tmp_path / "summary.json"]
    monkeypatch.setattr(cli_frontier, "frontier_study", lambda *a, **k: FrontierStudy(tmp_path, [], {}, {}, files))
    r = invoke("frontier", "heading", "--out", tmp_path)
    assert r.exit_code == 0, r.output
    assert r.output.strip().splitlines()[-1] == "wrote " + ", ".join(str(f) for f in files)
