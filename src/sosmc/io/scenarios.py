"""Scenarios: vehicle + uncertainty + reference + controller gains + horizon, as TOML (docs/scenarios.md).

The built-in scenarios in ``sosmc/scenarios/*.toml`` are in exactly the format a user
writes; ``Scenario.to_toml`` writes one back (``sosmc tune`` uses it).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .._jax import jax, jnp
from ..control.gains import first_fault
from ..control.smc import COSTATE_MODES, CONTROLLER_KINDS, SMC, SURFACES, prepare
from ..control.pid import PID, linear_model, pole_placement, prepare_pid
from ..control.nmpc import NMPC, NMPCSettings
from ..control.sosmc import SOSMC
from ..errors import ConfigError
from ..model.plant import UNCERTAINTY_KINDS, Uncertainty
from ..model.reference import (REFERENCE_KINDS, YAW_MODES, Reference, depth_reference, eta_d, heading_reference,
                               lawnmower_reference, reference_point)
from ..model.terms import DOF_NAMES
from ..model.vehicle import Vehicle
from ..sim.feedforward import NUMERICS
from ..sim.loop import THETA_LIMIT_DEG, check_multiple, check_steps
from ..model.thrusters import Thrusters
from .conditions import CurrentSpec, SensorSpec, actuation_of, build_conditions, current_from_table, sensors_from_table
from .files import atomic_write_text
from .nmpc import nmpc_controller, nmpc_from_table
from .toml import SEED_LIMIT, Table, check_name, check_seed, diagonal_or_matrix, read_toml  # noqa: F401 (re-exported)
from .uncertainty import check_plant_mass, named_uncertainty
from .vehicles import preset_names, read_vehicle

PAPER_SCENARIOS = ("depth", "heading", "lawnmower_25x15", "lawnmower_20x10", "lawnmower_30x20")


@dataclasses.dataclass(frozen=True)
class Gains:
    """Controller settings as written in a scenario file (per DOF X, Y, Z, K, M, N where vectors)."""

    lam: tuple[float, ...]
    delta: tuple[float, ...]
    S1: np.ndarray
    S2: np.ndarray
    gamma: float = 1.5
    Q: np.ndarray = dataclasses.field(default_factory=lambda: 2.0 * np.eye(12))
    U: Any = 1.0
    costate: str = "windowed"
    window: float = 1.0
    horizon: float = 2.0
    prediction_dt: float = 0.1
    surface: str = "ned"


@dataclasses.dataclass(frozen=True)
class PIDSettings:
    """The optional [pid] table (docs/scenarios.md); ``None`` entries take the default rule (docs/control.md).

    Per-DOF values are 6-vectors (X, Y, Z, K, M, N); ``bandwidth`` in rad/s, ``speed`` (m/s) the surge speed
    of the linearisation, ``integral_limit`` in N or N m (``inf``: no clamp).
    """

    bandwidth: tuple[float, ...] | None = None
    kp: tuple[float, ...] | None = None
    ki: tuple[float, ...] | None = None
    kd: tuple[float, ...] | None = None
    integral_limit: tuple[float, ...] | None = None
    feedforward: bool = False
    speed: float | None = None

    def to_dict(self) -> dict:
        d: dict[str, Any] = {k: list(v) if isinstance(v, tuple) else v
                             for k, v in dataclasses.asdict(self).items() if v is not None}
        return d


PID_FORCE_SHARE = 0.25  # default integral_limit of the forces: this share of the weight W


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    vehicle_spec: str
    vehicle: Vehicle
    reference: Reference
    gains: Gains
    t_final: float
    dt: float
    uncertainty: str = "reference"
    seed: int = 0
    amplitude: float = 1.0
    nu0: tuple[float, ...] = (0.0,) * 6
    position0: tuple[float, float, float] | None = (0.0, 0.0, 0.0)
    attitude0_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    control_dt: float | None = None
    numerics: str = "exact"
    paper: dict = dataclasses.field(default_factory=dict)
    source: str = ""
    thrusters: Thrusters | None = None   # the vehicle file's layout and battery (docs/realism.md)
    actuation: str = "ideal"             # ideal (B f, the paper's) | thrusters
    current: CurrentSpec | None = None   # [current]
    sensors: SensorSpec | None = None    # [sensors]
    pid: PIDSettings | None = None       # [pid] (None: the default rule)
    nmpc: NMPCSettings | None = None     # [nmpc] (docs/scenarios.md)
    vehicle_file: str | None = None      # the vehicle file's absolute path, where ``vehicle`` names a file
    vehicle_text: str | None = dataclasses.field(default=None, repr=False, compare=False)  # and its text, as read

    def replace(self, **changes) -> "Scenario":
        """The scenario with ``changes``, checked as a scenario file is (:func:`scenario_from_dict`: the error names
        the file's key). A change of the vehicle itself (``vehicle``, ``vehicle_spec``, ``thrusters``, ...) is
        taken as given, its types checked."""
        fields = [f.name for f in dataclasses.fields(self)]
        for key in changes:
            if key not in fields:
                near = difflib.get_close_matches(key, fields, n=1)
                raise ConfigError(f"Scenario.replace: unknown field '{key}'"
                                  + (f"; did you mean '{near[0]}'?" if near else f"; use one of {', '.join(fields)}"))
        for key, kind in (("vehicle", Vehicle), ("thrusters", (Thrusters, type(None))), ("vehicle_spec", str)):
            if key in changes and not isinstance(changes[key], kind):
                raise ConfigError(f"Scenario.replace({key}): got a value of type {type(changes[key]).__name__}, but "
                                  f"the field holds {kind.__name__ if isinstance(kind, type) else 'Thrusters or None'}"
                                  " (read a vehicle file with sosmc.io.vehicles.read_vehicle)")
        new = dataclasses.replace(self, **changes)
        if not changes.keys() & _VEHICLE_FIELDS:
            what = f"Scenario.replace({', '.join(sorted(changes))})"
            if new.position0 is None and "attitude0_deg" in changes:
                raise ConfigError(f"{what}: the scenario starts on the reference pose (position0 = None, the file's "
                                  "'initial.from_reference' = true), so an initial attitude is not used; give "
                                  "position0 as well to start elsewhere")
            if "seed" in changes:
                try:
                    check_seed(new.seed, "seed")
                except ConfigError as exc:
                    raise ConfigError(f"{what}: {exc}") from None
            try:
                checked = scenario_from_dict(new.to_dict(), source=new.source or new.name,
                                             vehicle=(new.vehicle, new.thrusters, new.vehicle_file, new.vehicle_text))
            except ConfigError as exc:
                raise ConfigError(f"{what}: {exc}") from None
            except (TypeError, ValueError, AttributeError) as exc:  # a value of another type than the field's
                raise ConfigError(f"{what}: a value of the wrong type ({type(exc).__name__}: {exc})") from None
            if "gains" in changes:  # as the file reads them: a scalar S1 becomes its matrix
                new = dataclasses.replace(new, gains=checked.gains)
        return new

    # -- pieces for the simulation
    def plant_uncertainty(self, kind: str | None = None, seed: int | None = None) -> Uncertainty:
        kind = kind or self.uncertainty
        unc = named_uncertainty(kind, seed=self.seed if seed is None else seed, amplitude=self.amplitude)
        if kind == "table2":
            check_plant_mass(self.vehicle, unc)
        return unc

    def initial_state(self) -> jnp.ndarray:
        """x0 on the free DOFs; ``position0 = None`` means start on the reference pose eta_d(0)."""
        veh = self.vehicle
        if self.position0 is None:
            eta = np.asarray(eta_d(self.reference, 0.0))
        else:
            eta = np.array([*self.position0, *np.radians(self.attitude0_deg)])
        nu = np.asarray(self.nu0)
        return jnp.concatenate([veh.reduce(jnp.asarray(nu)), veh.reduce(jnp.asarray(eta))])

    def realism(self) -> list[str]:
        """The realism settings the scenario has, as written in its file (none: the paper's ideal loop)."""
        return [name for name, there in (('actuation = "thrusters"', self.actuation != "ideal"),
                                         ("[current]", self.current is not None),
                                         ("[sensors]", self.sensors is not None)) if there]

    def conditions(self, **options):
        """The run's :class:`~sosmc.sim.conditions.Conditions` (None: the paper's ideal loop); options as for
        :func:`sosmc.io.conditions.build_conditions`."""
        return build_conditions(self, **options)

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))

    def controller(self, kind: str = "sosmc", costate: str | None = None) -> SMC | SOSMC | PID | NMPC:
        """The prepared controller on the free DOFs (gains of this scenario): ``smc``, ``sosmc``, ``pid`` or
        ``nmpc``."""
        if kind not in CONTROLLER_KINDS:
            raise ConfigError(f"unknown controller '{kind}'; choose one of {', '.join(CONTROLLER_KINDS)}")
        if kind == "pid":
            return self.pid_controller()
        if kind == "nmpc":
            return nmpc_controller(self)
        costate = self.gains.costate if costate is None else costate
        if costate not in COSTATE_MODES:
            raise ConfigError(f"unknown costate mode '{costate}'; choose one of {', '.join(COSTATE_MODES)}")
        veh, g = self.vehicle, self.gains
        free = list(veh.free)
        m = veh.B.shape[1]
        smc = prepare(veh, SMC(S1=jnp.asarray(g.S1[np.ix_(free, free)]), S2=jnp.asarray(g.S2[np.ix_(free, free)]),
                               lam=jnp.asarray(np.asarray(g.lam)[free]), gamma=jnp.asarray(g.gamma),
                               surface=g.surface))
        if not np.all(np.isfinite(np.asarray(smc.A))):
            raise ConfigError(f"scenario '{self.name}': S1 M^-1 B is singular; check 'controller.S1'")
        if kind == "smc":
            return smc
        delta = np.asarray(g.delta)
        delta = delta[free] if delta.size == 6 and m != 6 else delta
        Q, U = self.cost_weights()
        return SOSMC(smc=smc, delta=jnp.asarray(delta), Q=Q, U=U, costate=costate, window=g.window,
                     horizon=g.horizon, prediction_dt=g.prediction_dt)

    def pid_controller(self, bandwidth_scale: float = 1.0) -> PID:
        """The prepared PID of the [pid] table, its defaults by the rule of docs/control.md ("PID").

        ``bandwidth_scale`` multiplies the bandwidth omega (the frontier's PID family): the rule's gains are
        recomputed at the scaled omega; gains given in [pid] scale as the pure-inertia placement does
        (K_p s^2, K_i s^3, K_d s).
        """
        veh = self.vehicle
        free = list(veh.free)
        st = self.pid or PIDSettings()
        s = float(bandwidth_scale)
        scaled = "" if s == 1.0 else f" (x the bandwidth scale {s:g})"
        omega = (np.asarray(st.bandwidth)[free] if st.bandwidth is not None else self.default_bandwidth()) * s
        speed = self.default_pid_speed() if st.speed is None else st.speed
        m, d, k = linear_model(veh, speed)
        names = [f"{DOF_NAMES[i]} ({'XYZKMN'[i]})" for i in free]
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is named below, not warned of
            kp, ki, kd = pole_placement(m, d, k, omega)
            for gain, key, over, formula, bound in (
                    (kd, "kd", st.kd, "3 omega m - d", d / (3 * m)), (kp, "kp", st.kp, "3 omega^2 m - k",
                                                                      np.sqrt(np.maximum(k, 0) / (3 * m)))):
                if over is None and np.any(gain <= 0):
                    i = int(np.argmin(gain))
                    raise ConfigError(
                        f"'pid.bandwidth' = {omega[i]:g} rad/s{scaled} gives K_{key[1]} = {formula} = "
                        f"{gain[i]:.4g} <= 0 in {names[i]} (m = {m[i]:.4g}, d = {d[i]:.4g}, k = {k[i]:.4g}, "
                        f"linearised at {speed:g} m/s); use a bandwidth > {bound[i]:.4g} rad/s or give 'pid.{key}'"
                        + (" or a smaller 'pid.speed' (the damping d grows with it)" if st.speed is not None else ""))
            if st.kp is not None:
                kp = np.asarray(st.kp)[free] * s**2
            if st.ki is not None:
                ki = np.asarray(st.ki)[free] * s**3
            if st.kd is not None:
                kd = np.asarray(st.kd)[free] * s
        for gain, name in ((kp, "K_p"), (ki, "K_i"), (kd, "K_d")):
            if not np.all(np.isfinite(gain)):
                i = int(np.argmin(np.isfinite(gain)))
                raise ConfigError(f"the PID's {name} in {names[i]} overflows (not a finite number) at the bandwidth "
                                  f"{omega[i]:g} rad/s{scaled}; use a smaller 'pid.bandwidth'"
                                  + (" or bandwidth scale" if scaled else ""))
        limit = np.asarray(st.integral_limit)[free] if st.integral_limit is not None else self.default_integral_limit()
        return prepare_pid(veh, PID(Kp=jnp.asarray(kp), Ki=jnp.asarray(ki), Kd=jnp.asarray(kd),
                                    limit=jnp.asarray(limit, dtype=float), feedforward=st.feedforward))

    def default_bandwidth(self) -> np.ndarray:
        """The PID's default omega per free DOF: the SMC sliding surface's pole, the eigenvalues of S1^-1 S2
        (its diagonal when S1^-1 S2 is diagonal, else its slowest eigenvalue for every DOF)."""
        free = list(self.vehicle.free)
        A = np.linalg.solve(self.gains.S1[np.ix_(free, free)], self.gains.S2[np.ix_(free, free)])
        if np.allclose(A, np.diag(np.diag(A))):
            return np.diag(A).copy()
        return np.full(len(free), float(np.linalg.eigvals(A).real.min()))

    def default_pid_speed(self) -> float:
        """The PID's default linearisation speed: the reference's mean |u_d| over [0, t_final] (1001 samples)."""
        ts = jnp.linspace(0.0, self.t_final, 1001)
        nu = jax.vmap(lambda t: reference_point(self.vehicle, self.reference, t).nu)(ts)
        return float(np.mean(np.abs(np.asarray(nu[:, 0])))) if 0 in self.vehicle.free else 0.0

    def default_integral_limit(self) -> np.ndarray:
        """The PID's default integral bound per free DOF: 0.25 W for the forces and W |r_G - r_B|, the largest
        restoring moment (so the integral alone can hold any attitude), for the moments (inf, no clamp, where
        r_G = r_B)."""
        veh = self.vehicle
        W = float(veh.W)
        bg = float(np.linalg.norm(np.asarray(veh.r_G) - np.asarray(veh.r_B)))
        moment = W * bg if bg > 0 else np.inf
        return np.array([PID_FORCE_SHARE * W if i < 3 else moment for i in veh.free])

    def cost_weights(self):
        """(Q, U) of Eq. 20 on the free DOFs: Q (2n x 2n) on x = [nu; eta], U (m x m)."""
        veh, g = self.vehicle, self.gains
        free = list(veh.free)
        m = veh.B.shape[1]
        xi = free + [6 + i for i in free]
        U = np.asarray(g.U, dtype=float)
        U = U * np.eye(m) if U.ndim == 0 else (np.diag(U) if U.ndim == 1 else U)
        return jnp.asarray(np.asarray(g.Q)[np.ix_(xi, xi)]), jnp.asarray(U)

    # -- files
    def to_dict(self) -> dict:
        g = self.gains
        d: dict[str, Any] = {
            "name": self.name, "description": self.description, "vehicle": self.vehicle_spec,
            "t_final": self.t_final, "dt": self.dt,
        }
        if self.control_dt is not None:
            d["control_dt"] = self.control_dt
        if self.numerics != "exact":
            d["numerics"] = self.numerics
        if self.actuation != "ideal":
            d["actuation"] = self.actuation
        unc: dict[str, Any] = {"kind": self.uncertainty}
        if self.uncertainty == "random":
            unc["seed"] = self.seed
        if self.uncertainty == "table2":
            unc["amplitude"] = self.amplitude
        d["uncertainty"] = unc
        d["reference"] = reference_to_dict(self.reference)
        init: dict[str, Any] = {"nu": list(self.nu0)}
        if self.position0 is None:
            init["from_reference"] = True
        else:
            init["position"] = list(self.position0)
            init["attitude_deg"] = list(self.attitude0_deg)
        d["initial"] = init
        d["controller"] = {
            "lambda": list(g.lam), "delta": list(g.delta), "S1": _diag_or_matrix(g.S1), "S2": _diag_or_matrix(g.S2),
            "gamma": g.gamma, "Q": _diag_or_matrix(g.Q), "U": _diag_or_matrix(np.asarray(g.U, dtype=float)),
            "costate": g.costate, "window": g.window, "horizon": g.horizon, "prediction_dt": g.prediction_dt,
            "surface": g.surface,
        }
        if self.current is not None:
            d["current"] = self.current.to_dict()
        if self.sensors is not None:
            d["sensors"] = self.sensors.to_dict()
        if self.pid is not None:
            d["pid"] = self.pid.to_dict()
        if self.nmpc is not None:
            d["nmpc"] = self.nmpc.to_dict()
        if self.paper:
            d["paper"] = dict(self.paper)
        return d

    def to_toml(self, vehicle: str | None = None) -> str:
        """The scenario as TOML text; ``vehicle`` replaces the ``vehicle`` entry (a path to the vehicle file)."""
        d = self.to_dict()
        if vehicle is not None:
            d["vehicle"] = vehicle
        return dumps_toml(d)

    def write(self, path: str | Path) -> None:
        """The scenario as a TOML file at ``path``; a vehicle file is named relative to that file's folder (or
        absolutely, where no relative path leads there), so that the written scenario finds it from anywhere."""
        where = None
        if self.vehicle_file is not None:
            folder = Path(path).resolve().parent
            try:
                where = Path(os.path.relpath(self.vehicle_file, folder)).as_posix()
            except ValueError:  # another drive
                where = self.vehicle_file
        atomic_write_text(path, self.to_toml(vehicle=where))


