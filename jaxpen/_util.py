"""Small helpers every module shares (one of each): the float converter of soil constants, the
safe square root and the test for traced values."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def as_float_array(x):
    """``x`` as a JAX array of the default float (float64 under ``jax_enable_x64``): the
    converter of every soil constant."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` with a finite (zero) gradient where ``x <= 0`` (double ``where``)."""
    x = jnp.asarray(x)
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def is_traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is a tracer (inside ``jit``, ``vmap``, ``grad``): the
    concrete-value checks of the package skip traced values."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(trees))
