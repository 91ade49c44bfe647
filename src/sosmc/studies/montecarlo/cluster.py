"""Where the chunks of a study run: in this process, on local worker processes or on a Dask cluster.

A cluster never hangs a study: with no worker for :data:`NO_WORKER_TIMEOUT_S` seconds (the last one
was lost) or no scheduler for :data:`SCHEDULER_LOST_TIMEOUT_S` seconds, the study stops with one line
that says which was lost and that ``--resume`` continues it (the finished chunks are on disk). Dask's
own logging is silenced while the study runs, so that line is all a user sees. The local cluster of
``--workers`` listens on the loopback interface only (scheduler and workers) and has no dashboard.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
import uuid
from typing import Callable, NamedTuple

from ...errors import SosmcError, interrupted_in_callback
from ..extras import require
from .draws import run_chunk

SCHEDULER_TIMEOUT_S = 20  # seconds to reach a --scheduler before giving up
NO_WORKER_TIMEOUT_S = 60  # a cluster without any worker for this long stops the study
SCHEDULER_LOST_TIMEOUT_S = 10  # a scheduler unreachable for this long stops the study
POLL_S = 0.25  # how often the cluster's state is looked at
LOOPBACK = "127.0.0.1"

# compile-time events (seconds): tracing, lowering and XLA compilation of a jitted function, and building
# the generated C loop (sosmc.sim.native)
_COMPILE_EVENTS = frozenset({"/jax/core/compile/jaxpr_trace_duration",
                             "/jax/core/compile/jaxpr_to_mlir_module_duration",
                             "/jax/core/compile/backend_compile_duration",
                             "/sosmc/native/build_duration"})
_compile_s = [0.0]
_listening = [False]


class Timing(NamedTuple):
    """How long one chunk took where it ran: ``wall_s`` in all, ``compile_s`` of it compiling, on a cluster of
    ``workers`` workers at the time (1 in this process); ``loops``: what ran its batches
    (:func:`sosmc.sim.batch.loop_name`)."""

    wall_s: float
    compile_s: float
    workers: int
    loops: tuple = ()


def _on_event(name: str, seconds: float, **_kw) -> None:
    if name in _COMPILE_EVENTS:
        _compile_s[0] += seconds


def timed_chunk(spec_dict: dict, chunk: int, study: str | None = None):
    """``run_chunk`` and its wall time, compile time and loops (:func:`sosmc.sim.batch.loop_name`) in this process
    (runs on any worker)."""
    if not _listening[0]:
        import jax

        jax.monitoring.register_event_duration_secs_listener(_on_event)
        _listening[0] = True
    from ...sim import batch

    c0, t0, n0 = _compile_s[0], time.perf_counter(), batch.last_batch()
    df = run_chunk(spec_dict, chunk, study)
    loops = tuple(dict.fromkeys(batch.loops_since(n0)))
    return df, time.perf_counter() - t0, _compile_s[0] - c0, loops


_NOISY = ("distributed", "tornado", "asyncio", "bokeh")


@contextlib.contextmanager
def quiet_dask():
    """Silence Dask's (and its event loop's) logging for the duration: a failure is reported in one line."""
    names = [n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in _NOISY] + list(_NOISY)
    saved = {}
    for n in names:
        lg = logging.getLogger(n)
        saved[n] = (lg.level, lg.disabled)
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for n, (level, disabled) in saved.items():
            lg = logging.getLogger(n)
            lg.setLevel(level)
            lg.disabled = disabled


def local_cluster(n_workers: int):
    """A Dask ``LocalCluster`` of ``n_workers`` single-threaded worker processes (the compiled loop on 1 thread
    in each), listening on 127.0.0.1 only
    (scheduler, nannies, workers and their HTTP endpoints), without a dashboard.

    The scheduler's HTTP server (health and metrics routes) always starts: it gets a free loopback port
    rather than the default 8787, so studies can run side by side."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host=LOOPBACK,
                        dashboard_address=None, worker_dashboard_address=None, silence_logs=logging.CRITICAL,
                        scheduler_kwargs={"dashboard": False, "dashboard_address": f"{LOOPBACK}:0"},
                        env=_worker_env(), preload=["sosmc.studies.montecarlo.worker"])


def _worker_env() -> dict:
    """The local workers' environment: they share the cores, so the C loop runs on 1 thread in each; and
    they keep compiled programs where this process does (the ``sosmc`` command's cache), if it does."""
    import jax

    env = {"SOSMC_NATIVE_THREADS": "1"}
    if jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = str(jax.config.jax_compilation_cache_dir)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(jax.config.jax_persistent_cache_min_compile_time_secs)
    return env


