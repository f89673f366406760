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

import jax.numpy as jnp

from ..bodies import AbstractNose


def rigid_contact(v_r, v_z, active, node_r, node_z, nose: AbstractNose, z_tip, body_velocity,
                  friction, band, directional=True):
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

    Returns:
        ``(v_r, v_z)`` after contact, m/s.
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
    return u_r, u_z + body_velocity
