"""Batched closed loops: B runs as one compiled, vectorised computation (``vmap`` of
:func:`sosmc.sim.loop.closed_loop`).

The runs may differ in the plant (an :class:`~sosmc.model.plant.Uncertainty` per run), the
initial state, the gains (``lam``, ``delta``, ``gamma``, ``S1``, ``S2`` and the rest of the
:class:`~sosmc.control.Controller` arrays), the reference parameters (lane width,
spacing, depth, speeds), the realism conditions (``cond``) or only their random streams (``streams``: one
key per run for its current and sensor noise, the rest of ``cond`` shared). Each of the six inputs is either
shared by every run or carries a leading batch axis on every array leaf (name it in ``batched``).

Large batches run in chunks of one fixed size (the last one padded), so a single
compiled function serves every chunk; the chunk size follows a memory budget. On the CPU a chunk
is computed in tiles of at most 128 runs (cache-sized); on an accelerator (a CUDA jaxlib's GPU),
where parallelism is the whole point, a chunk is one computation and chunks may be far larger. In a tile of
8 runs or more the RK4 stages carry each state component as one array of runs (no transposes). Two
output modes: ``"metrics"`` (the running sums of docs/metrics.md accumulated inside the loop, memory
independent of the run length) and ``"trajectory"`` (every ``record_every``-th step).
"""

from __future__ import annotations

import collections
import dataclasses
import difflib
import functools
import inspect
import logging
import os
from typing import Callable, Iterable, NamedTuple, Sequence

import jax
import numpy as np

from .._jax import jnp
from ..control.gains import first_fault
from ..control.protocol import Controller
from ..control.smc import prepare
from ..errors import ConfigError, SosmcError, out_of_memory
from ..model.plant import Uncertainty, with_common_pattern
from ..model.reference import Reference
from ..model.vehicle import Vehicle
from . import native, zeros
from .conditions import Conditions
from .loop import closed_loop, table_bytes, table_rows

log = logging.getLogger("sosmc")

INPUTS = ("unc", "ref", "ctrl", "x0", "cond", "streams")
MODES = ("metrics", "trajectory")
KERNELS = ("auto", "native", "jax")
NATIVE_MIN_WORK = 1_000_000  # vehicle-steps (runs x steps) from which "auto" builds the compiled loop
NATIVE_MIN_RUNS = 8          # and runs: fewer leave most of a tile of SIMD lanes idle (slower than JAX)
NATIVE_MAX_SERIES = 256 << 20  # bytes of recorded series per chunk (the batch, where no chunk size is given) up to
                               # which "auto" records in the compiled loop (beyond, writing them to fresh memory
                               # costs it more than it saves; BENCHMARKS.md, twenty-fourth round)
DEFAULT_MEMORY_BUDGET = 1 << 30  # bytes per chunk on the CPU
MAX_CHUNK = 4096
MAX_CHUNK_ACCELERATOR = 1 << 18  # runs per chunk on a GPU: enough to fill one, with the progress still shown


def accelerated() -> bool:
    """Whether JAX computes on an accelerator (``jax.default_backend()`` is not the CPU, e.g. a CUDA GPU)."""
    return jax.default_backend() != "cpu"


def default_memory_budget() -> int:
    """Bytes a chunk may take: 1 GiB on the CPU; a quarter of the device's memory on an accelerator (4 GiB where
    the device does not report it)."""
    if not accelerated():
        return DEFAULT_MEMORY_BUDGET
    try:
        limit = int((jax.devices()[0].memory_stats() or {}).get("bytes_limit", 0))
    except Exception:  # noqa: BLE001 -- a backend without memory statistics
        limit = 0
    return limit // 4 if limit > 0 else 4 << 30


