"""The batched engine (sosmc.batch): batched runs equal unbatched ones, chunking does not matter,
divergence stays confined to its own run."""

import jax
import numpy as np
import pytest

import sosmc  # noqa: F401  (float64)
from sosmc.sim.batch import scenario_batch, simulate_batch, stack, with_gains, with_reference_params
from sosmc.errors import ConfigError
from sosmc.model.plant import draw_random
from sosmc.io.uncertainty import random_bounds
from sosmc.io.scenarios import builtin_path, load_scenario
from sosmc.sim.loop import closed_loop

N_STEPS = 150  # 1.5 s at h = 0.01 s
KEYS = ["effort", "effort_input", "mechanical_work_J", "path_error_max_mm", "path_error_avg_mm",
        "yaw_error_max_deg", "yaw_error_avg_deg", "x_error_avg_mm"]


@pytest.fixture(scope="module")
def scn():
    return load_scenario("lawnmower_25x15")


@pytest.fixture(scope="module")
def plants():
    b = random_bounds()
    return [draw_random(jax.random.PRNGKey(i), b) for i in range(5)]


def assert_close(batched_value, single_value, what):
    a, b = np.asarray(batched_value), np.asarray(single_value)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(1.0, float(np.max(np.abs(b)))), err_msg=what)


@pytest.mark.parametrize("chunk", [2, 8])
@pytest.mark.parametrize("kind,costate", [("smc", None), ("sosmc", "windowed"), ("sosmc", "none")])
def test_batched_plants_equal_unbatched(scn, plants, kind, costate, chunk):
    """Chunks of 2 runs carry the RK4 stages' state stacked, a chunk of 8 (5 runs and 3 of padding) component by
    component (COMPONENT_TILE): each run equals its single run either way."""
    ctrl = scn.controller(kind, costate)
    veh, ref, x0 = scn.vehicle, scn.reference, scn.initial_state()
    res = simulate_batch(veh, stack(plants), ref, ctrl, x0, dt=scn.dt, n_steps=N_STEPS, mode="trajectory",
                         record_every=10, chunk_size=chunk, kernel="jax")
    assert res.records["x"].shape == (5, N_STEPS // 10 + 1, 10)
    for i, unc in enumerate(plants):
        one = closed_loop(veh, unc, ref, ctrl, x0, dt=scn.dt, n_steps=N_STEPS, record_every=10)
        for k in KEYS:
            assert_close(res.metrics[k][i], one.metrics[k], f"run {i} {k}")
        assert_close(res.x_final[i], one.x_final, f"run {i} x_final")
        for k in ("x", "f", "P", "sigma"):
            assert_close(res.records[k][i], one.records[k], f"run {i} record {k}")
    # the runs really differ, so the comparison above is not vacuous
    assert np.unique(np.round(res.metrics["effort"], 6)).size == 5


def test_batched_gains_x0_and_reference_equal_unbatched(scn):
    veh, ref = scn.vehicle, scn.reference
    base = scn.controller("sosmc", "none")
    lam = np.asarray(base.lam)[None, :] * np.array([[0.5], [1.0], [2.0]])
    delta = np.asarray(base.delta)[None, :] * np.array([[0.0], [1.0], [3.0]])
    ctrls = with_gains(veh, base, lam=lam, delta=delta)
    x0 = np.tile(np.asarray(scn.initial_state()), (3, 1))
    x0[:, 0] = [0.0, 0.1, -0.2]  # surge velocity
    params = np.array([[25.0, 15.0, 50.0], [20.0, 10.0, 50.0], [30.0, 20.0, 40.0]])
    refs = with_reference_params(ref, params)
    unc = scn.plant_uncertainty()
    res = simulate_batch(veh, unc, refs, ctrls, x0, dt=scn.dt, n_steps=N_STEPS, batched=("ref", "ctrl", "x0"))
    for i in range(3):
        c = base.replace(lam=lam[i], delta=delta[i])
        one = closed_loop(veh, unc, ref.replace(params=params[i]), sosmc.prepare(veh, c), x0[i], dt=scn.dt,
                          n_steps=N_STEPS, record=False)
        for k in KEYS:
            assert_close(res.metrics[k][i], one.metrics[k], f"run {i} {k}")


def test_delta_zero_batch_gives_smc(scn):
    """delta = 0 in a gain batch reproduces SMC exactly (docs/control.md), also under vmap."""
    base = scn.controller("sosmc")
    ctrls = with_gains(scn.vehicle, base, delta=np.zeros((2, 5)))
    res = simulate_batch(scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrls, scn.initial_state(),
                         dt=scn.dt, n_steps=N_STEPS, batched=("ctrl",))
    smc = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("smc"),
                      scn.initial_state(), dt=scn.dt, n_steps=N_STEPS, record=False)
    assert_close(res.metrics["effort"], np.full(2, float(smc.metrics["effort"])), "effort")


