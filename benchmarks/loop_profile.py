"""Where a single XLA run's time goes, instruction by instruction: ``python benchmarks/loop_profile.py [smc sosmc]``.

For each controller, a child process compiles the single-run loop of ``lawnmower_25x15`` (20 000 steps, metrics
only, its reference table made once) and calls it without pause. ``perf record`` samples it for a few seconds,
and ``gdb``, attached to the same process, disassembles the compiled function that holds the hottest sample:
XLA registers its code with gdb's JIT interface, so the function has a name. Both tools must be on the PATH
(perf's software clock is enough: a virtual machine without hardware counters still samples).

Printed per controller: the function's instructions and its share of the samples, then every backward jump
longer than 200 bytes (a loop: the steps, the RK4 stages) with its instructions by kind (arithmetic, loads and
stores of floats, loads of addresses, the rest) and its share of the samples. Writes
``benchmarks/loop_profile.json``. The C emitted for the batched loop is another matter (costate_cost.py).
"""

from __future__ import annotations

import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import sys, time, jax
from sosmc.io.scenarios import load_scenario
from sosmc.sim import loop as L
scn = load_scenario("lawnmower_25x15")
veh, unc, ref, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.initial_state()
ctrl = scn.controller(sys.argv[1])
kw = dict(dt=scn.dt, n_steps=scn.n_steps, record=False)
table = L.reference_table(veh, ref, ctrl, x0, **kw)
run = L.closed_loop.lower(veh, unc, ref, ctrl, x0, table=table, **kw).compile()
jax.block_until_ready(run(veh, unc, ref, ctrl, x0, table=table))
print("ready", flush=True)
t0 = time.time()
while time.time() - t0 < float(sys.argv[2]):
    jax.block_until_ready(run(veh, unc, ref, ctrl, x0, table=table))
"""

LINE = re.compile(r"(?:=>)?\s*0x([0-9a-f]+)(?: <[^>]*>)?:\s*(.*)")


def kind(ins: str) -> str:
    """The class of one AT&T instruction: float arithmetic, float load/store/move, address load, or other."""
    op, _, args = ins.partition(" ")
    args = args.strip()
    memory_first = bool(re.match(r"-?(0x[0-9a-f]+)?\(", args))
    memory_last = bool(re.search(r",\s*-?(0x[0-9a-f]+)?\([^)]*\)$", args))
    if op in ("mov", "movabs", "lea"):
        return "address/integer load" if memory_first else "integer store" if memory_last else "integer move"
    if op in ("vmovsd", "vmovupd", "vmovups", "vmovapd", "vmovq"):
        return "float load" if memory_first else "float store" if memory_last else "float move"
    if op.startswith("v") and (op.endswith("sd") or op.endswith("pd")):
        return "float arithmetic" + (" (memory operand)" if "(" in args else "")
    return "other"


def profile(controller: str, seconds: float = 6.0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        child = subprocess.Popen([sys.executable, "-c", CHILD, controller, str(seconds + 30)], stdout=subprocess.PIPE,
                                 text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            data = os.path.join(tmp, "perf.data")
            subprocess.run(["perf", "record", "-q", "-p", str(child.pid), "-o", data, "--", "sleep", str(seconds)],
                           check=True, capture_output=True)
            ips = collections.Counter(int(line, 16) for line in subprocess.run(
                ["perf", "script", "-i", data, "-F", "ip"], check=True, capture_output=True,
                text=True).stdout.split())
            gdb = ["gdb", "-p", str(child.pid), "-batch"]
            top = ips.most_common(1)[0][0]
            sym = subprocess.run(gdb + ["-ex", f"info symbol {top:#x}"], capture_output=True, text=True).stdout
            m = re.search(r"^(\S+) \+ (\d+) in section", sym, re.M)
            if m is None:
                raise SystemExit(f"gdb could not name the hottest address {top:#x}: {sym.strip()[-200:]}")
            name, start = m.group(1), top - int(m.group(2))
            dis = subprocess.run(gdb + ["-ex", f"disassemble {start:#x},{start + 200_000:#x}"], capture_output=True,
                                 text=True).stdout
        finally:
            child.kill()
            child.wait()
    ins = [(int(a, 16), t) for a, t in (LINE.match(line).groups() for line in dis.splitlines() if LINE.match(line))]
    end = next(i for i, (_, t) in enumerate(ins) if t.startswith("ret"))
    fn = ins[: end + 1]
    lo, hi, total = fn[0][0], fn[-1][0], sum(ips.values())
    inside = sum(c for a, c in ips.items() if lo <= a <= hi)
    loops = []
    for a, t in fn:
        jump = re.match(r"j\w+\s+0x([0-9a-f]+)", t)
        if jump and a - int(jump.group(1), 16) > 200:
            first = int(jump.group(1), 16)
            body = [tt for x, tt in fn if first <= x <= a]
            loops.append(dict(offsets=[first - lo, a - lo], instructions=len(body),
                              samples=round(sum(c for x, c in ips.items() if first <= x <= a) / inside, 3),
                              kinds=dict(collections.Counter(kind(tt) for tt in body).most_common())))
    return dict(function=name, instructions=len(fn), share_of_samples=round(inside / total, 3), loops=loops)


def main() -> None:
    missing = [tool for tool in ("perf", "gdb") if shutil.which(tool) is None]
    if missing:
        raise SystemExit(f"loop_profile.py needs {' and '.join(missing)} on the PATH")
    out = {"load": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")}
    for controller in sys.argv[1:] or ["smc", "sosmc"]:
        res = out[controller] = profile(controller)
        print(f"{controller}: {res['function']}, {res['instructions']} instructions, "
              f"{res['share_of_samples']:.0%} of the samples")
        for loop in res["loops"]:
            kinds = ", ".join(f"{k} {v}" for k, v in loop["kinds"].items())
            print(f"  loop at {loop['offsets'][0]}..{loop['offsets'][1]}: {loop['instructions']} instructions, "
                  f"{loop['samples']:.0%} of the function's samples; {kinds}")
    Path(__file__).with_name("loop_profile.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