def _diag_or_matrix(A: np.ndarray):
    A = np.asarray(A, dtype=float)
    if A.ndim < 2:
        return A.tolist() if A.ndim else float(A)
    if np.allclose(A, np.diag(np.diag(A))):
        dg = np.diag(A)
        return float(dg[0]) if np.all(dg == dg[0]) else dg.tolist()
    return A.tolist()


# --------------------------------------------------------------------------- loading
def builtin_names() -> list[str]:
    files = resources.files("sosmc") / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_path(name: str):
    return resources.files("sosmc") / "scenarios" / f"{name}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (``sosmc scenarios`` lists them) or a scenario TOML file."""
    s = str(name_or_path)
    if not s.strip():
        raise ConfigError("the scenario's name is empty; give a built-in scenario's name ('sosmc scenarios' lists "
                          "them) or the path of a .toml file")
    if s in builtin_names():
        with resources.as_file(builtin_path(s)) as p:
            return scenario_from_dict(read_toml(p, "scenario"), source=s, base=None)
    if s.endswith(".toml") or os.sep in s or Path(s).exists():
        return scenario_from_dict(read_toml(s, "scenario"), source=s, base=Path(s).resolve().parent)
    raise ConfigError(
        f"unknown scenario '{s}'; run 'sosmc scenarios' to list the built-in ones, or give a path to a .toml file"
    )


