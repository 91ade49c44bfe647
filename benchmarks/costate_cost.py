"""What the SOSMC costate costs in the compiled batch loop: ``python benchmarks/costate_cost.py``.

Each variant of the windowed SOSMC loop is built as generated C (``sosmc.sim.native``) in a fresh
process, which saves its C and one call's input buffers (256 runs x 1000 steps of ``lawnmower_25x15``).
This process compiles them all and times the kernels directly (ctypes, one thread), 25 calls each,
interleaved, so that a busy spell on a shared machine slows every variant alike; next to SMC:

- ``smc``: the SMC loop;
- ``sosmc_none``: SOSMC with P = 0 (the step on the Hamiltonian, no costate);
- ``costate_Q_only``: P' = -Q (x - x_d), the costate without (dF/dx)' P;
- ``costate_diagonal_Q``: the same with Q's diagonal only (the scenario's Q is diagonal);
- ``still_water_nonsmooth``: (dF/dx)' P of F with D instead of D_mod (no tanh);
- ``sosmc_windowed``: the package's loop, (dF/dx)' P by reverse-mode AD;
- ``closed_form``: (dF/dx)' P in closed form (below; checked against AD first, 1.3e-15).

Prints a Markdown table; nothing of this is shipped: the closed form is kept here as the experiment.

``python benchmarks/costate_cost.py --one-lane`` builds the same variants with one run to a vector (scalar code,
no XLA buffers) and times one run of 20 000 steps (``costate_cost_one_lane.json``): the costate's
arithmetic alone, with no SIMD and none of XLA's memory traffic.

``python benchmarks/costate_cost.py --xla-single`` times the same variants (and ``costate_reference_only``,
P' = Q x_d: the costate integrated beside the plant without reading the plant's stage state; and SMC and SOSMC
with sin and cos in two other forms, the same bits, ``SINCOS``) as single XLA runs of 20 000 steps instead: each variant's loop compiled in turn in this process, its reference table made once, the
loops called interleaved (``costate_cost_xla.json``).
"""

from __future__ import annotations

import json
import pickle
import statistics
import subprocess
import sys
import time
from pathlib import Path

VARIANTS = ("smc", "sosmc_none", "costate_Q_only", "costate_diagonal_Q", "still_water_nonsmooth", "sosmc_windowed",
            "closed_form")


