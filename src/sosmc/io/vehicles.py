"""Vehicle files: presets shipped with the package and a user's own TOML, validated field by field."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from .._jax import jnp
from ..errors import ConfigError
from ..model.terms import DOF_NAMES, INPUT_NAMES
from ..model.thrusters import WATER_DENSITY, Thrusters, configuration_matrix, momentum_power_coeff, prepare_thrusters
from ..model.vehicle import MAGNITUDE, Vehicle, validate_vehicle
from .toml import Table, check_matrix, check_name, check_number, check_vector, number_leaves, number_text, read_toml

def preset_names() -> list[str]:
    """Names of the vehicle presets shipped with the package."""
    files = resources.files("sosmc") / "presets"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml") and p.name != "uncertainty.toml")


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """Load a vehicle preset by name (e.g. ``"auv150"``) or from a TOML file path, validated."""
    return read_vehicle(name_or_path)[0]


def load_thrusters(name_or_path: str | Path) -> Thrusters | None:
    """The thruster layout and battery of a vehicle preset or file (``None`` if it has no ``[[thrusters]]``)."""
    return read_vehicle(name_or_path)[1]


def read_vehicle(name_or_path: str | Path) -> tuple[Vehicle, Thrusters | None]:
    """A vehicle preset by name or a vehicle TOML file: the validated Vehicle and its thruster layout (or None)."""
    s = str(name_or_path)
    if s.endswith(".toml") or "/" in s or (s not in preset_names() and Path(s).exists()):
        data = read_toml(s, "vehicle")
        try:
            return vehicle_and_thrusters(data, source=s)
        except ConfigError as exc:  # the scenario's own fields are named alike: say which file is wrong
            raise ConfigError(f"vehicle file '{s}': {exc}") from None
    if s not in preset_names():
        raise ConfigError(
            f"unknown vehicle '{s}'; use one of {', '.join(preset_names())} or a path to a vehicle .toml file"
        )
    path = resources.files("sosmc") / "presets" / f"{s}.toml"
    with resources.as_file(path) as p:
        return vehicle_and_thrusters(read_toml(p, "vehicle"), source=s)


def vehicle_and_thrusters(data: dict, source: str = "vehicle") -> tuple[Vehicle, Thrusters | None]:
    """Split a parsed vehicle file into the Vehicle and its ``[[thrusters]]`` / ``[power]`` (validated)."""
    if not isinstance(data, dict):
        raise ConfigError("a vehicle file must be a TOML document of tables")
    body = {k: v for k, v in data.items() if k not in ("thrusters", "power")}
    veh = vehicle_from_dict(body, source=source)
    if "thrusters" not in data:
        if "power" in data:
            raise ConfigError("'power' is given but no '[[thrusters]]'; add the thruster layout or remove 'power'")
        return veh, None
    return veh, thrusters_from_list(data["thrusters"], data.get("power", {}), veh)


REACH = 1000.0  # m: a point of the body (a thruster, the centres of gravity and buoyancy) farther out is a unit slip
WEIGHT_RANGE = (1e-6, 1e6)  # a thruster's allocation weight: relative to the others (1e300 overflowed the allocation)
THRUSTER_DIAMETER = (1e-3, 100.0)  # m: a propeller disc outside these is not a vehicle's (1e-200 made the power nan)
THRUSTER_KEYS = ("name", "position", "direction", "forward", "reverse", "time_constant", "rate_limit", "diameter",
                 "efficiency", "weight", "power_curve")


def thrusters_from_list(items, power, veh: Vehicle) -> Thrusters:
    """The ``[[thrusters]]`` array of tables and the ``[power]`` table of a vehicle file (docs/realism.md)."""
    if not isinstance(items, list) or not items or not all(isinstance(t, dict) for t in items):
        raise ConfigError("'thrusters' must be an array of tables, one '[[thrusters]]' per thruster")
    names, r, d, fwd, rev, tau, rate, diam, eff, weight, curves = ([] for _ in range(11))
    for i, item in enumerate(items):
        t = Table(item, f"thrusters[{i}]")
        name = check_name(t.string("name", f"T{i + 1}"), f"thrusters[{i}].name",
                          "the netCDF variables thrust_<name> and power_<name>")
        if name in names:
            raise ConfigError(f"'thrusters[{i}].name' = {name!r} is used twice; give each thruster its own name")
        names.append(name)
        p = t.vector("position", 3)
        r.append(check_reach(p, f"thrusters[{i}].position"))
        dd = t.vector("direction", 3)
        big = float(np.abs(dd).max())
        if big == 0:
            raise ConfigError(f"'thrusters[{i}].direction' is the zero vector; give the direction the thruster pushes")
        dd = dd / big  # scaled first: the norm of 1e308-sized entries overflows
        d.append(dd / np.linalg.norm(dd))
        fwd.append(t.number("forward", positive=True))
        rev.append(t.number("reverse", positive=True))
        tau.append(t.number("time_constant"))  # >= 1 ms, checked below with the reason
        rl = t.raw("rate_limit", None)
        rate.append(np.inf if rl is None else check_number(rl, f"thrusters[{i}].rate_limit", positive=True))
        diam.append(t.number("diameter", positive=True))
        if not THRUSTER_DIAMETER[0] <= diam[-1] <= THRUSTER_DIAMETER[1]:
            raise ConfigError(f"'thrusters[{i}].diameter' = {diam[-1]:g} m must be in [{THRUSTER_DIAMETER[0]:g}, "
                              f"{THRUSTER_DIAMETER[1]:g}] m (the propeller's disc sets its momentum-theory power)")
        e = t.number("efficiency", positive=True)
        if e > 1:
            raise ConfigError(f"'thrusters[{i}].efficiency' = {e:g} must be in (0, 1]: the share of electrical "
                              "power that becomes ideal (momentum-theory) propulsive power")
        eff.append(e)
        weight.append(t.number("weight", 1.0, positive=True))
        if not WEIGHT_RANGE[0] <= weight[-1] <= WEIGHT_RANGE[1]:
            raise ConfigError(f"'thrusters[{i}].weight' = {weight[-1]:g} must be in [{WEIGHT_RANGE[0]:g}, "
                              f"{WEIGHT_RANGE[1]:g}]: the weights are relative to each other (1, the default, for "
                              "every thruster shares the force by least squares)")
        curves.append(_power_curve(t, i, fwd[-1], rev[-1]))
        t.finish()
    pw = Table(power, "power")
    hotel = pw.number("hotel", 0.0, nonnegative=True)
    capacity = pw.number("battery", positive=True)
    density = pw.number("water_density", WATER_DENSITY, positive=True)
    pw.finish()

    T = configuration_matrix(r, d)
    Tr = T[list(veh.free), :]
    if np.linalg.matrix_rank(Tr, tol=1e-9) < veh.n_free:
        missing = _uncovered(Tr, veh)
        raise ConfigError(f"the thrusters cannot push in every free DOF ({missing} left without authority); "
                          "add or turn thrusters so that [d; r x d] spans the free DOFs")
    for i, tc in enumerate(tau):
        if not tc >= 1e-3:
            raise ConfigError(f"'thrusters[{i}].time_constant' = {tc:g} s is below 1 ms; the lag needs dt well "
                              "below it (use >= 1e-3 s, a few times the run's dt)")
    K = max(len(c[0]) for c in curves)
    ct = np.array([np.pad(c[0], (0, K - len(c[0])), mode="edge") for c in curves])
    cp = np.array([np.pad(c[1], (0, K - len(c[1])), mode="edge") for c in curves])
    a = lambda v: jnp.asarray(np.asarray(v, dtype=float))  # noqa: E731
    thr = Thrusters(
        T=a(T), forward=a(fwd), reverse=a(rev), time_constant=a(tau), rate_limit=a(rate), weight=a(weight),
        power_coeff=a(momentum_power_coeff(diam, eff, density)), curve_thrust=a(ct), curve_power=a(cp),
        tabulated=jnp.asarray([c[2] for c in curves]), hotel=a(hotel), capacity=a(capacity), names=tuple(names),
        free=veh.free,
    )
    return prepare_thrusters(thr)


def check_reach(point: np.ndarray, name: str) -> np.ndarray:
    """A point of the body (m): within REACH of the body origin on every axis."""
    if np.abs(point).max() > REACH:
        raise ConfigError(f"'{name}' = {point.tolist()} is more than {REACH:g} m from the body origin; give it in "
                          "metres from the origin of the body frame")
    return point


def check_magnitudes(data) -> None:
    """Every number in ``data`` (a vehicle's body tables) at most MAGNITUDE in size, the first larger one named."""
    for name, value in number_leaves(data):
        if abs(value) > MAGNITUDE:
            raise ConfigError(f"'{name}' = {number_text(value)} is out of range: a vehicle's values must be at most "
                              f"{MAGNITUDE:g} in size (SI units: kg, m, s, N); check its units")


def _power_curve(t: Table, i: int, fwd: float, rev: float):
    """(thrust, power, tabulated) of a thruster's optional ``power_curve`` = [[thrust N, power W], ...]."""
    raw = t.raw("power_curve", None)
    if raw is None:
        return np.array([-rev, fwd]), np.zeros(2), False
    where = f"thrusters[{i}].power_curve"
    if not isinstance(raw, list) or len(raw) < 2:
        raise ConfigError(f"'{where}' must be a list of at least 2 [thrust N, power W] pairs")
    pts = np.stack([check_vector(p, f"{where}[{j}]", 2) for j, p in enumerate(raw)])
    if np.any(np.diff(pts[:, 0]) <= 0):
        j = int(np.argmax(np.diff(pts[:, 0]) <= 0)) + 1
        raise ConfigError(f"'{where}': the thrusts must increase strictly from one pair to the next (pair {j} has "
                          f"{pts[j, 0]:g} N after {pts[j - 1, 0]:g} N); list the pairs from -reverse to forward")
    if np.any(pts[:, 1] < 0):
        j = int(np.argmax(pts[:, 1] < 0))
        raise ConfigError(f"'{where}': a power must be >= 0 W (pair {j} has {pts[j, 1]:g} W at {pts[j, 0]:g} N)")
    if pts[0, 0] > -rev or pts[-1, 0] < fwd:
        raise ConfigError(f"'{where}' must cover the thrust range [-reverse, forward] = [{-rev:g}, {fwd:g}] N "
                          f"(it covers [{pts[0, 0]:g}, {pts[-1, 0]:g}] N)")
    return pts[:, 0], pts[:, 1], True


def _uncovered(Tr: np.ndarray, veh: Vehicle) -> str:
    """The free DOFs outside the span of the thrusters' columns (for the error message)."""
    out = []
    for k, dof in enumerate(veh.free):
        e = np.zeros(len(veh.free))
        e[k] = 1.0
        sol, *_ = np.linalg.lstsq(Tr, e, rcond=None)
        if np.linalg.norm(Tr @ sol - e) > 1e-6:
            out.append(DOF_NAMES[dof])
    return ", ".join(out) or "a combination of DOFs"


def _dof_index(name: str, where: str) -> int:
    if name in DOF_NAMES:
        return DOF_NAMES.index(name)
    raise ConfigError(f"'{where}' names unknown degree of freedom '{name}'; use one of {', '.join(DOF_NAMES)}")


def vehicle_from_dict(data: dict, source: str = "vehicle") -> Vehicle:
    """Build and validate a Vehicle from a parsed vehicle TOML document (see presets/auv150.toml)."""
    top = Table(data, "")
    name = top.string("name", Path(source).stem)
    if not name.strip():
        raise ConfigError("'name' is empty; give the vehicle a name (it is recorded with each run) or leave the key "
                          "out for the file's name")
    top.string("description", "")
    check_magnitudes({k: data[k] for k in ("rigid_body", "added_mass", "damping", "restoring", "actuation")
                      if k in data})

    rb = top.table("rigid_body", required=True)
    mass = rb.number("mass", positive=True)
    r_G = check_reach(rb.vector("r_G", 3), "rigid_body.r_G")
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
    if am.has("matrix") and am.has("diagonal"):
        raise ConfigError("'added_mass' gives both 'diagonal' and 'matrix'; give one of them (a full 'matrix' holds "
                          "its diagonal)")
    if am.has("matrix"):
        M_A = am.matrix("matrix", (6, 6))
    else:
        M_A = np.diag(am.vector("diagonal", 6, [0.0] * 6, nonnegative=True, spread=True))
    am.finish()
    if not np.allclose(M_A, M_A.T, atol=1e-9 * max(1.0, np.abs(M_A).max())):
        raise ConfigError("'added_mass.matrix' must be symmetric")

    dm = top.table("damping")
    if dm.has("linear") and isinstance(dm.data["linear"], list) and dm.data["linear"] and isinstance(dm.data["linear"][0], list):
        D_L = dm.matrix("linear", (6, 6))
    else:
        D_L = np.diag(dm.vector("linear", 6, [0.0] * 6, nonnegative=True, spread=True))
    d_quad = dm.vector("quadratic", 6, [0.0] * 6, nonnegative=True, spread=True)
    dm.finish()
    if np.any(np.linalg.eigvalsh(0.5 * (D_L + D_L.T)) < -1e-12):
        raise ConfigError("'damping.linear' must be positive semi-definite (dissipative)")

    rs = top.table("restoring")
    g0 = rs.number("gravity", 9.81, positive=True)
    W = rs.number("weight", mass * g0, nonnegative=True)
    B_f = rs.number("buoyancy", W, nonnegative=True)
    r_B = check_reach(rs.vector("r_B", 3, [0.0, 0.0, 0.0]), "restoring.r_B")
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
    if len(locked) < len(locked_names):
        twice = next(n for i, n in enumerate(locked_names) if n in locked_names[:i])
        raise ConfigError(f"'actuation.locked' names '{twice}' more than once; list each locked DOF once")
    free = tuple(i for i in range(6) if i not in locked)
    if not free:
        raise ConfigError("'actuation.locked' locks all six DOFs, which leaves nothing to control; leave at least "
                          "one DOF free")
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
