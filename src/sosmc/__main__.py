"""``python -m sosmc``: the ``sosmc`` command (the command-line layer's entry point, as ``sosmc.cli.__main__``)."""

from .cli import main

main()