def closed_form_vjp(veh, x, P, smooth: bool = False):
    """(dF/dx)' P of the nominal F(x, f) = [M^-1 (B f - n(nu, eta)); J(eta) nu] (still water), in closed form.

    With w = M^-T P_nu and p = P_eta: -(dn/dnu)' w + J' p and -(dg/deta)' w + (d(J nu)/deta)' p; Coriolis
    [a1 x w2; a1 x w1 + a2 x w2] + M' [w1 x nu2 + w2 x nu1; w2 x nu2] (a = M nu); R = R_z R_y R_x, each
    factor's derivative S(axis) R_axis.
    """
    from sosmc.model._components import (absolute, add, attitude, comps, cross, dot, entries, free, full, matvec, mul,
                                         neg, reduced, rigid_body_mass, solve_spd, stack, sub, tanh, vadd)

    def transpose(A):
        return [list(col) for col in zip(*A)]

    nf = veh.n_free
    nu, eta = full(veh, x[:nf]), full(veh, x[nf:])
    p_lin, p_ang = full(veh, P[nf:])[:3], full(veh, P[nf:])[3:]
    sphi, cphi, sth, cth, spsi, cpsi = attitude(eta)[:6]
    M_RB = rigid_body_mass(veh.mass, [veh.r_G[i] for i in range(3)], entries(veh.inertia, range(3), range(3)))
    M = [[add(a, b) for a, b in zip(ra, rb)] for ra, rb in zip(M_RB, entries(veh.M_A))]
    w = full(veh, solve_spd(transpose(reduced(veh, M, [0.0] * 6).M), comps(P[:nf])))
    nu1, nu2, w1, w2 = nu[:3], nu[3:], w[:3], w[3:]
    a = matvec(M, nu)
    back = matvec(transpose(M), [add(b, c) for b, c in zip(cross(w1, nu2), cross(w2, nu1))] + cross(w2, nu2))
    g_c = cross(a[:3], w2) + vadd(cross(a[:3], w1), cross(a[3:], w2))
    g_d = matvec(transpose(entries(veh.D_L)), w)
    for i in range(6):
        v = nu[i]
        if isinstance(v, float) or isinstance(w[i], float):
            continue
        th = tanh(v) if smooth else None
        slope = add(mul(2.0, v, th), mul(v, v, sub(1.0, mul(th, th)))) if smooth else mul(2.0, absolute(v))
        g_d[i] = add(g_d[i], mul(veh.d_quad[i], w[i], slope))
    g_nu = [neg(add(p, q, r)) for p, q, r in zip(g_c, back, g_d)]
    R = [[mul(cpsi, cth), add(neg(mul(spsi, cphi)), mul(cpsi, sth, sphi)), add(mul(spsi, sphi), mul(cpsi, cphi, sth))],
         [mul(spsi, cth), add(mul(cpsi, cphi), mul(sphi, sth, spsi)), add(neg(mul(cpsi, sphi)), mul(sth, spsi, cphi))],
         [neg(sth), mul(cth, sphi), mul(cth, cphi)]]
    Rtp = matvec(transpose(R), p_lin)
    sec = 1.0 / cth
    tth = mul(sth, sec)
    pi1, pi2, pi3 = p_ang
    g_nu = vadd(g_nu, Rtp + [pi1, add(mul(pi1, sphi, tth), mul(pi2, cphi), mul(pi3, sphi, sec)),
                             add(mul(pi1, cphi, tth), neg(mul(pi2, sphi)), mul(pi3, cphi, sec))])
    net = sub(veh.W, veh.B_f)
    mx, my, mz = (sub(mul(veh.r_G[i], veh.W), mul(veh.r_B[i], veh.B_f)) for i in range(3))
    dg_phi = [0.0, neg(mul(net, cth, cphi)), mul(net, cth, sphi), add(mul(my, cth, sphi), mul(mz, cth, cphi)),
              neg(mul(mx, cth, sphi)), neg(mul(mx, cth, cphi))]
    dg_th = [mul(net, cth), mul(net, sth, sphi), mul(net, sth, cphi), sub(mul(my, sth, cphi), mul(mz, sth, sphi)),
             sub(mul(mz, cth), mul(mx, sth, cphi)), sub(mul(mx, sth, sphi), mul(my, cth))]
    v = matvec(R, nu1)
    s = [add(mul(cpsi, v[0]), mul(spsi, v[1])), sub(mul(cpsi, v[1]), mul(spsi, v[0])), v[2]]
    u = [add(mul(cpsi, p_lin[0]), mul(spsi, p_lin[1])), sub(mul(cpsi, p_lin[1]), mul(spsi, p_lin[0])), p_lin[2]]
    turn, side = add(mul(sphi, nu2[1]), mul(cphi, nu2[2])), sub(mul(cphi, nu2[1]), mul(sphi, nu2[2]))
    g_phi = add(neg(dot(dg_phi, w)), sub(mul(Rtp[2], nu1[1]), mul(Rtp[1], nu1[2])),
                mul(pi1, side, tth), neg(mul(pi2, turn)), mul(pi3, side, sec))
    g_th = add(neg(dot(dg_th, w)), sub(mul(u[0], s[2]), mul(u[2], s[0])), mul(turn, add(pi1, mul(pi3, sth)), sec, sec))
    g_psi = sub(mul(p_lin[1], v[0]), mul(p_lin[0], v[1]))
    return stack(free(veh, g_nu) + free(veh, [0.0, 0.0, 0.0, g_phi, g_th, g_psi]), x[0])


def sincos_signs(x):
    """elementary's sincos with the quadrant's sign applied as a product by +-1 (the same bits as the negation),
    so that each of sin and cos is one select of the two kernels and one product: values used once."""
    from jax import lax

    import sosmc.model.elementary as E

    n, r, r_lo = E._reduce(x)
    s, c = E._kernel_sin(r, r_lo), E._kernel_cos(r, r_lo)
    q = E._sub(n, E._mul(4.0, lax.floor(E._mul(0.25, n))))
    one, two = lax.eq(q, 1.0), lax.eq(q, 2.0)
    odd = lax.bitwise_or(one, lax.eq(q, 3.0))
    sign_s, sign_c = E._select(lax.ge(q, 2.0), -1.0, 1.0), E._select(lax.bitwise_or(one, two), -1.0, 1.0)
    return E._mul(E._select(odd, c, s), sign_s), E._mul(E._select(odd, s, c), sign_c)


