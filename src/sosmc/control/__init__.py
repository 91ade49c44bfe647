"""Controllers behind one protocol (:mod:`.protocol`): SMC (paper §3.1), SOSMC (paper §3.2), PID and the optimum tracker."""

from .pid import PID, linear_model, pole_placement, prepare_pid
from .protocol import Context, Controller, Output
from .smc import SMC, SMCParts, prepare, sliding_surface, smc_force, switching
from .sosmc import SOSMC, costate_rhs, hamiltonian, hamiltonian_gradient, receding_costate, sosmc_force
from .tracker import Tracker

__all__ = [
    "Context", "Controller", "Output", "SMC", "SMCParts", "prepare", "sliding_surface", "smc_force", "switching",
    "SOSMC", "costate_rhs", "hamiltonian", "hamiltonian_gradient", "receding_costate", "sosmc_force", "Tracker",
    "PID", "linear_model", "pole_placement", "prepare_pid",
]
