"""Hand-written C reference loops of the SMC closed loop (issue 12): the yardstick of the package's speed.

``benchmarks/c/smc_loop.c`` is the held-control SMC loop of ``lawnmower_25x15`` (the uncertain plant of
docs/uncertainty.md, RK4 with the force held over each step, effort = sum f'f h) written again in C99:
a scalar single run (libm sin/cos/tanh) and a batched loop over B plants (structure of arrays, tiles of
8 runs, each number of the model a GCC vector of 8 doubles, inline polynomial sin/cos/tanh, OpenMP over
the tiles).
This script builds it with the system gcc (``-O3 -march=native -ffp-contract=off -fopenmp``, into a
cache directory), loads it with ctypes and

1. checks agreement with the package first: one run (reference uncertainty, 20 000 steps) against
   ``sosmc.sim.loop.closed_loop`` and 1024 random plants (1000 steps) against
   ``sosmc.sim.batch.simulate_batch`` (metrics mode); the relative differences of the effort and the
   final state are printed and the script exits 1 if one exceeds 1e-10;
2. times the scalar single run (steps/s), and the batched loop for B = 1024 on 1 and 2 threads
   (vehicle-steps/s), medians of 5.

``python benchmarks/c_reference.py [--check-only] [--json PATH] [--no-contract-off]``. Exit 2: no C compiler.
``measure(n_steps, B, threads)`` times the C loops from another script (bench.py) in the same process.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SRC = HERE / "c"
SCENARIO = "lawnmower_25x15"
FREE = (0, 1, 2, 4, 5)  # the C model is written for roll locked (u v w q r; x y z theta psi)
LANES = 8
TOL = 1e-10
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fopenmp")


class NoCompiler(RuntimeError):
    pass


# --------------------------------------------------------------------------- build
def dc_pattern(unc) -> list[tuple[int, int, int]]:
    """The Delta C terms (i, j, k) the plant sums, in sosmc's order, without those on the locked roll."""
    terms = unc.coriolis_terms
    if terms is None:
        from sosmc.model.plant import coriolis_terms_of
        terms = coriolis_terms_of(np.asarray(unc.d_coriolis))
    return [(i, j, k) for i, j, k in terms if i in FREE and j in FREE and k in FREE]


def pattern_header(pattern) -> str:
    lines = [f"#define DC_N {max(1, len(pattern))}", "#define DC_LIST(out, T, nu, X) \\"]
    lines += [f"    X(out, T, nu, {i}, {s}, {j}, {k}) \\" for s, (i, j, k) in enumerate(pattern)]
    return "\n".join(lines) + "\n\n"