_VEHICLE_FIELDS = {"vehicle", "vehicle_spec", "thrusters", "vehicle_file", "vehicle_text"}


def scenario_from_dict(data: dict, source: str = "scenario", base: Path | None = None, vehicle=None) -> Scenario:
    """Validate a parsed scenario document; every error names its field. ``vehicle``: (vehicle, thrusters,
    vehicle_file, vehicle_text) already read, where the document's ``vehicle`` entry is not to be read again
    (:meth:`Scenario.replace`)."""
    if isinstance(data, dict) and "rigid_body" in data and "reference" not in data:
        raise ConfigError(f"'{source}' describes a vehicle, not a scenario; give a scenario file, which names its "
                          "vehicle in 'vehicle = \"path/to/vehicle.toml\"'")
    top = Table(data, "")
    name = check_name(top.string("name", Path(source).stem))
    description = top.string("description", "")
    vehicle_spec = top.string("vehicle", "auv150")
    veh_path = vehicle_spec
    named_file = vehicle_spec.endswith(".toml") or "/" in vehicle_spec
    if base is not None and not Path(vehicle_spec).is_absolute() and vehicle_spec not in preset_names():
        if named_file or (base / vehicle_spec).exists():  # found beside the scenario, not where we run (a folder
            # there is read as the file, to be named as a folder)
            veh_path = str(base / vehicle_spec)
        elif vehicle is None:
            raise ConfigError(f"unknown vehicle '{vehicle_spec}' (no preset, and no file of that name beside the "
                              f"scenario in {base}); use one of {', '.join(preset_names())} or a path to a vehicle "
                              ".toml file, relative to the scenario file")
    if vehicle is not None:
        vehicle, thrusters, vehicle_file, vehicle_text = vehicle
    else:
        vehicle, thrusters = read_vehicle(veh_path)
        preset = vehicle_spec in preset_names() and not (vehicle_spec.endswith(".toml") or "/" in vehicle_spec)
        vehicle_file = None if preset else str(Path(veh_path).resolve())  # read_vehicle read a file
        vehicle_text = None if preset else Path(veh_path).read_text(encoding="utf-8-sig")
    t_final = top.number("t_final", positive=True)
    dt = top.number("dt", 0.01, positive=True)
    control_dt = top.raw("control_dt", None)
    if control_dt is not None:
        control_dt = Table({"control_dt": control_dt}, "").number("control_dt", positive=True)
        check_multiple(control_dt, dt, "control_dt")
    check_multiple(t_final, dt, "t_final")
    check_steps(t_final, dt)
    numerics = top.string("numerics", "exact", choices=tuple(NUMERICS))
    actuation = actuation_of(top.string("actuation", "ideal"), thrusters, vehicle_spec)
    current = current_from_table(top.table("current")) if top.has("current") else None
    sensors = sensors_from_table(top.table("sensors"), vehicle, dt) if top.has("sensors") else None
    if numerics != "exact" and (actuation != "ideal" or current is not None or sensors is not None):
        raise ConfigError("thrusters, '[current]' and '[sensors]' need numerics = \"exact\" (a held control)")

    ut = top.table("uncertainty")
    unc_kind = ut.string("kind", "reference", choices=UNCERTAINTY_KINDS)
    seed = check_seed(ut.raw("seed", 0), "uncertainty.seed")
    amplitude = ut.number("amplitude", 1.0, nonnegative=True)
    ut.finish()

    reference = reference_from_table(top.table("reference", required=True))

    it = top.table("initial")
    nu0 = tuple(it.vector("nu", 6, [0.0] * 6, spread=True))
    from_reference = it.raw("from_reference", False)
    if not isinstance(from_reference, bool):
        raise ConfigError(f"'initial.from_reference' must be true or false (got {from_reference!r})")
    if from_reference:
        for key in ("position", "attitude_deg"):
            if it.has(key):
                raise ConfigError(f"'initial.{key}' is not used with 'initial.from_reference' = true (the run starts "
                                  f"on the reference pose eta_d(0)); remove it, or set from_reference = false")
        position0 = None
        attitude0 = (0.0, 0.0, 0.0)
    else:
        position0 = tuple(it.vector("position", 3, [0.0] * 3))
        attitude0 = tuple(it.vector("attitude_deg", 3, [0.0] * 3))
    it.finish()
    if abs(attitude0[0]) > 180 or abs(attitude0[2]) > 180:
        given = ", ".join(f"{a:g}" for a in attitude0)
        raise ConfigError(f"'initial.attitude_deg' = [{given}]: roll and yaw must be within +-180 deg (an angle of "
                          "360 deg more is the same attitude; give it in [-180, 180])")
    if abs(attitude0[1]) >= THETA_LIMIT_DEG:
        raise ConfigError(f"'initial.attitude_deg' pitch = {attitude0[1]:g} deg must be within +-{THETA_LIMIT_DEG:g} "
                          "deg (J(eta) is singular at 90 deg)")
    if any(abs(nu0[i]) > 0 for i in vehicle.locked):
        raise ConfigError("'initial.nu' must be 0 on the vehicle's locked DOFs")
    _check_initial(nu0, position0)
    if any(abs(attitude0[i - 3]) > 0 for i in vehicle.locked if i >= 3):
        raise ConfigError("'initial.attitude_deg' must be 0 on the vehicle's locked angles (roll for the AUV-150)")

    gains = gains_from_table(top.table("controller", required=True), vehicle)
    pid = pid_from_table(top.table("pid")) if top.has("pid") else None
    nmpc = nmpc_from_table(top.table("nmpc"), vehicle) if top.has("nmpc") else None

    pt = paper_from_table(top.table("paper")) if top.has("paper") else {}
    top.finish()
    scn = Scenario(
        name=name, description=description, vehicle_spec=vehicle_spec, vehicle=vehicle, reference=reference,
        gains=gains, t_final=t_final, dt=dt, uncertainty=unc_kind, seed=seed, amplitude=amplitude, nu0=nu0,
        position0=position0, attitude0_deg=attitude0, control_dt=control_dt, numerics=numerics, paper=pt, source=source,
        thrusters=thrusters, actuation=actuation, current=current, sensors=sensors, pid=pid, nmpc=nmpc,
        vehicle_file=vehicle_file, vehicle_text=vehicle_text,
    )
    scn.controller("sosmc")  # fails early on a singular surface
    if unc_kind == "table2":
        scn.plant_uncertainty()  # and on an amplitude that makes the plant's mass matrix no mass matrix
    if pid is not None:
        scn.controller("pid")  # and on a bandwidth whose pole placement gives a gain <= 0
    return scn




