"""The kernels compiled at install time against the same sources compiled here: ``python benchmarks/prebuilt.py``.

Captures the compiled loop's input buffers of one ``lawnmower_25x15`` Monte Carlo chunk (64 runs, 400 s each, both
controllers), then times, on one thread, interleaved, each installed variant this CPU runs (``sosmc.sim.native.
prebuilt``: avx512, avx2, base) and the same source compiled on the spot with ``-march=native`` (``toolchain.build``),
and checks that every variant returns the same final state as the first. Prints a Markdown table.
"""

from __future__ import annotations

import os
import statistics
import time

os.environ["SOSMC_NATIVE_THREADS"] = "1"
os.environ.setdefault("SOSMC_JAX_CACHE", "0")

import numpy as np  # noqa: E402

from sosmc.sim import native  # noqa: E402
from sosmc.sim.native import prebuilt, toolchain  # noqa: E402
import sosmc.sim.batch as batch  # noqa: E402
from sosmc.studies.montecarlo.draws import run_chunk  # noqa: E402
from sosmc.studies.montecarlo.spec import make_spec  # noqa: E402

REPEATS = 7


def capture():
    """(kernel, its inputs) of each controller's loop in a 64-run chunk."""
    calls, real = [], native.Kernel.__call__

    def spy(self, *arrays):
        calls.append((self, [np.array(a) for a in arrays]))
        return real(self, *arrays)

    native.Kernel.__call__ = spy
    batch.NATIVE_MIN_WORK = 1
    try:
        run_chunk(make_spec("lawnmower_25x15", 64).to_dict(), 0)
    finally:
        native.Kernel.__call__ = real
    return calls


def main() -> None:
    lib = prebuilt.library()
    if lib is None:
        raise SystemExit("the kernel library is not installed (pip install . with a C compiler)")
    rows = []
    for (kernel, arrays), name in zip(capture(), ("SMC", "SOSMC windowed")):
        ((program, _),) = kernel._variants.values()
        variants = {}
        for isa, lanes, need in prebuilt.ISAS:
            os.environ["SOSMC_PREBUILT"] = isa
            hit = prebuilt.find(program.source)
            if hit is not None and hit[1] == isa:
                variants[f"installed {isa}"] = hit[0]
        os.environ["SOSMC_PREBUILT"] = "1"
        variants["compiled here (-march=native)"] = toolchain.build(program.source, native.ENTRY)
        key = next(iter(kernel._variants))
        times = {v: [] for v in variants}
        finals = {}
        for _ in range(REPEATS):
            for v, fn in variants.items():
                kernel._variants[key] = (program, fn)
                t0 = time.perf_counter()
                out = kernel(*arrays)
                times[v].append(time.perf_counter() - t0)
                finals[v] = out
        first = next(iter(finals.values()))
        for v in variants:
            same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(finals[v], first))
            rows.append((name, v, statistics.median(times[v]), min(times[v]), same))
    base = {}
    print(f"64 runs x 40 000 steps, one thread, {REPEATS} calls each, interleaved; CPU level {lib.sosmc_cpu_level()}\n")
    print("| loop | kernel | median | min | ÷ compiled here | same bits as the first |")
    print("|---|---|---|---|---|---|")
    for name, v, med, lo, same in rows:
        base.setdefault(name, {})[v] = med
    for name, v, med, lo, same in rows:
        ref = base[name]["compiled here (-march=native)"]
        print(f"| {name} | {v} | {med * 1e3:.0f} ms | {lo * 1e3:.0f} ms | {med / ref:.2f} | {'yes' if same else 'no'} |")


if __name__ == "__main__":
    main()