class BatchResult(NamedTuple):
    """Outputs of B runs as NumPy arrays with a leading run axis.

    ``metrics``: dict of (B,) arrays (``effort_input`` is (B, m)); NaN where a run diverged.
    ``failed``: (B,) bool; ``fail_step``: (B,) int, the first step whose result left the
    model's validity (-1 if none), so the divergence time is ``fail_step * dt``.
    ``x_final``: (B, 2n) the last valid state. ``records``: dict of (B, T, ...) arrays in
    ``"trajectory"`` mode, else None.
    """

    metrics: dict
    failed: np.ndarray
    fail_step: np.ndarray
    x_final: np.ndarray
    records: dict | None


def stack(items: Sequence) -> object:
    """Stack a list of pytrees of one structure (e.g. ``Uncertainty`` draws) along a new leading axis."""
    if not items:
        raise ConfigError("cannot stack an empty list of runs; give at least one")
    items = with_common_pattern(list(items))
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def batch_size(tree) -> int:
    """The leading-axis length shared by every leaf of a batched pytree."""
    sizes = {int(np.shape(leaf)[0]) for leaf in jax.tree_util.tree_leaves(tree) if np.ndim(leaf) > 0}
    if len(sizes) != 1:
        raise ConfigError(f"a batched input needs one leading run axis on every array (got lengths {sorted(sizes)})")
    return sizes.pop()


def with_gains(veh: Vehicle, ctrl: Controller, **gains) -> Controller:
    """A batched controller: ``ctrl`` with some gains replaced by per-run arrays, then prepared per run.

    ``gains``: any of ``lam`` (B, n), ``delta`` (B, m), ``gamma`` (B,), ``S1``/``S2`` (B, n, n),
    ``Q``, ``U``. The other gains are broadcast; A = (S1 M^-1 B)^-1 and K (Eq. 17-19) are
    recomputed for every run.
    """
    names = getattr(ctrl, "GAINS", ())
    bad = set(gains) - set(names)
    if bad:
        raise ConfigError(f"unknown gain(s) {sorted(bad)} for {getattr(ctrl, 'kind', 'this controller')}; "
                          f"use {', '.join(names)}")
    arrays = {k: jnp.asarray(v, dtype=float) for k, v in gains.items()}
    B = batch_size(arrays)
    fields = {}
    for name in names:
        base = jnp.asarray(getattr(ctrl, name))
        v = arrays.get(name)
        if v is None:
            v = jnp.broadcast_to(base, (B,) + base.shape)
        elif v.shape[1:] != base.shape:
            raise ConfigError(f"gain '{name}' must have shape (runs, {', '.join(map(str, base.shape))}) "
                              f"(got {tuple(v.shape)})")
        fields[name] = v
    check_gains(fields, set(arrays))
    if not (hasattr(ctrl, "A") or hasattr(ctrl, "smc")):  # no sliding-mode matrices to factor (e.g. NMPC's Q, U)
        return ctrl.replace(**fields)
    raw = ctrl.replace(A=None, K=None, Minv=None, **fields)
    return jax.vmap(lambda c: prepare(veh, c))(raw)


UNBOUNDED_GAINS = ("limit", "lo", "hi")  # may be infinite: a PID's integral clamp, an NMPC's force box


def check_gains(fields: dict, given: set) -> None:
    """Per-run gains (B, ...) checked as a scenario's [controller] table is (:mod:`sosmc.control.gains`), and finite.
    Those given are checked, with the gain each is checked against (delta with U, S1 with S2). The error names the
    gain and the first run that breaks it. Traced gains pass."""
    if any(isinstance(v, jax.core.Tracer) for v in fields.values()):
        return
    a = {k: np.asarray(v, dtype=float) for k, v in fields.items()}

    def fail(name, run, why):
        raise ConfigError(f"gain '{name}' of run {run} = {np.round(a[name][run], 6).tolist()} {why}")

    for name in sorted(given):
        bad = ~np.isfinite(a[name]).reshape(len(a[name]), -1).all(axis=1)
        if name not in UNBOUNDED_GAINS and bad.any():
            fail(name, int(np.argmax(bad)), "must be finite")
    checked = set(given)
    for pair in ({"delta", "U"}, {"S1", "S2"}):
        if checked & pair:
            checked |= pair
    fault = first_fault(**{k: a[k] for k in checked & set(a) & {"lam", "gamma", "delta", "Q", "U", "S1", "S2"}})
    if fault is not None:
        fail(*fault)


