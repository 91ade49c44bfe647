"""The realism layer states its physics (docs/realism.md): allocation, saturation, lag, power, the current
on the relative velocity, the Gauss-Markov process, reproducibility, and the ideal path left unchanged."""

import json
import math
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

import sosmc
from sosmc._jax import jnp
from sosmc.control.protocol import Output
from sosmc.io.conditions import CurrentSpec, SensorSpec
from sosmc.io.scenarios import load_scenario
from sosmc.io.uncertainty import named_uncertainty
from sosmc.io.vehicles import read_vehicle, vehicle_and_thrusters
from sosmc.model import _components as C
from sosmc.model.current import Current, gauss_markov_start, gauss_markov_step
from sosmc.model.plant import plant_derivative
from sosmc.model.thrusters import (TABLED, Thrusters, _subset_pinv, _weighted_pinv, allocate, configuration_matrix,
                                   momentum_power_coeff, power, prepare_thrusters, thrust_rate)
from sosmc.sim.conditions import Conditions
from sosmc.sim.loop import closed_loop
from sosmc.studies.run import plan

DATA = Path(__file__).parent / "data"
PRESET = Path(sosmc.__file__).parent / "presets" / "auv150.toml"


@pytest.fixture(scope="module")
def auv():
    return read_vehicle("auv150")


