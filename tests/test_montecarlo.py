"""The Monte Carlo study (sosmc.montecarlo): same seed same table, chunking and resume invariance,
divergence recorded, the Dask path, the CLI's outputs and its clean errors."""

import json

import jax
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import sosmc  # noqa: F401
from sosmc.cli import app
from sosmc.errors import ConfigError
from sosmc.io.scenarios import load_scenario
from sosmc.io.uncertainty import random_bounds
from sosmc.model.plant import draw_random
from sosmc.sim.loop import closed_loop
from sosmc.studies.montecarlo import chunk_path, describe, make_spec, run_study

from realism_tables import REALISM

T_FINAL = 0.5
SCN = "lawnmower_25x15"


def spec(**kw):
    base = dict(runs=5, seed=3, chunk_size=2, t_final=T_FINAL)
    base.update(kw)
    return make_spec(SCN, **base)


def table(out):
    return pd.read_parquet(out / "runs.parquet")


@pytest.fixture(scope="module")
def reference_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "ref"
    summary = run_study(spec(), out, figures=True)
    return out, summary




def test_a_study_runs_the_scenarios_current_and_sensors(reference_table, tmp_path):
    """The scenario's [current] and [sensors] were ignored: the study's table was the ideal loop's to the bit."""
    from sosmc.studies.montecarlo.draws import stream_keys

    path = tmp_path / "noisy.toml"
    path.write_text(load_scenario(SCN).to_toml() + REALISM)
    noisy = make_spec(str(path), 5, seed=3, chunk_size=2, t_final=T_FINAL)
    summary = run_study(noisy, tmp_path / "mc", figures=False, note=lambda _m: None)
    t, ideal = table(tmp_path / "mc"), table(reference_table[0])
    pd.testing.assert_series_equal(t["payload_u"], ideal["payload_u"])  # the same plants ...
    for kind in ("smc", "sosmc"):  # ... in a current, with noisy feedback
        assert (np.abs(t[f"{kind}_effort"] - ideal[f"{kind}_effort"]) > 1e-3 * ideal[f"{kind}_effort"]).all()
    assert summary["realism"]["current"] and summary["realism"]["sensors"] and "streams" in summary["realism"]
    # each run its own streams, none of them a key of its plant's draws, whatever the chunking
    keys = np.asarray(stream_keys(noisy, 0, 5))
    assert len({tuple(k) for k in keys}) == 5
    for i in range(5):
        plant_keys = np.asarray(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(3), i), 8))
        assert not any((np.asarray(jax.random.fold_in(keys[i], j)) == pk).all() for j in (1, 2) for pk in plant_keys)
    whole = make_spec(str(path), 5, seed=3, chunk_size=5, t_final=T_FINAL)
    run_study(whole, tmp_path / "whole", figures=False, note=lambda _m: None)
    pd.testing.assert_frame_equal(table(tmp_path / "whole"), t)
    with pytest.raises(ConfigError, match="numerics 'exact'"):
        make_spec(str(path), 5, numerics="authors")
    # a study started before the realism applied ran the ideal loop: resuming it under them is refused
    run_study(noisy, tmp_path / "old", figures=False, max_chunks=1, note=lambda _m: None)
    study = tmp_path / "old" / "chunks" / "study.json"
    old = json.loads(study.read_text())
    del old["realism"]
    study.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="started under other realism settings"):
        run_study(noisy, tmp_path / "old", resume=True, figures=False, note=lambda _m: None)


def test_outputs_and_statistics(reference_table):
    out, summary = reference_table
    t = table(out)
    assert t["run"].tolist() == list(range(5)) and (t["seed"] == 3).all()
    for col in ("smc_effort", "sosmc_effort", "smc_path_error_avg_mm", "sosmc_yaw_error_max_deg", "payload_u",
                "d_coriolis_uq_w", "d_mass", "effort_improvement_pct", "smc_diverged", "sosmc_divergence_time_s",
                "diverged"):
        assert col in t
    assert t["payload_u"].nunique() == 5  # each run its own plant
    s = json.loads((out / "summary.json").read_text())
    st = s["statistics"]["effort_improvement_pct"]
    assert st["n"] == 5 and st["ci95"][0] < st["mean"] < st["ci95"][1]
    assert st["mean"] == pytest.approx(float(t["effort_improvement_pct"].mean()), rel=1e-12)
    assert s["statistics"]["smc"]["path_error_avg_mm"]["p50"] == pytest.approx(
        float(np.median(t["smc_path_error_avg_mm"])), rel=1e-12)
    assert s["fraction_diverged"]["any"] == 0.0
    assert sorted(p.name for p in (out / "figures").iterdir()) == [
        "effort_vs_path_error.png", "errors_hist.png", "improvement_hist.png"]