def gains_from_table(t: Table, vehicle: Vehicle) -> Gains:
    """The [controller] table, each gain checked against what the equations allow (the error names key and why)."""
    m = vehicle.B.shape[1]
    free = list(vehicle.free)
    w = t._name
    lam = t.vector("lambda", 6, nonnegative=True, spread=True)
    delta = t.vector("delta", (6, m) if m != 6 else 6, nonnegative=True, spread=True)
    S1 = diagonal_or_matrix(t, "S1", 6, 1.0)
    S2 = diagonal_or_matrix(t, "S2", 6, 1.0)
    gamma = t.number("gamma", 1.5, positive=True)
    Q = diagonal_or_matrix(t, "Q", 12, 2.0)
    U = diagonal_or_matrix(t, "U", m, 1.0)
    costate = t.string("costate", "windowed", choices=COSTATE_MODES)
    window = t.number("window", 1.0, positive=True)
    horizon = t.number("horizon", 2.0, positive=True)
    prediction_dt = t.number("prediction_dt", 0.1, positive=True)
    surface = t.string("surface", "ned", choices=SURFACES)
    t.finish()
    # the conditions of sosmc.control.gains, on the free DOFs and inputs (one run); Q as written, all 12 x 12
    d = delta[free] if delta.size == 6 and m != 6 else delta
    fault = first_fault(lam=lam[free][None], delta=d[None], Q=Q[None], U=U[None],
                        S1=S1[np.ix_(free, free)][None], S2=S2[np.ix_(free, free)][None])
    if fault is not None:
        key = {"lam": "lambda"}.get(fault.gain, fault.gain)
        shown = {"lambda": lam, "delta": delta}.get(key)
        raise ConfigError(f"'{w(key)}'{'' if shown is None else f' = {shown.tolist()}'} {fault.why}")
    if prediction_dt > horizon:
        raise ConfigError(f"'{w('prediction_dt')}' = {prediction_dt:g} s must be <= '{w('horizon')}' = "
                          f"{horizon:g} s (the receding prediction takes horizon / prediction_dt steps)")
    check_multiple(horizon, prediction_dt, w("horizon"), step_name=w("prediction_dt"))
    if horizon / prediction_dt > 10_000:
        raise ConfigError(f"'{w('horizon')}' / '{w('prediction_dt')}' = {horizon / prediction_dt:.3g} "
                          "prediction steps per control step; use at most 10000 (a larger prediction_dt)")
    return Gains(tuple(lam), tuple(delta), S1, S2, gamma, Q, U, costate, window, horizon, prediction_dt, surface)


