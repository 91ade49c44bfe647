"""Uncertainty files: the named sets of docs/uncertainty.md (presets/uncertainty.toml) and the linear-form parser."""

from __future__ import annotations

import math
import re
from importlib import resources
from typing import Any

import jax
import numpy as np

from .._jax import jnp
from ..errors import ConfigError
from ..model.plant import UNCERTAINTY_KINDS, RandomBounds, Uncertainty, coriolis_terms_of, draw_random, plant_mass
from ..model.terms import NU_NAMES
from .toml import Table, check_number, read_toml

_TERM = re.compile(r"[+-]?[^+-]+")


def parse_linear_form(text: str, where: str) -> np.ndarray:
    """'-16v+5.88p' -> coefficients on (u, v, w, p, q, r)."""
    out = np.zeros(6)
    s = text.replace(" ", "")
    if s in ("", "0", "+0", "-0"):
        return out
    pos = 0
    for m in _TERM.finditer(s):
        if m.start() != pos:
            break
        pos = m.end()
        term = m.group(0)
        var = term[-1]
        if var not in NU_NAMES:
            try:
                if float(term) == 0.0:
                    continue
            except ValueError:
                pass
            raise ConfigError(
                f"'{where}' = {text!r}: each term must be a number times one of u, v, w, p, q, r"
            )
        coef = term[:-1]
        try:
            c = float(coef + "1") if coef in ("", "+", "-") else float(coef)
        except ValueError:
            raise ConfigError(f"'{where}' = {text!r}: cannot read the coefficient {coef!r}") from None
        out[NU_NAMES.index(var)] += c
    if pos != len(s):
        raise ConfigError(f"'{where}' = {text!r} is not a linear form in u, v, w, p, q, r")
    return out