def test_rows_equal_single_runs_on_the_documented_draws(reference_table):
    """Run i's row is what two separate closed loops give on the plant draw_random(fold_in(PRNGKey(seed), i))
    (the module's documented recipe): the drawn parameters, each controller's effort, and Eq. 27's improvement
    (E_SMC - E_SOSMC) / E_SMC x 100 % from those two efforts."""
    out, _ = reference_table
    t = table(out)
    sp = spec()
    scn = load_scenario(SCN)
    n_steps = int(round(T_FINAL / scn.dt))
    for i in (0, 3):
        unc = draw_random(jax.random.fold_in(jax.random.PRNGKey(sp.seed), i),
                          random_bounds(*sp.scale, sp.table2_scale))
        assert t.loc[i, "payload_u"] == pytest.approx(float(unc.payload[0]), rel=1e-15)
        effort = {}
        for kind in ("smc", "sosmc"):
            run = closed_loop(scn.vehicle, unc, scn.reference, scn.controller(kind), scn.initial_state(), dt=scn.dt,
                              n_steps=n_steps, record=False)
            assert not bool(run.failed)
            effort[kind] = float(run.metrics["effort"])
            assert t.loc[i, f"{kind}_effort"] == pytest.approx(effort[kind], rel=1e-9)
            assert t.loc[i, f"{kind}_path_error_avg_mm"] == pytest.approx(float(run.metrics["path_error_avg_mm"]),
                                                                          rel=1e-9)
        assert effort["smc"] != pytest.approx(effort["sosmc"], rel=1e-6)  # the two controllers differ
        want = (effort["smc"] - effort["sosmc"]) / effort["smc"] * 100.0
        assert t.loc[i, "effort_improvement_pct"] == pytest.approx(want, rel=1e-8, abs=1e-10)


def test_a_chunks_draws_are_the_documented_recipe_to_the_bit():
    """A chunk's draws (one program for the chunk) are the per-run recipe draw_random(fold_in(PRNGKey(seed), i)),
    in every bit."""
    from sosmc.studies.montecarlo.draws import draws

    sp = spec()
    got = draws(sp, 2, 3)
    one = jax.jit(lambda i, bounds: draw_random(jax.random.fold_in(jax.random.PRNGKey(sp.seed), i), bounds))
    for k, i in enumerate((2, 3, 4)):
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(one(i, sp.bounds())), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[k], np.asarray(b))


def test_same_seed_same_table_other_chunking(reference_table, tmp_path):
    out, _ = reference_table
    run_study(spec(chunk_size=3), tmp_path / "b", figures=False)
    a, b = table(out), table(tmp_path / "b")
    pd.testing.assert_frame_equal(a, b, rtol=1e-12, check_exact=False)
    run_study(spec(seed=4), tmp_path / "c", figures=False)
    assert not np.allclose(table(tmp_path / "c")["smc_effort"], a["smc_effort"])


def test_a_study_reads_its_scenario_once_and_the_next_study_afresh(reference_table, tmp_path, monkeypatch):
    """The chunks of one study in one process share the scenario they read (once, at the first chunk); another
    study reads its files again, so an edited scenario or vehicle is seen. The table is the same."""
    import importlib

    mc_draws = importlib.import_module("sosmc.studies.montecarlo.draws")  # the module (the package exports draws())
    reads = []
    real = mc_draws._setup  # a chunk's scenario, bounds, initial state and controllers
    monkeypatch.setattr(mc_draws, "_setup", lambda key: reads.append(key) or real(key))
    run_study(spec(), tmp_path / "a", figures=False)  # 3 chunks
    assert len(reads) == 1
    run_study(spec(), tmp_path / "b", figures=False)
    assert len(reads) == 2
    pd.testing.assert_frame_equal(table(tmp_path / "b"), table(reference_table[0]))