def _random_layout(rng, p=8):
    """p thrusters at random positions and directions, all six DOFs free (full rank with probability 1)."""
    r = rng.uniform(-2.0, 2.0, (p, 3))
    d = rng.normal(size=(p, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = lambda v: jnp.asarray(np.asarray(v, dtype=float))  # noqa: E731
    ones = np.ones(p)
    thr = Thrusters(T=a(configuration_matrix(r, d)), forward=a(100 * ones), reverse=a(50 * ones),
                    time_constant=a(0.2 * ones), rate_limit=a(np.inf * ones), weight=a(rng.uniform(0.5, 2.0, p)),
                    power_coeff=a(ones), curve_thrust=a(np.tile([-50.0, 100.0], (p, 1))),
                    curve_power=a(np.zeros((p, 2))), tabulated=jnp.zeros(p, bool), hotel=a(0.0), capacity=a(1.0),
                    names=tuple(f"T{i}" for i in range(p)), free=(0, 1, 2, 3, 4, 5))
    assert np.linalg.matrix_rank(np.asarray(thr.T)) == 6
    return prepare_thrusters(thr)


def _tr(thr):
    return np.asarray(thr.T)[list(thr.free), :]


def _inside(thr, rng, scale=0.9):
    """A random tau_r whose least-norm allocation stays inside the limits (scaled to ``scale`` of the nearest)."""
    tau = rng.normal(size=len(thr.free))
    u = np.asarray(thr.alloc) @ tau
    room = np.where(u > 0, np.asarray(thr.forward), np.asarray(thr.reverse)) / np.maximum(np.abs(u), 1e-300)
    return tau * scale * room.min()


# ---------------------------------------------------------------- allocation and saturation

def test_unsaturated_allocation_reproduces_the_commanded_force(auv):
    rng = np.random.default_rng(1)
    for thr in (auv[1], _random_layout(rng)):
        Tr = _tr(thr)
        W = np.asarray(thr.weight)
        null = np.linalg.svd(Tr)[2][Tr.shape[0]:]  # a basis of the null space of T_r
        for _ in range(20):
            tau = _inside(thr, rng)
            u, saturated = allocate(thr, jnp.asarray(tau))
            u = np.asarray(u)
            assert not bool(saturated)
            assert np.max(np.abs(Tr @ u - tau)) <= 1e-12 * max(1.0, np.max(np.abs(tau)))
            # least norm in the weight: no share of u along the null space, in the W inner product
            if null.size:
                assert np.max(np.abs(null @ (W * u))) <= 1e-9 * np.max(np.abs(W * u))


def test_an_unreachable_demand_is_flagged_and_the_commands_stay_within_the_limits(auv):
    """Whether a demand is reachable at all is decided independently (a linear program: some u within the
    limits with T_r u = tau); every unreachable demand must be flagged as saturated, and the commands stay
    within the limits. (Reachable demands the redistribution heuristic misses may be flagged too.)"""
    from scipy.optimize import linprog

    rng = np.random.default_rng(2)
    flagged = 0
    for thr in (auv[1], _random_layout(rng)):
        Tr = _tr(thr)
        lo, hi = -np.asarray(thr.reverse), np.asarray(thr.forward)
        for scale in (0.5, 1.0, 2.0, 1e6):
            for _ in range(10):
                tau = rng.normal(size=len(thr.free)) * scale * np.max(hi)
                u, saturated = allocate(thr, jnp.asarray(tau))
                u = np.asarray(u)
                assert np.all(u >= lo) and np.all(u <= hi)
                reachable = linprog(np.zeros(thr.count), A_eq=Tr, b_eq=tau, bounds=list(zip(lo, hi))).status == 0
                if not reachable:
                    assert bool(saturated), tau
                    flagged += 1
                elif not bool(saturated):
                    assert np.linalg.norm(Tr @ u - tau) <= 1e-9 * np.linalg.norm(tau)
    assert flagged > 10  # the unreachable case is exercised


def test_redistribution_delivers_what_one_saturated_thruster_leaves(auv):
    """Surge plus yaw: the least-norm split asks main_port beyond 120 N; the others can make up for it."""
    thr = auv[1]
    Tr = _tr(thr)
    tau = np.array([240.0, 0.0, 0.0, 0.0, 60.0])  # X, Y, Z, M, N on the free DOFs (roll locked)
    plain = np.asarray(thr.alloc) @ tau
    port = thr.names.index("main_port")
    over = (plain > np.asarray(thr.forward)) | (plain < -np.asarray(thr.reverse))
    assert over.tolist() == [i == port for i in range(thr.count)], plain  # exactly one thruster saturates
    clipped = np.clip(plain, -np.asarray(thr.reverse), np.asarray(thr.forward))
    u = np.asarray(allocate(thr, jnp.asarray(tau))[0])
    miss_clip = np.linalg.norm(Tr @ clipped - tau)
    miss = np.linalg.norm(Tr @ u - tau)
    assert miss_clip > 1.0
    assert miss < 1e-9 * np.linalg.norm(tau)  # feasible: the redistribution delivers all of it
    assert u[port] == pytest.approx(thr.forward[port])
    assert not bool(allocate(thr, jnp.asarray(tau))[1])  # delivered: not counted as saturated


def test_the_tabulated_allocations_over_every_subset_are_the_decomposed_ones(auv):
    """alloc_sets[m] is the weighted pseudo-inverse over the thrusters of subset m (bit i: thruster i), rank-deficient
    subsets (one or two thrusters) included; a layout of more than TABLED thrusters decomposes in the loop."""
    thr = auv[1]
    Tr, p = jnp.asarray(_tr(thr)), thr.count
    for m in range(2**p):
        active = jnp.asarray([(m >> i) & 1 == 1 for i in range(p)])
        want = np.asarray(_weighted_pinv(Tr, thr.weight, active))
        np.testing.assert_allclose(np.asarray(_subset_pinv(thr, Tr, active)), want, rtol=0, atol=1e-12 * np.abs(want).max())
        assert not np.asarray(thr.alloc_sets[m])[~np.asarray(active)].any()  # inactive thrusters get no share
    np.testing.assert_allclose(np.asarray(thr.alloc_sets[-1]), np.asarray(thr.alloc), rtol=1e-14, atol=0)
    big = _random_layout(np.random.default_rng(4), p=TABLED + 1)
    assert big.alloc_sets is None
    tau = _inside(big, np.random.default_rng(5), scale=3.0)  # beyond the limits: redistributed, decomposing
    u = np.asarray(allocate(big, jnp.asarray(tau))[0])
    assert (u <= np.asarray(big.forward) + 1e-9).all() and (u >= -np.asarray(big.reverse) - 1e-9).all()


def test_skipping_the_passes_that_fix_no_new_thruster_changes_no_command(auv):
    """allocate() runs a redistribution pass only while the last one fixed a new thruster at its limit (and none
    when no command is beyond one); every pass it skips would have left the commands as they were."""
    thr = auv[1]
    Tr = jnp.asarray(_tr(thr))
    lo, hi = -thr.reverse, thr.forward

    def every_pass(tau_r):
        u = thr.alloc @ tau_r
        fixed = (u > hi) | (u < lo)
        for _ in range(thr.count - 1):
            u_fixed = jnp.where(fixed, jnp.clip(u, lo, hi), 0.0)
            u = jnp.where(fixed, u_fixed, _weighted_pinv(Tr, thr.weight, ~fixed) @ (tau_r - Tr @ u_fixed))
            fixed = fixed | (u > hi) | (u < lo)
        return jnp.clip(u, lo, hi)

    rng = np.random.default_rng(8)
    taus = np.concatenate([[_inside(thr, rng, scale) for _ in range(40)] for scale in (0.5, 1.5, 3.0, 10.0)])
    got = np.asarray(jax.vmap(lambda t: allocate(thr, t)[0])(jnp.asarray(taus)))
    want = np.asarray(jax.vmap(every_pass)(jnp.asarray(taus)))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * float(np.abs(want).max()))
    at_limit = (want >= np.asarray(hi) - 1e-9) | (want <= np.asarray(lo) + 1e-9)
    assert 0.5 < at_limit.any(axis=1).mean() < 1.0  # most demands saturate some thruster, some none


def _shapes(jaxpr):
    """The shapes of every value a jaxpr computes, its inner jaxprs' (loops, branches, calls) included."""
    out = []
    for eqn in jaxpr.eqns:
        out += [tuple(v.aval.shape) for v in eqn.outvars if hasattr(v.aval, "shape")]
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's jaxpr, or a Jaxpr
                if hasattr(inner, "eqns"):
                    out += _shapes(inner)
    return out


def test_a_batch_of_allocations_keeps_one_copy_of_the_shared_subset_table(auv):
    """Batched over the demands, with the layout shared, the redistribution reads the one table of 2^p subset
    allocations: no value of the batched computation is a per-run copy of it (lax.cond under vmap broadcasts
    every operand of its branches to the batch, which made realism batches 1.6-1.7 x slower). The commands are
    each demand's own."""
    thr = auv[1]
    rng = np.random.default_rng(3)
    taus = jnp.asarray([_inside(thr, rng, 3.0) for _ in range(16)])
    batched = lambda t: jax.vmap(lambda tau: allocate(thr, tau))(t)  # noqa: E731
    table = tuple(thr.alloc_sets.shape)
    assert (16,) + table not in _shapes(jax.make_jaxpr(batched)(taus).jaxpr)
    u, saturated = batched(taus)
    for i in (0, 7, 15):
        one = allocate(thr, taus[i])
        np.testing.assert_array_equal(np.asarray(u[i]), np.asarray(one[0]))
        assert bool(saturated[i]) == bool(one[1])


@pytest.mark.parametrize("branching", [True, False], ids=["cpu", "accelerator"])
@pytest.mark.parametrize("pred", ["shared", "per run", "none of the runs"])
def test_the_models_cond_gives_lax_conds_values_and_derivatives_batched_or_not(pred, branching, monkeypatch):
    """sosmc.model.ops.cond equals lax.cond: one run; a batch with a shared or a per-run predicate (both branches
    taken in the batch, or none of its runs taking the first) with shared and batched operands; two nested
    batches; the reverse-mode derivative, also where the branch not taken has an infinite one (sqrt at 0);
    on the CPU and where the batch does not branch (an accelerator's form)."""
    from sosmc.model import elementary
    from sosmc.model.ops import cond

    monkeypatch.setattr(elementary, "branch_pays", lambda: branching)
    big = lambda x, a: (jnp.sin(x) * a, jnp.sqrt(jnp.maximum(x, 0.0)) + a.sum())  # noqa: E731
    small = lambda x, a: (x * x * a, x - a.sum())  # noqa: E731
    x = jnp.linspace(-1.0, 2.0, 6).at[1].set(0.0)  # at x = 0 sqrt's derivative is infinite; small is taken there
    a = jnp.array([0.5, -1.5])  # shared by the runs
    p = {"shared": jnp.asarray(False), "per run": x > 0.1, "none of the runs": x > 10.0}[pred]
    axes = (None if pred == "shared" else 0, 0)
    mine = lambda q, xi: cond(q, big, small, xi, a)  # noqa: E731
    ref = lambda q, xi: jax.lax.cond(q, big, small, xi, a)  # noqa: E731
    for q in (p, ~p) if pred == "shared" else (p,):
        for got, want in zip(jax.vmap(mine, axes)(q, x), jax.vmap(ref, axes)(q, x)):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    nested = lambda f: jax.vmap(jax.vmap(f, axes), (None if pred == "shared" else 0, 0))  # noqa: E731
    ps = p if pred == "shared" else jnp.stack([p, ~p])
    for got, want in zip(nested(mine)(ps, jnp.stack([x, -x])), nested(ref)(ps, jnp.stack([x, -x]))):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert bool(jnp.all(cond(jnp.asarray(False), big, small, x[2], a)[1] == small(x[2], a)[1]))
    loss = lambda f: lambda xs: jnp.sum(sum(jax.vmap(f, axes)(p, xs)[k].sum() for k in (0, 1)))  # noqa: E731
    g_mine, g_ref = jax.grad(loss(mine))(x), jax.grad(loss(ref))(x)
    assert bool(jnp.all(jnp.isfinite(g_mine)))  # big is never taken at x <= 0
    np.testing.assert_allclose(np.asarray(g_mine), np.asarray(g_ref), rtol=1e-15)
    one = lambda xi: cond(xi > 0.1, big, small, xi, a)[1]  # noqa: E731
    assert float(jax.grad(one)(0.0)) == 1.0  # small's slope; big's infinite one not taken


@pytest.mark.parametrize("branching", [True, False], ids=["cpu", "accelerator"])
@pytest.mark.parametrize("pred", ["shared", "per run"])
def test_the_models_cond_passes_what_its_branches_close_over_to_them(pred, branching, monkeypatch):
    """Branches closing over a value batched with the runs (a scale c per run, an offset j per run) give
    lax.cond's values in one batch and in two nested ones, and its derivative with respect to the closed-over c,
    batched and in one run (the closure used to end in a bare AssertionError, and under grad in an
    UnexpectedTracerError: the batching rule and the derivative rule see only the operands)."""
    from sosmc.model import elementary
    from sosmc.model.ops import cond

    monkeypatch.setattr(elementary, "branch_pays", lambda: branching)
    x = jnp.linspace(-1.0, 2.0, 6)
    c, j = 1.0 + 0.25 * x, jnp.arange(6)
    p = jnp.asarray(True) if pred == "shared" else x > 0.1
    qa = None if pred == "shared" else 0

    def run(branch):
        return lambda q, xi, ci, ji: branch(q, lambda y: jnp.sin(y) * ci + ji, lambda y: y * ci, xi)

    mine, ref = run(cond), run(jax.lax.cond)
    np.testing.assert_array_equal(np.asarray(jax.vmap(mine, (qa, 0, 0, 0))(p, x, c, j)),
                                  np.asarray(jax.vmap(ref, (qa, 0, 0, 0))(p, x, c, j)))
    nested = lambda f: jax.vmap(jax.vmap(f, (qa, 0, 0, 0)), (qa, 0, None, 0))  # noqa: E731
    ps = p if pred == "shared" else jnp.stack([p, ~p])
    np.testing.assert_array_equal(np.asarray(nested(mine)(ps, jnp.stack([x, -x]), c, jnp.stack([j, j + 1]))),
                                  np.asarray(nested(ref)(ps, jnp.stack([x, -x]), c, jnp.stack([j, j + 1]))))
    loss = lambda f: lambda cs: jnp.sum(jax.vmap(f, (qa, 0, 0, 0))(p, x, cs, j))  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.grad(loss(mine))(c)), np.asarray(jax.grad(loss(ref))(c)), rtol=1e-15)
    for q in (True, False):  # one run: the closure was an UnexpectedTracerError under grad
        slope = [float(jax.grad(lambda ci, f=f: f(jnp.asarray(q), 1.5, ci, 0))(2.0)) for f in (mine, ref)]
        assert slope[0] == slope[1] == pytest.approx(np.sin(1.5) if q else 1.5, rel=1e-15)