def sincos_pair(x):
    """elementary's sincos as one array [sin, cos] along a last axis of 2: cos x is sin in the next quadrant."""
    import jax.numpy as jnp
    from jax import lax

    import sosmc.model.elementary as E

    n, r, r_lo = E._reduce(x)
    s, c = E._kernel_sin(r, r_lo), E._kernel_cos(r, r_lo)
    quarter = jnp.add(n[..., None], jnp.array([0.0, 1.0]))
    q = E._sub(quarter, E._mul(4.0, lax.floor(E._mul(0.25, quarter))))
    v = E._select(lax.bitwise_or(lax.eq(q, 1.0), lax.eq(q, 3.0)), c[..., None], s[..., None])
    v = E._select(lax.ge(q, 2.0), E._neg(v), v)
    return v[..., 0], v[..., 1]


SINCOS = {"sincos_signs": sincos_signs, "sincos_pair": sincos_pair}
_SINCOS = None  # elementary's own, kept at the first patch


def _check_sincos() -> bool:
    """Whether each form of SINCOS gives elementary's sin and cos to the bit, over |x| <= 50 and random |x| <= 1e5."""
    import jax
    import numpy as np

    import sosmc.model.elementary as E

    rng = np.random.default_rng(0)
    x = jax.numpy.asarray(np.concatenate([np.linspace(-50.0, 50.0, 200_001), rng.uniform(-1e5, 1e5, 100_000)]))
    want = [np.asarray(a) for a in jax.jit(E._sincos)(x)]
    return all(np.array_equal(np.asarray(a), b) for f in SINCOS.values() for a, b in zip(jax.jit(f)(x), want))


def _patch(variant: str) -> None:
    import jax

    import sosmc.control.sosmc as S
    from sosmc.model.plant import nominal_derivative

    def still_water(veh, x, P, smooth):
        _, vjp = jax.vjp(lambda y: nominal_derivative(veh, y, jax.numpy.zeros(veh.B.shape[1]), smooth=smooth), x)
        return vjp(P)[0]

    def q_diag(ctrl, e):
        return jax.numpy.stack([ctrl.Q[i, i] for i in range(e.shape[0])]) * e

    rhs = {
        "costate_reference_only": lambda veh, ctrl, x, x_d, P: S.matvec(ctrl.Q, x_d),
        "costate_Q_only": lambda veh, ctrl, x, x_d, P: -S.matvec(ctrl.Q, x - x_d),
        "costate_diagonal_Q": lambda veh, ctrl, x, x_d, P: -q_diag(ctrl, x - x_d),
        "still_water_nonsmooth": lambda veh, ctrl, x, x_d, P: -S.matvec(ctrl.Q, x - x_d) - still_water(veh, x, P, False),
        "closed_form": lambda veh, ctrl, x, x_d, P: -S.matvec(ctrl.Q, x - x_d) - closed_form_vjp(veh, x, P, True),
    }.get(variant)
    if rhs is not None:
        S.costate_rhs = rhs
    import sosmc.model.elementary as E

    global _SINCOS
    _SINCOS = _SINCOS or E._sincos
    E._sincos = next((f for k, f in SINCOS.items() if variant.endswith(k)), _SINCOS)


def _check_closed_form() -> float:
    """Worst relative difference of the closed form from reverse-mode AD at random states, all DOFs free or not."""
    import jax
    import numpy as np

    import sosmc  # noqa: F401
    from sosmc.io.vehicles import load_vehicle
    from sosmc.model.plant import nominal_derivative

    veh, rng, worst = load_vehicle("auv150"), np.random.default_rng(0), 0.0
    for free in (veh.free, (0, 1, 2, 3, 4, 5), (0, 2, 4), (3, 4, 5)):
        v = veh.replace(B=jax.numpy.eye(6), inputs=("X", "Y", "Z", "K", "M", "N"), free=free)
        for smooth in (True, False):
            for _ in range(5):
                x, P = (jax.numpy.asarray(rng.normal(0, 0.5, 2 * len(free))) for _ in range(2))
                _, vjp = jax.vjp(lambda y: nominal_derivative(v, y, jax.numpy.zeros(6), smooth=smooth), x)
                a, b = np.asarray(vjp(P)[0]), np.asarray(closed_form_vjp(v, x, P, smooth))
                worst = max(worst, float(np.max(np.abs(a - b)) / np.max(np.abs(a))))
    return worst