def test_resume_continues_an_interrupted_study(reference_table, tmp_path):
    out, _ = reference_table
    part = run_study(spec(), tmp_path / "r", max_chunks=1, figures=False)
    assert part == {"complete": False, "chunks_missing": 2}
    assert chunk_path(tmp_path / "r", 0).exists() and not (tmp_path / "r" / "runs.parquet").exists()
    stamp = chunk_path(tmp_path / "r", 0).stat().st_mtime_ns
    with pytest.raises(ConfigError, match="--resume"):
        run_study(spec(), tmp_path / "r", figures=False)
    with pytest.raises(ConfigError, match="other settings"):
        run_study(spec(seed=9), tmp_path / "r", resume=True, figures=False)
    done = []
    run_study(spec(), tmp_path / "r", resume=True, figures=False, progress=lambda d, t: done.append(d))
    assert done == [2, 4, 5]  # starts from the chunk already written
    assert chunk_path(tmp_path / "r", 0).stat().st_mtime_ns == stamp  # not recomputed
    pd.testing.assert_frame_equal(table(tmp_path / "r"), table(out), rtol=1e-12, check_exact=False)


def test_resume_without_a_chunk_size_continues_in_the_studys_own_chunks(reference_table, tmp_path):
    """A study started with --chunk-size 2 continues with --resume alone (not the default chunks, which would be
    'other settings'): the chunks already written are kept and the table is the uninterrupted one."""
    out, _ = reference_table
    run_study(spec(), tmp_path / "r", max_chunks=1, figures=False)
    stamp = chunk_path(tmp_path / "r", 0).stat().st_mtime_ns
    args = ["montecarlo", SCN, "--runs", "5", "--seed", "3", "--t-final", str(T_FINAL), "--out", str(tmp_path / "r"),
            "--no-figures", "--resume"]
    r = CliRunner().invoke(app, [*args, "--chunk-size", "3"])
    assert r.exit_code == 2 and "other settings (chunk_size)" in r.output, r.output
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert chunk_path(tmp_path / "r", 0).stat().st_mtime_ns == stamp and not chunk_path(tmp_path / "r", 3).exists()
    pd.testing.assert_frame_equal(table(tmp_path / "r"), table(out), rtol=1e-12, check_exact=False)
    assert make_spec(SCN, runs=5, resume_from=tmp_path / "nothing_here").chunk_size == 5  # no study there: the default


def test_default_chunks_are_larger_on_an_accelerator(monkeypatch):
    """250 runs per chunk on the CPU; on a GPU 2^16, since a GPU is busy only with tens of thousands of runs."""
    from sosmc.sim import batch

    assert make_spec(SCN, runs=10**6).chunk_size == 250 and make_spec(SCN, runs=100).chunk_size == 100
    monkeypatch.setattr(batch, "accelerated", lambda: True)
    assert make_spec(SCN, runs=10**6).chunk_size == 2**16 and make_spec(SCN, runs=10**4).chunk_size == 10**4
    assert make_spec(SCN, runs=10**6, chunk_size=500).chunk_size == 500


def test_diverged_runs_recorded_never_dropped(tmp_path):
    """Plants with up to 150x the reference Coriolis/drag terms: some runs blow up, all are recorded."""
    s = make_spec(SCN, runs=6, seed=0, chunk_size=6, t_final=3.0, controller="smc", scale=(0.0, 150.0))
    summary = run_study(s, tmp_path / "d", figures=True)
    t = table(tmp_path / "d")
    assert len(t) == 6
    div = t["smc_diverged"].to_numpy()
    assert 0 < div.sum() < 6, "this plant range should give a mix of diverged and healthy runs"
    assert np.all(np.isnan(t.loc[div, "smc_effort"])) and np.all(np.isfinite(t.loc[~div, "smc_effort"]))
    times = t["smc_divergence_time_s"].to_numpy()
    assert np.all((times[div] > 0) & (times[div] <= 3.0)) and np.all(np.isnan(times[~div]))
    assert summary["fraction_diverged"]["smc"] == pytest.approx(div.mean())
    assert summary["statistics"]["smc"]["effort"]["n"] == int((~div).sum())