@pytest.fixture(scope="module")
def thruster_run():
    """Depth under SMC with thrusters, the first 2 s (the start-up saturates)."""
    return sosmc.simulate("depth", "smc", actuation="thrusters", t_final=2.0)


def test_closed_loop_thrusts_stay_within_their_limits(thruster_run):
    run = thruster_run
    thr = run.scenario.thrusters
    u = np.asarray(run.outcome.records["thrust"])
    fwd, rev = np.asarray(thr.forward), np.asarray(thr.reverse)
    assert np.all(u <= fwd) and np.all(u >= -rev)
    assert np.max(u / fwd) > 0.99  # the start-up does drive a thruster to its limit: the bound is tested
    assert run.metrics["saturated_share"] > 0


# ---------------------------------------------------------------- the lag and the rate limit

def _step_response(thr, command, h, n):
    def rk4(u, _):
        f = lambda v: thrust_rate(thr, v, command)  # noqa: E731
        k1 = f(u)
        k2 = f(u + 0.5 * h * k1)
        k3 = f(u + 0.5 * h * k2)
        k4 = f(u + h * k3)
        nxt = u + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return nxt, nxt

    _, us = jax.lax.scan(rk4, jnp.zeros(thr.count), None, length=n)
    return np.concatenate([np.zeros((1, thr.count)), np.asarray(us)])


