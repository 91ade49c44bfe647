"""The optional parts of the install (``pip install 'sosmc[EXTRA]'``) and the one-line error when one is missing.

The core (``sosmc run``, ``reproduce``, ``optimal``, ``tune``) needs none of them. Parquet tables
(``montecarlo``, ``frontier``) need ``pyarrow`` (extra ``parquet``); ``montecarlo --workers N`` and
``--scheduler`` need ``dask.distributed`` (extra ``dask``, which brings ``parquet`` too); ``all`` is both.
"""

from __future__ import annotations

import importlib

from ..errors import SosmcError

EXTRAS = {"pyarrow": "parquet", "distributed": "dask"}  # module -> the extra that installs it


def require(module: str, needed_by: str) -> None:
    """Import ``module`` (one of :data:`EXTRAS`) or raise a one-line SosmcError naming the extra to install."""
    try:
        importlib.import_module(module)
    except ImportError:
        raise SosmcError(f"{needed_by} needs {module}, which is not installed; "
                         f"pip install 'sosmc[{EXTRAS[module]}]'") from None