def test_chunking_invariance(scn, plants):
    ctrl = scn.controller("smc")
    args = (scn.vehicle, stack(plants), scn.reference, ctrl, scn.initial_state())
    whole = simulate_batch(*args, dt=scn.dt, n_steps=N_STEPS)
    seen = []
    parts = simulate_batch(*args, dt=scn.dt, n_steps=N_STEPS, chunk_size=2, on_chunk=lambda d, t: seen.append((d, t)))
    assert seen == [(2, 5), (4, 5), (5, 5)]
    for k in KEYS:
        assert_close(parts.metrics[k], whole.metrics[k], k)


def test_memory_budget_sets_chunks(scn, plants):
    ctrl = scn.controller("smc")
    seen = []
    simulate_batch(scn.vehicle, stack(plants), scn.reference, ctrl, scn.initial_state(), dt=scn.dt, n_steps=20,
                   memory_budget=70_000, on_chunk=lambda d, t: seen.append(d))
    assert seen == [2, 4, 5]  # 70 kB holds two runs of ~32 kB


def test_divergence_is_recorded_and_confined(scn):
    """A run whose gains blow it up is flagged with its divergence step; the other runs are untouched."""
    base = scn.controller("sosmc", "none")
    # f = (1 - 500) f_SMC: violently unstable (with_gains refuses a delta >= 1, as a scenario file does)
    ctrls = stack([base, base.replace(delta=np.full_like(np.asarray(base.delta), 500.0)), base])
    res = simulate_batch(scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrls, scn.initial_state(),
                         dt=scn.dt, n_steps=N_STEPS, batched=("ctrl",))
    assert res.failed.tolist() == [False, True, False]
    assert 0 < res.fail_step[1] <= N_STEPS and res.fail_step[0] == res.fail_step[2] == -1
    assert np.isnan(res.metrics["effort"][1]) and np.all(np.isfinite(res.metrics["effort"][[0, 2]]))
    assert np.all(np.isfinite(res.x_final[1]))  # the last valid state is kept
    one = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, base, scn.initial_state(), dt=scn.dt,
                      n_steps=N_STEPS, record=False)
    assert_close(res.metrics["effort"][0], one.metrics["effort"], "healthy run beside a diverged one")


def test_scenario_batch_and_errors(scn, plants):
    res = scenario_batch(scn, "smc", uncertainties=stack(plants[:2]), t_final=0.2)
    assert res.metrics["effort"].shape == (2,) and res.records is None
    with pytest.raises(ConfigError, match="nothing varies"):
        scenario_batch(scn, "smc", t_final=0.2)
    with pytest.raises(ConfigError, match="output mode"):
        simulate_batch(scn.vehicle, stack(plants), scn.reference, scn.controller("smc"), scn.initial_state(),
                       dt=0.01, n_steps=10, mode="everything")
    with pytest.raises(ConfigError, match="gain"):
        with_gains(scn.vehicle, scn.controller("smc"), kappa=np.ones((2, 5)))