def test_a_thruster_reaches_63_percent_at_its_time_constant(auv):
    thr = auv[1].replace(rate_limit=jnp.full(auv[1].count, jnp.inf))
    h = 1e-4
    tc = np.asarray(thr.time_constant)
    command = jnp.asarray(0.5 * np.asarray(thr.forward))
    us = _step_response(thr, command, h, int(round(tc.max() / h)))
    for i in range(thr.count):
        k = int(round(tc[i] / h))
        assert abs(k * h - tc[i]) < 1e-12
        assert us[k, i] / command[i] == pytest.approx(1 - math.exp(-1), abs=1e-9)


def test_the_rate_limit_caps_the_slope(auv):
    thr = auv[1]
    h = 1e-4
    rate = np.asarray(thr.rate_limit)
    command = jnp.asarray(2 * rate * np.asarray(thr.time_constant))  # the lag alone would start at 2 x the limit
    us = _step_response(thr, command, h, 2000)
    slope = np.diff(us, axis=0) / h
    assert np.all(slope <= rate * (1 + 1e-9))
    assert np.allclose(slope[0], rate, rtol=1e-12)  # at the start the limit, not the lag, sets the slope
    free = thr.replace(rate_limit=jnp.full(thr.count, jnp.inf))
    assert np.all(np.diff(_step_response(free, command, h, 1), axis=0)[0] / h > rate)  # the limit does bind


