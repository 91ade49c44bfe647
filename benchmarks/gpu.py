"""Batched throughput of the JAX loop on whatever device JAX computes on: ``python benchmarks/gpu.py``.

Made for a GPU (issue 12, item 5: B = 10^4 to 10^6 runs), and runs unchanged on the CPU, where
it measures the JAX loop (not the compiled C loop, which is for the CPU only). For each
controller (SMC, SOSMC windowed) and each batch size B it draws B random plants of
``lawnmower_25x15`` (the ``random`` set of a Monte Carlo study), runs them in chunks of at most
``--chunk`` runs (default: what ``simulate_batch`` chooses on this device, 2^18 on a GPU),
``--steps`` steps each, first once to compile, then ``--repeats`` times, and records the median
wall time as vehicle-steps per second, with the device, its peak memory and the machine's load.
A size whose first (compiling) call takes longer than ``--budget-s`` ends the sweep for that
controller, so a slow device cannot run for hours.

Writes ``--out`` (default ``benchmarks/gpu.json``) and prints a Markdown table. Nothing in the
package depends on this script or on a GPU. With a CUDA jaxlib (``pip install "jax[cuda12]"``)
JAX picks the GPU by itself; ``JAX_PLATFORMS=cpu`` forces the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import SCENARIO, first_and_repeats  # noqa: E402


def device_info() -> dict:
    import sosmc  # noqa: F401  (first: its XLA options apply only if set before JAX starts a backend)
    import jax
    import jaxlib

    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": str(getattr(dev, "device_kind", dev)),
            "devices": len(jax.devices()), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "python": platform.python_version(), "cores": os.cpu_count(), "load_average_at_start": os.getloadavg()}


def peak_bytes() -> int | None:
    import jax

    try:
        return int((jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use", 0)) or None
    except Exception:  # noqa: BLE001 -- the CPU reports no device memory
        return None


def measure(controller: str, B: int, steps: int, repeats: int, chunk: int | None) -> dict:
    """One controller and batch size: the first call (compiling), then the median of ``repeats`` calls."""
    import jax
    import numpy as np

    from sosmc.io.scenarios import load_scenario
    from sosmc.io.uncertainty import random_bounds
    from sosmc.model.plant import draw_random
    from sosmc.sim.batch import simulate_batch

    scn = load_scenario(SCENARIO)
    bounds = random_bounds()
    uncs = jax.jit(jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), bounds)))(
        jax.numpy.arange(B))
    jax.block_until_ready(uncs)
    args = (scn.vehicle, uncs, scn.reference, scn.controller(controller), scn.initial_state())
    kw = dict(dt=scn.dt, n_steps=steps, mode="metrics", kernel="jax", chunk_size=chunk)
    first, times, r = first_and_repeats(lambda: simulate_batch(*args, **kw), repeats)
    med = statistics.median(times) if times else first
    return {"controller": controller, "B": B, "n_steps": steps, "chunk": chunk, "first_call_s": first,
            "run_s_median": med, "run_s_all": times, "vehicle_steps_per_s": B * steps / med,
            "peak_device_bytes": peak_bytes(), "diverged": int(np.sum(r.failed)),
            "effort_mean": float(np.nanmean(r.metrics["effort"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--controllers", nargs="+", default=["smc", "sosmc"], choices=["smc", "sosmc"])
    ap.add_argument("--steps", type=int, default=1000, help="steps per run (h = 0.01 s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=None, help="runs per chunk (default: simulate_batch's choice)")
    ap.add_argument("--budget-s", type=float, default=120.0,
                    help="stop a controller's sweep after a size whose first call took longer")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("gpu.json"))
    a = ap.parse_args()
    info = device_info()
    print(f"device: {info['device']} ({info['backend']}), jax {info['jax']}, load {info['load_average_at_start']}",
          flush=True)
    rows = []
    for controller in a.controllers:
        for B in a.sizes:
            row = measure(controller, B, a.steps, a.repeats, a.chunk)
            rows.append(row)
            print(f"  {controller} B = {B}: {row['vehicle_steps_per_s']:.3e} vehicle-steps/s "
                  f"(first call {row['first_call_s']:.1f} s, median {row['run_s_median']:.3g} s)", flush=True)
            if row["first_call_s"] > a.budget_s:
                break
    info["load_average_at_end"] = os.getloadavg()
    tmp = a.out.with_suffix(".json.part")
    tmp.write_text(json.dumps({"machine": info, "runs": rows}, indent=1))
    tmp.replace(a.out)
    print(f"\n{SCENARIO}, {a.steps} steps per run, the JAX loop on {info['device']} ({info['backend']})")
    print("| controller | B | vehicle-steps/s | first call (compile + run) | median run | peak device memory |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        mem = f"{r['peak_device_bytes'] / 2**30:.1f} GiB" if r["peak_device_bytes"] else "n/a"
        print(f"| {r['controller']} | {r['B']:,} | {r['vehicle_steps_per_s']:.3e} | {r['first_call_s']:.1f} s | "
              f"{r['run_s_median']:.3g} s | {mem} |")


if __name__ == "__main__":
    main()