@pytest.mark.parametrize("file_edit,batched,why", [
    (("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = [1.0, 0.0, 8.0, 1.0, 3.0, 1.0]"),
     lambda n, m: dict(lam=np.stack([np.ones(n), np.r_[1.0, 0.0, np.ones(n - 2)]])), "must be > 0 on every free DOF"),
    (("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = [1.0, 1e300, 8.0, 1.0, 3.0, 1.0]"),
     lambda n, m: dict(lam=np.stack([np.ones(n), np.r_[1.0, 1e300, np.ones(n - 2)]])), "must be at most 1e+15 in size"),
    (("delta = [0.2, 0.3, 0.27, 0.0, 0.1, 0.1]", "delta = [0.2, 1.0, 0.27, 0.0, 0.1, 0.1]"),
     lambda n, m: dict(delta=np.stack([np.full(m, 0.2), np.r_[0.2, 1.0, np.full(m - 2, 0.2)]])), "must be in [0, 1)"),
    (("Q = 2.0 ", "Q = -2.0 "), lambda n, m: dict(Q=np.stack([np.eye(2 * n), -np.eye(2 * n)])),
     "must be symmetric positive semi-definite"),
    (("U = 1.0 ", "U = [1.0, -1.0, 1.0, 1.0, 1.0] "),
     lambda n, m: dict(U=np.stack([np.eye(m), np.diag(np.r_[1.0, -1.0, np.ones(m - 2)])])),
     "must be symmetric positive definite"),
    (("U = 1.0 ", "U = 4.0 "), lambda n, m: dict(U=np.stack([np.eye(m), 4 * np.eye(m)])),
     "with U: I - diag(delta) U has an eigenvalue <= 0"),
    (("S1 = 1.0 ", "S1 = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0] "),
     lambda n, m: dict(S1=np.stack([np.eye(n), np.diag(np.r_[1.0, 1.0, 0.0, np.ones(n - 3)])])), "is singular"),
    (("S2 = 1.0", "S2 = -1.0"), lambda n, m: dict(S2=np.stack([np.eye(n), -np.eye(n)])),
     "with S1: S1^-1 S2 has an eigenvalue with real part <= 0"),
])
def test_a_gain_a_file_refuses_is_refused_batched_for_the_same_reason(tmp_path, file_edit, batched, why):
    """The scenario file's [controller] and with_gains check one set of conditions (sosmc.control.gains): the same
    gain is refused by both, and the reason is the same text."""
    text = builtin_path("heading").read_text()
    assert file_edit[0] in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(file_edit[0], file_edit[1]))
    with pytest.raises(ConfigError) as from_file:
        load_scenario(str(path))
    scn = load_scenario("heading")
    veh = scn.vehicle
    with pytest.raises(ConfigError) as from_batch:
        with_gains(veh, scn.controller("sosmc"), **batched(veh.n_free, veh.B.shape[1]))
    file_msg, batch_msg = str(from_file.value), str(from_batch.value)
    assert why in file_msg and why in batch_msg, (file_msg, batch_msg)
    assert file_msg[file_msg.index(why):] == batch_msg[batch_msg.index(why):]
    assert "of run 1" in batch_msg


def test_bad_batches_are_refused_in_one_line(scn, plants, monkeypatch):
    """What a scenario file refuses is refused batched too, naming the run; so are inputs of the wrong shape."""
    monkeypatch.setattr("sosmc.sim.batch.available_memory", lambda: 16e9)  # a machine of 16 GB, whatever this one has
    veh, ctrl = scn.vehicle, scn.controller("sosmc")
    n = veh.n_free
    args = (veh, stack(plants[:2]), scn.reference, ctrl)
    kw = dict(dt=0.01, n_steps=10)
    none = jax.tree_util.tree_map(lambda a: a[:0], stack(plants[:2]))
    reversing = np.full((3, 5), 0.5)
    reversing[2, 0] = 1.0
    cases = [
        (lambda: simulate_batch(veh, none, scn.reference, ctrl, scn.initial_state(), **kw), "has no runs"),
        (lambda: simulate_batch(*args, np.zeros(2 * n + 1), **kw), rf"x0 must have shape \({2 * n},\)"),
        (lambda: scenario_batch(scn, "smc", x0=np.zeros(2 * n), t_final=0.1),
         rf"x0 must have shape \(runs, {2 * n}\) .*got \({2 * n},\)"),
        (lambda: scenario_batch(scn, "smc", x0=np.zeros((2, n)), t_final=0.1), "one state per run"),
        (lambda: scenario_batch(scn, "smc", uncertainties=stack(plants[:2]), t_final=1e7),
         r"this batch needs about .* GB of memory \(1000000000 steps, a chunk of 2 runs\) but .* is available"),
        (lambda: simulate_batch(*args, scn.initial_state(), record_every=0, mode="trajectory", **kw),
         "record_every must be a whole number >= 1"),
        (lambda: simulate_batch(*args, scn.initial_state(), control_every=1.5, **kw), "control_every must be"),
        (lambda: scenario_batch(scn, "smc", uncertainties=stack(plants[:2]), t_final=0.1, chunksize=2),
         "unknown option 'chunksize' of scenario_batch; did you mean 'chunk_size'"),
        (lambda: with_gains(veh, ctrl, lam=np.stack([np.ones(n), -np.ones(n)])), r"gain 'lam' of run 1 .* must be > 0"),
        (lambda: with_gains(veh, ctrl, delta=reversing), r"gain 'delta' of run 2 .* must be in \[0, 1\)"),
        (lambda: with_gains(veh, ctrl, gamma=np.array([1.0, np.nan])), "gain 'gamma' of run 1 = .* must be finite"),
        (lambda: with_gains(veh, ctrl, U=np.stack([np.eye(5), -np.eye(5)])), "gain 'U' of run 1 .* positive definite"),
        (lambda: with_gains(veh, ctrl, S2=np.stack([np.eye(5), -np.eye(5)])), "gain 'S2' of run 1 .* does not decay"),
        (lambda: with_gains(veh, ctrl, delta=np.full((2, 5), 0.9), U=np.stack([np.eye(5), 1.5 * np.eye(5)])),
         "gain 'delta' of run 1 .* with U: I - diag"),
    ]
    for call, message in cases:
        with pytest.raises(ConfigError, match=message):
            call()
    ok = with_gains(veh, ctrl, lam=np.stack([np.ones(n), 2 * np.ones(n)]), delta=np.full((2, 5), 0.5))
    assert np.asarray(ok.delta).shape == (2, 5)


