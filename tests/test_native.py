"""The compiled loop (sosmc.sim.native) is the JAX loop it is generated from, to rounding.

Two kinds of check: small loops that exercise one translation rule each against ``jax.vmap`` of the
same function (indices clamped as XLA clamps them, NaN propagation, scatters, conds, long inner
scans), and the package's own batched closed loops against ``kernel="jax"``. Every comparison is to
1e-12 of the quantity's scale; the rest of the suite runs the JAX loop (tests/conftest.py), so this
file is where the two meet.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sosmc
from sosmc.errors import ConfigError
from sosmc.model import elementary
from sosmc.model.plant import draw_random
from sosmc.io.uncertainty import random_bounds
from sosmc.sim import native
from sosmc.sim.batch import scenario_batch, simulate_batch

pytestmark = pytest.mark.skipif(native.compiler() is None, reason="no C compiler: the compiled loop is not built")

TOL = 1e-12


def assert_close(got, want, tol=TOL):
    """Leaf by leaf: the same shapes, NaN in the same places, and |got - want| <= tol * max(1, max |want|)."""
    gl, wl = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)
    assert len(gl) == len(wl)
    for g, w in zip(gl, wl):
        g, w = np.asarray(g, dtype=float), np.asarray(w, dtype=float)
        assert g.shape == w.shape
        np.testing.assert_array_equal(np.isnan(g), np.isnan(w))
        finite = np.isfinite(w)
        np.testing.assert_array_equal(g[np.isinf(w)], w[np.isinf(w)])
        if finite.any():
            scale = max(1.0, float(np.abs(w[finite]).max()))
            assert float(np.abs(g[finite] - w[finite]).max()) <= tol * scale


def both(step, *args, axes=None, n=30):
    """A loop of n steps ``c = step(c, k, *args)`` from c = args[0]: (compiled, JAX), batched over ``axes``."""
    axes = axes or (0,) + (None,) * (len(args) - 1)

    def one(veh, *a):
        c, _ = jax.lax.scan(lambda c, k: (step(c, k, *a[1:]), None), a[0], jnp.arange(n))
        return c

    fn = native.loop_function(one, None, list(args), axes)
    return fn(None, *args), jax.vmap(lambda *a: one(None, *a), in_axes=axes)(*args)


X = jnp.linspace(0.1, 0.9, 5 * 3).reshape(5, 3)  # 5 runs of a 3-vector


# --------------------------------------------------------------------------- translation rules
def test_inner_scans_unrolled_and_as_loops_with_outputs_that_are_the_carry():
    def step(c, k):
        short, ys4 = jax.lax.scan(lambda s, x: (0.5 * s + x, s), c[0], 0.1 * c)  # 3 steps: unrolled
        long_, ys = jax.lax.scan(lambda s, x: (0.9 * s + x, s), c[1], jnp.arange(20.0) * 1e-2)  # a C loop
        back, yb = jax.lax.scan(lambda s, x: (0.8 * s - x, s * x), c[2], jnp.arange(12.0) * 1e-2, reverse=True)
        return 0.5 * c + 0.01 * (short + ys4[1] + long_ + ys[7] + ys.sum() + back + yb[0] + yb[-1])

    assert_close(*both(step, X))


def test_indices_from_the_step_clamp_as_xla_does():
    table = jnp.arange(40.0 * 3).reshape(40, 3) / 7.0

    def step(c, k, tab):
        ahead = tab[k + 25]  # past the end from k = 15 on: dynamic_slice clamps to the last row
        back = jax.lax.dynamic_slice(tab, (k - 3, 0), (2, 3)).sum(0)  # before the start: clamped to row 0
        taken = jnp.take(tab, 2 * k, axis=0, mode="clip")
        return 0.5 * c + 1e-3 * (ahead + back + taken)

    assert_close(*both(step, X, table))
    per_run = jnp.stack([table * (i + 1) for i in range(5)])  # a table per run: read from the lanes
    assert_close(*both(step, X, per_run, axes=(0, 0)))


def test_scatter_sets_adds_and_drops_out_of_bounds_updates():
    def step(c, k):
        buf = jnp.zeros(6).at[k % 6].set(c[0]).at[(k + 1) % 6].add(c[1])
        buf = buf.at[k + 10].set(99.0, mode="drop")  # always out of bounds: dropped
        buf = buf.at[2].add(c[2])
        return 0.5 * c + 0.1 * buf[:3] + 0.01 * buf[3:]

    assert_close(*both(step, X))


def test_cond_switch_and_select_on_shared_and_per_run_predicates():
    """A shared predicate (the step number) becomes C if-blocks, only the branch taken running; a per-run one
    runs each branch that some run of the tile takes, and selects where they differ. A switch clamps its index, as lax.switch does."""
    def step(c, k):
        a = jax.lax.cond(k % 3 == 0, lambda: c * 0.9, lambda: c + 0.01)  # the same branch for every run
        b = jax.lax.cond(c[0] > 0.3, lambda: a * 0.5, lambda: a - 0.02)  # a branch per run: both, then select
        s = jax.lax.switch(k % 4, [lambda: b, lambda: -b, lambda: 2 * b, lambda: b * b])
        s = jax.lax.switch(k - 12, [lambda: s, lambda: s * 0.99, lambda: s + 0.003])  # clamped: <= 0, 1, >= 2
        i = (c[1] * 10.0).astype(jnp.int32) - 4  # per run, from -3 to 5: a two-way switch clamps it
        s = jax.lax.switch(i, [lambda: s * 0.98, lambda: s + 0.002])
        return jnp.where(s > 0.4, s * 0.7, jnp.sin(s)) * 0.9

    got, want = both(step, X)
    assert_close(got, want)
    fn = native.loop_function(lambda veh, c0: jax.lax.scan(lambda c, k: (step(c, k), None), c0, jnp.arange(30))[0],
                              None, [X], (0,))
    source = next(iter(fn.kernel._variants.values()))[0].source
    assert source.count("else {") == 3  # the last branch of each shared cond and switch
    assert source.count("v_any_eq(") == 5  # the per-run cond and switch: each branch if some run takes it (+ prelude)
    assert source.count("v_mini(v_maxi(") == 2  # lax.switch clamps its index, and so does its C; a cond (a bool) none


def test_nan_and_infinity_propagate_as_in_xla():
    start = X.at[2, 1].set(jnp.nan).at[4, 0].set(jnp.inf)

    def step(c, k):
        m = jnp.maximum(c, 0.2) + jnp.minimum(c[::-1], 0.6)
        return jnp.where(jnp.isfinite(c), 0.5 * m, c) + 1e-3 * jnp.minimum(c[1], 1.0)  # min(NaN, 1) is NaN

    got, want = both(step, start)
    want_ = np.asarray(want)
    assert np.isnan(want_[2]).all() and np.isinf(want_[4, 0]) and np.isfinite(want_[[0, 1, 3]]).all()
    assert_close(got, want)


def test_a_known_zero_times_nan_is_zero_and_the_run_stays_not_finite():
    """The one departure from XLA (emit.fold_zero): a product with a zero known when the code is generated
    is not computed, so NaN x 0 is 0 there; the run's own NaN stays."""
    start = X.at[2, 1].set(jnp.nan)
    got, want = both(lambda c, k: 0.5 * c + 0.0 * jnp.minimum(c[1], 1.0), start)
    got, want = np.asarray(got), np.asarray(want)
    assert np.isnan(want[2]).all() and np.isnan(got[2]).tolist() == [False, True, False]
    np.testing.assert_array_equal(np.delete(got, 2, axis=0), np.delete(want, 2, axis=0))


