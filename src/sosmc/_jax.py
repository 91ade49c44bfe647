"""JAX set-up shared by every module: float64 everywhere (docs/numerics.md), and one XLA option for speed.

XLA's CPU runtime launches every fused kernel of a loop body separately (about 100 ns each);
a closed-loop step is a few hundred such kernels but only a few thousand flops. XLA can
instead compile a whole ``while`` loop as one function when its buffers are "small"
(``xla_cpu_small_while_loop_byte_threshold``, default far below a simulation's). Raising the
threshold makes a single run ~5x faster (BENCHMARKS.md). It is read when JAX's CPU backend
starts, so it only applies if sosmc is imported before JAX runs its first computation; set
``SOSMC_XLA_DEFAULTS=0`` to leave ``XLA_FLAGS`` untouched.
"""

import os

_SMALL_LOOP = "xla_cpu_small_while_loop_byte_threshold"


def _add_xla_defaults() -> None:
    if os.environ.get("SOSMC_XLA_DEFAULTS", "1") == "0":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if _SMALL_LOOP in flags:
        return
    option = f"{_SMALL_LOOP}=1000000000000"
    if "--xla_backend_extra_options=" in flags:  # extend the user's list of backend options
        flags = flags.replace("--xla_backend_extra_options=", f"--xla_backend_extra_options={option},", 1)
    else:
        flags = f"{flags} --xla_backend_extra_options={option}".strip()
    os.environ["XLA_FLAGS"] = flags


_add_xla_defaults()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp"]
