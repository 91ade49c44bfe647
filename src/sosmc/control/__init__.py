"""Controllers: the sliding mode controller (SMC, §3.1) and its energy sub-optimal step (SOSMC, §3.2)."""

from .smc import Controller, SMCParts, prepare, sliding_surface, smc_force, switching
from .sosmc import costate_rhs, hamiltonian, hamiltonian_gradient, receding_costate, sosmc_force

__all__ = [
    "Controller", "SMCParts", "prepare", "sliding_surface", "smc_force", "switching",
    "costate_rhs", "hamiltonian", "hamiltonian_gradient", "receding_costate", "sosmc_force",
]