def test_tiles_divide_the_chunk():
    from sosmc.sim.batch import TILE, tile_for

    assert tile_for(100) == 100 and tile_for(1024) == TILE and tile_for(250) == 125 and tile_for(4096) == TILE
    assert tile_for(257) == 257  # a prime: one tile of the whole chunk
    for size in range(1, 3000):
        t = tile_for(size)
        assert size % t == 0 and (t == size or TILE // 4 <= t <= TILE)


def test_on_an_accelerator_a_chunk_is_one_computation_and_chunks_are_larger(monkeypatch):
    """With JAX on a GPU a chunk is not split into cache-sized tiles (a GPU needs many runs at once), chunks may
    hold up to 2^18 runs, and the default budget is a quarter of the device's memory (4 GiB if it reports none)."""
    from sosmc.sim import batch

    per_run = batch.run_bytes(5, 5, 20_000)
    assert not batch.accelerated()  # the test machines compute on the CPU
    assert batch.default_memory_budget() == batch.DEFAULT_MEMORY_BUDGET
    assert batch.chunk_size_for(1 << 40, per_run) == batch.MAX_CHUNK == 4096

    class Device:
        def __init__(self, stats):
            self.stats = stats

        def memory_stats(self):
            return self.stats

    monkeypatch.setattr(batch.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(batch.jax, "devices", lambda: [Device({"bytes_limit": 80 << 30})])
    assert batch.accelerated()
    assert batch.tile_for(4096, batch.accelerated()) == 4096 and batch.tile_for(10**6, True) == 10**6
    assert batch.default_memory_budget() == 20 << 30
    assert batch.chunk_size_for(batch.default_memory_budget(), per_run) == batch.MAX_CHUNK_ACCELERATOR == 1 << 18
    assert batch.chunk_size_for(1 << 30, per_run) == (1 << 30) // per_run  # the budget still bounds a chunk
    monkeypatch.setattr(batch.jax, "devices", lambda: [Device(None)])
    assert batch.default_memory_budget() == 4 << 30
    from sosmc.sim import native

    assert not native.enabled()  # the compiled C loop is for the CPU; on a GPU the JAX loop runs


def test_a_tiled_chunk_equals_its_runs_untiled(scn):
    """A chunk of 136 runs is computed as 2 tiles of 68 (lax.map of the vmapped loop): every run's metrics and
    final state equal those of the same runs in chunks of 68, one tile each."""
    b = random_bounds()
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(3), i), b))(np.arange(136))
    args = (scn.vehicle, uncs, scn.reference, scn.controller("smc"), scn.initial_state())
    tiled = simulate_batch(*args, dt=scn.dt, n_steps=40, chunk_size=136)
    whole = simulate_batch(*args, dt=scn.dt, n_steps=40, chunk_size=68)
    for k in KEYS:
        assert_close(tiled.metrics[k], whole.metrics[k], k)
    assert_close(tiled.x_final, whole.x_final, "x_final")
    assert np.unique(np.round(tiled.metrics["effort"], 6)).size == 136


