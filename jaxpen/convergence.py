"""Resolution studies: Richardson extrapolation, the observed order of convergence and the grid
convergence index.

A resolved force ``F(h)`` of the MPM solver (grid spacing ``h = R / cells_per_radius``)
behaves as ``F(h) = F* + C h^p + ...`` once the resolution is in its asymptotic range.  The
penetration forces converge at about first order (``p ≈ 1``, measured in
``benchmarks/convergence.py``: the soil within about a cell of the body surface moves with it,
which widens the body by O(h); the flat nose's quasi-steady force at about second order past
12 cells per radius), so two runs at coarse resolutions give a far better estimate of
``F*`` than one run at a fine one, at a fraction of its cost.

:func:`richardson` and :func:`grid_convergence_index` are plain arithmetic on their inputs:
they work on Python floats, NumPy arrays and JAX arrays alike, under ``jit``, ``vmap`` and
``grad`` (the extrapolated gradient is the extrapolation of the gradients).
:func:`observed_order` and :func:`continuum_limit` (one series' limit, the order it was taken
at and its uncertainty, as every resolution study here states them) take concrete floats.
"""

from __future__ import annotations

import numpy as np

__all__ = ["richardson", "observed_order", "grid_convergence_index", "continuum_limit",
           "ORDER_RANGE"]


def richardson(coarse, fine, cells: tuple[float, float], order: float = 1.0):
    """Richardson extrapolation to zero grid spacing from two resolutions.

    ``F* = F_fine + (F_fine - F_coarse) / (r^p - 1)`` with ``r = cells[1] / cells[0]`` the
    refinement ratio and ``p = order``.  With the default first order and cells (6, 8):
    ``F* = 4 F_8 - 3 F_6``.  Independent noise of the two runs is amplified by
    ``sqrt(r^2p + 1) / (r^p - 1)`` (×5 for (6, 8)): use it on smooth quantities (window means,
    filtered peaks), not on raw samples.

    Args:
        coarse, fine: the quantity at ``cells[0]`` and ``cells[1]`` cells per radius (any unit;
            arrays broadcast).
        cells: the two resolutions, cells per radius, ``cells[1] > cells[0]``.
        order: the order of convergence p (default 1, the solver's observed order).

    Returns:
        The extrapolated value, same unit and shape as the inputs.
    """
    c0, c1 = float(cells[0]), float(cells[1])
    if not c1 > c0 > 0:
        raise ValueError(f"cells must be two increasing positive resolutions (got {cells!r})")
    ratio = (c1 / c0) ** float(order)
    return fine + (fine - coarse) / (ratio - 1.0)


