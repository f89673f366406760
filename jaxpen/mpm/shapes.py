"""Quadratic B-spline weights on the (r, z) grid (3 nodes per axis per particle)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..config import Layout


#: a particle this many units in the last place of the grid's largest coordinate below a
#: cell's centre takes the stencil of one at the centre (see :func:`_weights`)
TIE_ULPS = 16.0


def _weights(x, extent: float):
    """Weights and d/dx (per unit spacing) of the 3 nodes from ``floor(x - 1/2)``; ``x`` lies
    within ``[-1, extent]`` cells.

    XLA computes ``x - 1/2`` once for the node index and again for the weights, and ``x =
    (z - z_lo) / h`` reaches them as a product with ``1 / h``, which LLVM contracts with the
    subtraction into a fused multiply-add in one copy and not in the other.  A particle within
    an ulp of the point where its first node changes then took its weights from one stencil
    and its nodes from the other, a cell apart: its mass, momentum and force went to the wrong
    nodes.  So ``x`` is first clamped to its range, an operation no multiply-add contracts
    across: every copy then starts from the same rounded ``x``, and a subtraction and a floor of
    the same numbers agree wherever they are computed.  (Before, a float32 particle of the flat
    nose at 400 m/s, 8 cells/R, took 2000 m/s in one step this way: benchmarks/precision.py.)

    The middle particle of 3 × 3 per cell starts at a cell's centre, where two stencils give
    the same weights; the tie is broken upward by :data:`TIE_ULPS` ulps of ``extent``, which
    changes the weights, polynomials continuous across the centre, by O(ulp²).
    """
    x = jnp.clip(x, -1.0, float(extent))
    tie = TIE_ULPS * float(np.finfo(x.dtype).eps) * max(float(extent), 1.0)
    base = jnp.floor(x - (0.5 - tie))
    f = x - base
    w = jnp.stack([0.5 * (1.5 - f) ** 2, 0.75 - (f - 1.0) ** 2, 0.5 * (f - 0.5) ** 2], axis=-1)
    dw = jnp.stack([f - 1.5, -2.0 * (f - 1.0), f - 0.5], axis=-1)
    return base, w, dw


def stencil(x: Float[Array, "N 2"], lay: Layout):
    """Separable stencil of each particle.

    Returns a dict with
        ``base``: flat index of the particle's first node (r index ``br`` from -1, z index
        ``bz`` from -1) in the base array of :mod:`.transfers`, int (N,);
        ``wr``, ``wz``: 1D weights of the nodes ``br + a``, ``bz + b`` (a, b = 0, 1, 2), (N, 3);
        ``dwr``, ``dwz``: their derivatives, 1/m, (N, 3);
        ``dxr``, ``dxz``: node minus particle coordinate, m (the mirror node at r = -h), (N, 3).

    On a graded grid (``lay.radial``) the r weights are those of the logical coordinate, ``dxr``
    is taken from the nodes' weighted centre, and the dict also holds ``xi`` (the logical
    coordinate), ``spacing`` (the local cell size, m) and ``inertia_r`` (``Σ w dxr²``, m²),
    each (N,).
    """
    h = lay.h
    k = jnp.arange(3, dtype=x.dtype)
    if lay.radial is None:
        br, wr, dwr = _weights(x[:, 0] / h, lay.n_r + 2)
        dwr, dxr = dwr / h, (br[:, None] + k) * h - x[:, :1]
        graded = {}
    else:  # B-splines of the logical coordinate; d/dr = d/dxi over the local spacing
        xi = lay.radial.logical(x[:, 0])
        br, wr, dwr = _weights(xi, lay.n_r + 2)
        spacing = lay.radial.spacing(xi)
        dwr = dwr / spacing[:, None]
        # node radii from a table of the rows i = -1 .. n_r + 1 (a gather, not three maps)
        table = jnp.asarray(lay.node_radius(np.arange(-1.0, lay.n_r + 2.0)), x.dtype)
        dxr = table[br.astype(jnp.int32)[:, None] + 1 + jnp.arange(3)] - x[:, :1]
        # offsets from the nodes' weighted centre (on uniform nodes the particle itself), and
        # the radial inertia about it (uniform: h²/4)
        dxr = dxr - jnp.sum(wr * dxr, axis=1, keepdims=True)
        graded = dict(xi=xi, spacing=spacing, inertia_r=jnp.sum(wr * dxr**2, axis=1))
    bz, wz, dwz = _weights((x[:, 1] - lay.z_lo) / h, lay.n_z + 2)
    base = (br.astype(jnp.int32) + 1) * (lay.n_z + 1) + (bz.astype(jnp.int32) + 1)
    return dict(base=base, wr=wr, wz=wz, dwr=dwr, dwz=dwz / h, dxr=dxr,
                dxz=(lay.z_lo + (bz[:, None] + k) * h) - x[:, 1:], **graded)