def run_chunks(spec_dict: dict, todo: list[int], finished: Callable, *, scheduler: str | None = None,
               workers: int = 1) -> None:
    """Run the chunks ``todo`` of a study; ``finished(chunk, table, timing)`` as each one ends (in any order).

    ``scheduler``: address of a running ``dask.distributed`` scheduler (each chunk becomes one task).
    Without it, ``workers = 1`` runs the chunks here and ``workers > 1`` starts that many single-threaded
    worker processes on this machine (:func:`local_cluster`; a compiled simulation loop runs on one core).
    An exception raised by ``finished`` stops the study (the chunks still running are cancelled).
    """
    if scheduler or workers > 1:
        require("distributed", "--scheduler" if scheduler else f"--workers {workers}")
    study = uuid.uuid4().hex  # the chunks of this call share their set-up in each process, and no later study's
    if not scheduler and (workers == 1 or len(todo) <= 1):
        for c in todo:
            df, wall, comp, loops = timed_chunk(spec_dict, c, study)
            finished(c, df, Timing(wall, comp, 1, loops))
        return
    if not todo:
        return
    with quiet_dask():
        _run_on_cluster(spec_dict, todo, finished, scheduler, workers, study)


def _run_on_cluster(spec_dict, todo, finished, scheduler, workers, study) -> None:
    from distributed import Client

    cluster = None
    where = f"the Dask scheduler at '{scheduler}'"
    try:
        if not scheduler:
            try:
                cluster = local_cluster(min(workers, len(todo)))
            except Exception as exc:
                raise SosmcError(f"cannot start {workers} local Dask workers ({type(exc).__name__}: {exc}); "
                                 "rerun with --workers 1") from None
            scheduler = cluster.scheduler_address
            where = f"the local Dask scheduler ({scheduler})"
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SosmcError(f"cannot reach {where} ({exc}); check --scheduler") from None
        try:
            _watch(client, spec_dict, todo, finished, where, study)
        finally:
            with contextlib.suppress(Exception):
                client.close(timeout=5)
    finally:
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)


def _n_workers(client) -> int | None:
    """The number of workers the scheduler knows (None when it does not answer)."""
    try:
        return len(client.scheduler_info()["workers"])
    except Exception:
        return None


def _watch(client, spec_dict, todo, finished, where, study) -> None:
    """Submit the chunks (a few per worker in flight, so a huge study is not queued whole), hand each result to
    ``finished`` and stop on a lost scheduler or lost workers."""
    chunks = iter(todo)
    pending: dict = {}
    no_scheduler_since = no_worker_since = None
    last_check = -math.inf
    n_workers = 1

    def top_up():
        while len(pending) < 2 * max(1, n_workers) + 1:
            c = next(chunks, None)
            if c is None:
                return
            fut = client.submit(timed_chunk, spec_dict, c, study, pure=False, key=f"sosmc-chunk-{c}-{time.time_ns()}")
            pending[fut] = c

    try:
        top_up()
        while pending:
            now = time.monotonic()
            if client.status != "running":
                no_scheduler_since = no_scheduler_since or now
                if now - no_scheduler_since > SCHEDULER_LOST_TIMEOUT_S:
                    raise SosmcError(f"lost {where} (unreachable for {SCHEDULER_LOST_TIMEOUT_S} s); the finished "
                                     "chunks are saved: restart the scheduler and its workers, then rerun with "
                                     "--resume")
                time.sleep(POLL_S)
                continue
            no_scheduler_since = None
            for fut in [f for f in pending if f.done()]:
                c = pending.pop(fut)
                if fut.status == "finished":
                    df, wall, comp, loops = fut.result()
                    finished(c, df, Timing(wall, comp, max(1, n_workers), loops))
                    continue
                if fut.status == "cancelled" or client.status != "running":
                    raise SosmcError(f"{where} cancelled chunk {c} (the scheduler restarted or was lost); the "
                                     "finished chunks are saved: rerun with --resume")
                exc = fut.exception()
                if isinstance(exc, SosmcError):
                    raise exc
                if isinstance(exc, KeyboardInterrupt) or interrupted_in_callback(exc):  # a Ctrl-C reached the worker
                    raise KeyboardInterrupt
                if type(exc).__name__ == "KilledWorker":
                    raise SosmcError(f"chunk {c} lost its Dask worker several times (the worker died: out of "
                                     "memory or killed); the finished chunks are saved: rerun with --resume, "
                                     "with fewer --workers or a smaller --chunk-size") from None
                raise SosmcError(f"a Dask worker failed on chunk {c} ({type(exc).__name__}: {exc}); check that "
                                 "the workers have sosmc installed, then rerun with --resume") from None
            top_up()
            if pending and now - last_check >= 1.0:
                last_check = now
                n = _n_workers(client)
                if n is not None:
                    n_workers = n
                if n == 0:
                    no_worker_since = no_worker_since or now
                    if now - no_worker_since > NO_WORKER_TIMEOUT_S:
                        raise SosmcError(f"lost the Dask workers: {where} has had no worker for "
                                         f"{NO_WORKER_TIMEOUT_S} s; the finished chunks are saved: start workers, "
                                         "then rerun with --resume")
                else:
                    no_worker_since = None
            if pending:
                time.sleep(POLL_S)
    finally:
        if pending:
            with contextlib.suppress(Exception):
                client.cancel(list(pending), force=True)