def observed_order(values, cells, bracket=(0.05, 6.0)) -> tuple[float, float]:
    """Observed order and extrapolated value from the three finest of several resolutions.

    Solves ``F(h) = F* + C h^p`` through the three points exactly (bisection in ``p``; the
    refinement ratios need not be equal).

    Args:
        values: the quantity at each resolution (sequence of floats).
        cells: the resolutions, cells per radius, increasing (same length).
        bracket: the range of orders searched.

    Returns:
        ``(p, F*)``; ``(nan, nan)`` when the three finest values are not monotone or no order
        in ``bracket`` fits (the resolutions are not in the asymptotic range).
    """
    c = np.asarray(cells, float)[-3:]
    f = np.asarray(values, float)[-3:]
    if c.shape != (3,) or f.shape != (3,) or np.any(np.diff(c) <= 0):
        raise ValueError("observed_order needs at least three increasing resolutions and values")
    h = 1.0 / c
    d1, d2 = f[0] - f[1], f[1] - f[2]
    if d1 == 0 or d2 == 0 or np.sign(d1) != np.sign(d2):
        return float("nan"), float("nan")
    target = d1 / d2

    def g(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - target

    lo, hi = bracket
    if g(lo) * g(hi) > 0:
        return float("nan"), float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(lo) * g(mid) <= 0:
            hi = mid
        else:
            lo = mid
    p = 0.5 * (lo + hi)
    C = d2 / (h[1] ** p - h[2] ** p)
    return float(p), float(f[2] - C * h[2] ** p)


#: Roache's safety factors of the grid convergence index: three runs and an observed order,
#: or two runs and an assumed one
GCI_SAFETY_OBSERVED, GCI_SAFETY_ASSUMED = 1.25, 3.0


def grid_convergence_index(coarse, fine, cells: tuple[float, float], order: float,
                           observed: bool = True):
    """Roache's grid convergence index of the finer run, in the quantity's own unit.

    ``GCI = Fs |F_fine - F_coarse| / (r^p - 1)``, ``r = cells[1] / cells[0]``: the distance of
    the finer run from its Richardson limit at order ``p``, times the safety factor ``Fs``
    (:data:`GCI_SAFETY_OBSERVED`, 1.25, where ``p`` is the order the three finest runs give;
    :data:`GCI_SAFETY_ASSUMED`, 3, where it is assumed).  It is the uncertainty this module's
    studies state for a limit, so that two series' limits agree when they lie within their
    GCIs combined.

    Args:
        coarse, fine: the quantity at ``cells[0]`` and ``cells[1]`` cells per radius.
        cells: the two resolutions, cells per radius, increasing.
        order: the order of convergence p (> 0).
        observed: whether ``order`` was observed (three runs) or assumed.

    Returns:
        The index, same unit and shape as the inputs, >= 0.
    """
    c0, c1 = float(cells[0]), float(cells[1])
    if not c1 > c0 > 0:
        raise ValueError(f"cells must be two increasing positive resolutions (got {cells!r})")
    if not float(order) > 0:
        raise ValueError(f"order = {order!r} must be > 0")
    safety = GCI_SAFETY_OBSERVED if observed else GCI_SAFETY_ASSUMED
    return safety * abs(fine - coarse) / ((c1 / c0) ** float(order) - 1.0)


#: The observed orders a series' limit is extrapolated with.  Outside it the three finest runs
#: are not in their asymptotic range (or noise dominates their differences), and the limit is
#: the two finest runs' at first order, the order of the body's O(h) widening.
ORDER_RANGE = (0.5, 3.0)


def continuum_limit(values, cells, order_range=ORDER_RANGE) -> tuple[float, float, bool, float]:
    """The limit of a resolution series, the order it was extrapolated with, and its uncertainty.

    With three or more resolutions whose three finest give an order (:func:`observed_order`)
    in ``order_range``, the limit is that order's; otherwise it is the first-order Richardson
    value of the two finest runs (:func:`richardson`).  The uncertainty is the finest run's
    grid convergence index at the order used (:func:`grid_convergence_index`: safety factor
    1.25 for an observed order, 3 for the assumed one).

    Args:
        values: the quantity at each resolution (floats, any unit).
        cells: the resolutions, cells per radius, increasing; at least two.
        order_range: ``(lowest, highest)`` order accepted as observed.

    Returns:
        ``(limit, order, observed, gci)``: the limit and its GCI in the quantity's unit, the
        order used, and whether it was observed (``False``: assumed 1).
    """
    values, cells = [float(v) for v in values], [float(c) for c in cells]
    if len(values) != len(cells) or len(cells) < 2:
        raise ValueError("continuum_limit needs a value at each of at least two resolutions")
    order, limit = observed_order(values, cells) if len(cells) >= 3 else (np.nan, np.nan)
    observed = bool(np.isfinite(order) and order_range[0] <= order <= order_range[1])
    if not observed:
        order, limit = 1.0, float(richardson(values[-2], values[-1], tuple(cells[-2:]), 1.0))
    gci = grid_convergence_index(values[-2], values[-1], tuple(cells[-2:]), order, observed)
    return float(limit), float(order), observed, float(gci)
