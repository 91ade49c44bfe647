"""The NMPC's cost in time (docs/control.md, "Nonlinear MPC"): a run timed apart from its compilation.

:func:`timed_run` compiles a :class:`~sosmc.studies.run.Plan` ahead of time, then runs it; the run's
wall time divided by its control instants (one horizon solve each) is the per-solve time. The run's
time includes the plant's own RK4 steps between instants (for SMC that whole run takes a few ms).
"""

from __future__ import annotations

import time
from typing import NamedTuple

from .run import Plan, Run, execute, plan


class SolveTiming(NamedTuple):
    """Wall times (s) of one run: its compilation, the run itself, its control instants and the time per solve."""

    compile_s: float
    run_s: float
    solves: int
    per_solve_s: float

    def line(self) -> str:
        return (f"NMPC: {self.solves} solves, {1e3 * self.per_solve_s:.2f} ms per solve "
                f"(run {self.run_s:.2f} s after {self.compile_s:.1f} s compiling)")


def control_instants(p: Plan) -> int:
    """The number of control instants (planner calls) of a plan: every ``control_every`` steps from k = 0."""
    n, every = p.kwargs["n_steps"], p.kwargs["control_every"]
    return -(-n // every)


def timed_execute(p: Plan) -> tuple[Run, SolveTiming]:
    """Compile the plan, then run it (:func:`~sosmc.studies.run.execute`); the run's time per control instant."""
    t0 = time.perf_counter()
    p.compile()
    t1 = time.perf_counter()
    r = execute(p)
    t2 = time.perf_counter()
    solves = control_instants(p)
    return r, SolveTiming(t1 - t0, t2 - t1, solves, (t2 - t1) / max(1, solves))


def timed_run(scenario, controller: str = "nmpc", **options) -> tuple[Run, SolveTiming]:
    """:func:`~sosmc.studies.run.simulate` with the time per control instant (options as there)."""
    return timed_execute(plan(scenario, controller, **options))