def _coriolis_tensor(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 6 or any(not isinstance(r, list) or len(r) != 6 for r in value):
        raise ConfigError(f"'{where}' must be a 6x6 matrix of strings such as \"10w\" or \"-16v+5.88p\"")
    T = np.zeros((6, 6, 6))
    for i, row in enumerate(value):
        for j, entry in enumerate(row):
            if isinstance(entry, (int, float)) and not isinstance(entry, bool):
                if entry != 0:
                    raise ConfigError(f"'{where}[{i}][{j}]' must be linear in the velocities, e.g. \"10w\"")
                continue
            if not isinstance(entry, str):
                raise ConfigError(f"'{where}[{i}][{j}]' must be a string such as \"10w\"")
            T[i, j] = parse_linear_form(entry, f"{where}[{i}][{j}]")
    return T


def uncertainty_from_table(t: Table) -> Uncertainty:
    """Read the deviation fields of an uncertainty table (the format of presets/uncertainty.toml)."""
    z = Uncertainty.zero()
    t.string("description", "")
    T = _coriolis_tensor(t.raw("coriolis"), t._name("coriolis")) if t.has("coriolis") else np.zeros((6, 6, 6))
    unc = Uncertainty(
        amplitude=jnp.asarray(t.number("amplitude", 1.0, nonnegative=True)),
        frequency=jnp.asarray(t.number("frequency", 1.0, nonnegative=True)),
        payload=jnp.asarray(t.vector("payload", 6, list(np.asarray(z.payload)), nonnegative=True, spread=True)),
        d_mass=jnp.asarray(t.number("mass", 0.0)),
        d_r_G=jnp.asarray(t.vector("r_G", 3, [0.0] * 3)),
        d_inertia=jnp.asarray(t.vector("inertia", 3, [0.0] * 3)),
        d_added_mass=jnp.asarray(t.vector("added_mass", 6, [0.0] * 6, spread=True)),
        d_quad=jnp.asarray(t.vector("quadratic_drag", 6, [0.0] * 6, nonnegative=True, spread=True)),
        d_restoring=jnp.asarray(t.number("restoring_moment", 0.0)),
        d_coriolis=jnp.asarray(T),
        coriolis_terms=coriolis_terms_of(T),
    )
    return unc


def _preset_sets() -> dict[str, Any]:
    path = resources.files("sosmc") / "presets" / "uncertainty.toml"
    with resources.as_file(path) as p:
        return read_toml(p, "uncertainty")


def named_uncertainty(kind: str, *, seed: int = 0, amplitude: float = 1.0,
                      scale: tuple[float, float] | None = None, table2_scale: float | None = None) -> Uncertainty:
    """The named sets of docs/uncertainty.md: ``none``, ``reference``, ``table2`` (times ``amplitude``), ``random`` (``seed``)."""
    if kind not in UNCERTAINTY_KINDS:
        raise ConfigError(f"unknown uncertainty '{kind}'; choose one of {', '.join(UNCERTAINTY_KINDS)}")
    if kind == "none":
        return Uncertainty.zero()
    sets = _preset_sets()
    if kind == "reference":
        return uncertainty_from_table(Table(sets["reference"], "reference"))
    if kind == "table2":
        tab = Table(sets["table2"], "table2")
        return uncertainty_from_table(tab).replace(amplitude=jnp.asarray(check_number(amplitude, "amplitude", nonnegative=True)))
    rnd = Table(sets["random"], "random")
    rnd.string("description", "")
    lo, hi = scale if scale is not None else rnd.vector("scale", 2)
    t2 = table2_scale if table2_scale is not None else rnd.number("table2_scale", nonnegative=True)
    return draw_random(jax.random.PRNGKey(int(seed)), random_bounds(lo, hi, t2))


def check_plant_mass(veh, unc: Uncertainty, key: str = "uncertainty.amplitude") -> None:
    """The plant of ``unc`` must stay a body: its mass matrix on the free DOFs positive definite for every
    excitation e in [0, amplitude]. Table 2's shift of the centre of gravity grows m r_G^2 faster than the
    inertia, so past an amplitude of about 23 (the AUV-150) M(t) is no longer a mass matrix and the run
    diverges; ``key`` is named, with the amplitude where the plant stops being a body (to 3 digits)."""
    a = float(unc.amplitude)
    if not a > 0:
        return
    ok = lambda es: np.asarray(_physical(veh, unc, jnp.asarray(es, dtype=float)))  # noqa: E731
    grid = np.linspace(0.0, a, 65)
    good = ok(grid)
    if good.all():
        return
    first = int(np.argmin(good))
    lo, hi = grid[first - 1], grid[first]
    while hi - lo > 1e-3 * hi:  # bisection, geometric while the bracket spans decades (an amplitude of 1e300)
        mid = math.sqrt(max(lo, 1.0) * hi) if hi > 1e3 * max(lo, 1.0) else 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok([mid])[0] else (lo, mid)
    raise ConfigError(f"'{key}' = {a:g}: at the excitation e = {hi:.3g} the plant's mass matrix is not positive "
                      f"definite (the deviations times e are no longer a physical body); use an amplitude below "
                      f"{hi:.3g}")


@jax.jit
def _physical(veh, unc: Uncertainty, es):
    """Per excitation in ``es``: is the plant's mass matrix on the free DOFs finite and positive definite?"""
    M = veh.reduce_matrix(jax.vmap(lambda e: plant_mass(veh, unc, e))(es))
    finite = jnp.all(jnp.isfinite(M), axis=(-2, -1))
    lowest = jnp.linalg.eigvalsh(jnp.where(finite[:, None, None], M, jnp.eye(M.shape[-1])))[:, 0]
    return finite & (lowest > 0)


def random_bounds(lo: float = 0.0, hi: float = 2.0, table2_scale: float = 1.0) -> RandomBounds:
    lo, hi = float(lo), float(hi)
    if not (0.0 <= lo <= hi):
        raise ConfigError(f"random uncertainty scale must satisfy 0 <= lo <= hi (got [{lo}, {hi}])")
    if table2_scale < 0:
        raise ConfigError(f"random uncertainty table2_scale must be >= 0 (got {table2_scale})")
    return RandomBounds(named_uncertainty("reference"), named_uncertainty("table2"), lo, hi, float(table2_scale))