# ---------------------------------------------------------------- power and energy

def test_power_is_momentum_theory_at_a_hand_computed_point(auv):
    thr = auv[1]
    i = thr.names.index("main_port")  # D = 0.15 m, efficiency 0.45, rho = 1025 kg/m^3
    # A = pi 0.15^2 / 4 = 0.0176714587 m^2; sqrt(2 rho A) = sqrt(36.2264903) = 6.01884460 kg^(1/2) m^(-1/2);
    # P(100 N) = 100^1.5 / (0.45 * 6.01884460) = 1000 / 2.70848007 = 369.210766 W
    u = np.zeros(thr.count)
    u[i] = 100.0
    assert float(power(thr, jnp.asarray(u))[i]) == pytest.approx(369.210766, rel=1e-7)
    u[i] = -100.0  # astern: the same |T|^(3/2) law
    assert float(power(thr, jnp.asarray(u))[i]) == pytest.approx(369.210766, rel=1e-7)
    assert float(momentum_power_coeff(0.15, 0.45, 1025.0)) == pytest.approx(369.210766 / 1000, rel=1e-7)
    assert float(power(thr, jnp.zeros(thr.count))[i]) == 0.0


def test_a_tabulated_power_curve_is_interpolated():
    data = tomllib.loads(PRESET.read_text())
    data["thrusters"][0]["power_curve"] = [[-60.0, 300.0], [0.0, 10.0], [120.0, 610.0]]
    _, thr = vehicle_and_thrusters(data)
    assert bool(thr.tabulated[0]) and not bool(thr.tabulated[1])
    for t, p in [(60.0, 310.0), (-30.0, 155.0), (0.0, 10.0), (120.0, 610.0), (-60.0, 300.0), (90.0, 460.0)]:
        u = np.zeros(thr.count)
        u[0] = t
        assert float(power(thr, jnp.asarray(u))[0]) == pytest.approx(p, rel=1e-12)


def test_the_loop_energy_is_the_integral_of_the_recorded_power(thruster_run):
    run = thruster_run
    P = np.asarray(run.outcome.records["power"]).sum(axis=1)  # W, at t = 0, h, ..., N h
    h = run.dt
    assert len(P) == run.scenario.n_steps + 1
    trap = h * (P.sum() - 0.5 * (P[0] + P[-1]))  # J
    # the trapezoid's error bound (T / 12) h^2 max|P''|, P'' from the samples' second differences
    bound = run.t_final / 12 * np.max(np.abs(np.diff(P, 2)))
    loop = run.metrics["thruster_energy_Wh"] * 3600.0
    assert abs(loop - trap) <= bound
    assert bound < 0.01 * trap  # the bound is tight enough to tell a wrong energy (a factor, a unit)
    hotel = float(run.scenario.thrusters.hotel)
    assert run.metrics["energy_Wh"] == pytest.approx(run.metrics["thruster_energy_Wh"] + hotel * 2.0 / 3600,
                                                     rel=1e-12)


# ---------------------------------------------------------------- the current

@jax.tree_util.register_static
class Zero:
    """A controller that asks nothing (f = 0): the protocol's five members (sosmc.control.protocol)."""

    lookahead = None

    def init(self, veh, x0):
        return ()

    def output(self, veh, ctx, x, state):
        m, n = veh.B.shape[1], veh.n_free
        z = jnp.zeros(m)
        return Output(z, z, z, z, jnp.zeros(n), jnp.zeros(2 * n))

    def rate(self, veh, x, state, x_d):
        return None

    def update(self, veh, state, k, dt):
        return state