#: the published [SMC, SOSMC] pairs a [paper] table may hold beside effort_improvement_pct (docs/scenarios.md)
PAPER_PAIRS = ("path_error_max_mm", "path_error_avg_mm", "yaw_error_max_deg", "yaw_error_avg_deg", "x_error_avg_mm")


def paper_from_table(t: Table) -> dict:
    """The published values the report compares against: the saving of Eq. 27 (%) and [SMC, SOSMC] pairs."""
    out = {}
    if t.has("effort_improvement_pct"):
        out["effort_improvement_pct"] = t.number("effort_improvement_pct")
    for key in PAPER_PAIRS:
        if t.has(key):
            out[key] = [float(v) for v in t.vector(key, 2, nonnegative=True)]
    t.finish()
    return out


def pid_from_table(t: Table) -> PIDSettings:
    """The [pid] table (docs/scenarios.md), each value checked (the error names the key and its bound)."""
    w = t._name
    bandwidth = kp = ki = kd = limit = None
    if t.has("bandwidth"):
        bandwidth = tuple(t.vector("bandwidth", 6, positive=True, spread=True))
    if t.has("kp"):
        kp = tuple(t.vector("kp", 6, nonnegative=True, spread=True))
    if t.has("ki"):
        ki = tuple(t.vector("ki", 6, nonnegative=True, spread=True))
    if t.has("kd"):
        kd = tuple(t.vector("kd", 6, nonnegative=True, spread=True))
    if t.has("integral_limit"):
        value = t.raw("integral_limit")
        items = [value] * 6 if isinstance(value, (int, float)) and not isinstance(value, bool) else value
        if not isinstance(items, list) or len(items) != 6:
            raise ConfigError(f"'{w('integral_limit')}' must be a number or 6 numbers, one per DOF (got {value!r})")
        for v in items:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v) > 0:
                raise ConfigError(f"'{w('integral_limit')}' entries must be > 0 (N or N m; inf: no clamp) "
                                  f"(got {value!r})")
        limit = tuple(float(v) for v in items)
    feedforward = t.raw("feedforward", False)
    if not isinstance(feedforward, bool):
        raise ConfigError(f"'{w('feedforward')}' must be true or false (got {feedforward!r})")
    speed = t.number("speed", nonnegative=True) if t.has("speed") else None
    t.finish()
    return PIDSettings(bandwidth, kp, ki, kd, limit, feedforward, speed)


