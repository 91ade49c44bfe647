"""``python -m sosmc.sim.native [FOLDER]``: regenerate the sources of the kernels compiled at install time
(:mod:`sosmc.sim.native.prebuilt`; FOLDER defaults to the package's ``prebuilt/``)."""

import sys
from pathlib import Path

from .prebuilt import HERE, write

written = write(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
print(f"{len(written)} kernel sources in {written[0].parent if written else HERE}")