def test_integers_bools_and_bit_patterns():
    def step(c, k):
        x, count, flag = c
        kk = jnp.round(x * 3.0).astype(jnp.int64)
        two_k = jax.lax.bitcast_convert_type((kk + 1023) << 52, jnp.float64)  # 2**kk, as elementary.tanh builds it
        flag = flag | (x[0] < 0.4)  # x decays: the runs cross 0.4 at steps of their own
        count = jnp.where(flag & (count < 0), k + 1, count)
        return (0.97 * x + 1e-3 * two_k, count, flag)

    init = (X, -jnp.ones(5, dtype=jnp.int64), jnp.zeros(5, dtype=bool))
    got, want = both(step, init)
    assert_close(got, want)
    steps = np.asarray(want[1])
    assert len(set(steps[steps > 1])) >= 2  # runs raised the flag at different steps


def test_random_keys_bits_and_normal_draws_are_jaxs():
    """Threefry keys folded with the step, uint32 and uint64 bits (equal to the bit) and the package's normal
    draws (sensor noise, a wandering current) from them, per-run keys."""
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(9))

    def step(c, k):
        key, bits, wide, x = c
        kk = jax.random.fold_in(key, k)
        b64 = jax.random.bits(kk, (2,), jnp.uint64)
        return (kk, bits ^ jax.random.bits(kk, (3,), jnp.uint32), wide ^ b64 ^ (b64 << 3),
                x + elementary.normal(kk, (4,)).sum())

    init = (keys, jnp.zeros((9, 3), jnp.uint32), jnp.zeros((9, 2), jnp.uint64), jnp.zeros(9))
    got, want = both(step, init, n=20)
    for g, w in zip(got[:3], want[:3]):
        assert np.asarray(g).dtype == np.asarray(w).dtype
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert_close(got[3], want[3], tol=1e-14)


