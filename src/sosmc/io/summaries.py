"""Text summaries of an optimum and of a delta tuning: the lines ``sosmc optimal``, ``frontier`` and ``tune``
print and ``DIR/report.md`` of a frontier study quotes (duck-typed on the result objects of
:mod:`sosmc.studies.optimal` and :mod:`sosmc.studies.tune`; io never imports studies)."""

from __future__ import annotations


def convergence_line(rep) -> str:
    """How far the solver got: |dJ/df| and |dJ/dv| by the exact discrete adjoint, iterations, wall time."""
    common = (f"  |dJ/df| = {rep.grad_norm:.3g} (at the SMC history {rep.grad_norm0:.3g}); |dJ/dv| (SMC-stabilised "
              f"coordinates) = {rep.grad_norm_v:.3g} (at the SMC history {rep.grad_norm_v0:.3g}); ")
    if rep.method == "ddp":
        return (common + f"Newton decrement {rep.decrement:.3g}; {rep.iterations} DDP iterations, "
                f"{rep.evaluations} forward passes, {rep.wall_s:.1f} s (+ {rep.compile_s:.0f} s compiling); "
                f"converged: {rep.converged} ({rep.message})")
    return (common + f"{rep.iterations} L-BFGS iterations, {rep.evaluations} evaluations, {rep.wall_s:.1f} s; "
            f"converged: {rep.converged} ({rep.message})")


def optimum_lines(res) -> list[str]:
    """An :class:`~sosmc.studies.optimal.OptimalResult`: J against the SMC's, convergence, its metrics."""
    rep = res.report
    nm, cl = res.nominal_metrics, res.closed_loop_metrics or {}
    lines = [
        f"optimum of '{res.scenario}' (Q x {res.q_scale:g}, U x {res.u_scale:g}; RK4 dt = {res.dt:g} s, "
        f"f held on a {res.control_dt:g} s grid, nominal model)",
        f"  J*  = {rep.J:.6g}   J(SMC history) = {rep.J0:.6g}   ratio {rep.J / rep.J0:.4f}"
        f"   (SMC closed loop at dt: {res.J_smc_closed_loop:.6g})",
        convergence_line(rep),
        f"  nominal (open loop): effort {nm['effort']:.6g} N^2 s, RMS path error {nm['path_error_rms_mm']:.2f} mm, "
        f"avg {nm['path_error_avg_mm']:.2f} mm, max {nm['path_error_max_mm']:.1f} mm, "
        f"yaw avg {nm['yaw_error_avg_deg']:.3f} deg",
    ]
    if cl:
        lines.append(f"  on the scenario's plant (SMC tracking x*): effort {cl['effort']:.6g} N^2 s, "
                     f"RMS path error {cl['path_error_rms_mm']:.2f} mm, avg {cl['path_error_avg_mm']:.2f} mm, "
                     f"max {cl['path_error_max_mm']:.1f} mm, yaw avg {cl['yaw_error_avg_deg']:.3f} deg")
    return lines


def tune_lines(tr) -> list[str]:
    """A :class:`~sosmc.studies.tune.TuneResult`: paper and tuned delta, their metrics, the search's cost."""
    names = list(tr.scenario.vehicle.inputs)
    fmt = lambda d: ", ".join(f"{n}={v:.4g}" for n, v in zip(names, d))  # noqa: E731
    out = [f"  paper delta: {fmt(tr.delta_paper)}", f"  tuned delta: {fmt(tr.delta)}"]
    for label, m in (("SMC", tr.smc), ("SOSMC paper delta", tr.paper), ("SOSMC tuned delta", tr.tuned)):
        out.append(f"  {label:<18} effort {m['effort']:.6g} N^2 s, path avg {m['path_error_avg_mm']:.2f} mm, "
                   f"max {m['path_error_max_mm']:.1f} mm, yaw avg {m['yaw_error_avg_deg']:.3f} deg")
    if tr.robust:
        r = tr.robust
        out.append(f"  worst of the robust plants (tuned): path avg {r['path_error_avg_mm']:.2f} mm, "
                   f"max {r['path_error_max_mm']:.1f} mm, yaw avg {r['yaw_error_avg_deg']:.3f} deg")
    out.append(f"  {tr.evaluations} closed-loop runs at dt = {tr.dt_search:g} s in {tr.generations} generations, "
               f"{tr.wall_s:.0f} s")
    return out