def test_dask_local_cluster(reference_table, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _ = reference_table
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        run_study(spec(), tmp_path / "k", scheduler=cluster.scheduler_address, figures=False)
    pd.testing.assert_frame_equal(table(tmp_path / "k"), table(out), rtol=1e-12, check_exact=False)


def test_describe():
    d = describe([1.0, 2.0, 3.0, np.nan])
    assert d["n"] == 3 and d["mean"] == 2.0 and d["std"] == 1.0 and d["p50"] == 2.0
    assert d["ci95"][0] == pytest.approx(2.0 - 4.302652729911275 / np.sqrt(3))
    assert describe([np.nan])["mean"] is None


@pytest.mark.parametrize("args,needle", [
    (["--runs", "0"], "--runs"),
    (["--runs", "2", "--controller", "pid"], "--controller"),
    (["--runs", "2", "--uncertainty", "reference"], "--uncertainty"),
    (["--runs", "2", "--chunk-size", "0"], "--chunk-size"),
    (["--runs", "2", "--t-final", "-1"], "--t-final"),
    (["--runs", "2", "--scale", "2", "1"], "--scale LO HI must satisfy"),
    (["--runs", "2", "--table2-scale", "-1"], "--table2-scale must be a finite number >= 0"),
    (["--runs", "2", "--costate", "sideways"], "costate"),
])
def test_cli_bad_input_one_line_exit_2(args, needle):
    r = CliRunner().invoke(app, ["montecarlo", SCN, *args])
    assert r.exit_code == 2, r.output
    msg = r.output.strip()
    assert needle in msg and "Traceback" not in msg and len(msg.splitlines()) == 1


def test_cli_a_study_of_one_run_prints_its_improvement_without_an_interval(tmp_path):
    """One run has no confidence interval (it is None in summary.json); the command printed it with a format
    and ended in a TypeError traceback after writing its files."""
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "1", "--t-final", str(T_FINAL), "--out",
                                 str(tmp_path / "one")])
    assert r.exit_code == 0, r.output
    assert "95 % CI n/a (one run)" in r.output and "over 1 run\n" in r.output
    assert json.loads((tmp_path / "one" / "summary.json").read_text())["statistics"]["effort_improvement_pct"][
        "ci95"] == [None, None]


def test_cli_a_study_too_large_for_the_memory_is_refused_before_any_work(tmp_path):
    """10^9 steps: the two reference tables alone would take terabytes; refused at once, nothing written."""
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "4", "--t-final", "1e7", "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "of memory" in r.output and "a shorter --t-final" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "m").exists()


def test_the_memory_check_counts_each_local_worker_process_and_names_the_fix():
    """Each of --workers N processes holds the reference tables and a chunk; a chunk too large asks for a smaller
    --chunk-size, tables too large for a shorter --t-final or a larger --dt."""
    from sosmc.studies.montecarlo.study import check_memory, memory_needed

    s = make_spec(SCN, runs=500, t_final=200.0)
    n, tables, runs = memory_needed(s)
    assert n == 20_000 and tables > runs > 0  # 250 runs a chunk; the tables: every step, and SOSMC's x_d between
    check_memory(s, 1, available=1.5 * (tables + runs))
    with pytest.raises(ConfigError, match="in each of 2 worker processes.*a larger --dt or fewer --workers"):
        check_memory(s, 2, available=1.5 * (tables + runs))
    big = make_spec(SCN, runs=10**6, chunk_size=10**6, t_final=1.0)
    n, tables, runs = memory_needed(big)
    with pytest.raises(ConfigError, match="use a smaller --chunk-size$"):
        check_memory(big, 1, available=0.5 * (tables + runs))


def test_cli_unknown_scenario_and_unreachable_scheduler(tmp_path, monkeypatch):
    monkeypatch.setattr("sosmc.studies.montecarlo.cluster.SCHEDULER_TIMEOUT_S", 2)
    r = CliRunner().invoke(app, ["montecarlo", "nowhere", "--runs", "2"])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "1", "--t-final", "0.05", "--out", str(tmp_path / "s"),
                                 "--scheduler", "tcp://127.0.0.1:1"])
    assert r.exit_code == 2 and "scheduler" in r.output, r.output


def test_cli_writes_the_three_outputs(tmp_path):
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "3", "--t-final", "0.2", "--controller", "both",
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert "effort improvement" in r.output
    for f in ("runs.parquet", "summary.json", "figures/improvement_hist.png"):
        assert (tmp_path / "o" / f).exists()


def test_worker_processes_give_the_same_table(reference_table, tmp_path):
    """--workers 2: chunks on two local worker processes, the same table as in-process."""
    out, _ = reference_table
    run_study(spec(), tmp_path / "w", workers=2, figures=False)
    pd.testing.assert_frame_equal(table(tmp_path / "w"), table(out), rtol=1e-12, check_exact=False)


def test_bad_worker_count_is_named(tmp_path):
    with pytest.raises(ConfigError, match="--workers"):
        run_study(spec(), tmp_path / "bad", workers=0)
    assert not (tmp_path / "bad").exists()