def test_lookups_at_indices_of_each_runs_own_state():
    """A table interpolated at a run's own value (a thruster's power curve: searchsorted in IEEE total order,
    uint32 halving, slices at per-run starts) and rows taken by a per-run index, clamped as XLA clamps them."""
    xp = jnp.array([-3.0, -1.0, -0.0, 0.5, 2.0, 4.0])
    fp = jnp.array([9.0, 1.0, 0.0, 0.25, 4.0, 16.0])
    rows = jnp.arange(12.0).reshape(4, 3)

    def step(c, k):
        x, acc = c
        i = jnp.round(x * 2.0).astype(jnp.int64)
        picked = jnp.take(rows, i, axis=0, mode="clip") + jax.lax.dynamic_slice(rows[:, 0], (i,), (2,)).sum()
        return (x * 1.07 - 0.05, acc + jnp.interp(x, xp, fp) + picked.sum())

    x0 = jnp.linspace(-4.0, 5.0, 11)
    assert_close(*both(step, (x0, jnp.zeros(11)), n=12))


def test_conversions_shifts_and_bool_tables_as_xla_has_them():
    """Float to int saturates (NaN to 0), uint32 to int32 wraps, a logical right shift of a negative int shifts
    its bits, and a shared bool table read at per-run indices gives the runs' own truth values."""
    flags = jnp.array([True, False, False, True, False])
    big = jnp.array([1e300, -1e300, jnp.nan, 3.7, -2.5, 2.0**63, 4e9])

    def step(c, k):
        x, acc = c
        i = jnp.clip(jnp.round(x * 4.0).astype(jnp.int64), 0, 4)
        pick = jnp.take(flags, i, mode="clip")
        ints = (big * (1.0 + 0.0 * x)).astype(jnp.int64).astype(float) * 2.0**-40 + (big * x).astype(jnp.int32)
        wrapped = (jnp.uint32(3_000_000_000) + k.astype(jnp.uint32)).astype(jnp.int32)
        logical = jax.lax.shift_right_logical(jnp.int64(-8), jnp.int64(1)).astype(float) * 2.0**-50
        return (x * 0.93 + 0.02, acc + jnp.where(pick, 1.0, -0.5) + 1e-6 * (ints.sum() + wrapped + logical))

    x0 = jnp.linspace(0.05, 0.95, 6)
    got, want = both(step, (x0, jnp.zeros(6)), n=15)
    assert_close(got, want)