def keyed(cond: Conditions, key) -> Conditions:
    """``cond`` with its current drawn from fold_in(key, 1) and its sensor noise from fold_in(key, 2) (one raw key):
    one run's streams, as :func:`simulate_batch` gives run i with ``streams[i]``."""
    out = cond
    if cond.current is not None:
        out = out.replace(current=out.current.replace(key=jax.random.fold_in(key, 1)))
    if cond.sensors is not None:
        out = out.replace(sensors=dataclasses.replace(out.sensors, key=jax.random.fold_in(key, 2)))
    return out


def with_streams(cond: Conditions, keys) -> Conditions:
    """Batched conditions: :func:`keyed` by each of ``keys`` (B x 2 raw keys, e.g.
    ``jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(B))``), the rest tiled. A batch runs faster with
    ``cond`` shared and the keys as ``streams`` (:func:`simulate_batch`): the same runs, without a copy of every
    thruster and current setting per run."""
    return jax.vmap(lambda k: keyed(cond, k))(jnp.asarray(keys))  # an output that is not mapped is tiled


def with_reference_params(ref: Reference, params) -> Reference:
    """A batched reference: ``ref`` with per-run ``params`` (B, 3), e.g. lawn-mower [W, S, depth] (docs/scenarios.md)."""
    p = jnp.asarray(params, dtype=float)
    if p.ndim != 2 or p.shape[1] != ref.params.shape[0]:
        raise ConfigError(f"reference params must have shape (runs, {ref.params.shape[0]}) (got {tuple(p.shape)})")
    return ref.replace(params=p, yaw_coeffs=jnp.broadcast_to(ref.yaw_coeffs, (p.shape[0],) + ref.yaw_coeffs.shape))


# --------------------------------------------------------------------------- compiled kernels
@functools.lru_cache(maxsize=64)
def _one(dt: float, n_steps: int, record: bool, record_every: int, control_every: int, precompute_reference: bool,
         numerics="exact", stage_components: bool = False) -> Callable:
    """One run of the closed loop for a configuration: ``one(veh, unc, ref, ctrl, x0, cond, streams, table)`` (one
    function per configuration, so the compiled kernels built from it are cached by it); ``streams``: the run's
    key for :func:`keyed`, or None; ``table``: the shared reference table, or None (tabulated in the loop);
    ``stage_components``: :func:`~sosmc.sim.loop.closed_loop`'s, set for the vmapped JAX loop's tiles of
    COMPONENT_TILE runs or more (the compiled loop reads the plain program)."""
    def one(veh, unc, ref, ctrl, x0, cond, streams, table):
        if streams is not None:
            cond = keyed(cond, streams)
        out = closed_loop(veh, unc, ref, ctrl, x0, dt=dt, n_steps=n_steps, record_every=record_every,
                          control_every=control_every, precompute_reference=precompute_reference, record=record,
                          numerics=numerics, conditions=cond, table=table, stage_components=stage_components)
        return out.metrics, out.failed, out.fail_step, out.x_final, out.records

    return one


