"""sosmc benchmarks: run ``python benchmarks/bench.py``; results go to BENCHMARKS.md by hand.

Measures, in one run, on this machine:

0. the yardstick: hand-written C loops of the same SMC closed loop (``benchmarks/c_reference.py``:
   scalar with libm and with polynomial trig, SIMD across runs on 1 and 2 threads), checked for
   agreement with the package first; every package speed is also given as a ratio to them;
1. a plain NumPy per-step loop of the SMC closed loop of ``lawnmower_25x15``;
2. single compiled runs of ``lawnmower_25x15`` (20 000 RK4 steps at h = 0.01 s) with SMC and
   SOSMC in each costate mode: compile time, steps/s, real-time factor;
3. batched throughput (vehicle-steps/s) for B = 1, 64, 256, 1024, 4096 random plants,
   metrics-only mode, with the XLA loop and with the generated C loop (``kernel="native"``), each
   in a fresh subprocess so its peak RSS is its own; a Monte Carlo study (both controllers,
   ``--mc-runs``, default 1000) in a fresh process: on 2 worker processes with an empty kernel
   cache (so it builds the C loops), then in-process and on 2 workers with the cache filled;
4. wall time of ``sosmc reproduce`` from a cold start (a fresh process, no compilation cache).

Every speed is also given as a ratio to the NumPy baseline. Writes ``benchmarks/last_run.json``
and prints a Markdown summary. Options: ``--skip-reproduce``, ``--batch-steps N`` (steps per
batched run, default 1000), ``--repeats R`` (default 5).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # c_reference
SCENARIO = "lawnmower_25x15"
BATCH_SIZES = (1, 64, 256, 1024, 4096)


def machine() -> dict:
    import jax
    import jaxlib
    import numpy as np

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "jaxlib": jaxlib.__version__, "numpy": np.__version__, "platform": platform.platform(),
            "load_average_at_start": os.getloadavg()}


# --------------------------------------------------------------------------- NumPy baseline
def numpy_baseline(n_steps: int) -> dict:
    """The SMC closed loop (Eq. 16-19) on the reference-uncertainty plant, one step at a time in NumPy.

    The reference is tabulated beforehand with sosmc's own (exact, AD) reference points, as the
    compiled loop does; the loop itself is plain NumPy: RK4, the plant of docs/uncertainty.md, the SMC force.
    """
    import jax
    import numpy as np

    import sosmc  # noqa: F401
    from sosmc.model.reference import reference_point
    from sosmc.io.scenarios import load_scenario

    scn = load_scenario(SCENARIO)
    veh, ref, h = scn.vehicle, scn.reference, scn.dt
    unc = jax.tree_util.tree_map(np.asarray, scn.plant_uncertainty())
    ctrl = jax.tree_util.tree_map(np.asarray, scn.controller("smc"))
    tab = jax.vmap(lambda t: reference_point(veh, ref, t))(np.arange(n_steps + 1) * h)
    tab = [np.asarray(a) for a in tab]
    free = list(veh.free)
    M_nom = np.asarray(veh.M)
    M_A, mass0, rG0, I0 = np.asarray(veh.M_A), float(veh.mass), np.asarray(veh.r_G), np.asarray(veh.inertia)
    d_quad, D_L = np.asarray(veh.d_quad), np.asarray(veh.D_L)
    W0, B_f, r_B, g0, Bm = float(veh.W), float(veh.B_f), np.asarray(veh.r_B), float(veh.g0), np.asarray(veh.B)
    K, A, S1, S2, lam, gamma = ctrl.K, ctrl.A, ctrl.S1, ctrl.S2, ctrl.lam, float(ctrl.gamma)

    def skew(a):
        return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])

    def coriolis(N, nu):
        a1 = N[:3, :3] @ nu[:3] + N[:3, 3:] @ nu[3:]
        a2 = N[3:, :3] @ nu[:3] + N[3:, 3:] @ nu[3:]
        return np.concatenate([np.cross(nu[3:], a1), np.cross(nu[:3], a1) + np.cross(nu[3:], a2)])

    def restoring(W, r_G, eta):
        sphi, cphi, sth, cth = np.sin(eta[3]), np.cos(eta[3]), np.sin(eta[4]), np.cos(eta[4])
        xg, yg, zg = r_G
        xb, yb, zb = r_B
        return np.array([(W - B_f) * sth, -(W - B_f) * cth * sphi, -(W - B_f) * cth * cphi,
                         -(yg * W - yb * B_f) * cth * cphi + (zg * W - zb * B_f) * cth * sphi,
                         (zg * W - zb * B_f) * sth + (xg * W - xb * B_f) * cth * cphi,
                         -(xg * W - xb * B_f) * cth * sphi - (yg * W - yb * B_f) * sth])

    def kinematics(eta, nu):
        phi, th, psi = eta[3:]
        cphi, sphi, cth, sth, cpsi, spsi = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
        R = np.array([[cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth],
                      [spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi],
                      [-sth, cth * sphi, cth * cphi]])
        p, q, r = nu[3:]
        tth = np.tan(th)
        return np.concatenate([R @ nu[:3], [p + (sphi * q + cphi * r) * tth, cphi * q - sphi * r,
                                            (sphi * q + cphi * r) / cth]])

    def expand(v):
        out = np.zeros(6)
        out[free] = v
        return out

    def plant(t, x, f):
        nu, eta = expand(x[:5]), expand(x[5:])
        e = float(unc.amplitude) * abs(np.sin(float(unc.frequency) * t))
        mass = mass0 + float(unc.d_mass) * e
        r_G = rG0 + unc.d_r_G * e
        mS = mass * skew(r_G)
        M_c = np.block([[mass * np.eye(3), -mS], [mS, I0 + np.diag(unc.d_inertia) * e]]) + M_A \
            + np.diag(unc.d_added_mass) * e
        M = M_c + np.diag(unc.payload) * e
        W = W0 + float(unc.d_mass) * e * g0
        extra = float(unc.d_restoring) * np.array([0, 0, 0, np.cos(eta[4]) * np.sin(eta[3]), np.sin(eta[4]), 0])
        n = (coriolis(M_c, nu) + np.einsum("ijk,k,j->i", unc.d_coriolis, nu, nu)
             + D_L @ nu + (d_quad + unc.d_quad) * np.abs(nu) * nu + restoring(W, r_G, eta) + extra)
        nu_dot = np.linalg.solve(M[np.ix_(free, free)], (Bm @ f - n)[free])
        return np.concatenate([nu_dot, kinematics(eta, nu)[free]])

    def smc(x, k):
        eta_d, eta_dot_d, nu_d, nu_dot_d = (a[k] for a in tab)
        nu, eta = expand(x[:5]), expand(x[5:])
        nominal = coriolis(M_nom, nu) + D_L @ nu + d_quad * np.abs(nu) * nu + restoring(W0, rG0, eta)
        f1 = K @ nominal[free] + A @ (S1 @ nu_dot_d)
        err_dot = kinematics(eta, nu)[free] - eta_dot_d
        err = x[5:] - eta_d
        f2 = -A @ (S2 @ err_dot)
        sigma = S1 @ (x[:5] - nu_d) + S2 @ err
        f3 = -A @ (lam * np.tanh(0.5 * gamma * sigma))
        return f1 + f2 + f3

    x = np.asarray(scn.initial_state(), dtype=float)
    effort = 0.0
    t0 = time.perf_counter()
    for k in range(n_steps):
        t = k * h
        f = smc(x, k)
        k1 = plant(t, x, f)
        k2 = plant(t + 0.5 * h, x + 0.5 * h * k1, f)
        k3 = plant(t + 0.5 * h, x + 0.5 * h * k2, f)
        k4 = plant(t + h, x + h * k3, f)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        effort += float(f @ f) * h
    wall = time.perf_counter() - t0
    return {"n_steps": n_steps, "wall_s": wall, "steps_per_s": n_steps / wall, "effort": effort}


# --------------------------------------------------------------------------- single runs
def single_runs(repeats: int) -> dict:
    """Each single-run program compiled first, then all called in turn, ``repeats`` rounds (the receding costate's
    in 2 of them: it is 10 x slower), so that a slow spell of the shared machine slows every program alike and
    their ratios hold (sequential medians once gave SOSMC / SMC 1.40 where interleaved calls gave 1.62-1.65)."""
    import jax

    import sosmc  # noqa: F401
    from sosmc.io.scenarios import load_scenario
    from sosmc.sim.loop import closed_loop

    scn = load_scenario(SCENARIO)
    veh, unc, ref, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.initial_state()
    programs, out = {}, {}
    for label, kind, costate in (("smc", "smc", None), ("sosmc_windowed", "sosmc", "windowed"),
                                 ("sosmc_receding", "sosmc", "receding"), ("sosmc_none", "sosmc", "none")):
        args = jax.device_put((veh, unc, ref, scn.controller(kind, costate), x0))
        t0 = time.perf_counter()
        compiled = closed_loop.lower(*args, dt=scn.dt, n_steps=scn.n_steps, record=False).compile()
        programs[label] = (compiled, args, time.perf_counter() - t0, repeats if costate != "receding" else
                           max(1, min(repeats, 2)))
    times: dict = {label: [] for label in programs}
    effort = {}
    for r in range(repeats):
        for label, (compiled, args, _, reps) in programs.items():
            if r < reps:
                t0 = time.perf_counter()
                res = jax.block_until_ready(compiled(*args))
                times[label].append(time.perf_counter() - t0)
                effort[label] = float(res.metrics["effort"])
    for label, (_, _, compile_s, reps) in programs.items():
        med = statistics.median(times[label])
        out[label] = {"compile_s": compile_s, "run_s_median": med, "run_s_min": min(times[label]), "runs": reps,
                      "steps_per_s": scn.n_steps / med, "real_time_factor": scn.t_final / med,
                      "effort": effort[label]}
    return out


# --------------------------------------------------------------------------- batched
def first_and_repeats(call, repeats: int) -> tuple[float, list[float], object]:
    """Time ``call()`` once (the first call: compiling, building) and then ``repeats`` times: (first_s, times_s,
    the last result)."""
    t0 = time.perf_counter()
    out = call()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t0)
    return first, times, out


def batched_worker(B: int, n_steps: int, repeats: int, controller: str, kernel: str = "jax") -> dict:
    """One batch size in this (fresh) process: compile, then the median of ``repeats`` runs. ``kernel``:
    ``jax`` (the XLA loop) or ``native`` (the generated C loop; its first call includes building it, unless
    the kernel cache already holds it)."""
    import jax

    import sosmc  # noqa: F401
    from sosmc.sim.batch import simulate_batch
    from sosmc.model.plant import draw_random
    from sosmc.io.uncertainty import random_bounds
    from sosmc.io.scenarios import load_scenario

    scn = load_scenario(SCENARIO)
    bounds = random_bounds()
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), bounds))(jax.numpy.arange(B))
    ctrl = scn.controller(controller)
    args = (scn.vehicle, uncs, scn.reference, ctrl, scn.initial_state())
    kw = dict(dt=scn.dt, n_steps=n_steps, chunk_size=B, mode="metrics", kernel=kernel)
    first, times, r = first_and_repeats(lambda: simulate_batch(*args, **kw), repeats)
    med = statistics.median(times)
    return {"B": B, "controller": controller, "kernel": kernel, "n_steps": n_steps, "first_call_s": first,
            "run_s_median": med,
            "vehicle_steps_per_s": B * n_steps / med, "peak_rss_MiB": peak_rss_mib(), "diverged": int(r.failed.sum())}


def c_reference(repeats: int, batch_steps: int) -> dict:
    """The C yardstick in this process: agreement with the package, then its timings (1 and 2 threads)."""
    import c_reference as cref

    loop = cref.CLoop()
    cref._LOOPS[SCENARIO] = loop
    agreement = cref.check(loop)
    if not agreement["pass"]:
        raise SystemExit(f"the C reference disagrees with the package (worst {agreement['worst_rel']:.2e})")
    one = cref.measure(n_steps=20000, B=1024, threads=1, repeats=repeats, batch_steps=batch_steps)
    two = cref.measure(n_steps=20000, B=1024, threads=2, repeats=repeats, batch_steps=batch_steps)
    return {"agreement": agreement, "timing": one, "timing_2_threads": two}


def peak_rss_mib() -> float:
    """This process's peak resident memory (VmHWM: reset at exec, unlike ru_maxrss, which a child inherits)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


