"""Helpers shared by the command modules: library defaults as option defaults, lists of numbers, a spinner."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import typer

from ..errors import SosmcError
from .app import err_console


def defaults(fn) -> dict:
    """The keyword defaults of a library function: the CLI shows and uses them, never a second copy."""
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def out_path(text: str | Path) -> Path:
    """The parser of every ``--out``: an empty text (an unset shell variable, ``--out ""``) would be the current
    folder, where the outputs would land unasked; it is a one-line error instead."""
    if isinstance(text, str) and not text.strip():
        raise typer.BadParameter("is empty; give a path ('.' for the current folder)")
    return Path(text)


def csv(values) -> str:
    """A default list of numbers or names as an option's text ("0.5,1,2,4")."""
    return ",".join(map(str, values))


def _times(n: int) -> str:
    return "twice" if n == 2 else f"{n} times"


def split_list(text: str, name: str, what: str = "item") -> tuple[str, ...]:
    """The items of a comma-separated option, stripped: none for an empty (or blank) text; an empty item between
    commas ("1,,2", "1,") or one given twice is a one-line error naming ``name`` (and the item)."""
    if not text.strip():
        return ()
    items = tuple(v.strip() for v in text.split(","))
    if not all(items):
        raise SosmcError(f"{name} has an empty item in '{text}'; give a comma-separated list without empty items "
                         "(no ',,' and no comma at either end)")
    for v in items:
        if items.count(v) > 1:
            raise SosmcError(f"{name}: the {what} '{v}' is given {_times(items.count(v))} in '{text}'; give each "
                             f"{what} once")
    return items


def parse_floats(text: str, name: str, positive: bool = False) -> tuple[float, ...]:
    """A comma-separated list of distinct finite numbers >= 0 (``positive``: > 0), else a one-line error naming
    ``name``: an empty item between commas, a word, a number out of range, a value given twice."""
    items = split_list(text, name, "value")
    try:
        vals = tuple(float(v) for v in items)
    except ValueError:
        raise SosmcError(f"{name} must be a comma-separated list of numbers (got '{text}')") from None
    if not vals or any(not np.isfinite(v) or v < 0 or (positive and v == 0) for v in vals):
        raise SosmcError(f"{name} must be > 0 (got '{text}')" if positive else
                         f"{name} must hold non-negative numbers (got '{text}')")
    for v, item in zip(vals, items):  # "1,1.0" is the same value twice
        if vals.count(v) > 1:
            raise SosmcError(f"{name}: the value '{item}' is given {_times(vals.count(v))} in '{text}'; give each "
                             "value once")
    return vals


def progress_bar():
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    return Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console,
                    transient=True, disable=not err_console.is_terminal)  # else it leaves an empty line