def test_an_unsigned_division_by_a_value_that_may_be_zero_is_refused():
    def step(c, k):
        return c + (jnp.uint32(7) // (k % 3).astype(jnp.uint32)).astype(jnp.float64)

    with pytest.raises(native.Unavailable, match="may be 0"):
        both(step, X)


def test_the_package_elementary_functions_over_wide_ranges():
    x = jnp.concatenate([jnp.linspace(-40.0, 40.0, 61), jnp.array([1e5, -3e5, 22.5, -0.6, 0.62])])

    def step(c, k):
        return (elementary.sin(c * 1.01) + elementary.cos(c) * 0.5 + elementary.tanh(c) + elementary.tan(0.3 * c)
                + elementary.wrapped_abs(c)) * 0.3 + c

    assert_close(*both(step, x.reshape(-1, 1), n=5), tol=1e-13)


def test_tanh_runs_its_far_branch_only_in_tiles_that_need_it_marked_rare_to_the_compiler():
    """elementary.tanh branches per tile of runs: tiles whose runs are all near zero, all far, and mixed give the
    JAX loop's values, and the far branch (``rare_*``) is the one the C tells the compiler to expect seldom."""
    near, far = jnp.linspace(-0.6, 0.6, 8), jnp.linspace(0.7, 9.0, 8)
    x = jnp.concatenate([near, far, jnp.where(jnp.arange(8) % 2 == 0, near, -far)]).reshape(-1, 1)

    def step(c, k):
        a, b = elementary.tanh_each(c[0] * 0.97, c[0] * 0.5)
        return jnp.stack([elementary.tanh(c[0]) + 0.1 * a + 0.01 * b])

    got, want = both(step, x, n=4)
    assert_close(got, want, tol=1e-15)  # the near-zero form is 4e-9 to 5e-3 off at these far x
    fn = native.loop_function(lambda veh, c0: jax.lax.scan(lambda c, k: (step(c, k), None), c0, jnp.arange(4))[0],
                              None, [x], (0,))
    source = next(iter(fn.kernel._variants.values()))[0].source
    assert source.count("__builtin_expect(v_any_eq(") == 2  # tanh and tanh_each: the far branch each


@pytest.mark.parametrize("runs", [1, 7, 9])
def test_any_number_of_runs_fills_the_last_tile(runs):
    x = jnp.linspace(0.1, 0.9, runs * 3).reshape(runs, 3)
    assert_close(*both(lambda c, k: 0.9 * c + 0.01 * jnp.cos(c[::-1]), x))


def test_the_kernel_follows_the_zeros_of_a_shared_matrix_when_they_move():
    """Specialised on a shared matrix's exact zeros (no products with them), the kernel given the same shapes
    with zeros elsewhere builds the variant for those: every call equals the JAX loop. A NaN times such a
    zero is 0, not NaN (emit.fold_zero), but a run whose state is not finite stays so."""
    diagonal = jnp.diag(jnp.array([0.5, -0.6, 0.7]))
    coupled = diagonal.at[0, 2].set(0.3)

    def one(veh, c0, A):
        c, _ = jax.lax.scan(lambda c, k: (0.9 * c + 0.05 * (A @ jnp.cos(c)), None), c0, jnp.arange(30))
        return c

    fn = native.loop_function(one, None, [X, diagonal], (0, None))
    for A in (diagonal, coupled, diagonal):
        assert_close(fn(None, X, A), jax.vmap(lambda c: one(None, c, A))(X))
    got = np.asarray(fn(None, X.at[1, 2].set(jnp.nan), diagonal))
    assert np.isnan(got[1, 2]) and np.isfinite(np.delete(got, 1, axis=0)).all()
    built = [p.stats["statements"] for p, _ in fn.kernel._variants.values()]
    assert len(built) == 2 and built[0] < built[1], built  # the diagonal's variant computes fewer products


def test_a_loop_it_cannot_translate_is_refused_with_the_reason():
    def step(c, k):
        return jax.lax.while_loop(lambda s: s[0] < 0.95, lambda s: s * 1.1, c)

    with pytest.raises(native.Unavailable, match="while"):
        both(step, X)


# --------------------------------------------------------------------------- the package's closed loops
@pytest.fixture(scope="module")
def lawnmower():
    return sosmc.load_scenario("lawnmower_25x15")


def plants(runs: int):
    keys = jnp.arange(runs)
    return jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(3), i), random_bounds()))(keys)


