"""The JAX loop of several checkouts, timed side by side: ``python benchmarks/ab_jax_loop.py NAME=CHECKOUT ...``
(for example ``old=/tmp/old new=.``, a ``git worktree`` of an earlier commit and this one).

Each round starts one fresh process per checkout, in turn, with ``PYTHONPATH=<checkout>/src``; it times, with that
checkout's package, single XLA runs of ``lawnmower_25x15`` (20 000 steps, SMC and SOSMC windowed, metrics only:
the median of 9 calls of the compiled program) and the JAX batched loop (``simulate_batch(kernel="jax")``, 256
drawn plants x 1000 steps: the median of 7 calls). Prints each checkout's medians over the rounds (and the least of
all its calls: on a machine shared with others, the minima move less), SOSMC / SMC, and
the effort (equal across checkouts to rounding, or the comparison is void); writes ``benchmarks/ab_jax_loop.json``.
Run it with a Python that has the dependencies but not sosmc installed: an installed sosmc (an editable one above
all) is imported instead of each checkout's, and the script refuses.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path


def worker() -> dict:
    import jax

    import sosmc
    from sosmc.io.scenarios import load_scenario
    from sosmc.io.uncertainty import random_bounds
    from sosmc.model.plant import draw_random
    from sosmc.sim.batch import simulate_batch
    from sosmc.sim.loop import closed_loop

    scn = load_scenario("lawnmower_25x15")
    veh, unc, ref, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.initial_state()
    out = {"sosmc": str(Path(sosmc.__file__).resolve())}
    for kind in ("smc", "sosmc"):
        ctrl = scn.controller(kind)
        run = closed_loop.lower(veh, unc, ref, ctrl, x0, dt=scn.dt, n_steps=scn.n_steps, record=False).compile()
        out[f"single {kind}"] = timed(lambda: jax.block_until_ready(run(veh, unc, ref, ctrl, x0)), 9,
                                      lambda r: float(r.metrics["effort"]))
    B = 256
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), random_bounds()))(
        jax.numpy.arange(B))
    for kind in ("smc", "sosmc"):
        ctrl = scn.controller(kind)
        kw = dict(dt=scn.dt, n_steps=1000, chunk_size=B, mode="metrics", kernel="jax")
        simulate_batch(veh, uncs, ref, ctrl, x0, **kw)
        out[f"batch {kind}"] = timed(lambda: simulate_batch(veh, uncs, ref, ctrl, x0, **kw), 7, batch_effort)
    return out


def timed(call, repeats: int, effort) -> tuple:
    """(median s, effort(the last result), least s) of ``repeats`` calls of ``call()``: a worker's entry."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = call()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), effort(r), min(ts)


def batch_effort(res) -> float:
    """The sum of a batch's efforts (equal across checkouts to rounding, or the comparison is void)."""
    import numpy as np

    return float(np.sum(res.metrics["effort"]))


def compare(script: str, doc: str, worker, out: Path, summarise=None) -> None:
    """The command line of an A/B script (``NAME=CHECKOUT ... [--rounds N]``, described by ``doc``): each round
    runs ``script --worker`` once per checkout, in turn, in a fresh process with ``PYTHONPATH=<checkout>/src``;
    ``worker()`` returns
    {label: (median s, effort, least s)} and the sosmc it imported. Prints and writes (``out``) each checkout's
    medians over the rounds and least of all calls; ``summarise(rows, medians, minima)`` adds to a checkout's row."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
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
            line = subprocess.run([sys.executable, script, "--worker"], env=env, check=True, capture_output=True,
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
        if summarise is not None:
            summarise(rows[name], med, low)
        print(name, json.dumps(rows[name]))
    info = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), load=os.getloadavg(),
                rounds=a.rounds, checkouts={k: str(v) for k, v in trees.items()})
    out.write_text(json.dumps(dict(info=info, results=rows), indent=1))


def ratios(row: dict, med: dict, low: dict) -> None:
    """SOSMC / SMC of the single and the batched runs, by medians and by minima."""
    for path in ("single", "batch"):
        row[f"{path} sosmc/smc"] = round(med[f"{path} sosmc"] / med[f"{path} smc"], 3)
        row[f"{path} sosmc/smc by minima"] = round(low[f"{path} sosmc"] / low[f"{path} smc"], 3)


def main() -> None:
    compare(__file__, __doc__, worker, Path(__file__).with_name("ab_jax_loop.json"), ratios)


if __name__ == "__main__":
    main()
