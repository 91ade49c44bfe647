"""Recorded batches (``simulate_batch(mode="trajectory")``) in XLA's loop and in the compiled one, in one process:
``python benchmarks/recorded_batch.py [--calls 7]``.

``lawnmower_25x15`` (20 000 steps), SMC and SOSMC windowed, the gains spread over the runs (as a frontier's sweep
does), B = 8 and 64 runs, recorded every step and every 10th. Each configuration is built and called once first
(the time to its first result, the compiler's included, is printed as ``first``), then the two loops are called
in turn ``--calls`` times; the median and least of those calls, their ratio, and the largest difference of the
records to the JAX loop's (relative to each series' largest value). Writes ``benchmarks/recorded_batch.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=7)
    a = ap.parse_args()

    import jax
    import numpy as np

    import sosmc
    from sosmc.sim.batch import LOOPS, simulate_batch, stack

    scn = sosmc.load_scenario("lawnmower_25x15")
    rows = []
    for B in (8, 32, 64):
        for every in (1, 10):
            for kind in ("smc", "sosmc"):
                base = scn.controller(kind)
                spread = np.linspace(0.5, 2.0, B)
                ctrls = [base.replace(lam=base.lam * s) if kind == "smc" else base.replace(delta=base.delta * s)
                         for s in spread]
                args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, stack(ctrls), scn.initial_state())
                kw = dict(dt=scn.dt, n_steps=scn.n_steps, batched=("ctrl",), mode="trajectory", record_every=every)
                first, out, loop = {}, {}, {}
                for kernel in ("jax", "native"):
                    t0 = time.perf_counter()
                    out[kernel] = simulate_batch(*args, kernel=kernel, **kw)
                    first[kernel] = time.perf_counter() - t0
                    loop[kernel] = LOOPS[-1][1]
                ts = {"jax": [], "native": []}
                for _ in range(a.calls):
                    for kernel in ts:
                        t0 = time.perf_counter()
                        simulate_batch(*args, kernel=kernel, **kw)
                        ts[kernel].append(time.perf_counter() - t0)
                diff = 0.0
                for k, want in out["jax"].records.items():
                    got, want = np.asarray(out["native"].records[k], float), np.asarray(want, float)
                    diff = max(diff, float(np.abs(got - want).max()) / max(1.0, float(np.abs(want).max())))
                med = {k: statistics.median(v) for k, v in ts.items()}
                row = dict(runs=B, record_every=every, controller=kind, loop=loop["native"],
                           first_s={k: round(v, 2) for k, v in first.items()},
                           median_ms={k: round(v * 1e3, 1) for k, v in med.items()},
                           min_ms={k: round(min(v) * 1e3, 1) for k, v in ts.items()},
                           jax_over_native=round(med["jax"] / med["native"], 2), records_rel_diff=diff)
                print(json.dumps(row), flush=True)
                rows.append(row)
    info = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), load=os.getloadavg(),
                jax=jax.__version__, calls=a.calls)
    Path(__file__).with_name("recorded_batch.json").write_text(json.dumps(dict(info=info, results=rows), indent=1))


if __name__ == "__main__":
    main()
