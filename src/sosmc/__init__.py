"""sosmc: 6-DOF AUV simulation and robust, energy-efficient trajectory tracking.

Implements Sarkar, Nandy, Vadali, Roy and Shome, "Modelling and simulation of a robust
energy efficient AUV controller" (Mathematics and Computers in Simulation): the Fossen
model of the CSIR-CMERI AUV-150, a sliding mode controller with smooth switching (SMC)
and its energy sub-optimal variant (SOSMC). Everything is JAX in float64.

Layers (each imports only those above it): ``model`` (the Fossen terms, vehicle, plant,
reference, integrators) -> ``control`` (the controller protocol, SMC, SOSMC, the optimum tracker) ->
``sim`` (the one closed loop, batches, metrics) -> ``studies`` (reproduce,
Monte Carlo, optimum, frontier, tune); ``io`` reads and writes files; ``cli`` is the leaf.
"""

from . import _console  # noqa: F401  (first: the console script holds a Ctrl-C while the package imports)
from ._version import __version__

from . import _jax  # noqa: F401  (enables float64 before anything else touches JAX)
from .control import (
    SMC, SOSMC, Context, Controller, Output, SMCParts, Tracker, costate_rhs, hamiltonian, hamiltonian_gradient, prepare, receding_costate,
    sliding_surface, smc_force, sosmc_force, switching,
)
from .errors import ConfigError, DivergenceError, SosmcError
from .io.scenarios import Scenario, builtin_names, load_scenario
from .io.uncertainty import named_uncertainty
from .io.vehicles import load_vehicle
from .model.plant import Uncertainty, nominal_derivative, nominal_forces, plant_derivative
from .model.reference import RefPoint, Reference, eta_d, reference_point
from .model.terms import coriolis_force, coriolis_matrix, damping_matrix, jacobian, kinematics, restoring, rigid_body_mass
from .model.vehicle import Vehicle
from .sim.loop import closed_loop
from .sim.metrics import effort_improvement
from .studies.run import Run, simulate

__all__ = [
    "__version__", "SMC", "SOSMC", "Context", "Controller", "Output", "SMCParts", "Tracker", "costate_rhs", "hamiltonian", "hamiltonian_gradient", "prepare",
    "receding_costate", "sliding_surface", "smc_force", "sosmc_force", "switching", "ConfigError",
    "DivergenceError", "SosmcError", "effort_improvement", "Uncertainty", "named_uncertainty",
    "nominal_derivative", "nominal_forces", "plant_derivative", "RefPoint", "Reference", "eta_d",
    "reference_point", "Scenario", "builtin_names", "load_scenario", "Run", "closed_loop", "simulate", "Vehicle",
    "coriolis_force", "coriolis_matrix", "damping_matrix", "jacobian", "kinematics", "load_vehicle", "restoring",
    "rigid_body_mass",
]