# --------------------------------------------------------------------------- writing
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer for the nested tables of scenario files."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}{k}"
        out += f"\n\n[{name}]\n" + dumps_toml(v, prefix=name + ".")
    return out.strip() + "\n" if not prefix else out.strip()


# --------------------------------------------------------------------------- the [reference] table
def reference_from_table(t: Table) -> Reference:
    """Build a Reference from a scenario's [reference] table."""
    kind = t.string("kind", choices=REFERENCE_KINDS)
    if kind == "depth":
        pitch = t.number("pitch_deg", 20.0)
        if abs(pitch) >= THETA_LIMIT_DEG:
            raise ConfigError(f"'{t._name('pitch_deg')}' = {pitch:g} deg must be within +-{THETA_LIMIT_DEG:g} deg "
                              "(J(eta) is singular at 90 deg; the run stops at 89 deg)")
        a, b = t.number("surge_speed", 0.25), t.number("heave_speed", 0.09)
        _check_path_speed(math.hypot(a, b), t._name("surge_speed"), t._name("heave_speed"))
        ref = depth_reference(a, b, pitch)
    elif kind == "heading":
        a, b = t.number("x_speed", 0.25), t.number("y_speed", 0.144)
        _check_path_speed(math.hypot(a, b), t._name("x_speed"), t._name("y_speed"))
        ref = heading_reference(a, b, t.number("yaw_deg", 30.0))
    else:
        width, spacing = t.number("width", 25.0, positive=True), t.number("spacing", 15.0, positive=True)
        # x = 2.5 sin(0.1 t) + 0.25 (S/15) t, y = (W/2) cos(0.05 t): |x'| <= 0.25 (1 + S/15), |y'| <= W/40
        _check_path_speed(math.hypot(0.25 * (1 + spacing / 15), width / 40), t._name("width"), t._name("spacing"))
        ref = lawnmower_reference(
            width, spacing, t.number("depth", 50.0), t.string("yaw", "series", choices=YAW_MODES),
            _terms(t.number("terms", 100, positive=True, integer=True), t._name("terms")),
        )
    t.finish()
    return ref


