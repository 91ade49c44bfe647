"""XLA CPU options A/B: compile CPU time, run time and bits of three closed loops under each setting.

Each setting runs in fresh processes, the settings alternating, ``--repeats`` rounds (default 3). A setting is
extra text for ``XLA_FLAGS`` on top of what ``sosmc._jax`` adds (a backend option sosmc already sets keeps the
user's entry). The programs: ``lawnmower_25x15`` SMC and SOSMC (windowed) single runs of 20 000 steps, and
256 SMC runs x 1000 steps batched (the JAX loop, ``jit(tiled)``). Compile CPU time is user + system time of
the process during ``compile()``; run time is the median of 5 calls. Prints medians per setting and whether
each setting's outputs equal the first setting's to the bit (else the largest relative difference).

Usage: ``python benchmarks/xla_options.py [--repeats R] [SETTING ...]``; with no setting, the tenth round's
three: sosmc's defaults, the MLIR fusion emitters back on (``SOSMC_XLA_DEFAULTS=0`` with sosmc's other
options), and loop unrolling off as well. Writes ``benchmarks/xla_options.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
_OTHERS = "xla_cpu_flatten_after_fusion=true,xla_cpu_small_while_loop_byte_threshold=1000000000000"

def _wide() -> str:
    """sosmc's vector-width flag where it sets one (AVX-512), so that the MLIR setting differs in the emitter only."""
    from sosmc._jax import _VECTOR_WIDTH, _has_avx512

    return f" --{_VECTOR_WIDTH}=512" if _has_avx512() else ""


SETTINGS = {  # name: (XLA_FLAGS, SOSMC_XLA_DEFAULTS)
    "mlir emitters": (f"--xla_backend_extra_options={_OTHERS}" + _wide(), "0"),
    "elemental (sosmc's default)": ("", "1"),
    "elemental + no loop unrolling": ("--xla_backend_extra_options=xla_cpu_disable_loop_unrolling=true", "1"),
}

WORKER = r'''
import json, resource, sys, time
import numpy as np
import jax, jax.numpy as jnp
from sosmc.io.scenarios import load_scenario
from sosmc.sim.batch import _kernel
from sosmc.sim.loop import closed_loop, numerics_of

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

scn = load_scenario("lawnmower_25x15")
veh, ref, x0, unc = scn.vehicle, scn.reference, scn.initial_state(), scn.plant_uncertainty()
out, leaves = {}, {}
for ctl, B in (("smc", 0), ("sosmc", 0), ("smc", 256)):
    ctrl = scn.controller(ctl)
    if B == 0:
        args = (veh, unc, ref, ctrl, x0)
        low = closed_loop.lower(*args, dt=scn.dt, n_steps=scn.n_steps, record=False)
    else:
        uncs = jax.tree_util.tree_map(lambda a: jnp.stack([a] * B), unc)
        args = (veh, uncs, ref, ctrl, x0, None, None, None)  # cond, streams, table
        low = _kernel(frozenset({"unc"}), float(scn.dt), 1000, False, 1, 1, True, numerics_of("exact")).lower(*args)
    c0 = cpu()
    fn = low.compile()
    compile_cpu = cpu() - c0
    result = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    name = f"{ctl} x{B}" if B else f"{ctl} single"
    out[name] = dict(compile_cpu_s=compile_cpu, run_s=float(np.median(times)))
    for i, leaf in enumerate(jax.tree_util.tree_leaves(result)):
        leaves[f"{name}/{i}"] = np.asarray(leaf)
np.savez(sys.argv[1], **leaves)
print(json.dumps(out))
'''


def run_setting(flags: str, defaults: str, npz: Path) -> dict:
    env = dict(os.environ, XLA_FLAGS=flags, SOSMC_XLA_DEFAULTS=defaults, SOSMC_NATIVE="0", SOSMC_JAX_CACHE="0")
    proc = subprocess.run([sys.executable, "-c", WORKER, str(npz)], env=env, capture_output=True, text=True,
                          check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def differ(a: Path, b: Path) -> float:
    """0.0 if every output is equal to the bit, else the largest relative difference."""
    import numpy as np

    x, y = np.load(a), np.load(b)
    worst = 0.0
    for k in x.files:
        p, q = x[k], y[k]
        if p.dtype.kind == "f" and not np.array_equal(p, q, equal_nan=True):
            worst = max(worst, float(np.nanmax(np.abs(p - q) / np.maximum(np.abs(p), 1e-300))))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("settings", nargs="*", help="extra XLA_FLAGS text, one setting each")
    a = ap.parse_args()
    settings = {s: (s, "1") for s in a.settings} if a.settings else SETTINGS
    rows = {name: [] for name in settings}
    with tempfile.TemporaryDirectory() as tmp:
        npz = {name: Path(tmp) / f"{i}.npz" for i, name in enumerate(settings)}
        for _ in range(a.repeats):
            for name, (flags, defaults) in settings.items():
                rows[name].append(run_setting(flags, defaults, npz[name]))
        first = next(iter(settings))
        bits = {name: differ(npz[first], npz[name]) for name in settings}
    summary = {}
    for name, runs in rows.items():
        summary[name] = {prog: {k: statistics.median(r[prog][k] for r in runs) for k in runs[0][prog]}
                         for prog in runs[0]}
        summary[name]["max_relative_difference_to_first"] = bits[name]
    (HERE / "xla_options.json").write_text(json.dumps(dict(repeats=a.repeats, load=os.getloadavg(), medians=summary),
                                                      indent=1))
    for name, progs in summary.items():
        cells = ", ".join(f"{p}: compile {v['compile_cpu_s']:.2f} s CPU, run {1e3 * v['run_s']:.1f} ms"
                          for p, v in progs.items() if isinstance(v, dict))
        print(f"{name}: {cells}; outputs vs {first!r}: {progs['max_relative_difference_to_first']:.2g}")


if __name__ == "__main__":
    main()