@pytest.mark.parametrize("controller", ["smc", "sosmc", "pid"])
def test_batched_closed_loops_equal_the_jax_loop(lawnmower, controller):
    kw = dict(uncertainties=plants(11), t_final=1.0)
    got = scenario_batch(lawnmower, controller, kernel="native", **kw)
    want = scenario_batch(lawnmower, controller, kernel="jax", **kw)
    assert_close((got.metrics, got.x_final, got.fail_step), (want.metrics, want.x_final, want.fail_step))
    np.testing.assert_array_equal(got.failed, want.failed)


@pytest.mark.parametrize("controller, every", [("smc", 1), ("sosmc", 5), ("pid", 2)])
def test_recorded_trajectories_equal_the_jax_loops(lawnmower, controller, every):
    """Every ``every``-th step of each run, written by the compiled loop straight into its output, and the last
    instant's record (the frozen steps after the end)."""
    kw = dict(uncertainties=plants(11), t_final=1.0, mode="trajectory", record_every=every)
    got = scenario_batch(lawnmower, controller, kernel="native", **kw)
    want = scenario_batch(lawnmower, controller, kernel="jax", **kw)
    assert got.records["x"].shape == (11, round(1.0 / lawnmower.dt) // every + 1, 2 * lawnmower.vehicle.n_free)
    assert sorted(got.records) == sorted(want.records)
    assert_close((got.records, got.metrics, got.x_final), (want.records, want.metrics, want.x_final))


def test_recorded_trajectories_with_thrusters_a_current_and_sensors_equal_the_jax_loops(tmp_path):
    from realism_tables import REALISM

    (tmp_path / "noisy.toml").write_text(sosmc.load_scenario("lawnmower_25x15").to_toml() + REALISM)
    scn = sosmc.load_scenario(str(tmp_path / "noisy.toml")).replace(actuation="thrusters")
    streams = jax.vmap(jax.random.PRNGKey)(jnp.arange(9))  # each run its own current and noise
    kw = dict(uncertainties=plants(9), t_final=0.5, mode="trajectory", record_every=2, conditions=scn.conditions(),
              streams=streams)
    got = scenario_batch(scn, "sosmc", kernel="native", **kw)
    want = scenario_batch(scn, "sosmc", kernel="jax", **kw)
    assert {"thrust", "power", "current", "measured"} <= set(want.records)
    assert sorted(got.records) == sorted(want.records)
    assert_close((got.records, got.metrics, got.x_final), (want.records, want.metrics, want.x_final))


def test_per_run_reference_gains_and_start_equal_the_jax_loop(lawnmower):
    runs = 6
    params = np.asarray(lawnmower.reference.params)[None] * np.linspace(0.9, 1.1, runs)[:, None]
    lam = np.asarray(lawnmower.controller("smc").lam)[None] * np.linspace(0.8, 1.2, runs)[:, None]
    x0 = np.tile(np.asarray(lawnmower.initial_state()), (runs, 1))
    x0[:, 0] += np.linspace(0.0, 0.3, runs)
    kw = dict(reference_params=params, gains={"lam": lam}, x0=x0, t_final=0.5)
    got = scenario_batch(lawnmower, "smc", kernel="native", **kw)
    want = scenario_batch(lawnmower, "smc", kernel="jax", **kw)
    assert_close((got.metrics, got.x_final), (want.metrics, want.x_final))


def test_diverging_runs_fail_at_the_same_step(lawnmower):
    runs = 5
    x0 = np.tile(np.asarray(lawnmower.initial_state()), (runs, 1))
    n = lawnmower.vehicle.n_free
    theta = n + lawnmower.vehicle.free.index(4)
    x0[:2, theta] = np.radians(88.9)  # two runs start next to the pitch limit, pitching up
    x0[:2, lawnmower.vehicle.free.index(4)] = 1.0
    got = scenario_batch(lawnmower, "smc", x0=x0, t_final=0.5, kernel="native")
    want = scenario_batch(lawnmower, "smc", x0=x0, t_final=0.5, kernel="jax")
    assert want.failed[:2].all() and not want.failed[2:].any()
    np.testing.assert_array_equal(got.failed, want.failed)
    np.testing.assert_array_equal(got.fail_step, want.fail_step)
    assert_close((got.metrics, got.x_final), (want.metrics, want.x_final))


def test_auto_falls_back_to_jax_and_native_names_the_reason(lawnmower, monkeypatch):
    import sosmc.sim.batch as batch

    monkeypatch.setenv("SOSMC_NATIVE", "1")
    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)
    monkeypatch.setattr(batch, "NATIVE_MIN_RUNS", 1)
    kw = dict(uncertainties=plants(4), t_final=0.3)
    want = scenario_batch(lawnmower, "smc", kernel="jax", **kw)

    def unavailable(*a, **k):
        raise native.Unavailable("no C compiler found (set CC, or install gcc or clang)")

    monkeypatch.setattr(native, "loop_function", unavailable)
    got = scenario_batch(lawnmower, "smc", kernel="auto", **kw)
    assert_close(got.metrics, want.metrics, tol=0.0)  # the JAX loop itself
    with pytest.raises(ConfigError, match=r"no C compiler.*kernel='jax'"):
        scenario_batch(lawnmower, "smc", kernel="native", **kw)