PATH_SPEED = 100.0  # m/s (about 200 knots): no underwater vehicle follows a faster path (1e300 made the run diverge)


def _check_path_speed(speed: float, *keys: str) -> None:
    """The reference path's largest speed (m/s) from its parameters ``keys``: at most PATH_SPEED."""
    if not speed <= PATH_SPEED:
        raise ConfigError(f"'{keys[0]}' and '{keys[1]}' make the path's speed reach {speed:.3g} m/s, more than the "
                          f"{PATH_SPEED:g} m/s (about 200 knots) any underwater vehicle can follow; check their units "
                          "(m, m/s)")


#: the largest initial turn rate (rad/s): a turn a second; and the farthest start from the origin (m)
TURN_RATE = 2 * math.pi
START_DISTANCE = 1e6


def _check_initial(nu0, position0) -> None:
    """The initial velocities within PATH_SPEED and TURN_RATE, the initial position within START_DISTANCE."""
    speed, rate = math.hypot(*nu0[:3]), math.hypot(*nu0[3:])
    if not speed <= PATH_SPEED:
        raise ConfigError(f"'initial.nu' starts at {speed:.3g} m/s, more than the {PATH_SPEED:g} m/s (about 200 knots) "
                          "of any underwater vehicle; check its units (u, v, w in m/s)")
    if not rate <= TURN_RATE:
        raise ConfigError(f"'initial.nu' starts turning at {rate:.3g} rad/s, more than a turn a second "
                          f"({TURN_RATE:.3g} rad/s); check its units (p, q, r in rad/s)")
    if position0 is not None and not math.hypot(*position0) <= START_DISTANCE:
        raise ConfigError(f"'initial.position' is {math.hypot(*position0):.3g} m from the origin, more than "
                          f"{START_DISTANCE / 1000:g} km; check its units (m)")


