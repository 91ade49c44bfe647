"""The ``sosmc`` command line: the typer app and one module per command group (nothing imports cli/)."""

from .app import main

__all__ = ["main"]
