"""A/B of two installed versions of sosmc on one machine: single SMC and SOSMC-windowed runs and batched
B = 1024 throughput, each version in a fresh process, alternating, two rounds.

Usage: ``python benchmarks/ab_layering.py OLD_PYTHON NEW_PYTHON``: the interpreters of two virtual
environments, OLD with sosmc before the layering (commit 8e6d5b8: modules sosmc.scenario, sosmc.simulate,
...) and NEW with the layered package. Writes ``benchmarks/ab_layering.json`` and prints the ratios.
"""
import json
import statistics
import subprocess
import sys
from pathlib import Path
CODE = r'''
import time, statistics, json, sys
import jax, numpy as np
new = sys.argv[1] == "new"
if new:
    from sosmc.io.scenarios import load_scenario
    from sosmc.sim.loop import closed_loop
    from sosmc.sim.batch import simulate_batch
    from sosmc.model.plant import draw_random
    from sosmc.io.uncertainty import random_bounds
else:
    from sosmc.scenario import load_scenario
    from sosmc.simulate import closed_loop
    from sosmc.batch import simulate_batch
    from sosmc.plant import draw_random, random_bounds
scn = load_scenario("lawnmower_25x15")
out = {}
for kind in ("smc", "sosmc"):
    ctrl = scn.controller(kind)
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl, scn.initial_state())
    f = lambda: jax.block_until_ready(closed_loop(*args, dt=0.01, n_steps=20000, record=False).metrics["effort"])
    t0 = time.perf_counter(); f(); comp = time.perf_counter() - t0
    ts = []
    for _ in range(7):
        t0 = time.perf_counter(); f(); ts.append(time.perf_counter() - t0)
    out[kind] = dict(compile_s=comp, run_s=statistics.median(ts), steps_per_s=20000 / statistics.median(ts))
B = 1024
keys = jax.random.split(jax.random.PRNGKey(0), B)
bounds = random_bounds(0.0, 2.0, 1.0)
uncs = jax.vmap(lambda k: draw_random(k, bounds))(keys)
ctrl = scn.controller("smc")
g = lambda: simulate_batch(scn.vehicle, uncs, scn.reference, ctrl, scn.initial_state(), dt=0.01, n_steps=1000, chunk_size=B)
g()
ts = []
for _ in range(3):
    t0 = time.perf_counter(); g(); ts.append(time.perf_counter() - t0)
out["batched_1024"] = dict(run_s=statistics.median(ts), vehicle_steps_per_s=B * 1000 / statistics.median(ts))
print(json.dumps(out))
'''
res = {"old": [], "new": []}
for rnd in range(2):
    for which, py in (("old", sys.argv[1]), ("new", sys.argv[2])):
        p = subprocess.run([py, "-c", CODE, which], capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin"})
        if p.returncode:
            print(which, p.stderr[-2000:]); sys.exit(1)
        res[which].append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(which, res[which][-1], flush=True)
Path(__file__).with_name("ab_layering.json").write_text(json.dumps(res, indent=1) + "\n")
for k, field in (("smc", "steps_per_s"), ("sosmc", "steps_per_s"), ("batched_1024", "vehicle_steps_per_s"), ("smc", "compile_s")):
    o = statistics.median(r[k][field] for r in res["old"]); n = statistics.median(r[k][field] for r in res["new"])
    print(f"{k} {field}: old {o:.4g} new {n:.4g} new/old {n / o:.3f}")
