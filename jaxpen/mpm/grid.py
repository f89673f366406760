"""A radially graded grid: cells of the nominal size ``h`` near the axis and the body, growing
smoothly toward the container wall (``SimConfig(radial_grading=RadialGrading(...))``).

The grid is uniform in a logical coordinate ``ξ`` (node ``i`` at ``ξ = i``), and the B-splines
are those of ``ξ``; the radius is a monotone map ``r(ξ)`` of three pieces:

* ``ξ <= n_fine``: ``r = h ξ`` (uniform, so the axis mirror node is at ``r = -h`` as before);
* ``n_fine <= ξ <= n_fine + m``: spacing ``h e^{β (ξ - n_fine)}`` (geometric growth, one
  ratio ``e^β`` per cell);
* beyond: the outer spacing ``h e^{β m}``, up to the wall at ``ξ = n_r``.

β is solved for (statically) so that the wall falls on a node at exactly ``container_radius``.
The map is C¹ (the spacing is continuous), so the B-splines of ``ξ`` stay C¹ in ``r`` and
their partition of unity holds exactly; the derivative in ``r`` is that in ``ξ`` over the
spacing.  Grading in ``z`` is not built: it needs the grid that moves with the body
(``SimConfig(grid_frame="body")``), where the particles, flowing past the body, would all have to
be sized for the finest cells.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np


class RadialGrading(eqx.Module):
    """Cells of ``h`` out to ``fine_radii`` nose radii, then growing to ``growth`` × ``h``
    over ``transition_cells`` cells (geometric, a ratio ``growth**(1/transition_cells)`` per
    cell), outer cells of about ``growth`` × ``h`` out to the wall.

    The time step stays that of ``h`` (the smallest cell), and the particles of each cell are
    ``particles_per_cell`` per axis of that cell, so the outer ones are larger: the soil there
    moves outward, into cells no finer than its own.  Cost ∝ the number of radial cells.

    Attributes:
        fine_radii: outer radius of the uniform region, in nose radii (>= 1 + 2 cells).
        growth: outer cell size over ``h`` (> 1; met as closely as a node on the wall allows).
        transition_cells: cells over which the size grows, >= 1.
        refinement: the uniform radial cells are ``h / refinement`` (>= 1; the z cells stay
            ``h``, and the step follows the smallest cell).
    """

    fine_radii: float = eqx.field(static=True, default=2.0, converter=float)
    growth: float = eqx.field(static=True, default=3.0, converter=float)
    transition_cells: int = eqx.field(static=True, default=4)
    refinement: int = eqx.field(static=True, default=1)

    def problems(self, nose_radius: float, h: float, container_radius: float) -> list[str]:
        """What is wrong with this grading for a nose of ``nose_radius`` (m), nominal cell
        ``h`` (m) and ``container_radius`` (m), one line each."""
        out = []
        if not (isinstance(self.refinement, (int, np.integer)) and self.refinement >= 1):
            out.append(f"RadialGrading(refinement=...) must be a whole number >= 1 "
                       f"(got {self.refinement!r})")
        if not (isinstance(self.transition_cells, (int, np.integer))
                and self.transition_cells >= 1):
            out.append(f"RadialGrading(transition_cells=...) must be a whole number >= 1 "
                       f"(got {self.transition_cells!r})")
        if not (math.isfinite(self.growth) and self.growth > 1.0):
            out.append(f"RadialGrading(growth=...) must be > 1 (got {self.growth:g}); "
                       "use radial_grading=None for a uniform grid")
        if not self.fine_radii * nose_radius >= nose_radius + 2 * h * (1 - 1e-9):
            out.append(f"RadialGrading(fine_radii={self.fine_radii:g}) leaves fewer than two "
                       f"uniform cells beyond the nose's radius; use fine_radii >= "
                       f"{1 + 2 * h / nose_radius:.3g}")
        if out:
            return out
        try:
            self.radial_map(h, nose_radius, container_radius)
        except ValueError as err:
            out.append(str(err))
        return out

    def radial_map(self, h: float, nose_radius: float, container_radius: float) -> RadialMap:
        """The static map for nominal cell ``h`` (the z cell), m: the whole number of outer cells (zero or
        more) whose growth comes closest to :attr:`growth`, with the growth exponent solved so
        that the wall is a node.  Raises ``ValueError`` when the container leaves no room for
        the uniform and the growing cells."""
        h = h / self.refinement  # the uniform radial cells
        growth = self.growth * self.refinement  # outer cells over those
        n_fine = int(round(self.fine_radii * nose_radius / h))
        m = int(self.transition_cells)
        r_fine = n_fine * h

        def transition_end(beta):  # r at the end of the growth, m
            return r_fine + h * (math.expm1(beta * m) / beta if beta > 0 else m)

        def wall(beta, n_outer):  # r of node n_fine + m + n_outer, m
            return transition_end(beta) + n_outer * h * math.exp(beta * m)

        def solve(n_outer):  # the growth exponent that puts that node on the wall (bisection)
            lo, hi = 0.0, 1.0
            while wall(hi, n_outer) < container_radius:
                hi *= 2.0
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if wall(mid, n_outer) < container_radius else (lo, mid)
            return 0.5 * (lo + hi)

        # the whole number of outer cells whose growth comes closest to the one asked for
        beta0 = math.log(growth) / m
        estimate = (container_radius - transition_end(beta0)) / (growth * h)
        candidates = [n for n in {max(0, math.floor(estimate)), max(0, math.floor(estimate)) + 1}
                      if wall(0.0, n) <= container_radius * (1 + 1e-12)]
        if not candidates:
            raise ValueError(
                f"container_radius {container_radius:g} m leaves no room for fine_radii "
                f"{self.fine_radii:g} R and {m} growing cells; widen the container, lower "
                "fine_radii or transition_cells, or use radial_grading=None")
        n_outer = min(candidates, key=lambda n: abs(solve(n) * m - math.log(growth)))
        beta = solve(n_outer)
        if beta * m < 1e-3:
            raise ValueError(f"the container fits uniform cells of {h:g} m: the grading would "
                             "be uniform; use radial_grading=None")
        return RadialMap(h=h, n_fine=n_fine, cells=m, beta=beta, n_r=n_fine + m + n_outer)


def _array_module(x):
    """NumPy for NumPy arrays and Python numbers (the static layout), else JAX."""
    return np if isinstance(x, (np.ndarray, float, int)) else jnp


class RadialMap(NamedTuple):
    """The static map ``r(ξ)`` of a :class:`RadialGrading` (see the module docstring)."""

    h: float  # the uniform (smallest) radial cell, m
    n_fine: int  # uniform cells from the axis
    cells: int  # growing cells
    beta: float  # growth exponent per cell
    n_r: int  # radial cells in all (the wall at xi = n_r)

    @property
    def outer_spacing(self) -> float:
        """Cell size beyond the growth, m."""
        return self.h * math.exp(self.beta * self.cells)

    @property
    def r_fine(self) -> float:
        return self.n_fine * self.h

    @property
    def r_grown(self) -> float:
        """Radius where the growth ends, m."""
        return self.r_fine + self.h * math.expm1(self.beta * self.cells) / self.beta

    def radius(self, xi):
        """``r(ξ)``, m, for logical coordinates ``xi`` (NumPy or JAX arrays, any shape)."""
        xp = _array_module(xi)
        s = xp.clip(xi - self.n_fine, 0.0, self.cells)
        grown = self.h * xp.expm1(self.beta * s) / self.beta
        outer = self.outer_spacing * xp.maximum(xi - self.n_fine - self.cells, 0.0)
        return self.h * xp.minimum(xi, self.n_fine) + grown + outer

    def logical(self, r):
        """``ξ(r)`` for radii ``r``, m (JAX arrays): the inverse of :meth:`radius`."""
        in_growth = jnp.clip(r - self.r_fine, 0.0, self.r_grown - self.r_fine)
        grown = jnp.log1p(self.beta * in_growth / self.h) / self.beta
        outer = jnp.maximum(r - self.r_grown, 0.0) / self.outer_spacing
        return jnp.minimum(r, self.r_fine) / self.h + grown + outer

    def spacing(self, xi):
        """Cell size ``dr/dξ`` at ``xi``, m (NumPy or JAX arrays)."""
        xp = _array_module(xi)
        s = xp.clip(xi - self.n_fine, 0.0, self.cells)
        return self.h * xp.exp(self.beta * s)
