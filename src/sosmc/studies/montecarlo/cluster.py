"""Where the chunks of a study run: in this process, on local worker processes or on a Dask cluster."""

from __future__ import annotations

import logging
from typing import Callable

from ...errors import SosmcError
from .draws import run_chunk

SCHEDULER_TIMEOUT_S = 20  # seconds to reach a --scheduler before giving up


def run_chunks(spec_dict: dict, todo: list[int], finished: Callable, *, scheduler: str | None = None,
               workers: int = 1) -> None:
    """Run the chunks ``todo`` of a study; ``finished(chunk, table)`` as each one ends (in any order).

    ``scheduler``: address of a running ``dask.distributed`` scheduler (each chunk becomes one task).
    Without it, ``workers = 1`` runs the chunks here and ``workers > 1`` starts that many single-threaded
    worker processes on this machine (a Dask ``LocalCluster``; a compiled simulation loop runs on one core).
    """
    cluster = None
    if not scheduler and workers > 1 and len(todo) > 1:
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=min(workers, len(todo)), threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)  # any free port: studies can run side by side
        scheduler = cluster.scheduler_address
    if not scheduler:
        for c in todo:
            finished(c, run_chunk(spec_dict, c))
        return
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - dask[distributed] is a dependency
        raise SosmcError("--scheduler needs dask.distributed; pip install 'dask[distributed]'") from None
    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        if cluster is not None:
            cluster.close()
        raise SosmcError(f"cannot reach the Dask scheduler at '{scheduler}' ({exc}); check --scheduler") from None
    try:
        futures = {client.submit(run_chunk, spec_dict, c, pure=False): c for c in todo}
        for fut in as_completed(futures):
            try:
                df = fut.result()
            except SosmcError:
                raise
            except Exception as exc:  # a worker without sosmc, out of memory, killed, ...
                raise SosmcError(f"a Dask worker failed on chunk {futures[fut]} ({type(exc).__name__}: {exc}); "
                                 "check that the workers have sosmc installed, then rerun with --resume") from None
            finished(futures[fut], df)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