MC_SNIPPET = """
import json, sys, time
sys.path.insert(0, {here!r})
from bench import peak_rss_mib
from sosmc.studies.montecarlo import make_spec, run_study
spec = make_spec({scenario!r}, {runs}, seed=0, chunk_size={chunk})
t0 = time.perf_counter()
run_study(spec, {out!r}, figures=False, workers={workers})
print(json.dumps(dict(wall_s=time.perf_counter() - t0, peak_rss_MiB=peak_rss_mib())))
"""


def montecarlo_study(runs: int, workers: int, chunk: int = 250, cache: str | None = None) -> dict:
    """A ``runs``-run study (both controllers, full 200 s) in a fresh process, ``workers`` worker
    processes (1: in-process), its C kernels in ``cache`` (``SOSMC_CACHE_DIR``); the 10 000-run time is
    extrapolated linearly from it (the compile and worker start-up included once per ``runs``, so the
    extrapolation is conservative). Peak RSS is the main process's (with workers, each worker process
    holds about as much)."""
    env = dict(os.environ, **({"SOSMC_CACHE_DIR": cache} if cache else {}))
    with tempfile.TemporaryDirectory() as tmp:
        code = MC_SNIPPET.format(here=str(HERE), scenario=SCENARIO, runs=runs, out=str(Path(tmp) / "mc"),
                                 chunk=chunk, workers=workers)
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    r = {"runs": runs, "workers": workers, "chunk_size": chunk, "kernel_cache": "filled" if cache and any(
        Path(cache).iterdir()) else "empty", **json.loads(p.stdout.strip().splitlines()[-1])}
    r["extrapolated_10000_runs_s"] = r["wall_s"] * 10000 / runs
    return r


