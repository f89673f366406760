"""Particle-to-grid and grid-to-particle transfers over 3 × 3 stencils, with the axis mirror.

Scatter: each particle adds its 3 × 3 × k contributions as ONE row to the array of base nodes
(one row per particle instead of nine: the CPU scatter's cost is per row), and nine dense
shifted adds spread the base array onto the nodes.  Gather: the nine neighbours of every base
node are stacked densely, and each particle reads one row.

Axis: the node column left of the axis (r = -h) is the mirror of the column at r = +h.  Its
contributions add to that column with the sign of the r-components flipped, and it reads back
``(-v_r, v_z)``: the MPM of the mirrored field (even in v_z, odd in v_r), so partition of
unity and momentum hold.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..config import Layout


def p2g(lay: Layout, base, values, r_sign):
    """Scatter per-particle stencil values onto the grid.

    Args:
        lay: grid layout.
        base: base-node index of each particle, (N,).
        values: contributions to nodes (br + a, bz + b), shape (N, 3, 3, k).
        r_sign: (k,) array of ±1: -1 for r-components (flipped by the axis mirror).

    Returns:
        Nodal sums, shape (rows, cols, k): rows i = 0..n_r+1, cols j = -1..n_z+1.
    """
    n_b_r, n_b_z = lay.n_r + 1, lay.n_z + 1
    k = values.shape[-1]
    B = jnp.zeros((n_b_r * n_b_z, 9 * k), values.dtype).at[base].add(values.reshape(-1, 9 * k))
    B = B.reshape(n_b_r, n_b_z, 3, 3, k)
    E = jnp.zeros((n_b_r + 2, n_b_z + 2, k), values.dtype)
    for a in range(3):
        for b in range(3):
            E = E.at[a:a + n_b_r, b:b + n_b_z].add(B[:, :, a, b])
    grid = E[1:]
    return grid.at[1].add(E[0] * r_sign)


def g2p(lay: Layout, base, grid, r_sign):
    """Gather the 3 × 3 nodal values of each particle's stencil.

    Args:
        grid: nodal values (rows, cols, k).
        r_sign: (k,) ±1, -1 for r-components.

    Returns:
        (N, 3, 3, k): values at nodes (br + a, bz + b), mirror applied.
    """
    n_b_r, n_b_z = lay.n_r + 1, lay.n_z + 1
    k = grid.shape[-1]
    E = jnp.concatenate([grid[1:2] * r_sign, grid], axis=0)
    nb = jnp.stack([E[a:a + n_b_r, b:b + n_b_z] for a in range(3) for b in range(3)], axis=2)
    return nb.reshape(n_b_r * n_b_z, 9 * k)[base].reshape(-1, 3, 3, k)
