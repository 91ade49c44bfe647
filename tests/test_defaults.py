"""Each default is written once, in the library; the command line shows and uses the same value."""

import inspect

import typer

from sosmc.cli import app
from sosmc.studies import frontier as fr
from sosmc.studies.montecarlo import ACCELERATOR_CHUNK_SIZE, DEFAULT_CHUNK_SIZE, StudySpec, make_spec, run_study
from sosmc.studies.optimal import DEFAULT_DT, SOLVER_DEFAULTS, ddp_solver, optimal
from sosmc.studies.run import simulate
from sosmc.studies.tune import tune

COMMANDS = typer.main.get_command(app).commands


def option(command, name):
    return next(p for p in COMMANDS[command].params if p.name == name)


def default(fn, name):
    return inspect.signature(fn).parameters[name].default


def test_optimal_defaults():
    assert option("optimal", "dt").default == default(optimal, "dt") == default(ddp_solver, "dt") == DEFAULT_DT
    assert option("optimal", "q").default == default(optimal, "q_scale")
    assert option("optimal", "u").default == default(optimal, "u_scale")
    assert option("optimal", "method").default == default(optimal, "method")
    ddp, lb = SOLVER_DEFAULTS["ddp"], SOLVER_DEFAULTS["lbfgs"]
    assert f"default {ddp.maxiter} for ddp, {lb.maxiter} for lbfgs" in option("optimal", "maxiter").help
    assert f"(default {lb.polish_iter})" in option("optimal", "polish").help
    assert ddp.polish_iter == 0  # DDP needs no polish: --polish with ddp is an error


def test_frontier_defaults():
    assert option("frontier", "dt").default == default(fr.frontier, "dt") == default(fr.frontier_study, "dt")
    for name in ("delta_scales", "lambda_scales", "q_scales", "costates"):
        text = option("frontier", name).default
        assert tuple(text.split(",")) == tuple(str(v) for v in default(fr.frontier, name)), name
    assert option("frontier", "opt_dt").default == default(fr.frontier, "opt_dt") == DEFAULT_DT
    assert option("frontier", "opt_method").default == default(fr.frontier, "opt_method")
    assert default(fr.frontier, "opt_maxiter") is None and default(fr.frontier, "opt_polish") is None  # the solver's
    ddp, lb = SOLVER_DEFAULTS["ddp"], SOLVER_DEFAULTS["lbfgs"]
    assert f"default {ddp.maxiter} ddp, {lb.maxiter} lbfgs" in option("frontier", "opt_maxiter").help
    assert option("frontier", "tune_delta").default == default(fr.frontier_study, "tune_delta")
    assert option("frontier", "report").default == default(fr.frontier_study, "report")


def test_tune_montecarlo_run_defaults():
    assert option("tune", "dt").default == default(tune, "dt")
    assert option("tune", "robust").default == default(tune, "robust")
    assert option("montecarlo", "seed").default == default(make_spec, "seed") == StudySpec.seed
    assert option("montecarlo", "uncertainty").default == default(make_spec, "uncertainty") == StudySpec.uncertainty
    assert option("montecarlo", "controller").default == default(make_spec, "controller")
    assert option("montecarlo", "workers").default == default(run_study, "workers")
    chunk_help = option("montecarlo", "chunk_size").help
    assert f"(default {DEFAULT_CHUNK_SIZE}, {ACCELERATOR_CHUNK_SIZE} on a GPU" in chunk_help
    assert StudySpec.chunk_size == DEFAULT_CHUNK_SIZE
    assert make_spec("heading", 3).chunk_size == 3 and make_spec("heading", 1000).chunk_size == DEFAULT_CHUNK_SIZE
    assert option("run", "controller").default == default(simulate, "controller")