MAX_TERMS = 100_000


def _terms(value: float, key: str) -> int:
    """The yaw series' length: at most MAX_TERMS (the reference table costs terms x steps; the authors' is 100)."""
    if value > MAX_TERMS:
        raise ConfigError(f"'{key}' = {value:g} terms; use at most {MAX_TERMS} (the series' terms fall as 1/n, the "
                          "reference table costs terms x steps; the authors' series has 100)")
    return int(value)


def _degrees(rad: float) -> float:
    """``rad`` in degrees, with the fewest digits that read back as ``rad`` (30, not 29.999999999999996)."""
    for digits in range(12, 18):
        deg = float(f"{np.degrees(rad):.{digits}g}")
        if float(np.radians(deg)) == rad:
            return deg
    return float(np.degrees(rad))


def reference_to_dict(ref: Reference) -> dict:
    """The inverse of reference_from_table (for writing scenario files)."""
    p = [float(v) for v in np.asarray(ref.params)]
    if ref.kind == "depth":
        return {"kind": "depth", "surge_speed": p[0], "heave_speed": p[1], "pitch_deg": _degrees(p[2])}
    if ref.kind == "heading":
        return {"kind": "heading", "x_speed": p[0], "y_speed": p[1], "yaw_deg": _degrees(p[2])}
    return {"kind": "lawnmower", "width": p[0], "spacing": p[1], "depth": p[2], "yaw": ref.yaw,
            "terms": int(ref.yaw_coeffs.shape[0])}