def test_without_a_compiler_the_loop_is_unavailable(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(native.Unavailable, match="no C compiler"):
        both(lambda c, k: c * 0.5, X)


def test_kernel_choices_are_validated(lawnmower):
    kw = dict(uncertainties=plants(2), t_final=0.1)
    with pytest.raises(ConfigError, match="unknown kernel 'fast'"):
        scenario_batch(lawnmower, "smc", kernel="fast", **kw)


def test_simulate_batch_uses_the_compiled_loop_when_enabled(lawnmower, monkeypatch):
    """``auto`` takes the compiled loop when SOSMC_NATIVE allows it (the suite's default is 0, the JAX loop) and
    the batch is large enough to repay building it."""
    import sosmc.sim.batch as batch

    monkeypatch.setenv("SOSMC_NATIVE", "1")
    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 90)  # 3 runs x 30 steps
    monkeypatch.setattr(batch, "NATIVE_MIN_RUNS", 1)
    calls = []
    real = native.loop_function

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(native, "loop_function", spy)
    veh, unc = lawnmower.vehicle, plants(3)
    args = (veh, unc, lawnmower.reference, lawnmower.controller("smc"), lawnmower.initial_state())
    got = simulate_batch(*args, dt=lawnmower.dt, n_steps=30)
    assert calls
    monkeypatch.setenv("SOSMC_NATIVE", "0")
    want = simulate_batch(*args, dt=lawnmower.dt, n_steps=30)
    assert len(calls) == 1
    assert_close(got.metrics, want.metrics)
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    simulate_batch(*args, dt=lawnmower.dt, n_steps=29)  # 87 vehicle-steps: below the threshold, the JAX loop
    assert len(calls) == 1
    series = 3 * batch.series_bytes(veh.n_free, veh.B.shape[1], 30)  # 3 runs' records
    monkeypatch.setattr(batch, "NATIVE_MAX_SERIES", series)
    got = simulate_batch(*args, dt=lawnmower.dt, n_steps=30, mode="trajectory")
    assert len(calls) == 2  # recorded in the compiled loop
    monkeypatch.setattr(batch, "NATIVE_MAX_SERIES", series - 1)
    want = simulate_batch(*args, dt=lawnmower.dt, n_steps=30, mode="trajectory")
    assert len(calls) == 2  # too many bytes of records: the JAX loop
    assert_close(got.records, want.records)


