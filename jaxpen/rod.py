"""The measuring rod: a long elastic–perfectly-plastic bar whose end is the nose.

In the inverse experiment a container of sand is fired onto the end of a long steel rod and the
force is read from strain gauges on the rod.  In the soil frame the rod moves into the sand at
the impact velocity; its far end is too far away to matter within the run.  The rod is modelled
as a 1D bar in uniaxial stress (lateral inertia neglected, so Poisson's ratio does not enter):

* nodes ``x_i = i dx`` measured from the nose backwards along the rod, node velocities ``u_i``
  (m/s, positive into the soil), cells with compressive stress ``sigma_i`` (Pa);
* ``m_0 du_0/dt = S sigma_0 - F`` at the nose (``F`` the soil's resistance force),
  ``m_i du_i/dt = S (sigma_i - sigma_{i-1})`` inside, the far node held at the impact velocity;
* ``dsigma_i/dt = E (u_{i+1} - u_i) / dx``, then ``|sigma_i| <= yield_stress`` (perfect
  plasticity; the paper's soft rod has a 0.3 GPa yield point).

Symplectic Euler with sub-steps so that the bar's own CFL condition ``c dt_sub <= 0.9 dx``,
``c = sqrt(E / rho)``, holds whatever the soil solver's step.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .drives import AbstractDrive

__all__ = ["MeasuringRod", "RodDriveState", "RodProperties", "RodState", "rod_substeps", "rod_init", "rod_advance", "rod_gauge_force"]


class RodProperties(eqx.Module):
    """Static description of the measuring rod (SI units; defaults = the paper's steel rod).

    Attributes:
        radius: rod (and nose) radius, m.
        length: modelled length, m; must exceed half the wave path of the run
            (``c * duration / 2``, ``c`` ≈ 5064 m/s for steel) so that the far end stays
            unaffected.
        cells: number of bar cells (static).
        youngs_modulus: E, Pa.  density: kg/m³.  yield_stress: Pa (1.8 GPa; the paper's soft rod
            0.3 GPa).
        gauge_position: distance of the strain-gauge station from the nose, m.
        nose_mass: extra mass lumped on the nose node, kg (0: the nose is the rod's end).
    """

    radius: float = eqx.field(static=True, default=0.01)
    length: float = eqx.field(static=True, default=0.5)
    cells: int = eqx.field(static=True, default=250)
    youngs_modulus: float = eqx.field(static=True, default=200e9)
    density: float = eqx.field(static=True, default=7800.0)
    yield_stress: float = eqx.field(static=True, default=1.8e9)
    gauge_position: float = eqx.field(static=True, default=0.05)
    nose_mass: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        for name in ("radius", "length", "youngs_modulus", "density", "yield_stress"):
            if not getattr(self, name) > 0:
                raise ValueError(f"rod {name} must be > 0 (got {getattr(self, name)})")
        if not 0 <= self.gauge_position < self.length:
            raise ValueError(f"gauge_position must lie on the rod, in [0, {self.length}) m "
                             f"(got {self.gauge_position})")
        if self.cells < 2:
            raise ValueError(f"rod cells must be >= 2 (got {self.cells})")

    @property
    def wave_speed(self) -> float:
        """Bar wave speed sqrt(E / rho), m/s."""
        return math.sqrt(self.youngs_modulus / self.density)


class RodState(eqx.Module):
    """State of the bar: node velocities ``u`` (m/s, shape (n_cells + 1,), node 0 = the nose)
    and cell stresses ``sigma`` (Pa, compression positive, shape (n_cells,))."""

    u: Float[Array, " nodes"]
    sigma: Float[Array, " cells"]


def _cell_size(rod) -> float:
    return rod.length / rod.cells


def rod_substeps(rod, dt: float) -> int:
    """Static number of bar sub-steps per soil step ``dt`` (s) for a bar CFL number <= 0.9."""
    wave_speed = math.sqrt(rod.youngs_modulus / rod.density)
    return max(1, math.ceil(wave_speed * dt / (0.9 * _cell_size(rod))))


def rod_init(rod, velocity) -> RodState:
    """The bar moving rigidly at the impact ``velocity`` (m/s), unstressed."""
    dtype = jnp.result_type(float)
    u = jnp.full((rod.cells + 1,), 1.0, dtype) * velocity
    return RodState(u=u, sigma=jnp.zeros((rod.cells,), dtype))


def rod_advance(rod, state: RodState, force, dt: float, velocity) -> RodState:
    """Advance the bar by ``dt`` (s) under the soil's resistance ``force`` (N) on the nose.

    ``velocity`` (m/s) is the impact velocity at which the far end keeps moving.
    """
    dx = _cell_size(rod)
    area = math.pi * rod.radius**2
    n_sub = rod_substeps(rod, dt)
    h = dt / n_sub
    # lumped masses: half cells at the ends; the nose's own mass sits on node 0
    mass = jnp.full((rod.cells + 1,), rod.density * area * dx).at[0].mul(0.5).at[-1].mul(0.5)
    mass = mass.at[0].add(rod.nose_mass)
    young = rod.youngs_modulus
    yield_stress = rod.yield_stress

    def sub(st, _):
        push = area * jnp.concatenate([st.sigma, jnp.zeros(1)])   # from the cell behind
        pull = area * jnp.concatenate([jnp.zeros(1), st.sigma])   # from the cell in front
        net = push - pull
        net = net.at[0].add(-force)
        u = st.u + h * net / mass
        u = u.at[-1].set(velocity)
        sigma = st.sigma + h * young * (u[1:] - u[:-1]) / dx
        sigma = jnp.clip(sigma, -yield_stress, yield_stress)
        return RodState(u=u, sigma=sigma), None

    state, _ = jax.lax.scan(sub, state, None, length=n_sub)
    return state


def rod_gauge_force(rod, state: RodState):
    """Axial force ``S sigma`` (N, compression positive) in the cell at the gauge station."""
    index = min(rod.cells - 1, int(rod.gauge_position / _cell_size(rod)))
    return math.pi * rod.radius**2 * state.sigma[index]


class RodDriveState(eqx.Module):
    """State of a :class:`MeasuringRod` drive: tip position ``z`` (m), the bar, and the impact
    velocity at which the rod's far end keeps moving (m/s)."""

    position: Float[Array, ""]
    bar: RodState
    impact_velocity: Float[Array, ""]


class MeasuringRod(AbstractDrive):
    """Drive: the nose is the end of a long elastic–perfectly-plastic measuring rod.

    In the soil frame the rod enters at the impact velocity; the soil's resistance launches a
    compression wave up the bar, and ``Result.rod_force`` is ``S sigma`` at the gauge station
    ``rod.gauge_position`` (default 50 mm behind the nose).  ``MeasuringRod()`` is the paper's
    steel rod (yield 1.8 GPa); ``MeasuringRod(yield_stress=0.3e9)`` its soft variant.
    """

    rod: RodProperties

    def __init__(self, rod: RodProperties | None = None, **rod_fields):
        if rod is not None and rod_fields:
            raise ValueError("give either a RodProperties or its fields as keywords, not both")
        self.rod = rod if rod is not None else RodProperties(**rod_fields)

    def init(self, velocity, position=0.0):
        v = jnp.asarray(velocity)
        return RodDriveState(position=jnp.asarray(position, v.dtype) + jnp.zeros_like(v),
                             bar=rod_init(self.rod, v), impact_velocity=v)

    def advance(self, state, force, dt):
        bar = rod_advance(self.rod, state.bar, force, dt, state.impact_velocity)
        return RodDriveState(position=state.position + dt * bar.u[0], bar=bar,
                             impact_velocity=state.impact_velocity)

    def velocity(self, state):
        return state.bar.u[0]

    def rod_force(self, state):
        return rod_gauge_force(self.rod, state.bar)
