"""The closed loop as generated C: the batched loop's hot ``scan``, compiled per configuration.

:func:`sosmc.sim.batch.simulate_batch` runs B closed loops as ``vmap`` of
:func:`sosmc.sim.loop.closed_loop`. This package takes the jaxpr of one run, finds its loop (the
``scan`` over the steps), translates the loop body into C (:mod:`.emit`: one SIMD lane per run,
tiles of 4 or 8 runs), compiles it once for this CPU (:mod:`.toolchain`) and runs everything else (the
reference table, the controller's preparation, the final metrics) in JAX as before: the compiled
loop is called from inside the same jitted, vmapped function through ``jax.pure_callback`` on the
host's NumPy buffers.

There is one definition of the physics, the JAX model; the C is generated from it, never written
by hand, and agrees with the JAX loop to rounding (tests/test_native.py). Where the loop uses
something the generator does not translate, no compiler is found, or ``SOSMC_NATIVE=0`` is set, the
JAX loop runs (``kernel="jax"`` in ``simulate_batch`` asks for it; ``kernel="native"`` insists).
The shipped scenarios' Monte Carlo loops were compiled when the package was installed (:mod:`.prebuilt`)
and need no compiler.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import math
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable

import jax
import numpy as np

from ...errors import SosmcError
from . import prebuilt
from .emit import ENTRY, SMALL, Program, Unsupported, scan_program, vary_of
from .toolchain import BuildError, build, compiler, lanes_for_cpu, required_compiler

__all__ = ["Unavailable", "enabled", "threads", "loop_function", "ready", "Unsupported", "BuildError",
           "compiler", "BUILD_EVENT"]

BUILD_EVENT = "/sosmc/native/build_duration"  # a jax.monitoring duration: generating and compiling a kernel


class _NoCtrlCTraceback(logging.Filter):
    """JAX logs any exception a callback raises with its traceback before handing it on; a Ctrl-C landing in the
    compiled loop is no error, and the command reports it in one line (sosmc.errors.interrupted_in_callback)."""

    def filter(self, record: logging.LogRecord) -> bool:
        kind = record.exc_info[0] if record.exc_info else None
        return not (kind is not None and issubclass(kind, KeyboardInterrupt))


logging.getLogger("jax._src.callback").addFilter(_NoCtrlCTraceback())


class Unavailable(Exception):
    """The compiled loop cannot serve this batch (the message says why); the JAX loop runs instead."""


def threads() -> int:
    """Threads a compiled loop shares its tiles out to: ``$SOSMC_NATIVE_THREADS``, else the cores this process
    may use (a study's worker processes are started with 1: the workers already share the cores)."""
    value = os.environ.get("SOSMC_NATIVE_THREADS", "").strip()
    if value.isdigit() and int(value) >= 1:
        return int(value)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_POOL: list = [None, 0]
_BUILDER: list = [None]


def _builder() -> ThreadPoolExecutor:
    """Where the C compiler runs while the caller goes on (its own process: a core of its own)."""
    if _BUILDER[0] is None:
        _BUILDER[0] = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sosmc-build")
    return _BUILDER[0]


def _pool(n: int):
    if _POOL[1] != n:
        if _POOL[0] is not None:
            _POOL[0].shutdown(wait=False)
        _POOL[0], _POOL[1] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="sosmc-native"), n
    return _POOL[0]