def build(pattern, extra_flags=(), flags=FLAGS) -> Path:
    """Compile smc_loop.c with this Delta C pattern; the .so is cached by the hash of sources and flags."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise NoCompiler("no C compiler found (gcc or cc on PATH, or CC)")
    header = pattern_header(pattern)
    flags = list(flags) + list(extra_flags)
    key = hashlib.sha256()
    for p in sorted(SRC.glob("*.[ch]")):
        key.update(p.read_bytes())
    key.update(header.encode())
    key.update(" ".join([cc] + flags).encode())
    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sosmc-c-reference"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError:
        root = Path(tempfile.gettempdir()) / "sosmc-c-reference"
        root.mkdir(parents=True, exist_ok=True)
    out = root / key.hexdigest()[:16]
    lib = out / "libsmc_loop.so"
    if lib.exists():
        return lib
    out.mkdir(exist_ok=True)
    (out / "dc_pattern.h").write_text(header)
    tmp = out / f"libsmc_loop.{os.getpid()}.so"
    cmd = [cc, *flags, "-std=c99", "-D_GNU_SOURCE", "-fPIC", "-shared", f"-I{out}", f"-I{SRC}",
           str(SRC / "smc_loop.c"), "-o", str(tmp), "-lm"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"compiling the C reference failed:\n{' '.join(cmd)}\n{p.stderr}")
    os.replace(tmp, lib)
    return lib


_D = ctypes.POINTER(ctypes.c_double)
_L = ctypes.POINTER(ctypes.c_long)


def load(lib: Path):
    so = ctypes.CDLL(str(lib))
    for fn in (so.smc_run_scalar_libm, so.smc_run_scalar_poly):
        fn.restype = ctypes.c_double
        fn.argtypes = [_D, _D, _D, _D, _D, ctypes.c_double, ctypes.c_long, _D, _L]
    so.smc_run_batch.restype = None
    so.smc_run_batch.argtypes = [_D, _D, ctypes.c_long, _D, _D, _D, ctypes.c_double, ctypes.c_long, ctypes.c_int,
                                 _D, _D, _L]
    so.smc_lanes.restype = ctypes.c_int
    so.smc_unc_fields.restype = ctypes.c_int
    so.lawnmower_table.restype = ctypes.c_int
    so.lawnmower_table.argtypes = [_D, ctypes.c_long, _D, ctypes.c_double, ctypes.c_long, _D]
    return so


def _p(a: np.ndarray):
    return a.ctypes.data_as(_D)


# --------------------------------------------------------------------------- packing
def pack_vehicle(veh) -> np.ndarray:
    if tuple(veh.free) != FREE or veh.B.shape[1] != 5:
        raise SystemExit(f"error: the C reference is written for free DOFs {FREE} and 5 inputs "
                         f"(got {tuple(veh.free)}, {veh.B.shape[1]})")
    a = lambda v: np.asarray(v, dtype=float).ravel()  # noqa: E731
    return np.concatenate([a(veh.mass), a(veh.r_G), a(veh.inertia), a(veh.M_A), a(veh.D_L), a(veh.d_quad),
                           a(veh.W), a(veh.B_f), a(veh.r_B), a(veh.g0), a(np.asarray(veh.B)[list(FREE), :])])


def pack_controller(ctrl) -> np.ndarray:
    a = lambda v: np.asarray(v, dtype=float).ravel()  # noqa: E731
    return np.concatenate([a(ctrl.K), a(ctrl.A), a(ctrl.S1), a(ctrl.S2), a(ctrl.lam), a(ctrl.gamma)])


def pack_uncertainty(unc, pattern) -> np.ndarray:
    """UNC_FIELDS x B (B = the leading axis of a batched Uncertainty; a single one gives a column)."""
    amp = np.asarray(unc.amplitude, dtype=float)
    B = amp.shape[0] if amp.ndim else 1
    col = lambda v, n: np.asarray(v, dtype=float).reshape(B, n)  # noqa: E731
    T = np.asarray(unc.d_coriolis, dtype=float).reshape(B, 6, 6, 6)
    dc = (np.stack([T[:, i, j, k] for i, j, k in pattern], axis=1) if pattern else np.zeros((B, 1)))
    rows = np.concatenate([col(unc.amplitude, 1), col(unc.frequency, 1), col(unc.payload, 6), col(unc.d_mass, 1),
                           col(unc.d_r_G, 3), col(unc.d_inertia, 3), col(unc.d_added_mass, 6), col(unc.d_quad, 6),
                           col(unc.d_restoring, 1), dc], axis=1)
    return np.ascontiguousarray(rows.T)


def reference_table(veh, ref, h: float, n_steps: int) -> np.ndarray:
    """(n_steps + 1) x 20: eta_d, eta_d', nu_d, nu_d' from sosmc's own reference_point (as bench.py does)."""
    import jax

    from sosmc.model.reference import reference_point

    tab = jax.vmap(lambda t: reference_point(veh, ref, t))(np.arange(n_steps + 1) * h)
    return np.ascontiguousarray(np.concatenate([np.asarray(a) for a in tab], axis=1))