def test_a_neutral_vehicle_without_input_drifts_with_the_water(auv):
    veh = auv[0]
    assert float(veh.W) == float(veh.B_f) and float(veh.r_G[2]) > float(veh.r_B[2])  # neutral, G below B
    v_c = np.array([0.3, -0.2, 0.05])  # NED, m/s
    scn = load_scenario("depth")
    n = veh.n_free
    x0 = jnp.concatenate([veh.reduce(jnp.asarray([*v_c, 0, 0, 0])), jnp.zeros(n)])  # nu = nu_c at eta = 0
    h, steps = 0.01, 2000
    out = closed_loop(veh, named_uncertainty("none"), scn.reference, Zero(), x0, dt=h, n_steps=steps,
                      conditions=Conditions(current=Current.constant(v_c)))
    xs = np.asarray(out.records["x"])
    nu, eta = xs[:, :n], xs[:, n:]
    assert np.max(np.abs(nu - np.asarray(veh.reduce(jnp.asarray([*v_c, 0, 0, 0]))))) < 1e-12  # nu_r stays 0
    t = np.arange(len(xs)) * h
    pos = eta[:, :3]  # x, y, z are free
    assert np.max(np.abs(pos - np.outer(t, v_c))) < 1e-9
    assert t[-1] == pytest.approx(20.0)
    assert np.max(np.abs(eta[:, 3:])) < 1e-12  # no pitch or yaw


def _rotation(phi, theta, psi):
    """R(Theta), body to NED (zyx Euler angles)."""
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    return np.array([[cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st],
                     [sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf],
                     [-st, ct * sf, ct * cf]])


def test_a_turning_vehicle_moves_through_a_uniform_current_as_through_still_water():
    """Galilean invariance: in a constant uniform current the motion relative to the water is the still-water
    motion, nu(t) = nu_still(t) + R(Theta(t))' v_c and eta(t) = eta_still(t) + [v_c t; 0], also while the
    vehicle turns and pitches (where the term -M_A nu_c' = -M_A [nu_c1 x omega; 0] matters).

    On the AUV-150 with all six DOFs free: its locked roll holds phi = 0 although phi' = tan(theta) r when it
    pitches and turns, so its frame does not turn with omega and the invariance holds only approximately."""
    data = tomllib.loads(PRESET.read_text())
    data["actuation"] = {"inputs": ["X", "Y", "Z", "K", "M", "N"], "locked": []}
    veh, _ = vehicle_and_thrusters({k: v for k, v in data.items() if k not in ("thrusters", "power")})
    v_c = np.array([0.4, -0.3, 0.1])
    n = veh.n_free
    nu0 = np.array([0.6, 0.1, -0.05, 0.05, 0.08, 0.25])  # surging, rolling, pitching up and turning
    eta0 = np.array([0.0, 0.0, 5.0, 0.0, 0.1, 0.3])
    scn = load_scenario("depth")
    h, steps = 0.01, 1500

    def run(nu_start, cond):
        x0 = jnp.concatenate([veh.reduce(jnp.asarray(nu_start)), veh.reduce(jnp.asarray(eta0))])
        out = closed_loop(veh, named_uncertainty("none"), scn.reference, Zero(), x0, dt=h, n_steps=steps,
                          conditions=cond)
        xs = np.asarray(out.records["x"])
        nu, eta = np.zeros((len(xs), 6)), np.zeros((len(xs), 6))
        nu[:, list(veh.free)], eta[:, list(veh.free)] = xs[:, :n], xs[:, n:]
        return nu, eta

    nu_s, eta_s = run(nu0, None)
    nu_c0 = _rotation(*eta0[3:]).T @ v_c
    nu_w, eta_w = run(nu0 + np.r_[nu_c0, 0, 0, 0], Conditions(current=Current.constant(v_c)))
    t = np.arange(steps + 1) * h
    assert np.ptp(eta_s[:, 5]) > 1.0 and np.ptp(eta_s[:, 4]) > 0.02 and np.ptp(eta_s[:, 3]) > 0.01  # it turns
    assert np.max(np.abs(eta_w[:, 3:] - eta_s[:, 3:])) < 1e-9
    assert np.max(np.abs(eta_w[:, :3] - np.outer(t, v_c) - eta_s[:, :3])) < 1e-8
    rel = np.array([nu_w[k, :3] - _rotation(*eta_w[k, 3:]).T @ v_c for k in range(len(t))])
    assert np.max(np.abs(rel - nu_s[:, :3])) < 1e-9
    assert np.max(np.abs(nu_w[:, 3:] - nu_s[:, 3:])) < 1e-9