def worker(variant: str, runs: int, steps: int, out: str, lanes: int = 0) -> None:
    """Build the variant's compiled loop in this (fresh) process, ``lanes`` runs to a vector where given (else the
    CPU's); save its C and one call's input buffers."""
    import ctypes

    import jax
    import numpy as np

    _patch(variant)
    import sosmc.sim.native as N

    if lanes:
        N.lanes_for_cpu = lambda: lanes
    from sosmc.io.scenarios import load_scenario
    from sosmc.io.uncertainty import random_bounds
    from sosmc.model.plant import draw_random
    from sosmc.sim.batch import simulate_batch

    saved: dict = {}
    built = N.Kernel._variant

    def capturing_variant(self, zeros):
        program, fn = built(self, zeros)
        L = program.lanes

        def capture(first, end, ins, outs):
            n_tiles = end - first
            ptrs = ctypes.cast(ins, ctypes.POINTER(ctypes.c_void_p))
            sizes = [int(np.prod(shape, dtype=np.int64)) * (n_tiles * L if vary else 1)
                     for shape, vary in zip(program.in_shapes, program.in_vary)]
            saved["ins"] = [ctypes.string_at(ptrs[j], 8 * n) for j, n in enumerate(sizes)]
            saved["outs"] = [8 * int(np.prod(shape, dtype=np.int64)) * (n_tiles * L if vary else 1)
                             for shape, vary in zip(program.out_shapes, program.out_vary)]
            saved["n_tiles"], saved["source"] = n_tiles, program.source
            fn(first, end, ins, outs)
        return program, capture

    N.Kernel._variant = capturing_variant
    scn = load_scenario("lawnmower_25x15")
    bounds = random_bounds()
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), bounds))(jax.numpy.arange(runs))
    ctrl = scn.controller("smc" if variant == "smc" else "sosmc")
    if variant == "sosmc_none":
        ctrl = ctrl.replace(costate="none")
    r = simulate_batch(scn.vehicle, uncs, scn.reference, ctrl, scn.initial_state(), dt=scn.dt, n_steps=steps,
                       chunk_size=runs, mode="metrics", kernel="native")
    saved["effort_sum"] = float(jax.numpy.sum(r.metrics["effort"]))
    Path(out).write_bytes(pickle.dumps(saved))


def load_kernel(saved: dict, stem: Path) -> tuple:
    """Compile a saved kernel's C (``stem``.c, .so) with the package's flags and bind it to copies of its saved
    buffers: ``(fn, n_tiles, in_pointers, out_pointers, ins, outs)``; call ``fn(0, n_tiles, in, out)``."""
    import ctypes

    from sosmc.sim.native.toolchain import FLAGS, compiler

    src, lib = stem.with_suffix(".c"), stem.with_suffix(".so")
    src.write_text(saved["source"])
    subprocess.run([compiler(), *FLAGS, str(src), "-o", str(lib), "-lm"], check=True)
    fn = ctypes.CDLL(str(lib)).sosmc_kernel
    fn.restype, fn.argtypes = None, [ctypes.c_longlong, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]
    ins = [ctypes.create_string_buffer(b, len(b)) for b in saved["ins"]]
    outs = [ctypes.create_string_buffer(n) for n in saved["outs"]]
    ip = (ctypes.c_void_p * len(ins))(*[ctypes.addressof(b) for b in ins])
    op = (ctypes.c_void_p * len(outs))(*[ctypes.addressof(b) for b in outs])
    return fn, saved["n_tiles"], ip, op, ins, outs


XLA_VARIANTS = ("smc", "sosmc_none", "costate_reference_only", "costate_Q_only", "still_water_nonsmooth",
                "sosmc_windowed", "closed_form", "smc_sincos_signs", "sosmc_windowed_sincos_signs", "smc_sincos_pair",
                "sosmc_windowed_sincos_pair")


