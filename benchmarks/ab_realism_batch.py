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

import inspect
import sys
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent


def worker() -> dict:
    import jax

    import sosmc
    from sosmc.io.scenarios import scenario_from_dict
    from sosmc.io.uncertainty import random_bounds
    from sosmc.model.plant import draw_random
    from sosmc.sim.batch import simulate_batch, with_streams

    sys.path.insert(0, str(HERE.parent / "tests"))
    from ab_jax_loop import batch_effort, timed  # beside this script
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
            out[f"{kernel} {kind}"] = timed(lambda: simulate_batch(veh, uncs, ref, ctrl, x0, **kw), 5, batch_effort)
    return out


def main() -> None:
    from ab_jax_loop import compare  # beside this script

    compare(__file__, __doc__, worker, HERE / "ab_realism_batch.json")


if __name__ == "__main__":
    main()
