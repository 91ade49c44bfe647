"""Vehicle files: presets shipped with the package and a user's own TOML, validated field by field."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from .._jax import jnp
from ..errors import ConfigError
from ..model.terms import DOF_NAMES, INPUT_NAMES
from ..model.vehicle import Vehicle, validate_vehicle
from .toml import Table, check_matrix, check_vector, read_toml

def preset_names() -> list[str]:
    """Names of the vehicle presets shipped with the package."""
    files = resources.files("sosmc") / "presets"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml") and p.name != "uncertainty.toml")


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """Load a vehicle preset by name (e.g. ``"auv150"``) or from a TOML file path, validated."""
    s = str(name_or_path)
    if s.endswith(".toml") or "/" in s or (s not in preset_names() and Path(s).is_file()):
        data = read_toml(s, "vehicle")
        return vehicle_from_dict(data, source=s)
    if s not in preset_names():
        raise ConfigError(
            f"unknown vehicle '{s}'; use one of {', '.join(preset_names())} or a path to a vehicle .toml file"
        )
    path = resources.files("sosmc") / "presets" / f"{s}.toml"
    with resources.as_file(path) as p:
        return vehicle_from_dict(read_toml(p, "vehicle"), source=s)


def _dof_index(name: str, where: str) -> int:
    if name in DOF_NAMES:
        return DOF_NAMES.index(name)
    raise ConfigError(f"'{where}' names unknown degree of freedom '{name}'; use one of {', '.join(DOF_NAMES)}")


def vehicle_from_dict(data: dict, source: str = "vehicle") -> Vehicle:
    """Build and validate a Vehicle from a parsed vehicle TOML document (see presets/auv150.toml)."""
    top = Table(data, "")
    name = top.string("name", Path(source).stem)
    top.string("description", "")

    rb = top.table("rigid_body", required=True)
    mass = rb.number("mass", positive=True)
    r_G = rb.vector("r_G", 3)
    inertia_raw = rb.raw("inertia")
    if isinstance(inertia_raw, list) and inertia_raw and isinstance(inertia_raw[0], list):
        inertia = check_matrix(inertia_raw, "rigid_body.inertia", (3, 3))
    else:
        inertia = np.diag(check_vector(inertia_raw, "rigid_body.inertia", 3, positive=True))
    rb.finish()
    if not np.allclose(inertia, inertia.T):
        raise ConfigError("'rigid_body.inertia' must be symmetric")
    if np.any(np.linalg.eigvalsh(inertia) <= 0):
        raise ConfigError("'rigid_body.inertia' must be positive definite")

    am = top.table("added_mass")
    if am.has("matrix"):
        M_A = am.matrix("matrix", (6, 6))
    else:
        M_A = np.diag(am.vector("diagonal", 6, [0.0] * 6, nonnegative=True))
    am.finish()
    if not np.allclose(M_A, M_A.T, atol=1e-9 * max(1.0, np.abs(M_A).max())):
        raise ConfigError("'added_mass.matrix' must be symmetric")

    dm = top.table("damping")
    if dm.has("linear") and isinstance(dm.data["linear"], list) and dm.data["linear"] and isinstance(dm.data["linear"][0], list):
        D_L = dm.matrix("linear", (6, 6))
    else:
        D_L = np.diag(dm.vector("linear", 6, [0.0] * 6, nonnegative=True))
    d_quad = dm.vector("quadratic", 6, [0.0] * 6, nonnegative=True)
    dm.finish()
    if np.any(np.linalg.eigvalsh(0.5 * (D_L + D_L.T)) < -1e-12):
        raise ConfigError("'damping.linear' must be positive semi-definite (dissipative)")

    rs = top.table("restoring")
    g0 = rs.number("gravity", 9.81, positive=True)
    W = rs.number("weight", mass * g0, nonnegative=True)
    B_f = rs.number("buoyancy", W, nonnegative=True)
    r_B = rs.vector("r_B", 3, [0.0, 0.0, 0.0])
    rs.finish()

    ac = top.table("actuation")
    inputs = ac.raw("inputs", list(INPUT_NAMES))
    if not isinstance(inputs, list) or not all(isinstance(s, str) for s in inputs) or not inputs:
        raise ConfigError("'actuation.inputs' must be a non-empty list of input names")
    if len(set(inputs)) != len(inputs):
        raise ConfigError("'actuation.inputs' has a repeated name")
    locked_names = ac.raw("locked", [])
    if not isinstance(locked_names, list):
        raise ConfigError("'actuation.locked' must be a list of DOF names, e.g. [\"roll\"]")
    locked = sorted({_dof_index(n, "actuation.locked") for n in locked_names})
    free = tuple(i for i in range(6) if i not in locked)
    if ac.has("B"):
        B = ac.matrix("B", (6, len(inputs)))
    else:
        B = np.zeros((6, len(inputs)))
        for j, n in enumerate(inputs):
            if n not in INPUT_NAMES:
                raise ConfigError(
                    f"'actuation.inputs' names '{n}', which is not one of {', '.join(INPUT_NAMES)}; "
                    "give 'actuation.B' explicitly for other inputs"
                )
            B[INPUT_NAMES.index(n), j] = 1.0
    ac.finish()
    top.finish()

    veh = Vehicle(
        mass=jnp.asarray(mass), r_G=jnp.asarray(r_G), inertia=jnp.asarray(inertia), M_A=jnp.asarray(M_A),
        D_L=jnp.asarray(D_L), d_quad=jnp.asarray(d_quad), W=jnp.asarray(W), B_f=jnp.asarray(B_f),
        r_B=jnp.asarray(r_B), g0=jnp.asarray(g0), B=jnp.asarray(B), name=name, inputs=tuple(inputs), free=free,
    )
    validate_vehicle(veh)
    return veh
