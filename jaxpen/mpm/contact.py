"""Rigid-body contact at grid nodes (DESIGN.md §5).

After the grid update, a node whose signed distance to the body (at its current position) is
at most the contact band and whose velocity relative to the body approaches it along the SDF
normal loses its normal relative velocity (impermeability); its tangential relative velocity
is reduced by Coulomb friction in impulse form, ``|dv_t| <= k |dv_n|``.  Separating nodes are
left free, so the soil detaches and cavities open by themselves.  In axisymmetry the tangent is
the scalar direction ``t = (n_z, -n_r)``: no norm of a possibly-zero vector appears, so the
gradients stay finite at rest and at zero slip.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from ..bodies import AbstractNose


def rigid_contact(v_r, v_z, active, node_r, node_z, nose: AbstractNose, z_tip, body_velocity,
                  friction, band, directional=True, return_impulse=False):
    """Apply contact to the grid velocities.

    Args:
        v_r, v_z: nodal velocities after the grid update, m/s, shape (n_nodes,).
        active: nodes that carry mass, bool (n_nodes,).
        node_r, node_z: node positions, m (n_nodes,).
        nose: body shape; the body moves along +z with its tip at ``z_tip`` (m).
        body_velocity: axial body velocity, m/s.
        friction: Coulomb coefficient k (dimensionless, traced).
        band: contact band, m.
        directional: if True (the solver's choice) a node is a candidate where its SDF is at
            most ``band · max(n_z, 0)``: the band lies ahead of surfaces that advance into the
            soil (a flat face: one band; a cone of half-angle β: ``band · sin β`` along the
            normal, i.e. ``band`` along the axis) and vanishes beside the cylinder.  If False,
            where the SDF is at most ``band``.
        return_impulse: also return the normal velocity change and the closest surface point.

    Returns:
        ``(v_r, v_z)`` after contact, m/s; with ``return_impulse``
        ``(v_r, v_z, dv_n, r_c, zeta_c)``: ``dv_n >= 0`` the normal relative velocity removed
        (m/s; times the node mass, the normal impulse of the body on the node; 0 where not
        engaged) and ``(r_c, zeta_c) = node - phi n`` the node's closest surface point (body
        frame, m).
    """
    phi, n_r, n_z = nose.sdf_and_normal(node_r, node_z - z_tip)
    u_r, u_z = v_r, v_z - body_velocity  # relative to the body
    u_n = u_r * n_r + u_z * n_z
    # The band lies ahead of the surface only where the surface advances into the soil
    # (scaled by the normal's axial component): it keeps the soil in front of a flat face
    # from being overrun, without widening the body sideways (which inflates the force).
    reach = band * jnp.maximum(n_z, 0.0) if directional else band
    engaged = active & (phi <= reach) & (u_n < 0)
    dv_n = jnp.where(engaged, -u_n, 0.0)  # >= 0
    u_r = u_r + dv_n * n_r
    u_z = u_z + dv_n * n_z
    u_t = u_r * n_z - u_z * n_r
    limit = friction * dv_n
    dv_t = -jnp.clip(u_t, -limit, limit)
    u_r = u_r + dv_t * n_z
    u_z = u_z - dv_t * n_r
    if return_impulse:
        zeta = node_z - z_tip
        return u_r, u_z + body_velocity, dv_n, node_r - phi * n_r, zeta - phi * n_z
    return u_r, u_z + body_velocity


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
    """Contact pressure per bin (Pa, (n_bins,)) from the per-node normal contact forces
    (N, full circle, (n_nodes,)) at the closest surface points ``(r_c, zeta_c)``.

    A node's surface share: its force is spread over arc length with a tent of half-width
    ``spread`` (the grid spacing) centred on its closest point, reflected at the tip and at the
    end of the head (a node on the head stays on the head, one on the cylinder on the
    cylinder), so that a uniform pressure on a face of nodes ``h`` apart — the half share of a
    node at a corner included — is recovered exactly.  The shares are summed per arc-length
    bin (what lies beyond the last bin is dropped) and divided by the bins' lateral area.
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
