"""Reading and validating the TOML data files (vehicles, uncertainty sets, scenarios).

Every accessor names the offending field in its error (``ConfigError``), so a user
editing a file learns what to fix in one line.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file, turning a missing or malformed file into a one-line ConfigError."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} file '{p}' is a folder; give the path of a .toml file")
    if not p.is_file():
        if p.exists():  # a device, a pipe or a socket (reading a pipe would wait for a writer)
            raise ConfigError(f"{what} file '{p}' is not a regular file; give the path of a .toml file")
        if p.is_symlink():
            raise ConfigError(f"{what} file '{p}' is a symbolic link to nothing (or a loop of links); check the "
                              "link or give the file's own path")
        raise ConfigError(f"{what} file '{p}' does not exist; check the path")
    try:
        with p.open("rb") as fh:
            raw = fh.read()
        if raw.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark (some Windows editors write one)
            raw = raw[3:]
        data = tomllib.loads(raw.decode("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file '{p}' is not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} file '{p}' cannot be read: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{what} file '{p}' nests arrays or tables too deeply to be read; flatten its "
                          "values") from None
    too_large = next(((k, v) for k, v in number_leaves(data) if too_large_for_float(v)), None)
    if too_large is not None:
        key, value = too_large
        raise ConfigError(f"{what} file '{p}': '{key}' = {number_text(value)} is too large to compute with (a number "
                          "of the model is at most about 1.8e308); check the value")
    if not data:  # read on, the first required field would be named as missing, not the file as empty
        docs = "uncertainty" if what == "uncertainty" else "scenarios"
        raise ConfigError(f"{what} file '{p}' is empty (it holds no fields); write its fields (docs/{docs}.md lists "
                          "them) or give another file")
    return data


def number_leaves(data, where: str = ""):
    """(dotted key, value) of every number (not a bool) in nested tables and arrays, in file order."""
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, list) else ()
    for key, value in items:
        name = f"{where}[{key}]" if isinstance(key, int) else f"{where}.{key}" if where else key
        if isinstance(value, (dict, list)):
            yield from number_leaves(value, name)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield name, value


def too_large_for_float(value) -> bool:
    """An integer beyond the largest float (TOML's parser reads any number of digits; float() of it raises
    OverflowError)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and abs(int(value)) > _FLOAT_MAX


_FLOAT_MAX = int(np.finfo(float).max)


def number_text(value) -> str:
    """A number for a message: ``:g``, or the first digits and their count for an integer too large for a float."""
    if too_large_for_float(value):
        digits = str(abs(int(value)))
        return f"{'-' if value < 0 else ''}{digits[:6]}... ({len(digits)} digits)"
    return f"{value:g}"


