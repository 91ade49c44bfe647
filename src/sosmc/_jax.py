"""JAX set-up shared by every module: float64 everywhere (docs/numerics.md), and XLA options for speed.

XLA's CPU runtime launches every fused kernel of a loop body separately (about 100 ns each);
a closed-loop step is a few hundred such kernels but only a few thousand flops. XLA can
instead compile a whole ``while`` loop as one function when its buffers are "small"
(``xla_cpu_small_while_loop_byte_threshold``, default far below a simulation's). Raising the
threshold makes a single run ~5x faster (BENCHMARKS.md). A second backend option,
``xla_cpu_flatten_after_fusion``, flattens the call graph after fusion: the optimised loop
then has ~40 % fewer multiplications, fewer values being recomputed inside several fusions
(~1.9x on a single run, 1.5-1.7x batched). A third, ``xla_cpu_disable_new_fusion_emitters``, has
XLA generate its fused kernels with its elemental IR emitter instead of the newer MLIR fusion
emitters: a closed loop then compiles with 9-27 % less CPU time and runs as fast (6 % faster to 2 %
slower; BENCHMARKS.md, tenth round). On a CPU with AVX-512, XLA is also asked for
512-bit vectors (``xla_cpu_prefer_vector_width``; its default is 256): a batched loop is
elementwise across its runs, and the wider vectors make it ~1.7x faster. The options are read
when JAX's CPU backend starts, so they only apply if sosmc is imported before JAX runs its
first computation; a flag the user set is kept, and ``SOSMC_XLA_DEFAULTS=0`` leaves
``XLA_FLAGS`` untouched. (XLA reads the emitter option by its presence: ``=false`` keeps the elemental
emitter too, so ``SOSMC_XLA_DEFAULTS=0`` is the way back to XLA's own choice.) Backend options that an
XLA version does not know are ignored, so none of these can stop JAX from starting.
"""

import os

_SMALL_LOOP = "xla_cpu_small_while_loop_byte_threshold"
_FLATTEN = "xla_cpu_flatten_after_fusion"
_ELEMENTAL = "xla_cpu_disable_new_fusion_emitters"
_BACKEND_OPTIONS = {_SMALL_LOOP: "1000000000000", _FLATTEN: "true", _ELEMENTAL: "true"}
_VECTOR_WIDTH = "xla_cpu_prefer_vector_width"


def _has_avx512() -> bool:
    """Whether this CPU has AVX-512F (Linux' /proc/cpuinfo; False where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def _add_xla_defaults(avx512: bool | None = None) -> None:
    if os.environ.get("SOSMC_XLA_DEFAULTS", "1") == "0":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for name, value in _BACKEND_OPTIONS.items():
        if name in flags:
            continue
        option = f"{name}={value}"
        if "--xla_backend_extra_options=" in flags:  # extend the user's list of backend options
            flags = flags.replace("--xla_backend_extra_options=", f"--xla_backend_extra_options={option},", 1)
        else:
            flags = f"{flags} --xla_backend_extra_options={option}".strip()
    if _VECTOR_WIDTH not in flags and (_has_avx512() if avx512 is None else avx512):
        flags = f"{flags} --{_VECTOR_WIDTH}=512"
    os.environ["XLA_FLAGS"] = flags


_add_xla_defaults()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402


#: programs that took longer than this to compile are kept (a 500-run study: 5 programs, 13 s -> 9 s compiling)
MIN_CACHED_COMPILE_S = 0.1


def enable_compilation_cache() -> str | None:
    """Keep XLA's compiled programs between processes (JAX's persistent compilation cache); the directory used.

    The ``sosmc`` command calls this: a second ``sosmc run`` of a scenario then skips most of its compiling
    (``sosmc run depth``: 9 s -> 6 s). Where: ``$SOSMC_JAX_CACHE`` if it is a path, else
    ``$XDG_CACHE_HOME/sosmc/jax`` (``~/.cache/sosmc/jax``); ``SOSMC_JAX_CACHE=0`` turns it off, and a cache
    the user configured for JAX (``JAX_COMPILATION_CACHE_DIR``) is kept. JAX keys every entry by the program,
    the jax and jaxlib versions and the XLA flags, so a stale entry is never used. A directory that cannot be
    written leaves the cache off; an entry that cannot be read is compiled again (JAX's warning silenced).
    """
    import warnings
    from pathlib import Path

    setting = os.environ.get("SOSMC_JAX_CACHE", "")
    if setting == "0":
        return None
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    if setting:
        path = Path(setting)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        path = (Path(xdg) if xdg else Path.home() / ".cache") / "sosmc" / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    warnings.filterwarnings("ignore", message="Error (reading|writing) persistent compilation cache")
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # JAX's default, 1 s, keeps too few
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_S)
    return str(path)


class _PluginErrorInOneLine:
    """A logging filter: JAX's report of an accelerator plugin it could not start, in one line, no traceback."""

    def filter(self, record) -> bool:
        if record.exc_info and str(record.msg).startswith("Jax plugin configuration error"):
            exc = record.exc_info[1]
            plugin = record.args[0] if isinstance(record.args, tuple) and record.args else "a plugin"
            why = (str(exc).strip().splitlines() or [""])[0] if exc is not None else ""
            record.msg = ("warning: JAX could not start %s (%s: %s); it computes on the backends that started, the CPU at "
                          "least. A working GPU driver, or JAX without its CUDA plugin, removes this line")
            record.args = (plugin, type(exc).__name__, why)
            record.exc_info, record.exc_text = None, None
        return True


def plugin_errors_in_one_line() -> None:
    """The ``sosmc`` command calls this: a CUDA jaxlib on a machine without a usable GPU makes JAX log a traceback
    when its backends start (then it goes on, on the CPU); that report becomes one line."""
    import logging

    logger = logging.getLogger("jax._src.xla_bridge")
    if not any(isinstance(f, _PluginErrorInOneLine) for f in logger.filters):
        logger.addFilter(_PluginErrorInOneLine())


__all__ = ["jax", "jnp", "enable_compilation_cache", "plugin_errors_in_one_line"]