@pytest.mark.parametrize("u_c", [0.5, -0.4])
def test_damping_acts_on_the_relative_velocity(auv, u_c):
    """At rest in a surge current u_c the water drags the vehicle along: force d_u |u_c| u_c on it."""
    veh = auv[0]
    d_u = float(veh.d_quad[0])
    zero = [jnp.asarray(0.0)] * 6
    nu_c = [jnp.asarray(u_c)] + zero[1:]
    terms = C.nominal_terms(veh, zero, C.attitude(zero), nu_c=nu_c)  # n = C nu + D nu + g, subtracted from B f
    assert float(terms.n[0]) == pytest.approx(-d_u * abs(u_c) * u_c, rel=1e-12)
    assert all(abs(float(v)) < 1e-12 for v in terms.n[1:])
    # through the plant: M nu' = d_u |u_c| u_c in surge at nu = 0, eta = 0
    x = jnp.zeros(2 * veh.n_free)
    acc = np.asarray(plant_derivative(veh, named_uncertainty("none"), 0.0, x, jnp.zeros(veh.B.shape[1]),
                                      v_c=jnp.asarray([u_c, 0.0, 0.0])))[:veh.n_free]
    M = np.asarray(veh.reduce_matrix(veh.M))
    expect = np.zeros(veh.n_free)
    expect[0] = d_u * abs(u_c) * u_c
    assert np.allclose(M @ acc, expect, rtol=0, atol=1e-12 * d_u)
    assert np.sign(acc[0]) == np.sign(u_c)


def test_gauss_markov_stationary_mean_variance_and_correlation():
    h, N = 1.0, 200_000
    tau = np.array([50.0, 20.0])
    sigma = np.array([0.1, 0.2])
    cur = Current(jnp.asarray([0.5, 0.0, 0.0]), jnp.asarray(tau[0]), jnp.asarray(sigma[0]), jnp.asarray(tau[1]),
                  jnp.asarray(sigma[1]), jax.random.PRNGKey(7))

    def step(dev, k):
        nxt = gauss_markov_step(cur, dev, h, k)
        return nxt, nxt

    _, devs = jax.lax.scan(step, gauss_markov_start(cur), jnp.arange(N))
    devs = np.asarray(devs)
    a = np.exp(-h / tau)
    for j in range(2):
        x = devs[:, j]
        # AR(1): var(mean) = sigma^2 (1 + a) / ((1 - a) N); var(s^2) = 2 sigma^4 (1 + a^2) / ((1 - a^2) N)
        se_mean = sigma[j] * np.sqrt((1 + a[j]) / ((1 - a[j]) * N))
        se_var = sigma[j] ** 2 * np.sqrt(2 * (1 + a[j] ** 2) / ((1 - a[j] ** 2) * N))
        assert abs(x.mean()) < 4 * se_mean
        assert abs(x.var() - sigma[j] ** 2) < 4 * se_var
        xc = x - x.mean()
        r1 = np.dot(xc[1:], xc[:-1]) / np.dot(xc, xc)
        assert abs(r1 - a[j]) < 4 * np.sqrt((1 - a[j] ** 2) / N)


# ---------------------------------------------------------------- reproducibility, the ideal path, known current

def _noisy(seed_current, seed_sensors):
    scn = load_scenario("depth")
    return scn.replace(current=CurrentSpec(velocity=(0.2, 0.1, 0.0), speed_sigma=0.05, speed_tau=10.0,
                                           direction_sigma_deg=10.0, direction_tau=10.0, seed=seed_current),
                       sensors=SensorSpec(dt=0.05, velocity_sigma=(0.01,) * 6, pose_sigma=(0.05,) * 6,
                                          seed=seed_sensors))


def test_the_same_seed_gives_the_same_run_and_another_seed_another():
    runs = {s: sosmc.simulate(_noisy(*s), "smc", t_final=2.0) for s in [(1, 2), (3, 2), (1, 4)]}
    base = sosmc.simulate(_noisy(1, 2), "smc", t_final=2.0).outcome.records
    same = runs[(1, 2)].outcome.records
    for k in ("x", "f", "current", "measured"):
        assert np.array_equal(np.asarray(base[k]), np.asarray(same[k])), k
    cur_other = runs[(3, 2)].outcome.records
    assert not np.array_equal(np.asarray(cur_other["current"]), np.asarray(base["current"]))
    assert np.array_equal(np.asarray(cur_other["measured"])[0] - np.asarray(cur_other["x"])[0],
                          np.asarray(base["measured"])[0] - np.asarray(base["x"])[0])  # sensor stream unchanged
    sen_other = runs[(1, 4)].outcome.records
    assert np.array_equal(np.asarray(sen_other["current"]), np.asarray(base["current"]))
    assert not np.array_equal(np.asarray(sen_other["measured"]), np.asarray(base["measured"]))


