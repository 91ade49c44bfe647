"""The compiled loop's kernels of several checkouts, timed side by side: ``python benchmarks/ab_kernels.py
NAME=CHECKOUT ...`` (for example ``old=/tmp/old new=.``, a ``git worktree`` of an earlier commit and this one).

For each checkout and each variant (``smc`` and ``sosmc_windowed`` unless ``--variants`` says otherwise), that
checkout's own ``benchmarks/costate_cost.py`` builds the generated C in a fresh process with that checkout's
package, and saves it with one call's input buffers (256 runs x 1000 steps of ``lawnmower_25x15``). This
process compiles every kernel with the package's flags and calls them directly (ctypes, one thread),
``--rounds`` times each, interleaved, so that a busy spell on a shared machine slows them all alike.

Prints one row per kernel: C statements, divisions, min and median time, median / the first kernel's median,
and the effort summed over the runs (equal across checkouts to rounding, or the comparison is void).
Writes ``benchmarks/ab_kernels.json``. Run it with a Python that has the dependencies but not sosmc installed: an
installed sosmc (an editable one above all) is imported instead of each checkout's, and the script refuses.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkouts", nargs="+", metavar="NAME=CHECKOUT")
    ap.add_argument("--variants", default="smc,sosmc_windowed")
    ap.add_argument("--rounds", type=int, default=25)
    a = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from costate_cost import load_kernel  # this checkout's, beside this script

    trees = dict(c.split("=", 1) for c in a.checkouts)
    for name, root in trees.items():  # an installed sosmc (an editable install above all) shadows PYTHONPATH
        src = Path(root).resolve() / "src"
        found = subprocess.run([sys.executable, "-c", "import sosmc; print(sosmc.__file__)"], check=True, text=True,
                               capture_output=True, env={**os.environ, "PYTHONPATH": str(src)}).stdout.strip()
        if not Path(found).resolve().is_relative_to(src):
            sys.exit(f"error: with PYTHONPATH={src} this Python imports sosmc from {found}, so '{name}' would time "
                     "another checkout's code; run this script with a Python that has the dependencies but not sosmc "
                     "installed (a venv whose .pth names this one's site-packages will do)")
    runs, steps = 256, 1000
    kernels = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, root in trees.items():
            root = Path(root).resolve()
            for v in a.variants.split(","):
                env = {**os.environ, "PYTHONPATH": str(root / "src"), "SOSMC_NATIVE_THREADS": "1",
                       "SOSMC_CACHE_DIR": f"{tmp}/{name}", "SOSMC_JAX_CACHE": "0"}
                dump = Path(tmp) / f"{name}_{v}.pkl"
                subprocess.run([sys.executable, str(root / "benchmarks" / "costate_cost.py"), "--worker", v, str(runs),
                                str(steps), str(dump)], check=True, env=env, capture_output=True, text=True)
                saved = pickle.loads(dump.read_bytes())
                kernels[f"{name} {v}"] = dict(call=load_kernel(saved, Path(tmp) / f"{name}_{v}"),
                                              statements=saved["source"].count(";"),
                                              divisions=saved["source"].count(" / "), effort_sum=saved["effort_sum"])
                print(f"  built {name} {v}", flush=True)
        times: dict = {k: [] for k in kernels}
        for _ in range(a.rounds):
            for k, kern in kernels.items():
                fn, n_tiles, ip, op, *_ = kern["call"]
                t0 = time.perf_counter()
                fn(0, n_tiles, ctypes.cast(ip, ctypes.c_void_p), ctypes.cast(op, ctypes.c_void_p))
                times[k].append(time.perf_counter() - t0)
    first = statistics.median(next(iter(times.values())))
    print(f"\n{runs} runs x {steps} steps, one thread, {a.rounds} interleaved calls each, load {os.getloadavg()}")
    print("| kernel | C statements | divisions | min | median | ÷ first | effort, sum over runs |")
    print("|---|---|---|---|---|---|---|")
    rows = {}
    for k, t in times.items():
        kern = kernels[k]
        rows[k] = {"min_s": min(t), "median_s": statistics.median(t), "statements": kern["statements"],
                   "divisions": kern["divisions"], "effort_sum": kern["effort_sum"]}
        print(f"| {k} | {kern['statements']} | {kern['divisions']} | {min(t) * 1e3:.1f} ms | "
              f"{statistics.median(t) * 1e3:.1f} ms | {statistics.median(t) / first:.3f} | {kern['effort_sum']:.12e} |")
    Path(__file__).with_name("ab_kernels.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