@pytest.mark.parametrize("realism", [False, True])
def test_a_monte_carlo_chunk_has_the_same_rows_either_way(monkeypatch, tmp_path, realism):
    """Also with a wandering current, noisy sensors and the thrusters' energy metered: their draws (threefry,
    normal deviates) and lookups (the allocation over the active thrusters, the power curves) run in the C loop."""
    import sosmc.sim.batch as batch
    from sosmc.studies.montecarlo.draws import run_chunk
    from sosmc.studies.montecarlo.spec import StudySpec

    from realism_tables import REALISM

    scenario = "lawnmower_25x15"
    if realism:
        scenario = str(tmp_path / "noisy.toml")
        (tmp_path / "noisy.toml").write_text(sosmc.load_scenario("lawnmower_25x15").to_toml() + REALISM)
    spec = StudySpec(scenario=scenario, runs=11, chunk_size=11, t_final=1.0).to_dict()
    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)
    monkeypatch.setattr(batch, "NATIVE_MIN_RUNS", 1)
    built, real = [], native.loop_function

    def spy(*a, **k):
        try:
            fn = real(*a, **k)
        except native.Unavailable as exc:  # the JAX loop would run instead, and the rows would be equal trivially
            built.append(str(exc))
            raise
        built.append(fn)
        return fn

    monkeypatch.setattr(native, "loop_function", spy)
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    got = run_chunk(spec, 0)
    assert built and all(callable(b) and native.ready(b) is None for b in built), built  # translated and compiled
    monkeypatch.setenv("SOSMC_NATIVE", "0")
    want = run_chunk(spec, 0)
    assert list(got.columns) == list(want.columns)
    for col in want.columns:
        assert_close(got[col].to_numpy(dtype=float), want[col].to_numpy(dtype=float))


def test_rounding_keeps_the_sign_of_zero_and_leaves_large_values():
    x = jnp.array([-0.3, -0.0, 0.0, 0.5, 1.5, 2.5, -2.5, -0.7, 2.0**52 + 1.0, -(2.0**53), 3e300, 0.49999999999999994])

    def step(c, k):
        return c * 0.0 + 1.0 / jnp.round(x) + jnp.floor(x)  # 1 / round(-0.3) is -inf, 1 / round(0.5) is +inf

    got, want = both(step, jnp.zeros((2, x.size)), n=1)
    assert np.isneginf(np.asarray(want)[:, 0]).all() and np.isposinf(np.asarray(want)[:, 3]).all()
    assert_close(got, want, tol=0.0)


def test_a_generator_failure_falls_back_instead_of_failing_the_run(monkeypatch):
    def broken(*a, **k):
        raise IndexError("a rule that does not fit")

    monkeypatch.setattr(native, "scan_program", broken)
    with pytest.raises(native.Unavailable, match=r"could not be translated \(IndexError"):
        both(lambda c, k: c * 0.25, X)


def test_tiles_shared_out_to_threads_give_the_same_runs(monkeypatch):
    x = jnp.linspace(0.1, 0.9, 37 * 3).reshape(37, 3)  # 5 tiles of 8 lanes, the last one padded

    def step(c, k):
        return 0.9 * c + 0.01 * jnp.sin(c[::-1] * (k + 1.0))

    monkeypatch.setenv("SOSMC_NATIVE_THREADS", "1")
    one_thread, want = both(step, x)
    monkeypatch.setenv("SOSMC_NATIVE_THREADS", "3")
    assert native.threads() == 3
    got, _ = both(step, x)
    assert_close(got, one_thread, tol=0.0)
    assert_close(got, want)


