"""Rigid-body contact between the body and the soil: one interface, three treatments.

A contact is a static, hashable :class:`AbstractContact` held by ``SimConfig.contact``.  It may
act in two phases of the step:

* the **particle phase** (before particle-to-grid): :meth:`AbstractContact.particle_force`
  returns a force on each particle, scattered to the grid with the stress divergence;
* the **grid phase** (after the grid update): :meth:`AbstractContact.grid_velocity` changes the
  nodal velocities.

Whatever the phase, the force on the body is minus the momentum the contact gives the soil
per unit time (the step sums both phases), and the normal part of that exchange, located at
the closest surface point, is what the contact-pressure profile bins.

Three treatments:

* :class:`ParticlePenalty` (the default): a penalty force on every particle whose half-size
  overlaps the body (the SDF evaluated at the particle), with Coulomb friction.  The soil's
  surface is where its particles are, so the body is not widened by the grid.
* :class:`ParticleDetectedNodeContact`: the node contact below, engaged only at the nodes most
  of whose soil actually touches the body (from the particles' SDF gaps).
* :class:`NodeBandContact`: the node contact of earlier versions, engaged at every node whose
  own SDF lies within a band ahead of the advancing surface (kept for comparison).

In axisymmetry the tangent is the scalar direction ``t = (n_z, -n_r)``: no norm of a possibly
zero vector appears, so the gradients stay finite at rest and at zero slip.  Units: SI; masses
and forces of particles and nodes are per radian (kg/rad, N/rad), as everywhere in the solver.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..bodies import AbstractNose

__all__ = ["AbstractContact", "ParticlePenalty", "ParticleDetectedNodeContact",
           "NodeBandContact", "Body", "ParticleLoads", "GridContact", "bin_pressure",
           "pressure_bins"]


class Body(NamedTuple):
    """The rigid body at the start of a step: its nose (static), tip position ``z`` (m) and
    axial velocity (m/s, positive into the soil)."""

    nose: AbstractNose
    tip: object
    velocity: object


class ParticleLoads(NamedTuple):
    """What a particle-phase contact gives each of the N particles.

    ``force``: force of the body on the particle, N/rad, (N, 2) as (f_r, f_z);
    ``normal``: its normal (compressive) part, N/rad, >= 0, (N,);
    ``surface_r``, ``surface_zeta``: the particle's closest surface point (body frame), m, (N,).
    """

    force: object
    normal: object
    surface_r: object
    surface_zeta: object


class GridContact(NamedTuple):
    """What a grid-phase contact returns for the nodes.

    ``v_r``, ``v_z``: nodal velocities after contact, m/s; ``dv_n``: normal relative velocity
    removed (m/s, >= 0; times the node mass, the normal impulse on the node);
    ``surface_r``, ``surface_zeta``: the node's closest surface point (body frame), m.
    """

    v_r: object
    v_z: object
    dv_n: object
    surface_r: object
    surface_zeta: object


class AbstractContact(eqx.Module):
    """Interface of a body–soil contact treatment (static configuration; final subclasses).

    A subclass overrides :meth:`particle_force`, :meth:`grid_velocity` or both; the defaults do
    nothing.  ``friction`` (the Coulomb coefficient) and everything that depends on the soil
    constants are traced, so neither recompiles.
    """

    def particle_force(self, body: Body, x, v, mass, rho, rho0, friction, dt, spacing,
                       limit_step) -> ParticleLoads | None:
        """Contact forces on the particles, or ``None`` when the contact acts on the grid only.

        Args:
            body: the body at the start of the step.
            x, v: particle positions (m) and velocities (m/s), (N, 2) as (r, z).
            mass: per-radian particle masses, kg/rad, (N,).
            rho: particle densities, kg/m³, (N,); ``rho0`` the initial density.
            friction: Coulomb coefficient, dimensionless.
            dt: time step, s.
            spacing: initial particle spacing ``h / particles_per_cell``, m.
            limit_step: the run's CFL-limit step ``h_min / (c + V)`` (its step at cfl 1), s,
                :func:`jaxpen.config.limit_step`: a time scale of the grid that the step
                taken does not change.
        """
        return None

    def particle_touching(self, body: Body, x, rho, rho0, dt, spacing):
        """Per-particle weight in [0, 1] of soil in touch with the body (N,), scattered to the
        nodes with the mass, or ``None`` when the grid phase does not need it."""
        return None

    def grid_velocity(self, body: Body, v_r, v_z, active, node_r, node_z, touching, friction,
                      h) -> GridContact | None:
        """Contact on the nodal velocities (m/s, (n_nodes,)), or ``None`` for none.

        ``active``: nodes with mass; ``node_r``, ``node_z``: node positions (m); ``touching``:
        the mass fraction of each node's soil in touch with the body (from
        :meth:`particle_touching`; ``None`` if that returned ``None``); ``h``: grid spacing, m.
        """
        return None


def _node_constraint(body: Body, v_r, v_z, engaged_where, node_r, node_z, friction):
    """Impermeability and impulse-form Coulomb friction at the nodes where
    ``engaged_where(phi, n_z)`` holds and the soil approaches the body."""
    phi, n_r, n_z = body.nose.sdf_and_normal(node_r, node_z - body.tip)
    u_r, u_z = v_r, v_z - body.velocity  # relative to the body
    u_n = u_r * n_r + u_z * n_z
    engaged = engaged_where(phi, n_z) & (u_n < 0)
    dv_n = jnp.where(engaged, -u_n, 0.0)  # >= 0
    u_r = u_r + dv_n * n_r
    u_z = u_z + dv_n * n_z
    u_t = u_r * n_z - u_z * n_r
    limit = friction * dv_n
    dv_t = -jnp.clip(u_t, -limit, limit)
    u_r = u_r + dv_t * n_z
    u_z = u_z - dv_t * n_r
    zeta = node_z - body.tip
    return GridContact(u_r, u_z + body.velocity, dv_n, node_r - phi * n_r, zeta - phi * n_z)


class NodeBandContact(AbstractContact):
    """Node contact engaged by the node's own distance to the body (the earlier default).

    A node with mass whose SDF is at most ``band · h · max(n_z, 0)`` and whose velocity
    relative to the body approaches it along the normal loses its normal relative velocity;
    its tangential relative velocity is reduced by Coulomb friction, ``|dv_t| <= k |dv_n|``.
    Separating nodes stay free, so the soil detaches.

    The band (in cells) lies ahead of surfaces that advance into the soil only: without it the
    face overruns the soil (the uniaxial piston 20% low), with one cell it holds the soil.  But
    a particle a fraction of a cell ahead of the face already moves with the body, so the body
    acts as if larger by up to ``h``: an O(h) excess of the force, and an engagement impulse of
    the band's soil at first contact (measured in ``benchmarks/convergence.py``).
    """

    band: float = eqx.field(static=True, default=1.0, converter=float)

    def grid_velocity(self, body, v_r, v_z, active, node_r, node_z, touching, friction, h):
        reach = self.band * h
        return _node_constraint(body, v_r, v_z,
                                lambda phi, n_z: active & (phi <= reach * jnp.maximum(n_z, 0.0)),
                                node_r, node_z, friction)


def _particle_gap(body: Body, x, rho, rho0, spacing, advance, half_size=0.5):
    """SDF of each particle (m) to the body moved ``advance`` (m) along +z, minus the
    particle's half-size ``half_size · spacing · sqrt(rho0/rho)`` (its initial half-width,
    shrunk isotropically with its volume), with the outward normal."""
    phi, n_r, n_z = body.nose.sdf_and_normal(x[:, 0], x[:, 1] - (body.tip + advance))
    half = half_size * spacing * jnp.sqrt(rho0 / rho)
    return phi - half, phi, n_r, n_z


class ParticleDetectedNodeContact(AbstractContact):
    """Node contact engaged where the soil really reaches the body.

    A particle touches the body when its SDF, against the body at the end of the step, is at
    most its half-size.  A node is engaged (impermeability and Coulomb friction as in
    :class:`NodeBandContact`) when more than half of its mass (the majority) comes from
    touching particles.  The detection knows where the soil's surface is, so no band ahead of
    the face is needed; but the nodal velocity field of a node contact still reaches a particle
    through all nine nodes of its stencil.
    """

    def particle_touching(self, body, x, rho, rho0, dt, spacing):
        gap = _particle_gap(body, x, rho, rho0, spacing, dt * body.velocity)[0]
        return (gap <= 0).astype(x.dtype)

    def grid_velocity(self, body, v_r, v_z, active, node_r, node_z, touching, friction, h):
        return _node_constraint(body, v_r, v_z, lambda phi, n_z: active & (touching > 0.5),
                                node_r, node_z, friction)


class ParticlePenalty(AbstractContact):
    """Penalty contact on the particles (the default).

    A particle of half-size ``a = spacing/2 · sqrt(rho0/rho)`` overlapping the body by
    ``delta = a - phi > 0`` (``phi`` its SDF) is pushed out along the SDF normal by

    ``f_n = k · ramp(delta) + c · max(-u_n, 0)``,  ``k = m omega²``,  ``c = 2 · damping · m ·
    omega``,  ``omega = stiffness / limit_step``,

    with ``ramp`` C¹ (quadratic over the first ``eps = 0.025 spacing`` of overlap, linear
    beyond), so the activation is smooth, and ``u_n`` the particle's normal velocity relative
    to the body; the dashpot is switched on linearly over the same ``eps``, so the force is
    continuous in the particle's position and velocity.  The spring's frequency is set by the
    grid, not by the step: ``limit_step`` is the run's CFL-limit step ``h_min / (c + V)``, so
    ``omega dt = stiffness · cfl``, inside the explicit limit ``omega dt < 2`` at any step (no
    time-step bound of its own).  A frequency ``stiffness / dt`` instead would make the contact
    stiffer as the step shrinks and engage the soil in a fixed number of steps, so in less time:
    at 6 cells per radius the flat nose's first microsecond took a third more impulse at cfl 0.1
    than at 0.5 (``benchmarks/convergence.py --cfls``).  The overlap under a pressure ``p`` is
    ``p limit_step² / (rho · spacing · stiffness²)``, a few percent of the particle at the
    pressures of a 300 m/s impact, O(h) as the cells shrink.  ``damping`` is the fraction of
    critical damping of the contact oscillator (1: the particle does not bounce off the body).
    ``follows_step=True`` gives a frequency that follows the step, ``omega = stiffness / (2 dt)``
    (the same as the default at cfl 0.5 up to the rounding of the step to the output interval;
    kept to reproduce the tables measured with it, which say so).
    ``half_size`` is the particle's half-width as a fraction of its initial spacing (0.5: the
    particle's own edge touches the surface; 0: its centre does, for the error budget).  Friction
    is Coulomb, regularised as the viscous force that stops the slip within one step and capped
    by the cone: ``f_t = -clip(m u_t / dt, -k_f f_n, k_f f_n)`` (finite gradients at zero
    slip).  The normal force is compressive only, so the soil detaches freely.
    ``node_walls=True`` also holds the nodes on and inside the surface as
    :class:`NodeBandContact` with no band does: with ``SimConfig(grid_frame="body")`` a flat
    face and the cylinder lie on grid lines, and their nodes then act as walls, as the
    container's do.
    """

    stiffness: float = eqx.field(static=True, default=1.0, converter=float)
    damping: float = eqx.field(static=True, default=1.0, converter=float)
    half_size: float = eqx.field(static=True, default=0.5, converter=float)
    follows_step: bool = eqx.field(static=True, default=False, converter=bool)
    node_walls: bool = eqx.field(static=True, default=False, converter=bool)

    def grid_velocity(self, body, v_r, v_z, active, node_r, node_z, touching, friction, h):
        if not self.node_walls:
            return None
        return _node_constraint(body, v_r, v_z, lambda phi, n_z: active & (phi <= 0.0),
                                node_r, node_z, friction)

    def particle_force(self, body, x, v, mass, rho, rho0, friction, dt, spacing, limit_step):
        gap, phi, n_r, n_z = _particle_gap(body, x, rho, rho0, spacing, 0.0, self.half_size)
        delta = -gap
        eps = 0.025 * spacing
        pos = delta > 0
        ramp = jnp.where(pos, jnp.where(delta < eps, 0.5 * delta**2 / eps, delta - 0.5 * eps),
                         0.0)
        omega = 0.5 * self.stiffness / dt if self.follows_step else self.stiffness / limit_step
        u_r, u_z = v[:, 0], v[:, 1] - body.velocity
        u_n = u_r * n_r + u_z * n_z
        # The dashpot acts only while the particle overlaps and approaches (never adhesive),
        # switched on over the same ramp as the spring, so the force is continuous in the state.
        closing = jnp.maximum(-u_n, 0.0) * jnp.clip(delta / eps, 0.0, 1.0)
        f_n = mass * omega * (omega * ramp + 2.0 * self.damping * closing)
        u_t = u_r * n_z - u_z * n_r
        limit = friction * f_n
        f_t = -jnp.clip(mass * u_t / dt, -limit, limit)
        force = jnp.stack([f_n * n_r + f_t * n_z, f_n * n_z - f_t * n_r], axis=-1)
        zeta = x[:, 1] - body.tip
        return ParticleLoads(force, f_n, x[:, 0] - phi * n_r, zeta - phi * n_z)


def pressure_bins(nose: AbstractNose, n_bins: int):
    """Static bins of the contact-pressure profile (numpy).

    The bins split the arc length ``s`` along the generatrix, from the tip (on the axis) over
    the whole head and one body radius of the cylinder behind it, ``0 <= s <=
    nose.head_arc_length + nose.radius``, into ``n_bins`` equal parts.

    Returns:
        ``(centres, width, area)``: bin centres (m, (n_bins,)), bin width Δs (m) and each bin's
        lateral surface area over the full circle ``∫ 2π r ds`` (m², (n_bins,)).
    """
    return _pressure_bins(nose, int(n_bins))


@functools.lru_cache(maxsize=32)
def _pressure_bins(nose, n_bins):
    s_max = nose.head_arc_length + nose.radius
    edges = np.linspace(0.0, s_max, n_bins + 1)
    # Dense enough that the trapezoid rule is exact for polylines to rounding and ~1e-8 for
    # curved generatrices.
    s = np.linspace(0.0, s_max, 64 * n_bins + 1)
    s = np.unique(np.concatenate([s, edges]))
    r = nose.generatrix_radius(s)
    cum = np.concatenate([[0.0], np.cumsum(np.pi * (r[1:] + r[:-1]) * np.diff(s))])
    area = np.diff(np.interp(edges, s, cum))
    return 0.5 * (edges[1:] + edges[:-1]), s_max / n_bins, area


def _tent_cdf(x):
    """CDF of the unit tent kernel on [-1, 1]."""
    x = jnp.clip(x, -1.0, 1.0)
    return jnp.where(x < 0, 0.5 * (1.0 + x) ** 2, 1.0 - 0.5 * (1.0 - x) ** 2)


def bin_pressure(nose: AbstractNose, n_bins: int, normal_force, r_c, zeta_c, spread):
    """Contact pressure per bin (Pa, (n_bins,)) from normal contact forces (N, full circle,
    one per node or particle) at their closest surface points ``(r_c, zeta_c)``.

    A point's surface share: its force is spread over arc length with a tent of half-width
    ``spread`` (the grid spacing) centred on its closest point, reflected at the tip and at the
    end of the head (a point on the head stays on the head, one on the cylinder on the
    cylinder), so that a uniform pressure on a face of points ``spread`` (or an integer
    fraction of it) apart — the half share of a node at a corner included — is recovered
    exactly.  The shares are summed per arc-length bin (what lies beyond the last bin is
    dropped) and divided by the bins' lateral area.
    """
    _, width, area = pressure_bins(nose, n_bins)
    s_head = nose.head_arc_length
    s = nose.arc_length(r_c, zeta_c)
    on_head = s <= s_head * (1 + 1e-9)
    lo = jnp.where(on_head, 0.0, s_head)  # reflecting boundary below
    # Reflecting boundary above; on the cylinder beyond the bins, where images stay unbinned.
    hi = jnp.where(on_head, s_head, s_head + nose.radius + 2 * spread)
    s = jnp.clip(s, lo, hi)
    k_span = int(np.ceil(2 * spread / width)) + 2  # bins a tent can touch
    first = jnp.floor((s - spread) / width).astype(jnp.int32)
    total = jnp.zeros((n_bins,), normal_force.dtype)

    def share(a, b):  # tent mass within [a, b] (a <= b), with both reflections
        mass = _tent_cdf((b - s) / spread) - _tent_cdf((a - s) / spread)
        # reflection at lo: the part below lo (mirror image 2 lo - x) lands in [a, b]
        mass += (_tent_cdf((2 * lo - a - s) / spread) - _tent_cdf((2 * lo - b - s) / spread))
        mass += (_tent_cdf((2 * hi - a - s) / spread) - _tent_cdf((2 * hi - b - s) / spread))
        return mass

    for j in range(-k_span, k_span + 1):  # a reflected image can reach bins below ``first``
        idx = first + j
        a = jnp.maximum(idx * width, lo)
        b = jnp.minimum((idx + 1) * width, hi)
        keep = (idx >= 0) & (idx < n_bins) & (b > a)
        w = jnp.where(keep, share(a, jnp.maximum(a, b)) * normal_force, 0.0)
        total = total.at[jnp.clip(idx, 0, n_bins - 1)].add(w)
    return total / jnp.asarray(area, normal_force.dtype)