class CLoop:
    """The C loops of one scenario, with its vehicle, gains and reference packed once."""

    def __init__(self, scenario: str = SCENARIO, extra_flags=(), flags=FLAGS):
        import jax

        import sosmc  # noqa: F401  (float64)
        from sosmc.io.scenarios import load_scenario
        from sosmc.io.uncertainty import random_bounds

        self.scn = scn = load_scenario(scenario)
        self.unc_ref = scn.plant_uncertainty()
        pattern = dc_pattern(self.unc_ref)
        rnd_pattern = dc_pattern(random_bounds().reference)
        if rnd_pattern != pattern:
            raise SystemExit("error: the random set's Delta C pattern differs from the reference set's")
        self.pattern = pattern
        self.flags = list(flags) + list(extra_flags)
        self.lib = build(pattern, extra_flags, flags)
        self.so = load(self.lib)
        assert self.so.smc_lanes() == LANES
        self.n_fields = self.so.smc_unc_fields()
        self.veh = pack_vehicle(scn.vehicle)
        self.ctrl = pack_controller(scn.controller("smc"))
        self.x0 = np.ascontiguousarray(np.asarray(scn.initial_state(), dtype=float))
        self.h = float(scn.dt)
        self._tables: dict[int, np.ndarray] = {}
        self._jax = jax

    def table(self, n_steps: int) -> np.ndarray:
        if n_steps not in self._tables:
            self._tables[n_steps] = reference_table(self.scn.vehicle, self.scn.reference, self.h, n_steps)
        return self._tables[n_steps]

    def c_table(self, n_steps: int) -> np.ndarray:
        """The reference table tabulated in C (lawnmower, yaw series by Clenshaw)."""
        ref = self.scn.reference
        p = np.ascontiguousarray(np.asarray(ref.params, dtype=float))
        a = np.ascontiguousarray(np.asarray(ref.yaw_coeffs, dtype=float))
        out = np.empty((n_steps + 1, 20))
        rc = self.so.lawnmower_table(_p(p), a.shape[0], _p(a), self.h, n_steps, _p(out))
        if rc != 0:
            raise RuntimeError("lawnmower_table: unsupported reference")
        return out

    def scalar(self, unc=None, n_steps: int | None = None, table=None, poly: bool = False):
        """One run: libm's sin/cos/tanh, or (``poly``) the tiles' polynomial ones."""
        n_steps = self.scn.n_steps if n_steps is None else n_steps
        if unc is None:  # packed once: packing goes through JAX arrays and costs more than the C run itself
            if getattr(self, "_u_ref", None) is None:
                self._u_ref = np.ascontiguousarray(pack_uncertainty(self.unc_ref, self.pattern)[:, 0])
            u = self._u_ref
        else:
            u = np.ascontiguousarray(pack_uncertainty(unc, self.pattern)[:, 0])
        tab = self.table(n_steps) if table is None else table
        x = np.empty(10)
        fail = ctypes.c_long(0)
        run = self.so.smc_run_scalar_poly if poly else self.so.smc_run_scalar_libm
        eff = run(_p(self.veh), _p(u), _p(self.ctrl), _p(tab), _p(self.x0), self.h, n_steps, _p(x),
                 ctypes.byref(fail))
        return eff, x, fail.value

    def random_plants(self, B: int):
        import jax

        from sosmc.io.uncertainty import random_bounds
        from sosmc.model.plant import draw_random

        bounds = random_bounds()
        return jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), bounds))(
            jax.numpy.arange(B))

    def pack_batch(self, uncs) -> np.ndarray:
        U = pack_uncertainty(uncs, self.pattern)
        B = U.shape[1]
        pad = (-B) % LANES
        if pad:  # pad with copies of the last plant
            U = np.concatenate([U, np.repeat(U[:, -1:], pad, axis=1)], axis=1)
        return np.ascontiguousarray(U), B

    def batch(self, U: np.ndarray, n_steps: int, threads: int = 1, B: int | None = None):
        Bp = U.shape[1]
        tab = self.table(n_steps)
        eff, x, fail = np.empty(Bp), np.empty((10, Bp)), np.zeros(Bp, dtype=np.int_)
        self.so.smc_run_batch(_p(self.veh), _p(U), Bp, _p(self.ctrl), _p(tab), _p(self.x0), self.h, n_steps,
                              int(threads), _p(eff), _p(x), fail.ctypes.data_as(_L))
        B = Bp if B is None else B
        return eff[:B], x[:, :B].T, fail[:B]


