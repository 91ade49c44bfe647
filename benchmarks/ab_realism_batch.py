"""Batched runs with a current and sensor noise, several checkouts side by side:
``python benchmarks/ab_realism_batch.py NAME=CHECKOUT ... [--rounds 3]`` (e.g. ``old=/tmp/old new=.``).

Each round starts one fresh process per checkout, in turn, with ``PYTHONPATH=<checkout>/src``. The worker times
``simulate_batch`` on ``lawnmower_25x15`` with a wandering current and noisy sensors appended (the tests'
``tests/realism_tables.py``; the thruster layout meters the energy): 256 drawn plants x 1000 steps, one stream
key per run, SMC and SOSMC, on XLA's loop (``kernel="jax"``) and the compiled one (``kernel="native"``); the
median and least of 5 calls after a warm-up. A checkout whose ``simulate_batch`` takes ``streams`` gets them with
the conditions shared; an older one gets the conditions tiled per run (``with_streams``), as its studies did. The
effort sums are printed so that the runs can be seen to be the same (to rounding). Writes
``benchmarks/ab_realism_batch.json``. Run it with a Python that has the dependencies but not sosmc installed.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent


def worker() -> dict:
    import jax
    import numpy as np

    import sosmc
    from sosmc.io.scenarios import scenario_from_dict
    from sosmc.io.uncertainty import random_bounds
    from sosmc.model.plant import draw_random
    from sosmc.sim.batch import simulate_batch, with_streams

    sys.path.insert(0, str(HERE.parent / "tests"))
    from realism_tables import REALISM

    path = Path(sosmc.__file__).parent / "scenarios" / "lawnmower_25x15.toml"
    scn = scenario_from_dict(tomllib.loads(path.read_text() + REALISM), base=path.parent)
    veh, ref, x0 = scn.vehicle, scn.reference, scn.initial_state()
    B = 256
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), random_bounds()))(
        jax.numpy.arange(B))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(1), i))(jax.numpy.arange(B))
    cond = scn.conditions()
    if "streams" in inspect.signature(simulate_batch).parameters:
        given = dict(conditions=cond, streams=keys, batched=("unc",))
    else:
        given = dict(conditions=with_streams(cond, keys), batched=("unc", "cond"))
    out = {"sosmc": str(Path(sosmc.__file__).resolve())}
    for kernel in ("jax", "native"):
        for kind in ("smc", "sosmc"):
            ctrl = scn.controller(kind)
            kw = dict(dt=scn.dt, n_steps=1000, chunk_size=B, mode="metrics", kernel=kernel, **given)
            simulate_batch(veh, uncs, ref, ctrl, x0, **kw)
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                r = simulate_batch(veh, uncs, ref, ctrl, x0, **kw)
                ts.append(time.perf_counter() - t0)
            out[f"{kernel} {kind}"] = (statistics.median(ts), float(np.sum(r.metrics["effort"])), min(ts))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkouts", nargs="*", metavar="NAME=CHECKOUT")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker()))
        return
    trees = {name: Path(path).resolve() for name, path in (c.split("=", 1) for c in a.checkouts)}
    got: dict = {name: [] for name in trees}
    for _ in range(a.rounds):
        for name, tree in trees.items():
            env = dict(os.environ, PYTHONPATH=str(tree / "src"))
            line = subprocess.run([sys.executable, __file__, "--worker"], env=env, check=True, capture_output=True,
                                  text=True).stdout.strip().splitlines()[-1]
            res = json.loads(line)
            if not Path(res.pop("sosmc")).is_relative_to(tree):
                sys.exit(f"{name}: the worker imported another sosmc than {tree}'s (is sosmc installed?)")
            got[name].append(res)
    rows = {}
    for name, runs in got.items():
        med = {k: statistics.median(r[k][0] for r in runs) for k in runs[0]}
        low = {k: min(r[k][2] for r in runs) for k in runs[0]}
        rows[name] = {k: dict(median_ms=round(v * 1e3, 2), min_ms=round(low[k] * 1e3, 2), effort=runs[0][k][1])
                      for k, v in med.items()}
        print(name, json.dumps(rows[name]))
    info = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), load=os.getloadavg(),
                rounds=a.rounds, checkouts={k: str(v) for k, v in trees.items()})
    HERE.joinpath("ab_realism_batch.json").write_text(json.dumps(dict(info=info, results=rows), indent=1))


if __name__ == "__main__":
    main()
