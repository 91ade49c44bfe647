"""``python -m sosmc.cli``: the ``sosmc`` command."""

from . import main

main()