# --------------------------------------------------------------------------- agreement
def rel(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def state_rel(x_c, x_p) -> float:
    """max over runs of max(|dnu|/|nu|_inf, |deta|/|eta|_inf): velocities and poses each on their own scale."""
    x_c, x_p = np.atleast_2d(x_c), np.atleast_2d(x_p)
    out = 0.0
    for sl in (slice(0, 5), slice(5, 10)):
        d = np.max(np.abs(x_c[:, sl] - x_p[:, sl]), axis=1) / np.maximum(np.max(np.abs(x_p[:, sl]), axis=1), 1e-300)
        out = max(out, float(np.max(d)))
    return out


def check(loop: CLoop, batch_B: int = 1024, batch_steps: int = 1000) -> dict:
    import jax

    from sosmc.sim.batch import simulate_batch
    from sosmc.sim.loop import closed_loop

    scn = loop.scn
    veh, ref, ctrl, x0 = scn.vehicle, scn.reference, scn.controller("smc"), scn.initial_state()
    res = {}
    pk = jax.block_until_ready(closed_loop(veh, loop.unc_ref, ref, ctrl, x0, dt=scn.dt, n_steps=scn.n_steps,
                                           record=False))
    e_pkg, x_pkg = float(pk.metrics["effort"]), np.asarray(pk.x_final)
    for label, poly in (("scalar_libm", False), ("scalar_poly", True)):
        eff, x, fail = loop.scalar(poly=poly)
        res[label] = {"n_steps": scn.n_steps, "effort_c": eff, "effort_package": e_pkg,
                      "effort_rel": abs(eff - e_pkg) / abs(e_pkg), "state_rel": state_rel(x, x_pkg),
                      "failed": int(fail != 0)}
    # the C-tabulated reference against sosmc's own table
    tab_c, tab_p = loop.c_table(scn.n_steps), loop.table(scn.n_steps)
    res["reference_table_rel"] = {name: rel(tab_c[:, 5 * i:5 * i + 5], tab_p[:, 5 * i:5 * i + 5])
                                  for i, name in enumerate(("eta_d", "eta_dot_d", "nu_d", "nu_dot_d"))}
    eff, x, fail = loop.scalar(table=tab_c)
    res["scalar_libm_c_table"] = {"effort_rel": abs(eff - e_pkg) / abs(e_pkg), "state_rel": state_rel(x, x_pkg)}

    uncs = loop.random_plants(batch_B)
    r = simulate_batch(veh, uncs, ref, ctrl, x0, dt=scn.dt, n_steps=batch_steps, chunk_size=batch_B, mode="metrics")
    U, B = loop.pack_batch(uncs)
    eff, x, fail = loop.batch(U, batch_steps, threads=1, B=B)
    e_pkg = np.asarray(r.metrics["effort"])
    ok = (~np.asarray(r.failed)) & (fail == 0)
    res["batch_simd"] = {"B": B, "n_steps": batch_steps,
                         "effort_rel": float(np.max(np.abs(eff[ok] - e_pkg[ok]) / np.abs(e_pkg[ok]))),
                         "state_rel": state_rel(x[ok], np.asarray(r.x_final)[ok]),
                         "failed_package": int(np.sum(r.failed)), "failed_c": int(np.sum(fail != 0)),
                         "failed_agree": bool(np.array_equal(np.asarray(r.failed), fail != 0))}
    worst = max(v for k in ("scalar_libm", "scalar_poly", "batch_simd") for v in
                (res[k]["effort_rel"], res[k]["state_rel"]))
    worst = max(worst, res["scalar_libm_c_table"]["effort_rel"], res["scalar_libm_c_table"]["state_rel"])
    res["worst_rel"] = worst
    res["pass"] = bool(worst <= TOL and res["batch_simd"]["failed_agree"])
    return res


# --------------------------------------------------------------------------- timing
def _median_time(fn, repeats: int) -> float:
    fn()  # warm (page faults, OpenMP thread start)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


_LOOPS: dict = {}


def measure(n_steps: int = 20000, B: int = 1024, threads: int = 1, repeats: int = 5, batch_steps: int = 1000,
            scenario: str = SCENARIO) -> dict:
    """Times of the C loops in this process: the scalar single run of ``n_steps`` (steps/s; and with the
    reference tabulated in C), the SIMD batch of ``B`` random plants for ``batch_steps`` steps on ``threads``."""
    loop = _LOOPS.get(scenario) or _LOOPS.setdefault(scenario, CLoop(scenario))
    loop.table(n_steps)
    t_scalar = _median_time(lambda: loop.scalar(n_steps=n_steps), repeats)
    t_poly = _median_time(lambda: loop.scalar(n_steps=n_steps, poly=True), repeats)
    t_table = _median_time(lambda: loop.c_table(n_steps), repeats)
    tab = loop.c_table(n_steps)
    t_scalar_tab = _median_time(lambda: (loop.c_table(n_steps), loop.scalar(n_steps=n_steps, table=tab)), repeats)
    U, Bv = loop.pack_batch(loop.random_plants(B))
    loop.table(batch_steps)
    t_batch = _median_time(lambda: loop.batch(U, batch_steps, threads=threads), repeats)
    return {"scenario": scenario, "library": str(loop.lib), "flags": loop.flags, "repeats": repeats,
            "scalar": {"n_steps": n_steps, "run_s_median": t_scalar, "steps_per_s": n_steps / t_scalar},
            "scalar_poly": {"n_steps": n_steps, "run_s_median": t_poly, "steps_per_s": n_steps / t_poly},
            "scalar_with_c_table": {"n_steps": n_steps, "run_s_median": t_scalar_tab,
                                    "steps_per_s": n_steps / t_scalar_tab, "table_s_median": t_table},
            "batch": {"B": Bv, "B_padded": U.shape[1], "n_steps": batch_steps, "threads": threads,
                      "run_s_median": t_batch, "vehicle_steps_per_s": Bv * batch_steps / t_batch}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check-only", action="store_true")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    try:
        loop = CLoop()
    except NoCompiler as exc:
        print(f"error: {exc}; install gcc (e.g. apt-get install gcc) or set CC", file=sys.stderr)
        return 2
    _LOOPS[SCENARIO] = loop
    out = {"load_average_at_start": os.getloadavg(), "library": str(loop.lib), "flags": list(FLAGS)}
    print(f"built {loop.lib}", flush=True)
    chk = check(loop)
    out["agreement"] = chk
    print("agreement with the package (relative differences):")
    for k in ("scalar_libm", "scalar_poly", "scalar_libm_c_table", "batch_simd"):
        print(f"  {k:20s} effort {chk[k]['effort_rel']:.2e}  final state {chk[k]['state_rel']:.2e}")
    print("  reference table (C vs sosmc): " + ", ".join(f"{k} {v:.1e}" for k, v in chk["reference_table_rel"].items()))
    b = chk["batch_simd"]
    print(f"  diverged runs: package {b['failed_package']}, C {b['failed_c']} (same runs: {b['failed_agree']})")
    if not chk["pass"]:
        print(f"error: the C reference disagrees with the package (worst {chk['worst_rel']:.2e} > {TOL:g})",
              file=sys.stderr)
        if a.json:
            a.json.write_text(json.dumps(out, indent=2) + "\n")
        return 1
    if not a.check_only:
        t1 = measure(20000, 1024, 1, a.repeats)
        t2 = measure(20000, 1024, 2, a.repeats)
        out["timing"] = {"threads_1": t1, "threads_2": t2}
        print(f"scalar single run (libm): {t1['scalar']['steps_per_s']:,.0f} steps/s; polynomial trig: "
              f"{t1['scalar_poly']['steps_per_s']:,.0f} steps/s"
              f" (with the C table: {t1['scalar_with_c_table']['steps_per_s']:,.0f} steps/s)")
        for t in (t1, t2):
            print(f"SIMD batch B={t['batch']['B']}, {t['batch']['threads']} thread(s): "
                  f"{t['batch']['vehicle_steps_per_s']:,.0f} vehicle-steps/s")
    out["load_average_at_end"] = os.getloadavg()
    print(f"load average: start {out['load_average_at_start']}, end {out['load_average_at_end']}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
