"""sosmc: 6-DOF AUV simulation and robust, energy-efficient trajectory tracking.

Implements Sarkar, Nandy, Vadali, Roy and Shome, "Modelling and simulation of a robust
energy efficient AUV controller" (Mathematics and Computers in Simulation): the Fossen
model of the CSIR-CMERI AUV-150, a sliding mode controller with smooth switching (SMC)
and its energy sub-optimal variant (SOSMC). Everything is JAX in float64.
"""

__version__ = "0.1.0"

from . import _jax  # noqa: F401  (enables float64 before anything else touches JAX)
from .control import (
    Controller, SMCParts, costate_rhs, hamiltonian, hamiltonian_gradient, prepare, receding_costate,
    sliding_surface, smc_force, sosmc_force, switching,
)
from .errors import ConfigError, DivergenceError, SosmcError
from .metrics import effort_improvement
from .plant import Uncertainty, named_uncertainty, nominal_derivative, nominal_forces, plant_derivative
from .reference import RefPoint, Reference, eta_d, reference_point
from .scenario import Scenario, builtin_names, load_scenario
from .simulate import Run, closed_loop, simulate
from .vehicle import (
    Vehicle, coriolis_force, coriolis_matrix, damping_matrix, jacobian, kinematics, load_vehicle, restoring,
    rigid_body_mass,
)

__all__ = [
    "__version__", "Controller", "SMCParts", "costate_rhs", "hamiltonian", "hamiltonian_gradient", "prepare",
    "receding_costate", "sliding_surface", "smc_force", "sosmc_force", "switching", "ConfigError",
    "DivergenceError", "SosmcError", "effort_improvement", "Uncertainty", "named_uncertainty",
    "nominal_derivative", "nominal_forces", "plant_derivative", "RefPoint", "Reference", "eta_d",
    "reference_point", "Scenario", "builtin_names", "load_scenario", "Run", "closed_loop", "simulate", "Vehicle",
    "coriolis_force", "coriolis_matrix", "damping_matrix", "jacobian", "kinematics", "load_vehicle", "restoring",
    "rigid_body_mass",
]