def xla_single(calls: int = 15) -> None:
    """Single XLA runs of each of XLA_VARIANTS, the loop alone (its table made once, outside the timing): built
    in turn in this process (each with the costate of its variant), then called interleaved ``calls`` times."""
    import os

    import jax

    import sosmc.control.sosmc as S
    from sosmc.io.scenarios import load_scenario
    from sosmc.sim import loop as L

    scn = load_scenario("lawnmower_25x15")
    veh, unc, ref, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.initial_state()
    original, loops = S.costate_rhs, {}
    for v in XLA_VARIANTS:
        S.costate_rhs = original
        _patch(v)
        jax.clear_caches()  # the variant's costate is traced anew, not found in a cache under the same arguments
        L.closed_loop._programs.clear()
        ctrl = scn.controller("smc" if v.startswith("smc") else "sosmc")
        if v == "sosmc_none":
            ctrl = ctrl.replace(costate="none")
        kw = dict(dt=scn.dt, n_steps=scn.n_steps, record=False)
        table = L.reference_table(veh, ref, ctrl, x0, **kw)
        loops[v] = (L.closed_loop.lower(veh, unc, ref, ctrl, x0, table=table, **kw).compile(), ctrl, table)
    S.costate_rhs = original
    times: dict = {v: [] for v in loops}
    efforts = {}
    for _ in range(calls):
        for v, (run, ctrl, table) in loops.items():
            t0 = time.perf_counter()
            out = jax.block_until_ready(run(veh, unc, ref, ctrl, x0, table=table))
            times[v].append(time.perf_counter() - t0)
            efforts[v] = float(out.metrics["effort"])
    smc_min, smc_med = min(times["smc"]), statistics.median(times["smc"])
    print(f"single XLA runs of {scn.n_steps} steps (the loop alone), {calls} interleaved calls each, "
          f"load {os.getloadavg()}")
    print("| variant | loop time (min) | ÷ SMC | median ÷ SMC median | effort |")
    print("|---|---|---|---|---|")
    rows = {}
    for v, t in times.items():
        rows[v] = {"min_s": min(t), "median_s": statistics.median(t), "effort": efforts[v]}
        print(f"| {v} | {min(t) * 1e3:.2f} ms | {min(t) / smc_min:.2f} | {statistics.median(t) / smc_med:.2f} | "
              f"{efforts[v]:.10e} |")
    for form in SINCOS:
        a, b = rows[f"smc_{form}"], rows[f"sosmc_windowed_{form}"]
        print(f"{form}: SMC {a['min_s'] / smc_min:.2f} x the package's SMC, SOSMC {b['min_s'] / a['min_s']:.2f} x "
              f"its SMC (least), {b['median_s'] / a['median_s']:.2f} (medians)")
    rows["sincos_forms_equal_to_the_bit"] = _check_sincos()
    print("the sincos forms equal elementary's to the bit:", rows["sincos_forms_equal_to_the_bit"])
    Path(__file__).with_name("costate_cost_xla.json").write_text(json.dumps(rows, indent=1))


def main() -> None:
    if sys.argv[1:2] == ["--worker"]:
        worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], int((sys.argv[6:] or [0])[0]))
        return
    if sys.argv[1:2] == ["--xla-single"]:
        xla_single()
        return
    import ctypes
    import os
    import tempfile

    one_lane = sys.argv[1:2] == ["--one-lane"]
    runs, steps, rounds, lanes = (1, 20000, 25, 1) if one_lane else (256, 1000, 25, 0)
    print(f"closed form against AD: worst relative difference {_check_closed_form():.1e}", flush=True)
    kernels = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "SOSMC_NATIVE_THREADS": "1", "SOSMC_CACHE_DIR": tmp}
        for v in VARIANTS:
            dump = Path(tmp) / f"{v}.pkl"
            subprocess.run([sys.executable, __file__, "--worker", v, str(runs), str(steps), str(dump), str(lanes)],
                           check=True, env=env, capture_output=True, text=True)
            saved = pickle.loads(dump.read_bytes())
            kernels[v] = (*load_kernel(saved, Path(tmp) / v), saved["effort_sum"], saved["source"].count(";"))
            print(f"  built {v}", flush=True)
        times: dict = {v: [] for v in VARIANTS}
        for _ in range(rounds):  # interleaved: a busy spell on the shared machine slows every variant alike
            for v, (fn, n_tiles, ip, op, *_rest) in kernels.items():
                t0 = time.perf_counter()
                fn(0, n_tiles, ctypes.cast(ip, ctypes.c_void_p), ctypes.cast(op, ctypes.c_void_p))
                times[v].append(time.perf_counter() - t0)
    smc_min, smc_med = min(times["smc"]), statistics.median(times["smc"])
    width = f"{lanes} lane{'s' * (lanes > 1)}" if lanes else "the CPU's lanes"
    print(f"\n{runs} runs x {steps} steps, {width}, one thread, {rounds} interleaved calls each, load {os.getloadavg()}")
    print("| variant | C statements | kernel time (min) | ÷ SMC | median ÷ SMC median | effort, sum over runs |")
    print("|---|---|---|---|---|---|")
    rows = {}
    for v in VARIANTS:
        t = times[v]
        rows[v] = {"min_s": min(t), "median_s": statistics.median(t), "effort_sum": kernels[v][6],
                   "statements": kernels[v][7]}
        print(f"| {v} | {kernels[v][7]} | {min(t) * 1e3:.1f} ms | {min(t) / smc_min:.2f} | "
              f"{statistics.median(t) / smc_med:.2f} | {kernels[v][6]:.10e} |")
    name = "costate_cost_one_lane.json" if one_lane else "costate_cost.json"
    Path(__file__).with_name(name).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