def enabled() -> bool:
    """Whether batched runs try the compiled loop: on the CPU backend, unless ``SOSMC_NATIVE=0``; always while
    :func:`collecting`."""
    if _COLLECTING:
        return True
    if os.environ.get("SOSMC_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return jax.default_backend() == "cpu"


# --------------------------------------------------------------------------- finding the loop
def _subjaxpr(eqn):
    if eqn.primitive.name in ("jit", "pjit"):
        return eqn.params["jaxpr"]
    return None


def _main_scan(jaxpr, path=()):
    """The longest ``scan`` reached through ``jit`` calls only (the loop over the steps), as a path of equations."""
    best = None
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            cand = (int(eqn.params["length"]), path + (eqn,))
        elif _subjaxpr(eqn) is not None:
            cand = _main_scan(_subjaxpr(eqn).jaxpr, path + (eqn,))
        else:
            continue
        if cand is not None and (best is None or cand[0] >= best[0]):
            best = cand
    return best


def _flags_at(jaxpr, flags, path) -> list[bool]:
    """Which operands of the last equation on ``path`` vary between runs, given which inputs of ``jaxpr`` do."""
    env = dict(zip(jaxpr.invars, flags))
    lit = lambda v: type(v).__name__ == "Literal"
    for eqn in jaxpr.eqns:
        ins = [False if lit(v) else env.get(v, False) for v in eqn.invars]
        if eqn is path[0]:
            if len(path) == 1:
                return ins
            return _flags_at(_subjaxpr(eqn).jaxpr, ins, path[1:])
        sub = _subjaxpr(eqn)
        outs = vary_of(sub.jaxpr, ins) if sub is not None else [any(ins)] * len(eqn.outvars)
        env.update(zip(eqn.outvars, outs))
    raise Unavailable("the loop was not found where it was traced")


def _interpret(jaxpr, consts, args, path, replace):
    """Evaluate ``jaxpr`` (under the caller's vmap and jit), with the equation at the end of ``path`` replaced."""
    env = {}
    read = lambda v: v.val if type(v).__name__ == "Literal" else env[v]
    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        if path and eqn is path[0]:
            if len(path) == 1:
                outs = replace(ins)
            else:
                sub = _subjaxpr(eqn)
                outs = _interpret(sub.jaxpr, sub.consts, ins, path[1:], replace)
        else:
            bound = eqn.primitive.get_bind_params(eqn.params)  # (subfuns, params) before JAX 0.7, params after
            subfuns, params = bound if isinstance(bound, tuple) else ((), bound)
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*subfuns, *ins, **params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, o in zip(eqn.outvars, outs):
            if type(v).__name__ != "DropVar":
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _sources(jaxpr, path, names=None) -> list:
    """For each operand of the equation at the end of ``path``: the index of the input of ``jaxpr`` it is
    (passed on unchanged through the ``jit`` calls on the path), else None (computed before the loop)."""
    names = dict((v, i) for i, v in enumerate(jaxpr.invars)) if names is None else names
    lit = lambda v: type(v).__name__ == "Literal"
    eqn = path[0]
    ins = [None if lit(v) else names.get(v) for v in eqn.invars]
    if len(path) == 1:
        return ins
    sub = _subjaxpr(eqn).jaxpr
    return _sources(sub, path[1:], {v: i for v, i in zip(sub.invars, ins) if i is not None})


# --------------------------------------------------------------------------- the host side
class Kernel:
    """A compiled loop and the buffer layout it expects (:func:`sosmc.sim.native.emit.scan_program`),
    specialised on the exact zeros of the shared matrices it is given (a vehicle's M_A and D, the gains).

    ``generate(zeros)`` makes the program for ``zeros`` ({operand: mask of its zero entries}); ``special``
    names the operands that may be specialised (small shared float operands passed in unchanged) and
    ``zeros`` the masks expected. Every call reads the zeros of the operands it is given and runs the
    variant made for exactly those, building it first where it is new: a kernel never computes with zeros
    that are not there.

    The expected variant is generated here, while the loop is traced (a generator error falls back to JAX
    there), and handed to the C compiler in the background, so that the caller can trace other loops
    meanwhile; :func:`ready` waits for it before the loop first runs, so a compiler error falls back
    to JAX too, and never surfaces from inside a running XLA program.
    """

    def __init__(self, generate: Callable, out_dtypes, special=(), zeros=None):
        self.generate, self.out_dtypes, self.special = generate, list(out_dtypes), tuple(special)
        self._lock = threading.Lock()
        zeros = dict(zeros or {})
        self.isa = None  # the instruction set (prebuilt.ISAS) of the installed kernel it last found; None: none
        if _COLLECTING:  # studies.montecarlo.kernels: the sources only
            _COLLECTING[-1][1].extend(generate(zeros, lanes) for lanes in _COLLECTING[-1][0])
            self._variants = {}
            return
        with _timed():  # JAX reports its own tracing; this is the generator's and the compiler's
            program = generate(zeros)
            installed = self._installed(program)
            if installed is None:
                required_compiler()
        fn = installed if installed is not None else _builder().submit(build, program.source, ENTRY)
        self._variants: dict = {self._key(zeros): (program, fn)}

    def _installed(self, program):
        """The kernel compiled at install time for exactly this program's source, else None (:mod:`.prebuilt`)."""
        hit = prebuilt.find(program.source)
        if hit is None:
            return None
        fn, self.isa = hit
        return fn

    def _key(self, zeros: dict) -> tuple:
        return tuple((j, np.packbits(zeros[j]).tobytes()) for j in self.special if j in zeros)

    def _variant(self, zeros: dict):
        key = self._key(zeros)
        with self._lock:
            if key not in self._variants:
                with _timed():
                    program = self.generate(zeros)
                    fn = self._installed(program)
                    self._variants[key] = (program, fn if fn is not None else build(program.source, ENTRY))
        return self._variant_of(key)

    def wait(self) -> str | None:
        """Wait for the build started at trace time; why it failed, or None."""
        for key, (_, fn) in list(self._variants.items()):
            if isinstance(fn, Future):
                try:
                    self._variant_of(key)
                except BuildError as exc:
                    return str(exc)
        return None

    def _variant_of(self, key):
        with self._lock:
            program, fn = self._variants[key]
            if isinstance(fn, Future):  # the build started at trace time: wait for it (the time waited is counted)
                with _timed():
                    fn = fn.result()
                self._variants[key] = (program, fn)
            return program, fn

    def __call__(self, *arrays):
        p, fn = self._variant({j: np.asarray(arrays[j]).reshape(-1) == 0.0 for j in self.special})
        L = p.lanes
        B = max([int(np.shape(a)[0]) for a in arrays] + [1])
        n_tiles = math.ceil(B / L)
        Bp = n_tiles * L
        bufs = []
        for a, vary, kind, shape in zip(arrays, p.in_vary, p.in_kinds, p.in_shapes):
            a = np.asarray(a)
            size = int(np.prod(shape, dtype=np.int64))
            dtype = np.float64 if kind == "f" else np.int64
            if vary:
                a = np.broadcast_to(a, (B,) + a.shape[1:]).reshape(B, size)
                if Bp > B:  # pad the last tile with copies of the last run
                    a = np.concatenate([a, np.repeat(a[-1:], Bp - B, axis=0)], 0)
                a = a.astype(dtype)
                if kind == "b":
                    a = -a
                bufs.append(np.ascontiguousarray(a.reshape(n_tiles, L, size).transpose(0, 2, 1)))
            else:
                if a.shape[0] != 1:
                    raise RuntimeError("a loop operand taken as shared arrived with one value per run")
                bufs.append(np.ascontiguousarray(a.reshape(size), dtype=dtype))
        outs = []
        for vary, kind, shape in zip(p.out_vary, p.out_kinds, p.out_shapes):
            size = int(np.prod(shape, dtype=np.int64))
            dtype = np.float64 if kind == "f" else np.int64
            outs.append(np.empty((n_tiles, size, L) if vary else (size,), dtype=dtype))
        in_ptrs = (ctypes.c_void_p * max(1, len(bufs)))(*[b.ctypes.data for b in bufs])
        out_ptrs = (ctypes.c_void_p * max(1, len(outs)))(*[o.ctypes.data for o in outs])
        ins, outs_p = ctypes.cast(in_ptrs, ctypes.c_void_p), ctypes.cast(out_ptrs, ctypes.c_void_p)
        n = min(threads(), n_tiles)
        if n <= 1:
            fn(0, n_tiles, ins, outs_p)
        else:  # ctypes lets go of the GIL during the call, so the threads run the tiles in parallel
            cuts = np.linspace(0, n_tiles, n + 1).round().astype(int)
            list(_pool(n).map(lambda i: fn(int(cuts[i]), int(cuts[i + 1]), ins, outs_p), range(n)))
        results = []
        for o, vary, kind, shape, dtype in zip(outs, p.out_vary, p.out_kinds, p.out_shapes, self.out_dtypes):
            o = o.transpose(0, 2, 1).reshape(Bp, -1)[:B] if vary else np.broadcast_to(o, (B, o.size))
            o = o.reshape((B,) + tuple(shape))
            results.append(np.ascontiguousarray(o != 0 if kind == "b" else o, dtype=dtype))
        return results


@contextlib.contextmanager
def _timed():
    """Record the time spent inside as a :data:`BUILD_EVENT` (compile time of a study's chunk)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        jax.monitoring.record_event_duration_secs(BUILD_EVENT, time.perf_counter() - t0)


def ready(fn) -> str | None:
    """Wait for the C compiler on the kernel of ``fn`` (a :func:`loop_function`); why it failed, or None. On a
    failure, later batches of that configuration run in JAX at once."""
    why = fn.kernel.wait()
    if why is not None:
        _CACHE[fn.cache_key] = Unavailable(why)
    return why


_CACHE: dict = {}


def loop_function(one: Callable, veh, args: list, axes: tuple) -> Callable:
    """A jitted ``f(veh, *args)`` equal to ``jax.vmap(one, in_axes=(None,) + axes)`` whose loop is compiled C.

    ``args``: example batched inputs (their per-run shapes and structure define the kernel); ``axes``:
    0 for an input with a leading run axis, None for a shared one. Raises :class:`Unavailable` with the
    reason when the loop cannot be compiled.
    """
    leaves, tree = jax.tree_util.tree_flatten((veh, *args))
    leaf_axes = _leaf_axes(veh, args, axes)
    per_run = [jax.ShapeDtypeStruct(np.shape(x)[1:] if ax == 0 else np.shape(x), jax.numpy.result_type(x))
               for x, ax in zip(leaves, leaf_axes)]
    key = (one, tree, tuple((s.shape, str(s.dtype)) for s in per_run), tuple(leaf_axes))
    if key in _CACHE and not _COLLECTING:
        hit = _CACHE[key]
        if isinstance(hit, Unavailable):
            raise hit
        return hit
    try:
        fn = _build(one, tree, per_run, leaf_axes, leaves)
        fn.cache_key = key
    except (Unsupported, BuildError) as exc:
        _CACHE[key] = Unavailable(str(exc))
        raise _CACHE[key] from None
    except SosmcError:  # a setting of the user's (SOSMC_PREBUILT) that is wrong: one line, not a silent fallback
        raise
    except Exception as exc:  # noqa: BLE001 -- a generator bug must cost speed, not the run: JAX takes over
        _CACHE[key] = Unavailable(f"the loop could not be translated ({type(exc).__name__}: {exc})")
        raise _CACHE[key] from None
    if not _COLLECTING:
        _CACHE[key] = fn
    return fn


_COLLECTING: list = []  # [(lanes, programs)] while collecting() runs


@contextlib.contextmanager
def collecting(lanes=(4, 8)):
    """Inside, every loop :func:`loop_function` traces is generated at each of ``lanes`` into the yielded list of
    :class:`Program` and compiled nowhere (:func:`sosmc.studies.montecarlo.kernels.generate`); nothing is cached."""
    programs: list[Program] = []
    _COLLECTING.append((tuple(lanes), programs))
    try:
        yield programs
    finally:
        _COLLECTING.pop()


def _leaf_axes(veh, args, axes) -> list:
    out = [None] * len(jax.tree_util.tree_leaves(veh))
    for a, ax in zip(args, axes):
        out += [ax] * len(jax.tree_util.tree_leaves(a))
    return out


def _build(one, tree, per_run, leaf_axes, leaves) -> Callable:
    def flat_one(*flat):
        veh, *rest = jax.tree_util.tree_unflatten(tree, flat)
        return one(veh, *rest)

    closed, out_shape = jax.make_jaxpr(flat_one, return_shape=True)(*per_run)
    out_tree = jax.tree_util.tree_structure(out_shape)
    found = _main_scan(closed.jaxpr)
    if found is None:
        raise Unsupported("the run has no loop over its steps")
    path = found[1]
    scan = path[-1]
    flags = _flags_at(closed.jaxpr, [ax == 0 for ax in leaf_axes], path)
    avals, lanes = [v.aval for v in scan.invars], lanes_for_cpu()
    special, zeros = [], {}
    for j, (src, a, fl) in enumerate(zip(_sources(closed.jaxpr, path), avals, flags)):
        if src is None or fl or a.dtype != np.float64 or not 0 < a.size <= SMALL:
            continue
        special.append(j)
        if not isinstance(leaves[src], (jax.core.Tracer, jax.ShapeDtypeStruct)):  # the zeros the first call will see
            zeros[j] = np.asarray(leaves[src]).reshape(-1) == 0.0

    def generate(zeros: dict, lanes: int = lanes) -> Program:
        return scan_program(scan.params, avals, flags, lanes, zeros=[zeros.get(j) for j in range(len(avals))])

    kernel = Kernel(generate, [v.aval.dtype for v in scan.outvars], special, zeros)
    shapes = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in scan.outvars]

    def replace(ins):
        return jax.pure_callback(kernel, shapes, *ins, vmap_method="expand_dims")

    def run_one(*flat):
        return _interpret(closed.jaxpr, closed.consts, flat, path, replace)

    batched = jax.vmap(run_one, in_axes=tuple(leaf_axes))

    @jax.jit
    def run(veh, *args):
        flat = jax.tree_util.tree_leaves((veh, *args))
        return jax.tree_util.tree_unflatten(out_tree, batched(*flat))

    run.kernel = kernel
    return run
