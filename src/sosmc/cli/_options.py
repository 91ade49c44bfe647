"""Helpers shared by the command modules: library defaults as option defaults, lists of numbers, a spinner."""

from __future__ import annotations

import inspect

import numpy as np

from ..errors import SosmcError
from .app import err_console


def defaults(fn) -> dict:
    """The keyword defaults of a library function: the CLI shows and uses them, never a second copy."""
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def csv(values) -> str:
    """A default list of numbers or names as an option's text ("0.5,1,2,4")."""
    return ",".join(map(str, values))


def parse_floats(text: str, name: str, positive: bool = False) -> tuple[float, ...]:
    """A comma-separated list of finite numbers >= 0 (``positive``: > 0), else a one-line error naming ``name``."""
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SosmcError(f"{name} must be a comma-separated list of numbers (got '{text}')") from None
    if not vals or any(not np.isfinite(v) or v < 0 or (positive and v == 0) for v in vals):
        raise SosmcError(f"{name} must be > 0 (got '{text}')" if positive else
                         f"{name} must hold non-negative numbers (got '{text}')")
    return vals


def progress_bar():
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    return Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console,
                    transient=True, disable=not err_console.is_terminal)  # else it leaves an empty line
