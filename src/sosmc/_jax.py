"""JAX set-up shared by every module: float64 everywhere (SPEC §10)."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp"]