class Table:
    """A TOML table being validated: tracks used keys so unknown ones are reported."""

    def __init__(self, data: Any, where: str):
        if not isinstance(data, dict):
            raise ConfigError(f"'{where}' must be a table (got {type(data).__name__})")
        self.data = data
        self.where = where
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                near = difflib.get_close_matches(key, [k for k in self.data if k not in self.used], n=1, cutoff=0.7)
                hint = f" ('{self._name(near[0])}' is not a field: a misspelling?)" if near else ""
                raise ConfigError(f"missing required field '{self._name(key)}'{hint}; add it to the file "
                                  "(docs/scenarios.md lists every field of scenario and vehicle files)")
            return default
        return self.data[key]

    def table(self, key: str, required: bool = False) -> "Table":
        value = self.raw(key, ... if required else {})
        return Table(value, self._name(key))

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise ConfigError(f"'{self._name(key)}' must be a string (got {value!r})")
        if choices is not None and value not in choices:
            raise ConfigError(
                f"'{self._name(key)}' = {value!r} is unknown; choose one of {', '.join(choices)}"
            )
        return value

    def number(
        self,
        key: str,
        default: Any = ...,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        integer: bool = False,
    ) -> float:
        value = self.raw(key, default)
        return check_number(value, self._name(key), positive=positive, nonnegative=nonnegative, integer=integer)

    def vector(self, key: str, length: int | tuple[int, ...], default: Any = ..., *, nonnegative: bool = False,
               positive: bool = False, spread: bool = False) -> np.ndarray:
        value = self.raw(key, default)
        return check_vector(value, self._name(key), length, nonnegative=nonnegative, positive=positive, spread=spread)

    def matrix(self, key: str, shape: tuple[int, int], default: Any = ...) -> np.ndarray:
        value = self.raw(key, default)
        return check_matrix(value, self._name(key), shape)

    def finish(self) -> None:
        """Reject keys that were never read: a typo must not be silently ignored."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(
                f"unknown key '{self._name(unknown[0])}'; remove it or check the spelling"
            )


def check_number(value: Any, name: str, *, positive=False, nonnegative=False, integer=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"'{name}' must be a number (got {value!r})")
    if too_large_for_float(value):  # float() would raise OverflowError
        raise ConfigError(f"'{name}' = {number_text(value)} is too large to compute with (a number of the model is "
                          "at most about 1.8e308)")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"'{name}' must be finite (got {value!r})")
    if positive and v <= 0:
        raise ConfigError(f"'{name}' must be > 0 (got {value!r})")
    if nonnegative and v < 0:
        raise ConfigError(f"'{name}' must be >= 0 (got {value!r})")
    if integer and v != int(v):
        raise ConfigError(f"'{name}' must be a whole number (got {value!r})")
    return v


NAME_LENGTH = 100
_NOT_IN_NAMES = set('/\\:*?"<>|')


def check_name(name: str, key: str = "name", names: str = "output files (e.g. frontier_<name>.png)") -> str:
    """A name that ``names`` something (a scenario's its output files, frontier_<name>.png, <name>_tuned.toml; a
    thruster's its netCDF variables): a plain file name on every system, no folder in it."""
    bad = sorted({c for c in name if c in _NOT_IN_NAMES or ord(c) < 32 or ord(c) == 127})
    if bad or name.strip() in ("", ".", "..") or len(name) > NAME_LENGTH:
        why = (f"has {', '.join(repr(c) for c in bad)}" if bad else "is empty" if not name.strip()
               else f"is longer than {NAME_LENGTH} characters" if len(name) > NAME_LENGTH else f"is {name!r}")
        raise ConfigError(f"'{key}' = {name!r} {why}, but it names {names}; use letters, digits, spaces, '-', '_' "
                          "and '.'")
    return name


def check_seconds(value: Any, name: str) -> float | None:
    """A time step or a duration given as an option (``name``, e.g. ``--dt``): None (the scenario's own), else a
    real number, finite and > 0, as a float."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} must be a number of seconds (got {value!r})")
    if too_large_for_float(value):  # math.isfinite would raise
        raise ConfigError(f"{name} = {number_text(value)} is too large to compute with (at most about 1.8e308)")
    if not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be a finite number > 0 (got {value:g})")
    return float(value)


def check_vector(value: Any, name: str, length: int | tuple[int, ...], *, nonnegative=False,
                 positive=False, spread=False) -> np.ndarray:
    """A list of ``length`` numbers (or one of the lengths). ``spread``: one number stands for every entry (a
    per-DOF or per-input list: gains, velocities, drag); otherwise (a point, a direction, an interval) a lone number
    is refused, as it would be read as the same value on every axis."""
    lengths = (length,) if isinstance(length, int) else tuple(length)
    lone = isinstance(value, (int, float)) and not isinstance(value, bool)
    if lone and spread and lengths:
        value = [value] * lengths[0]
    elif lone:
        want = " or ".join(str(n) for n in lengths)
        raise ConfigError(f"'{name}' must be a list of {want} numbers (got the single number {value!r}); write every "
                          f"entry, e.g. {[value] * lengths[0]!r}")
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"'{name}' must be a list of numbers (got {value!r})")
    if len(value) not in lengths:
        want = " or ".join(str(n) for n in lengths)
        raise ConfigError(f"'{name}' must have {want} entries (got {len(value)})")
    out = np.array([check_number(v, f"{name}[{i}]") for i, v in enumerate(value)], dtype=float)
    if nonnegative and np.any(out < 0):
        raise ConfigError(f"'{name}' entries must be >= 0 (got {list(value)})")
    if positive and np.any(out <= 0):
        raise ConfigError(f"'{name}' entries must be > 0 (got {list(value)})")
    return out


def check_matrix(value: Any, name: str, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != shape[0]:
        raise ConfigError(f"'{name}' must be a {shape[0]}x{shape[1]} matrix (a list of {shape[0]} rows)")
    rows = [check_vector(row, f"{name}[{i}]", shape[1]) for i, row in enumerate(value)]
    return np.stack(rows)


def diagonal_or_matrix(table: Table, key: str, n: int, default: Any = ...) -> np.ndarray:
    """A weight given as a scalar, an n-vector (its diagonal) or a full n x n matrix."""
    value = table.raw(key, default)
    name = table._name(key)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return check_number(value, name) * np.eye(n)
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], (list, tuple)):
        return check_matrix(value, name, (n, n))
    return np.diag(check_vector(value, name, n))


def check_seed(value, name: str = "seed") -> int:
    """A seed of the random plant: a whole number 0 <= seed < 2**63 (jax.random.PRNGKey takes an int64)."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 2.0**53:
        value = int(value)
    if isinstance(value, np.integer):  # a NumPy integer (a seed from an array, np.int64(3))
        value = int(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, int):
        raise ConfigError(f"'{name}' must be a whole number 0 <= seed < 2**63 (got {value!r})")
    if not 0 <= value < SEED_LIMIT:
        raise ConfigError(f"'{name}' = {value} is out of range: a seed must be 0 <= seed < 2**63 "
                          "(= 9223372036854775808, the int64 key of jax.random)")
    return value



SEED_LIMIT = 2**63