@pytest.mark.parametrize("kind,mode", [("smc", "metrics"), ("sosmc", "trajectory")])
def test_a_shared_reference_table_gives_what_each_batch_tabulates(scn, plants, kind, mode):
    """A reference table made once (reference_table, as a study's chunks share it) gives every batch what that
    batch computes with its own table, to rounding; a table made for other steps is refused in one line.

    Not to the bit: the two batches are two XLA programs (one tabulates inside its loop's program), and XLA
    fuses each program's arithmetic on its own, contracting a * b + c into one fused multiply-add where a
    fusion holds both. One effort in five once differed in its last bit (2.3e-16)."""
    from sosmc.model.reference import reference_point
    from sosmc.sim.loop import reference_table

    ctrl = scn.controller(kind)
    veh, ref, x0 = scn.vehicle, scn.reference, scn.initial_state()
    record = mode == "trajectory"
    kw = dict(dt=scn.dt, n_steps=N_STEPS, mode=mode, record_every=10, chunk_size=2)
    table = reference_table(veh, ref, ctrl, x0, dt=scn.dt, n_steps=N_STEPS, record_every=10, record=record)
    rows = N_STEPS + 10 * record + 1
    assert table.rows == rows and table.points.eta.shape[0] == rows
    if kind == "sosmc":  # SOSMC's costate: x_d at the half steps too, as the reference gives it there
        t_mid = (np.arange(rows - 1) + 0.5) * scn.dt
        want = np.stack([np.asarray(reference_point(veh, ref, t).x) for t in t_mid[::37]])
        np.testing.assert_allclose(table.mid[::37], want, rtol=1e-14, atol=1e-14)
        smc_table = reference_table(veh, ref, scn.controller("smc"), x0, dt=scn.dt, n_steps=N_STEPS, record_every=10,
                                    record=record)
        assert smc_table.mid is None
        with pytest.raises(ConfigError, match="this loop reads .* apart and x_d at the half steps"):
            simulate_batch(veh, stack(plants), ref, ctrl, x0, table=smc_table, **kw)
    else:
        assert table.mid is None
    own = simulate_batch(veh, stack(plants), ref, ctrl, x0, **kw)
    shared = simulate_batch(veh, stack(plants), ref, ctrl, x0, table=table, **kw)
    rounding = lambda a, b, what: np.testing.assert_allclose(  # noqa: E731
        a, b, rtol=1e-14, atol=1e-14 * max(1.0, float(np.max(np.abs(b)))), err_msg=what)
    for k in KEYS:
        rounding(shared.metrics[k], own.metrics[k], k)
    rounding(shared.x_final, own.x_final, "x_final")
    short = reference_table(veh, ref, ctrl, x0, dt=scn.dt, n_steps=N_STEPS - 10, record_every=10, record=record)
    with pytest.raises(ConfigError, match="reference table has .* rows .* apart.*; this loop reads"):
        simulate_batch(veh, stack(plants), ref, ctrl, x0, table=short, **kw)
    other_dt = reference_table(veh, ref, ctrl, x0, dt=2 * scn.dt, n_steps=N_STEPS, record_every=10, record=record)
    assert other_dt.rows == rows  # as many rows, at other times: refused too
    with pytest.raises(ConfigError, match="reference table has .* rows .* apart.*; this loop reads"):
        simulate_batch(veh, stack(plants), ref, ctrl, x0, table=other_dt, **kw)
    with pytest.raises(ConfigError, match="needs the reference, controller and x0 shared"):
        simulate_batch(veh, stack(plants), ref, ctrl, jax.numpy.stack([x0] * 5), batched=("unc", "x0"), table=table,
                       **kw)


@pytest.mark.parametrize("kernel", ["jax", pytest.param("native", marks=pytest.mark.skipif(
    __import__("sosmc.sim.native", fromlist=["compiler"]).compiler() is None, reason="no C compiler"))])
def test_each_runs_own_streams_give_what_one_run_with_that_key_gives(kernel):
    """``streams``: run i draws the shared conditions' current and sensor noise from its key (keyed), whichever
    loop runs the batch (both with the rest of the conditions shared)."""
    import tomllib
    from pathlib import Path

    from realism_tables import REALISM
    from sosmc.io.scenarios import scenario_from_dict
    from sosmc.sim.batch import keyed

    path = Path(sosmc.__file__).parent / "scenarios" / "heading.toml"
    scn = scenario_from_dict(tomllib.loads(path.read_text() + REALISM), base=path.parent)
    cond = scn.conditions()
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(9), i))(np.arange(8))
    res = scenario_batch(scn, "smc", conditions=cond, streams=keys, t_final=0.3, kernel=kernel)
    efforts = set()
    for i in (0, 5):
        one = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("smc"),
                          scn.initial_state(), dt=scn.dt, n_steps=30, record=False, conditions=keyed(cond, keys[i]))
        for k in KEYS:
            assert_close(res.metrics[k][i], one.metrics[k], f"run {i} {k}")
        assert_close(res.x_final[i], one.x_final, f"run {i} x_final")
        efforts.add(float(res.metrics["effort"][i]))
    assert len(efforts) == 2  # the runs' streams differ
    with pytest.raises(ConfigError, match="raw PRNG keys"):
        scenario_batch(scn, "smc", conditions=cond, streams=np.zeros((8, 3)), t_final=0.3)
    with pytest.raises(ConfigError, match="names 'streams' but none"):
        simulate_batch(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("smc"),
                       scn.initial_state(), dt=scn.dt, n_steps=3, conditions=cond, batched=("streams",))
