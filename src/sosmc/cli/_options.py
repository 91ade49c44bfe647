"""Helpers shared by the command modules: lists of numbers, a spinner."""

from __future__ import annotations

import numpy as np

from ..errors import SosmcError
from .app import err_console


def parse_floats(text: str, name: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SosmcError(f"{name} must be a comma-separated list of numbers (got '{text}')") from None
    if not vals or any(not np.isfinite(v) or v < 0 for v in vals):
        raise SosmcError(f"{name} must hold non-negative numbers (got '{text}')")
    return vals


def progress_bar():
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    return Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console,
                    transient=True)