def test_a_chunk_counts_its_compile_time_once(monkeypatch):
    """The kernel's build is compile time of the chunk (the study's estimate subtracts it), counted once."""
    import sosmc.sim.batch as batch
    from sosmc.studies.montecarlo.cluster import timed_chunk
    from sosmc.studies.montecarlo.spec import StudySpec

    spec = StudySpec(scenario="lawnmower_25x15", runs=11, chunk_size=11, t_final=0.7).to_dict()
    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    _, wall, compile_s, _ = timed_chunk(spec, 0)
    assert 0.0 < compile_s < wall


def test_chunked_batches_equal_one_chunk(lawnmower):
    """Chunks of 4 (the last one padded) run the kernel built for the batch's per-run shapes."""
    kw = dict(uncertainties=plants(11), t_final=1.0, kernel="native")
    whole = scenario_batch(lawnmower, "smc", **kw)
    chunked = scenario_batch(lawnmower, "smc", chunk_size=4, **kw)
    assert_close((chunked.metrics, chunked.x_final), (whole.metrics, whole.x_final), tol=0.0)


def test_a_compiler_error_falls_back_to_jax_though_the_build_ran_in_the_background(lawnmower, monkeypatch):
    """The C compiler runs in the background from the trace on; when it refuses the kernel, ``auto`` runs the batch
    in JAX (and that configuration from then on) and ``native`` names the compiler's message."""
    import sosmc.sim.batch as batch

    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)
    monkeypatch.setattr(batch, "NATIVE_MIN_RUNS", 1)
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    monkeypatch.setattr(native, "_CACHE", {})
    calls = []

    def refused(source, entry):
        calls.append(entry)
        raise native.BuildError("cc failed on the generated kernel: error: something it did not like")

    monkeypatch.setattr(native, "build", refused)
    kw = dict(uncertainties=plants(4), t_final=0.3)
    want = scenario_batch(lawnmower, "smc", kernel="jax", **kw)
    got = scenario_batch(lawnmower, "smc", kernel="auto", **kw)
    assert_close(got.metrics, want.metrics, tol=0.0)  # the JAX loop itself
    assert calls == [native.ENTRY]
    again = scenario_batch(lawnmower, "smc", kernel="auto", **kw)  # known to fail: no second build
    assert_close(again.metrics, want.metrics, tol=0.0)
    assert calls == [native.ENTRY]
    monkeypatch.setattr(native, "_CACHE", {})
    with pytest.raises(ConfigError, match=r"cc failed on the generated kernel: error: something.*kernel='jax'"):
        scenario_batch(lawnmower, "smc", kernel="native", **kw)


@pytest.mark.parametrize("given", ["arrays", "shapes"])
def test_a_prepared_batch_is_built_once_and_runs_as_the_unprepared_one(lawnmower, monkeypatch, given):
    """``prepare=True`` traces the loop and starts its build, returning nothing, from the batched inputs or their
    shapes alone (a study prepares before it draws its plants); the run that follows uses that kernel (no
    second build) and gives what the JAX loop gives."""
    monkeypatch.setattr(native, "_CACHE", {})
    built, real = [], native.build

    def counting(source, entry):
        built.append(entry)
        return real(source, entry)

    monkeypatch.setattr(native, "build", counting)
    kw = dict(uncertainties=plants(4), t_final=0.3)
    shape_of = lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype)  # noqa: E731
    shapes = dict(kw, uncertainties=jax.tree_util.tree_map(shape_of, kw["uncertainties"])) if given == "shapes" else kw
    assert scenario_batch(lawnmower, "sosmc", kernel="native", prepare=True, **shapes) is None
    (prepared,) = [fn for fn in native._CACHE.values() if callable(fn)]
    assert native.ready(prepared) is None  # the build runs in the background: wait for it, then count
    assert built == [native.ENTRY]
    got = scenario_batch(lawnmower, "sosmc", kernel="native", **kw)
    assert built == [native.ENTRY]
    want = scenario_batch(lawnmower, "sosmc", kernel="jax", **kw)
    assert_close((got.metrics, got.x_final), (want.metrics, want.x_final))