@functools.lru_cache(maxsize=64)
def _kernel(batched: frozenset, dt: float, n_steps: int, record: bool, record_every: int, control_every: int,
            precompute_reference: bool, numerics="exact") -> Callable:
    """One jitted ``vmap`` of the closed loop per configuration, run tile by tile (:func:`tile_for`); JAX
    caches it per input shape."""
    axes = tuple(0 if name in batched else None for name in INPUTS) + (None,)  # the table is shared
    x0 = INPUTS.index("x0")

    def tiled(masks, veh, *args):
        size = batch_size([a for a, ax in zip(args, axes) if ax == 0])
        tile = tile_for(size, accelerated())
        one = _one(dt, n_steps, record, record_every, control_every, precompute_reference, numerics,
                   tile >= COMPONENT_TILE)
        runs = jax.vmap(zeros.folded(one, masks), in_axes=(None,) + axes)
        if tile == size:
            return runs(veh, *args)
        split = lambda tree: jax.tree_util.tree_map(lambda a: a.reshape((size // tile, tile) + a.shape[1:]), tree)  # noqa: E731
        tiles = [split(a) if ax == 0 else None for a, ax in zip(args, axes)]
        out = jax.lax.map(lambda t: runs(veh, *(p if ax == 0 else a for p, a, ax in zip(t, args, axes))), tiles)
        return jax.tree_util.tree_map(lambda a: a.reshape((size,) + a.shape[2:]), out)

    jitted = jax.jit(tiled, static_argnums=0)

    def masks(veh, args):
        """The exact zeros of the batch's shared inputs (sosmc.sim.zeros; x0's are not read)."""
        read = [True] * len(jax.tree_util.tree_leaves(veh))
        for i, (a, ax) in enumerate(zip(args, axes)):
            read += [ax is None and i != x0] * len(jax.tree_util.tree_leaves(a))
        return zeros.zero_masks(jax.tree_util.tree_leaves((veh, *args)), read)

    def run(veh, *args):
        return jitted(masks(veh, args), veh, *args)

    run.lower = lambda veh, *args: jitted.lower(masks(veh, args), veh, *args)
    return run


TILE = 128
COMPONENT_TILE = 8  # runs in a tile from which its RK4 stages carry the state component by component (fewer: as fast
                    # or faster with it stacked; BENCHMARKS.md, nineteenth round)


def tile_for(size: int, accelerator: bool = False) -> int:
    """The runs computed together inside a chunk: the largest divisor of ``size`` in [TILE/4, TILE], else ``size``.

    The compiled step is a few hundred elementwise loops over the runs of a tile; with at most
    128 runs their intermediates stay in the core's caches (1.2x over one tile of 1024 runs,
    1.4x over 4096, BENCHMARKS.md); at least 32 keep each loop's overhead small. On an
    ``accelerator`` the whole chunk is one tile: a GPU needs tens of thousands of runs at once to be busy.
    """
    if accelerator or size <= TILE:
        return size
    for t in range(TILE, TILE // 4 - 1, -1):
        if size % t == 0:
            return t
    return size


def series_bytes(n_free: int, m: int, n_steps: int, record_every: int = 1) -> int:
    """The recorded series of one run in ``"trajectory"`` mode (bytes, an estimate that errs high)."""
    return (n_steps // record_every + 1) * (8 * n_free + 4 * m) * 8


WORKING_SET = 4096 * 8  # bytes of one run's RK4 step: a few hundred doubles, counted large for XLA's temporaries


def run_bytes(n_free: int, m: int, n_steps: int, *, mode: str = "metrics", record_every: int = 1,
              ref_batched: bool = False, precompute_reference: bool = True, compiled: bool = False) -> int:
    """A conservative estimate of the memory one run of a batch needs (bytes).

    Working set of one RK4 step (:data:`WORKING_SET`), plus the recorded series in ``"trajectory"`` mode (two
    copies of them in the ``compiled`` loop: its own buffers and XLA's copy of them), plus the per-run
    precomputed reference when the reference is batched.
    """
    per = WORKING_SET
    if mode == "trajectory":
        per += series_bytes(n_free, m, n_steps, record_every) * (2 if compiled else 1)
    if ref_batched and precompute_reference:
        per += (2 * n_steps + 1) * 4 * n_free * 8 * 2
    return per


def available_memory() -> float | None:
    """Bytes of memory available now: MemAvailable of /proc/meminfo, else the free physical pages."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def gigabytes(b: float) -> str:
    return f"{b / 1e9:.3g} GB"


def check_memory(veh: Vehicle, n_steps: int, size: int, rows: int, *, mode: str = "metrics",
                 record_every: int = 1, ref_batched: bool = False, fix: str | None = None) -> None:
    """Refuse a batch whose chunk of ``size`` runs, with the ``rows`` rows of its shared reference table (0:
    none made), would not fit in the memory available now (the system ends such a process without a word): the
    tables and the recorded series, which grow with the steps; not the runs' working set, which is small and on an
    accelerator in its own memory. ``fix``: what to do, in the caller's terms (default: simulate_batch's
    arguments)."""
    avail = available_memory()
    n = veh.n_free
    grows = run_bytes(n, veh.B.shape[1], n_steps, mode=mode, record_every=record_every, ref_batched=ref_batched,
                      precompute_reference=True) - WORKING_SET
    need = table_bytes(n, rows, midpoints=True) + size * grows  # x_d at the half steps: the larger table
    if avail is not None and need > avail:
        fix = fix or ("fewer steps (a shorter t_final or a larger dt)"
                      + (", a larger record_every" if mode == "trajectory" else "") + " or a smaller chunk_size")
        raise ConfigError(f"this batch needs about {gigabytes(need)} of memory ({n_steps} steps, a chunk of {size} "
                          f"run{'s' if size != 1 else ''}) but {gigabytes(avail)} is available; use {fix}")


def chunk_size_for(budget_bytes: int, per_run_bytes: int, cap: int | None = None) -> int:
    """The largest chunk (at most ``cap``; default 4096 runs on the CPU, 2^18 on an accelerator) whose runs fit in
    ``budget_bytes``."""
    if cap is None:
        cap = MAX_CHUNK_ACCELERATOR if accelerated() else MAX_CHUNK
    return int(max(1, min(cap, budget_bytes // max(1, per_run_bytes))))


def _take(tree, lo: int, hi: int, size: int):
    """Rows lo..hi-1 of a batched pytree, padded to ``size`` rows by repeating the last one."""
    def one(a):
        a = jnp.asarray(a)
        part = a[lo:hi]
        if hi - lo < size:
            part = jnp.concatenate([part, jnp.repeat(part[-1:], size - (hi - lo), axis=0)], 0)
        return part

    return jax.tree_util.tree_map(one, tree)


def simulate_batch(veh: Vehicle, unc: Uncertainty, ref: Reference, ctrl: Controller, x0, *, dt: float, n_steps: int,
                   batched: Iterable[str] = ("unc",), mode: str = "metrics", record_every: int = 1,
                   control_every: int = 1, chunk_size: int | None = None,
                   memory_budget: int | None = None, precompute_reference: bool | None = None,
                   on_chunk: Callable[[int, int], None] | None = None, numerics="exact",
                   conditions: Conditions | None = None, kernel: str = "auto",
                   prepare: bool = False, table=None, streams=None) -> BatchResult | None:
    """Simulate B closed loops at once; each result equals :func:`~sosmc.sim.loop.closed_loop` on that run's inputs.

    ``batched`` names the inputs that carry a leading run axis (``unc``, ``ref``, ``ctrl``,
    ``x0``, ``cond``; a batched ``ctrl`` must be prepared per run, see :func:`with_gains`;
    ``conditions``, see :func:`with_streams`). ``streams`` (B x 2 raw keys, always batched): run i draws the
    current and the sensor noise of the shared ``conditions`` from ``streams[i]`` (:func:`keyed`). Runs are
    processed in chunks of ``chunk_size`` (default: as many as fit ``memory_budget`` bytes,
    :func:`default_memory_budget`, at most 4096 on the CPU and 2^18 on an accelerator); every chunk has the same
    shape, so one compilation serves them all.
    ``on_chunk(done, total)`` is called after each chunk. Diverged runs are flagged in
    ``failed`` and stop only themselves. ``numerics``: ``exact`` or ``authors`` (see
    :func:`~sosmc.sim.loop.closed_loop`). ``prepare``: return None after tracing the loop and starting to compile
    its C kernel in the background (where the compiled loop is to run); a later call with the same
    configuration finds it, so that the builds of several configurations overlap, as a study's
    controllers' do; batched inputs may then be given as their shapes (``jax.eval_shape`` of them), so that
    the compiler starts before they are computed. ``table``: the runs' reference table (:func:`~sosmc.sim.loop.reference_table`), made
    once for many batches that share the vehicle, reference and controller (a study's chunks); None makes it
    once per chunk where the reference is shared.
    """
    from .loop import numerics_of

    numerics = numerics_of(numerics)
    batched = frozenset(batched) | ({"streams"} if streams is not None else set())
    if streams is not None:
        streams = jnp.asarray(streams)
        if conditions is None:
            raise ConfigError("'streams' need 'conditions' (a current or sensors) to draw from")
        if streams.ndim != 2 or streams.shape[1] != 2 or streams.dtype != jnp.uint32:
            raise ConfigError(f"'streams' must be B x 2 raw PRNG keys (uint32), one per run (got {streams.dtype} "
                              f"{tuple(streams.shape)})")
    if not batched <= set(INPUTS) or not batched:
        raise ConfigError(f"'batched' must name one or more of {', '.join(INPUTS)} (got {sorted(batched)})")
    if "streams" in batched and streams is None:
        raise ConfigError("'batched' names 'streams' but none are given; pass streams=keys (B x 2 raw keys)")
    if mode not in MODES:
        raise ConfigError(f"unknown output mode '{mode}'; choose 'metrics' or 'trajectory'")
    if kernel not in KERNELS:
        raise ConfigError(f"unknown kernel '{kernel}'; choose {', '.join(KERNELS)}")
    if n_steps < 1 or not dt > 0:
        raise ConfigError(f"need n_steps >= 1 and dt > 0 (got {n_steps}, {dt})")
    for name, value in (("n_steps", n_steps), ("record_every", record_every), ("control_every", control_every)):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"{name} must be a whole number >= 1 (got {value!r})")
    record = mode == "trajectory"
    if record and n_steps % record_every:
        raise ConfigError(f"record_every = {record_every} must divide the {n_steps} steps")
    inputs = dict(unc=unc, ref=ref, ctrl=ctrl, x0=jnp.asarray(x0), cond=conditions, streams=streams)
    B = batch_size([inputs[k] for k in sorted(batched)])
    if B < 1:
        raise ConfigError("the batch has no runs (its batched inputs have a leading axis of length 0)")
    shape = tuple(inputs["x0"].shape)
    if shape[int("x0" in batched):] != (2 * veh.n_free,) or len(shape) != 1 + int("x0" in batched):
        width = f"(runs, {2 * veh.n_free})" if "x0" in batched else f"({2 * veh.n_free},)"
        raise ConfigError(f"x0 must have shape {width} ({'one state per run: ' if 'x0' in batched else ''}"
                          f"[nu, eta] over the vehicle's {veh.n_free} free DOFs; got {shape})")
    if precompute_reference is None:
        precompute_reference = "ref" not in batched  # a shared reference is tabulated once for all runs
    if table is not None and (not precompute_reference or batched & {"ref", "ctrl", "x0"}):
        raise ConfigError("a shared reference table needs the reference, controller and x0 shared by the runs "
                          "(not batched) and precompute_reference; leave table=None")
    if chunk_size is not None and chunk_size < 1:
        raise ConfigError(f"chunk size must be >= 1 (got {chunk_size})")
    config = (float(dt), int(n_steps), record, int(record_every) if record else 1, int(control_every),
              bool(precompute_reference), numerics)
    fn, why = None, None
    worth = B * int(n_steps) >= NATIVE_MIN_WORK and B >= NATIVE_MIN_RUNS  # else it does not repay the compiler
    if record:  # and recorded series small enough that the fresh memory they are written to does not outweigh it
        series = series_bytes(veh.n_free, veh.B.shape[1], n_steps, record_every)
        worth = worth and min(B, chunk_size or B) * series <= NATIVE_MAX_SERIES
    if kernel == "native" or (kernel == "auto" and worth and native.enabled()):
        axes = tuple(0 if k in batched else None for k in INPUTS)
        try:  # the kernel depends on the per-run shapes only, which the whole batch shows as well as a chunk
            fn = native.loop_function(_one(*config), veh, [inputs[k] for k in INPUTS] + [table], axes + (None,))
        except native.Unavailable as exc:
            if kernel == "native":
                raise ConfigError(f"the compiled loop cannot run this batch: {exc}; use kernel='jax'") from None
            why = str(exc)
            log.info("batched runs in JAX: %s", exc)
    if prepare:
        return None
    if fn is not None:
        why = native.ready(fn)  # the C compiler started when the loop was traced
        if why is not None:
            if kernel == "native":
                raise ConfigError(f"the compiled loop cannot run this batch: {why}; use kernel='jax'")
            log.info("batched runs in JAX: %s", why)
            fn = None
    if fn is None:
        fn = _kernel(batched, *config)
    if chunk_size is None:
        per = run_bytes(veh.n_free, veh.B.shape[1], n_steps, mode=mode, record_every=record_every,
                        ref_batched="ref" in batched, precompute_reference=precompute_reference,
                        compiled=hasattr(fn, "kernel"))
        chunk_size = chunk_size_for(default_memory_budget() if memory_budget is None else memory_budget, per)
    size = min(int(chunk_size), B)
    shared = precompute_reference and table is None and "ref" not in batched  # one table, made in the loop
    check_memory(veh, n_steps, size, table_rows(ctrl, dt, n_steps, record_every, record) if shared else 0,
                 mode=mode, record_every=record_every, ref_batched="ref" in batched and precompute_reference)
    LOOPS.append((last_batch() + 1, loop_name(fn, why)))
    pieces = []
    for lo in range(0, B, size):
        hi = min(B, lo + size)
        args = [(_take(inputs[k], lo, hi, size) if k in batched else inputs[k]) for k in INPUTS]
        try:
            out = jax.device_get(fn(veh, *args, table))
        except Exception as exc:
            if not out_of_memory(exc):
                raise
            per = run_bytes(veh.n_free, veh.B.shape[1], n_steps, mode=mode, record_every=record_every,
                            ref_batched="ref" in batched, precompute_reference=precompute_reference)
            raise SosmcError(f"the batch ran out of memory in a chunk of {size} runs of {n_steps} steps (about "
                             f"{gigabytes(per)} a run); use a smaller chunk_size, fewer steps (a shorter "
                             "t_final or a larger dt)" + (" or a larger record_every" if record else "")) from None
        pieces.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[: hi - lo], out))
        if on_chunk is not None:
            on_chunk(hi, B)
    cat = lambda *xs: np.concatenate(xs, 0)  # noqa: E731
    metrics, failed, fail_step, x_final, records = jax.tree_util.tree_map(cat, *pieces) if len(pieces) > 1 else pieces[0]
    return BatchResult(dict(metrics), np.asarray(failed), np.asarray(fail_step), np.asarray(x_final),
                       None if records is None else dict(records))


LOOPS: collections.deque = collections.deque(maxlen=64)  # (number, loop_name) of this process's latest batches


def loops_since(number: int) -> list[str]:
    """What ran the batches after batch ``number`` (:func:`last_batch`)."""
    return [name for k, name in LOOPS if k > number]


def last_batch() -> int:
    """The number of this process's latest batch (-1 before any): the mark for :func:`loops_since`."""
    return LOOPS[-1][0] if LOOPS else -1


def loop_name(fn, why: str | None = None) -> str:
    """What ran a batch, for a study's estimate line: the installed kernel (and its instruction set), C compiled
    here, or JAX (with the reason where the compiled loop was tried)."""
    kernel = getattr(fn, "kernel", None)
    if kernel is not None:
        return f"installed C kernel ({kernel.isa})" if kernel.isa else "C compiled here"
    return f"JAX ({why})" if why else "JAX"


# --------------------------------------------------------------------------- scenario-level helper
_SCENARIO_SUPPLIED = ("veh", "unc", "ref", "ctrl", "x0", "dt", "n_steps", "batched", "control_every", "conditions",
                      "streams")  # simulate_batch's arguments that scenario_batch makes from its own


def scenario_batch(scn, controller: str = "sosmc", *, costate: str | None = None, uncertainties: Uncertainty | None = None,
                   x0=None, gains: dict | None = None, reference_params=None, t_final: float | None = None,
                   dt: float | None = None, conditions: Conditions | None = None, streams=None,
                   **kwargs) -> BatchResult:
    """Batch the runs of one :class:`~sosmc.io.scenarios.Scenario`, varying any of plant, x0, gains, reference.

    ``uncertainties``: a batched Uncertainty (e.g. ``jax.vmap(draw_random)``); ``x0``: (B, 2n);
    ``gains``: per-run arrays for :func:`with_gains`; ``reference_params``: (B, 3). What is not
    given is the scenario's own. ``conditions``: the realism layer shared by the runs, with ``streams``
    (B x 2 keys) the runs' own current and noise streams (:func:`keyed`). Other keywords go to
    :func:`simulate_batch`.
    """
    from .loop import check_multiple, check_period

    options = [p for p in inspect.signature(simulate_batch).parameters if p not in _SCENARIO_SUPPLIED]
    unknown = sorted(set(kwargs) - set(options))
    if unknown:
        close = difflib.get_close_matches(unknown[0], options, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else "; see help(sosmc.sim.batch.simulate_batch)"
        raise ConfigError(f"unknown option '{unknown[0]}' of scenario_batch{hint}")
    dt = float(dt if dt is not None else scn.dt)
    t_final = float(t_final if t_final is not None else scn.t_final)
    check_multiple(t_final, dt, "t_final")
    veh = scn.vehicle
    ctrl = scn.controller(controller, costate)
    batched = []
    unc = scn.plant_uncertainty()
    if uncertainties is not None:
        unc = uncertainties
        batched.append("unc")
    ref = scn.reference
    if reference_params is not None:
        ref = with_reference_params(ref, reference_params)
        batched.append("ref")
    if gains:
        ctrl = with_gains(veh, ctrl, **gains)
        batched.append("ctrl")
    if x0 is None:
        x0 = scn.initial_state()
    else:
        x0 = jnp.asarray(x0, dtype=float)
        batched.append("x0")
    if streams is not None:
        batched.append("streams")
    if not batched:
        raise ConfigError("nothing varies across the batch: give uncertainties, x0, gains, reference_params or "
                          "streams")
    control_every = 1
    control_dt = scn.control_dt if scn.control_dt is not None else getattr(ctrl, "control_dt", None)
    if control_dt is not None:  # the scenario's, else the controller's own (NMPC: its step)
        check_period(control_dt, t_final, "control_dt")
        control_every = int(round(control_dt / dt))
    if scn.sensors is not None and conditions is not None and conditions.sensors is not None:
        check_period(scn.sensors.dt, t_final, "sensors.dt")
    kwargs.setdefault("numerics", scn.numerics)
    return simulate_batch(veh, unc, ref, ctrl, x0, dt=dt, n_steps=int(round(t_final / dt)), batched=batched,
                          control_every=control_every, conditions=conditions, streams=streams, **kwargs)


__all__ = [
    "BatchResult", "simulate_batch", "scenario_batch", "stack", "batch_size", "with_gains",
    "with_reference_params", "with_streams", "keyed", "run_bytes", "series_bytes", "chunk_size_for", "accelerated",
    "default_memory_budget",
]