def montecarlo(runs: int) -> list[dict]:
    """The study cold (an empty kernel cache, 2 workers), then warm in-process and on 2 workers."""
    with tempfile.TemporaryDirectory() as cache:
        cold = montecarlo_study(runs, 2, cache=cache)
        cold["kernel_cache"] = "empty"
        return [cold, montecarlo_study(runs, 1, cache=cache), montecarlo_study(runs, 2, cache=cache)]


def batched(n_steps: int, repeats: int) -> list[dict]:
    """Both loops (XLA and the generated C) per controller and batch size, each in a fresh process; the C
    kernels are built into a fresh cache, so the first native call of a controller includes its build."""
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, SOSMC_CACHE_DIR=cache)
        for controller in ("smc", "sosmc"):
            for B in BATCH_SIZES:
                if controller == "sosmc" and B not in (1, 1024):
                    continue
                for kernel in ("jax", "native"):
                    reps = repeats if B * n_steps <= 300_000 else max(2, repeats // 2)
                    cmd = [sys.executable, __file__, "--batched-worker", str(B), str(n_steps), str(reps), controller,
                           kernel]
                    p = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
                    rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
                    print(f"  batched {controller} {kernel} B={B}: {rows[-1]['vehicle_steps_per_s']:.0f} "
                          f"vehicle-steps/s (first call {rows[-1]['first_call_s']:.1f} s)", flush=True)
    return rows


def reproduce_cold() -> dict:
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", "from sosmc.cli import main; main()", "reproduce", "--out",
                            str(Path(tmp) / "results")], capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "returncode": p.returncode}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--skip-reproduce", action="store_true")
    ap.add_argument("--batch-steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--mc-runs", type=int, default=1000, help="runs of the Monte Carlo study (default 1000)")
    ap.add_argument("--batched-worker", nargs=5, metavar=("B", "N", "R", "CTRL", "KERNEL"))
    a = ap.parse_args()
    if a.batched_worker:
        B, N, R, C, K = a.batched_worker
        print(json.dumps(batched_worker(int(B), int(N), int(R), C, K)))
        return
    res = {"machine": machine(), "scenario": SCENARIO}
    print("NumPy baseline ...", flush=True)
    res["numpy_baseline"] = numpy_baseline(20000)
    print("single runs ...", flush=True)
    res["single"] = single_runs(a.repeats)
    print("batched ...", flush=True)
    res["batched"] = batched(a.batch_steps, a.repeats)
    print("C reference loops (agreement, then timing) ...", flush=True)  # after the single runs: their compile
    res["c_reference"] = c_reference(a.repeats, a.batch_steps)         # times would hit its check's cache
    print(f"Monte Carlo ({a.mc_runs} runs, both controllers; cold on 2 workers, then warm in-process and on 2) ...",
          flush=True)
    res["montecarlo"] = montecarlo(a.mc_runs)
    if not a.skip_reproduce:
        print("sosmc reproduce (cold) ...", flush=True)
        res["reproduce_cold"] = reproduce_cold()
    res["machine"]["load_average_at_end"] = os.getloadavg()
    base = res["numpy_baseline"]["steps_per_s"]
    cr = res["c_reference"]
    c_scalar, c_poly = cr["timing"]["scalar"]["steps_per_s"], cr["timing"]["scalar_poly"]["steps_per_s"]
    c_simd = cr["timing"]["batch"]["vehicle_steps_per_s"]
    (HERE / "last_run.json").write_text(json.dumps(res, indent=2) + "\n")
    print("\n| measurement | value | ÷ C (same kind) | x NumPy baseline |\n|---|---|---|---|")
    print(f"| C scalar, libm | {c_scalar:,.0f} steps/s | 1 | {c_scalar / base:.0f} |")
    print(f"| C scalar, polynomial trig | {c_poly:,.0f} steps/s | 1 | {c_poly / base:.0f} |")
    print(f"| C SIMD B={cr['timing']['batch']['B']}, 1 thread | {c_simd:,.0f} vehicle-steps/s | 1 | {c_simd / base:.0f} |")
    c2 = cr["timing_2_threads"]["batch"]["vehicle_steps_per_s"]
    print(f"| C SIMD, 2 threads | {c2:,.0f} vehicle-steps/s | {c2 / c_simd:.2f} | {c2 / base:.0f} |")
    print(f"| NumPy loop, SMC | {base:,.0f} steps/s | | 1 |")
    for k, v in res["single"].items():
        print(f"| single {k} | {v['steps_per_s']:,.0f} steps/s (RTF {v['real_time_factor']:,.0f}, compile "
              f"{v['compile_s']:.2f} s) | {v['steps_per_s'] / c_scalar:.2f} of libm C, {v['steps_per_s'] / c_poly:.2f} "
              f"of polynomial C | {v['steps_per_s'] / base:.0f} |")
    for r in res["batched"]:
        print(f"| batched {r['controller']} {r['kernel']} B={r['B']} | {r['vehicle_steps_per_s']:,.0f} vehicle-steps/s "
              f"(first call {r['first_call_s']:.1f} s, peak RSS {r['peak_rss_MiB']:.0f} MiB) | "
              f"{r['vehicle_steps_per_s'] / c_simd:.3f} of SIMD C | "
              f"{r['vehicle_steps_per_s'] / base:.0f} |")
    for mc in res["montecarlo"]:
        print(f"| montecarlo {mc['runs']} runs x 2 controllers, workers={mc['workers']}, kernel cache "
              f"{mc['kernel_cache']} | {mc['wall_s']:.1f} s "
              f"(10 000 runs: {mc['extrapolated_10000_runs_s'] / 60:.1f} min), peak RSS {mc['peak_rss_MiB']:.0f} MiB | |")
    if "reproduce_cold" in res:
        print(f"| sosmc reproduce, cold | {res['reproduce_cold']['wall_s']:.1f} s (rc {res['reproduce_cold']['returncode']}) | |")
    rel = abs(res["numpy_baseline"]["effort"] - res["single"]["smc"]["effort"]) / res["single"]["smc"]["effort"]
    print(f"\nNumPy baseline effort vs compiled SMC effort: relative difference {rel:.2e}")
    one, win = res["single"]["smc"], res["single"]["sosmc_windowed"]
    print(f"single runs (table and loop, interleaved calls): SOSMC windowed / SMC {win['run_s_median'] / one['run_s_median']:.2f} "
          f"(medians), {win['run_s_min'] / one['run_s_min']:.2f} (least)")


if __name__ == "__main__":
    main()