def test_the_streams_of_a_seed_use_no_key_of_a_random_plant_drawn_with_that_seed():
    """`sosmc run --uncertainty random --seed s` draws the plant's 8 fields from split(PRNGKey(s), 8), which JAX's
    partitionable threefry makes fold_in(PRNGKey(s), j): a current or a noise of seed s keyed fold_in(PRNGKey(s), 1)
    or 2 would be the plant's own draws again. Their streams' keys are none of those, nor each other."""
    seed = 5
    plant = {tuple(np.asarray(k).tolist()) for k in jax.random.split(jax.random.PRNGKey(seed), 8)}
    plant.add(tuple(np.asarray(jax.random.PRNGKey(seed)).tolist()))
    cur = tuple(np.asarray(CurrentSpec(speed_sigma=0.1, seed=seed).build().key).tolist())
    sen = tuple(np.asarray(SensorSpec(dt=0.1, pose_sigma=(0.1,) * 6, seed=seed).build(load_scenario("depth").vehicle,
                                                                                    0.01).key).tolist())
    assert cur not in plant and sen not in plant and cur != sen


PAPER = ("effort", "effort_input", "mechanical_work_J", "path_error_max_mm", "path_error_avg_mm",
         "yaw_error_max_deg", "yaw_error_avg_deg", "x_error_avg_mm", "effort_late", "effort_peak")


@pytest.mark.parametrize("controller", ["smc", pytest.param("sosmc", marks=pytest.mark.slow)])
def test_ideal_thrusters_only_meter_and_change_no_number(controller):
    p = plan("heading", controller, t_final=3.0)
    thr = p.scenario.thrusters
    ideal = closed_loop(*p.args, **{**p.kwargs, "conditions": None})
    metered = closed_loop(*p.args, **{**p.kwargs, "conditions": Conditions(thrusters=thr, actuation="ideal")})
    # equal to rounding: metering adds the allocation to the compiled step, and XLA may then fuse (and round) the
    # same arithmetic of the paper's loop in another order (differences of a few ulp, never of the physics)
    for k in PAPER:
        np.testing.assert_allclose(np.asarray(metered.metrics[k]), np.asarray(ideal.metrics[k]), rtol=1e-13,
                                   atol=0, err_msg=k)
    for k in ("x", "f"):
        np.testing.assert_allclose(np.asarray(metered.records[k]), np.asarray(ideal.records[k]), rtol=1e-12,
                                   atol=1e-12, err_msg=k)
    assert float(metered.metrics["thruster_energy_Wh"]) > 0


@pytest.mark.slow
@pytest.mark.parametrize("key", ["depth/smc", "depth/sosmc", "heading/smc", "heading/sosmc"])
def test_the_paper_runs_equal_those_before_the_realism_layer(key):
    stored = json.loads((DATA / "pre_realism_metrics.json").read_text())["metrics"][key]
    scenario, controller = key.split("/")
    run = sosmc.simulate(scenario, controller, record=False)
    for name, value in stored.items():
        assert run.metrics[name] == pytest.approx(value, rel=1e-12, abs=0), name


def test_a_known_current_lowers_the_smc_path_error():
    scn = load_scenario("heading")
    errors = {}
    for known in (False, True):
        cur = CurrentSpec(velocity=(0.0, 0.3, 0.0), known=known)
        errors[known] = sosmc.simulate(scn.replace(current=cur), "smc", t_final=20.0,
                                       record=False).metrics["path_error_avg_mm"]
    assert errors[True] < errors[False]


def test_current_rate_follows_the_frame_of_a_locked_roll_vehicle():
    """nu_c' in the plant is the time derivative of R(Theta)' v_c along the model's own kinematics, also when
    the locked roll keeps phi = 0 (the frame then turns at T^-1 Theta', not at [0, q, r])."""
    veh = load_scenario("depth").vehicle  # the AUV-150, roll locked
    assert 3 not in veh.free
    rng = np.random.default_rng(3)
    v_c = jnp.asarray([0.4, -0.3, 0.1])
    for _ in range(5):
        nu = C.full(veh, jnp.asarray(rng.normal(size=veh.n_free) * 0.3))
        eta = C.full(veh, jnp.asarray(np.r_[rng.normal(size=3), rng.normal(size=2) * 0.4]))
        eta_dot = C.full(veh, jnp.stack(C.free(veh, C.kinematics(C.attitude(eta), nu))))

        def along(e):
            return jnp.stack(C.body_current(C.attitude(C.full(veh, e)), v_c)[:3])

        free_eta = jnp.stack(C.free(veh, eta))
        _, exact = jax.jvp(along, (free_eta,), (jnp.stack(C.free(veh, eta_dot)),))
        nu_c = C.body_current(C.attitude(eta), v_c)
        model = jnp.stack(C.cross(nu_c[:3], C.frame_rate(veh, C.attitude(eta), nu)))
        np.testing.assert_allclose(np.asarray(model), np.asarray(exact), rtol=1e-12, atol=1e-14)
        naive = jnp.stack(C.cross(nu_c[:3], nu[3:]))
        assert np.max(np.abs(np.asarray(naive - exact))) > 1e-4  # [0, q, r] would be wrong here
