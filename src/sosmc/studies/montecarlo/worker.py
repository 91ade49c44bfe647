"""Run in each local Dask worker process at its start (a Dask preload, :func:`~.cluster.local_cluster`).

A Ctrl-C reaches the whole process group: the ``sosmc`` command stops the study and closes its cluster, and a
worker that took the signal too printed a traceback of its own. The workers ignore it.
"""

import signal


def dask_setup(worker) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
