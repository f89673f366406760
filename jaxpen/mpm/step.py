"""The one pure step function of the axisymmetric MPM (USL; the transfer is swappable).

Per step: the particle phase of the contact (forces on the particles that touch the body),
particle-to-grid (mass, momentum, internal and contact force: one scatter), grid update with
slip walls and the axis condition, the grid phase of the contact, grid-to-particle (velocity,
velocity gradient, hoop rate), then the soil update at the particles (density, history,
pressure, deviator, artificial viscosity) and the drive.  The contact treatment is the
swappable ``config.contact`` (:mod:`jaxpen.mpm.contact`), the velocity transfer the swappable
``config.transfer`` (:mod:`jaxpen.mpm.transfer_schemes`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._util import safe_sqrt
from ..config import SimConfig, layout, limit_step, steps_per_run
from .contact import Body, bin_pressure
from .shapes import stencil
from .transfers import g2p, p2g
from .state import Dynamic, State

_TWO_PI = 2.0 * np.pi


def _cell_mean(value, volume, x, lay, xi):
    """Volume-weighted mean of a per-particle ``value`` over the particles of each grid cell,
    read back at the particles (mean dilatation: one volumetric strain rate per cell); ``xi``:
    the particles' logical radial coordinate (graded grid) or ``None``."""
    n_cells_z = lay.n_z
    xi = x[:, 0] / lay.h if xi is None else xi
    i = jnp.clip(jnp.floor(xi).astype(jnp.int32), 0, lay.n_r - 1)
    j = jnp.clip(jnp.floor((x[:, 1] - lay.z_lo) / lay.h).astype(jnp.int32), 0, n_cells_z - 1)
    cell = i * n_cells_z + j
    n = lay.n_r * n_cells_z
    num = jax.ops.segment_sum(volume * value, cell, num_segments=n)
    den = jax.ops.segment_sum(volume, cell, num_segments=n)
    return num[cell] / den[cell]


def _stencil_velocity(v, C, dxr, dxz):
    """A particle's affine velocity field ``v + C (x_node - x_p)`` at its 3 x 3 stencil nodes,
    m/s, (N, 3, 3, 2), from ``v`` (N, 2), ``C[i, j] = dv_i/dx_j`` (N, 2, 2) and the node offsets
    ``dxr`` (N, 3, 1), ``dxz`` (N, 1, 3): what APIC scatters as momentum per unit mass."""
    return (v[:, None, None, :] + C[:, None, None, :, 0] * dxr[..., None]
            + C[:, None, None, :, 1] * dxz[..., None])


def _cut_at_body(w, dNr, dNz, keep):
    """Weights (N, 3, 3) and their r and z derivatives (1/m) renormalised over the nodes each
    particle keeps (``keep`` in [0, 1] per particle and node): they sum to one again, and the
    gradients are those of the renormalised weights.  A particle that keeps almost nothing
    (deep inside the body, where the contact is pushing it out) keeps its plain weights."""
    sum_ = lambda a: jnp.sum(a, axis=(1, 2), keepdims=True)  # noqa: E731
    total = sum_(w * keep)
    ok = total > 1e-3
    total = jnp.where(ok, total, 1.0)
    w_cut = w * keep / total
    dNr_cut = (dNr * keep - w_cut * sum_(dNr * keep)) / total
    dNz_cut = (dNz * keep - w_cut * sum_(dNz * keep)) / total
    return (jnp.where(ok, w_cut, w), jnp.where(ok, dNr_cut, dNr), jnp.where(ok, dNz_cut, dNz))


def _affine_from_moments(first_r, first_z, inertia_inv):
    """APIC's ``C[i, j] = Σ_n N_n v_i (x_n − x_p)_j (D⁻¹)`` from the first moments of the
    nodal field (N, 2) each, with ``inertia_inv`` a scalar (uniform B-splines: 4/h²), the
    particles' own diagonal (N, 2) or their own (N, 2, 2)."""
    B = jnp.stack([first_r, first_z], axis=-1)  # B[:, i, j]
    if jnp.ndim(inertia_inv) == 0:
        return inertia_inv * B
    if jnp.ndim(inertia_inv) == 2:
        return B * inertia_inv[:, None, :]
    return jnp.einsum("nij,njk->nik", B, inertia_inv)


def _box_sum(a, rows, cols):
    """Each node's sum of ``a`` (n_nodes, k) over its 3 × 3 neighbourhood of nodes (cut at the
    grid's edges), (n_nodes, k)."""
    g = jnp.pad(a.reshape(rows, cols, -1), ((1, 1), (1, 1), (0, 0)))
    out = sum(g[i:i + rows, j:j + cols] for i in range(3) for j in range(3))
    return out.reshape(a.shape)


def _container_bottom(lay):
    """The container's bottom, m: the depth of the fixed grid's last node row."""
    return lay.z_lo + lay.n_z * lay.h


def _at_the_bottom(node_z, lay):
    """The nodes at or below the container's bottom (``node_z``: their depths, m, in the
    container's frame), which the slip bottom holds axially."""
    return node_z >= _container_bottom(lay) - 1e-6 * lay.h


def _grid_constants(config: SimConfig, dtype):
    lay = layout(config)
    i = np.arange(lay.rows)[:, None]
    c = np.arange(lay.cols)[None, :]
    r = np.broadcast_to(lay.node_radius(i.astype(float)), (lay.rows, lay.cols)).ravel()
    z = np.broadcast_to(lay.z_lo + (c - 1) * lay.h, (lay.rows, lay.cols)).ravel()
    fix_r = np.broadcast_to((i == 0) | (i >= lay.n_r), (lay.rows, lay.cols)).ravel()
    fix_z = _at_the_bottom(z, lay)
    return (jnp.asarray(r, dtype), jnp.asarray(z, dtype), jnp.asarray(fix_r), jnp.asarray(fix_z))


def step(config: SimConfig, dynamic: Dynamic, state: State) -> State:
    """Advance the state by one time step: ``layout(config).dt`` (a static number), or the
    run's own traced ``dynamic.dt`` (``config.soil_time_step`` or ``config.travel``:
    :func:`jaxpen.config.steps_per_run`)."""
    lay = layout(config)
    h = lay.h
    dt = dynamic.dt if steps_per_run(config) else lay.dt
    params = dynamic.params
    P = state.particles
    dtype = P.x.dtype
    node_r, node_z, fix_r, fix_z = _grid_constants(config, dtype)
    n_nodes = lay.rows * lay.cols
    drive = config.drive
    body = Body(config.nose, drive.position(state.drive), drive.velocity(state.drive))
    bottom = _container_bottom(lay)
    if config.grid_frame == "body":
        # The grid moves with the body (its tip starts on a node at z = 0): the stencils are
        # those of the particles' positions relative to it, the nodes' positions in the
        # container's frame follow it, and the bottom, fixed in the soil, holds the nodes at or
        # below it.
        shift = body.tip
        x_grid = P.x.at[:, 1].add(-shift)
        node_z = node_z + shift
        fix_z = _at_the_bottom(node_z, lay)
    else:
        shift, x_grid = 0.0, P.x

    # --- contact, particle phase ------------------------------------------------------------
    contact = config.contact
    spacing = h / config.particles_per_cell
    loads = contact.particle_force(body, P.x, P.v, P.mass, P.rho, params.rho0, dynamic.friction,
                                   dt, spacing, limit_step(config, dt))
    touching = contact.particle_touching(body, P.x, P.rho, params.rho0, dt, spacing)

    # --- particle to grid ------------------------------------------------------------------
    st = stencil(x_grid, lay)
    base = st["base"]
    outer = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731  (N, 3, 3)
    w = outer(st["wr"], st["wz"])
    dNr = outer(st["dwr"], st["wz"])
    dNz = outer(st["wr"], st["dwz"])
    dxr, dxz = st["dxr"][:, :, None], st["dxz"][:, None, :]
    kinv = 4.0 / h**2  # inverse inertia of quadratic B-splines
    if lay.radial is not None:  # the radial one is the particle's own (offsets centred)
        kinv = jnp.stack([1.0 / st["inertia_r"], jnp.full_like(st["inertia_r"], kinv)], -1)
    if config.body_cut is not None:
        phi = config.nose.sdf(node_r, node_z - body.tip)
        node_keep = config.body_cut.node_weight(phi, h).reshape(lay.rows, lay.cols, 1)
        keep = g2p(lay, base, node_keep, jnp.ones((1,), dtype))[..., 0]
        w, dNr, dNz = _cut_at_body(w, dNr, dNz, keep)
        # offsets from the kept nodes' weighted centre (the particle itself for full
        # B-spline stencils): APIC's affine scatter then adds no momentum of its own
        dxr = dxr - jnp.sum(w * dxr, axis=(1, 2), keepdims=True)
        dxz = dxz - jnp.sum(w * dxz, axis=(1, 2), keepdims=True)
        # the particle's own inertia over the nodes it keeps (no longer h²/4 I), (N, 2, 2)
        offsets = jnp.stack(jnp.broadcast_arrays(dxr, dxz), axis=-1)
        kinv = jnp.linalg.inv(jnp.einsum("nab,nabi,nabj->nij", w, offsets, offsets))
    r_p = P.x[:, 0, None, None]
    vol = (P.mass / P.rho)[:, None, None]
    srr, szz, stt, srz = (P.s[:, k, None, None] for k in range(4))
    p = P.p[:, None, None]
    f_r = -vol * ((srr - p) * dNr + srz * dNz + (stt - p) * w / r_p)
    f_z = -vol * (srz * dNr + (szz - p) * dNz)
    if loads is not None:
        f_r = f_r + loads.force[:, 0, None, None] * w
        f_z = f_z + loads.force[:, 1, None, None] * w
    m = P.mass[:, None, None] * w
    transfer = config.transfer
    if transfer.affine:
        v_nodes = _stencil_velocity(P.v, P.C, dxr, dxz)
    else:
        v_nodes = P.v[:, None, None, :]
    channels = [m, m * v_nodes[..., 0], m * v_nodes[..., 1], f_r, f_z]
    r_sign = [1.0, -1.0, 1.0, -1.0, 1.0]
    if touching is not None:
        channels.append(m * touching[:, None, None])
        r_sign.append(1.0)
    if transfer.needs_support:
        # the corners of each particle's own cell: the nodes within a cell of it in r and z,
        # whose 1D B-spline weights exceed 1/8 (the third node of each axis is farther)
        support_channel = len(channels)
        channels.append(outer(st["wr"] > 0.125, st["wz"] > 0.125).astype(dtype))
        r_sign.append(1.0)
    upd = jnp.stack(channels, axis=-1)
    grid = p2g(lay, base, upd, jnp.asarray(r_sign, dtype)).reshape(n_nodes, len(channels))
    g_m = grid[:, 0]

    # --- grid update -----------------------------------------------------------------------
    # Empty nodes (a node mass ~ rho h^2 r ~ 1e3 h^3 kg/rad; the default floor is 1e-12 of it).
    active = g_m > config.mass_floor * h**3
    inv_m = jnp.where(active, 1.0 / jnp.where(active, g_m, 1.0), 0.0)
    # The start velocity keeps the axial walls' inflow (FLIP reads the walls' change of it);
    # both walls act on the updated velocity below.
    fixed = jnp.stack([fix_r, jnp.zeros_like(fix_z)], axis=-1)
    r_signs = jnp.asarray([-1.0, 1.0], dtype)

    # The round trip's kernels (a loop invariant): the nodal field's value at the particles and,
    # for an affine transfer, its first moments, from which APIC reads its gradient.
    if transfer.affine:
        read = jnp.stack([w, w * dxr, w * dxz], axis=-1)  # (N, 3, 3, 3)
    else:
        read = w[..., None]

    def round_trip(v_nodal):
        # S+S v: the nodal field read at the particles (with its affine part for an affine
        # transfer), scattered back mass-weighted, as the step's own transfer does.
        at_nodes = g2p(lay, base, v_nodal.reshape(lay.rows, lay.cols, 2), r_signs)
        moments = jnp.sum(read[..., :, None] * at_nodes[..., None, :], axis=(1, 2))  # (N, ·, 2)
        if transfer.affine:
            gradient = _affine_from_moments(moments[:, 1], moments[:, 2], kinv)  # dv_i/dx_j
            v_p = _stencil_velocity(moments[:, 0], gradient, dxr, dxz)
        else:
            v_p = moments[:, None, None, 0]
        back = p2g(lay, base, m[..., None] * v_p, r_signs)
        return jnp.where(fixed, 0.0, back.reshape(n_nodes, 2) * inv_m[:, None])

    lumped = jnp.where(fixed, 0.0, grid[:, 1:3] * inv_m[:, None])
    if transfer.needs_support:
        # (per component, without the walls' nodes, whose velocity the walls then set)
        walls = jnp.stack([fix_r, fix_z], axis=-1)
        support = (grid[:, support_channel] > 0)[:, None] & ~walls
        near_mass = _box_sum(jnp.where(support, g_m[:, None], 0.0), lay.rows, lay.cols)
        # node n's momentum m_n v_n goes to the kept nodes k of its 3 x 3 neighbourhood in
        # proportion to their mass: δv_k = Σ_n m_n v_n / M_n over the n beside k, M_n the kept
        # mass beside n (a symmetric neighbourhood, so the sums match); a loop invariant
        share = jnp.where(near_mass > 0, g_m[:, None] / jnp.where(near_mass > 0, near_mass, 1.0),
                          0.0)

        def spread(v):
            return jnp.where(support, _box_sum(share * v, lay.rows, lay.cols), 0.0)

        start = transfer.grid_velocity(lumped, round_trip, support, spread)
    else:
        start = transfer.grid_velocity(lumped, round_trip)
    v_r = start[:, 0] + dt * grid[:, 3] * inv_m
    v_z = start[:, 1] + dt * grid[:, 4] * inv_m
    v_r = jnp.where(fix_r, 0.0, v_r)
    v_z = jnp.where(fix_z, 0.0, v_z)

    # --- contact, grid phase ---------------------------------------------------------------
    n_bins = config.outputs.pressure_bins
    node_touching = None if touching is None else grid[:, 5] * inv_m
    on_grid = contact.grid_velocity(body, v_r, v_z, active, node_r, node_z, node_touching,
                                    dynamic.friction, h)
    # Momentum the body gave the soil per unit time, axial, full circle: the resistance.
    force = jnp.zeros((), dtype)
    normal_forces, surface_r, surface_zeta = [], [], []
    if loads is not None:
        force = force + _TWO_PI * jnp.sum(loads.force[:, 1])
        normal_forces.append(_TWO_PI * loads.normal)
        surface_r.append(loads.surface_r)
        surface_zeta.append(loads.surface_zeta)
    if on_grid is not None:
        vc_r = jnp.where(fix_r, 0.0, on_grid.v_r)
        vc_z = jnp.where(fix_z, 0.0, on_grid.v_z)
        force = force + _TWO_PI * jnp.sum(g_m * (vc_z - v_z)) / dt
        normal_forces.append(_TWO_PI * g_m * on_grid.dv_n / dt)
        surface_r.append(on_grid.surface_r)
        surface_zeta.append(on_grid.surface_zeta)
    else:
        vc_r, vc_z = v_r, v_z
    if n_bins > 0:
        # Normal force of the body on each node or particle (full circle), binned by arc length.
        cat = jnp.concatenate
        pressure = bin_pressure(config.nose, n_bins, cat(normal_forces), cat(surface_r),
                                cat(surface_zeta), h)
    else:
        pressure = None

    # --- grid to particle ------------------------------------------------------------------
    fields = [vc_r, vc_z]
    signs = [-1.0, 1.0]
    if transfer.needs_start_velocity:
        fields += [start[:, 0], start[:, 1]]
        signs += [-1.0, 1.0]
    nodal = jnp.stack(fields, axis=-1).reshape(lay.rows, lay.cols, len(fields))
    g = g2p(lay, base, nodal, jnp.asarray(signs, dtype))
    # Every particle quantity read from the grid is a weighted sum over the 3 x 3 stencil:
    # form them all in ONE reduction (kernels x fields) instead of a reduction per sum.
    kernels = [w, dNr, dNz]
    if transfer.affine:
        kernels += [w * dxr, w * dxz]
    n_p = w.shape[0]
    K = jnp.stack(kernels, axis=-1).reshape(n_p, 9, -1, 1)
    sums = jnp.sum(K * g.reshape(n_p, 9, 1, -1), axis=1)  # (N, kernel, field)
    v_pic = sums[:, 0, :2]
    L = jnp.swapaxes(sums[:, 1:3, :2], 1, 2)  # L[i, j] = d v_i / d x_j
    hoop = v_pic[:, 0] / P.x[:, 0]
    v_new = transfer.particle_velocity(
        P.v, v_pic, sums[:, 0, 2:4] if transfer.needs_start_velocity else None)
    if transfer.affine:
        C_new = _affine_from_moments(sums[:, 3, :2], sums[:, 4, :2], kinv)
    else:
        C_new = P.C
    x_new = P.x + dt * v_pic
    r_max = lay.wall_radius
    z_top = lay.z_lo + shift
    z_bottom = bottom if config.grid_frame == "container" else jnp.minimum(bottom, bottom + shift)
    x_new = jnp.stack([jnp.clip(x_new[:, 0], 0.05 * lay.h_min / config.particles_per_cell, r_max),
                       jnp.clip(x_new[:, 1], z_top, z_bottom)], axis=-1)

    # --- soil update -----------------------------------------------------------------------
    tr_d = L[:, 0, 0] + L[:, 1, 1] + hoop
    if config.volumetric == "cell":
        tr_d = _cell_mean(tr_d, P.mass / P.rho, x_grid, lay, st.get("xi"))
    rho = P.rho * jnp.exp(-dt * tr_d)
    # Materialise the inputs of the soil model: without the barrier XLA fuses (and recomputes)
    # the whole gather/reduction chain into each of the Bézier Newton iterations.
    rho, L, hoop = jax.lax.optimization_barrier((rho, L, hoop))
    p_new, slope, history = params.compress(rho, P.history)
    s_new = params.deviator_update(P.s, L, hoop, dt, p=p_new)
    c = safe_sqrt(slope + 4.0 * params.G / (3.0 * rho))
    compress = tr_d < 0
    # the viscosity's length: the particle's cell (graded: its larger size)
    h_q = h if lay.radial is None else jnp.maximum(st["spacing"], h)
    q = jnp.where(compress, rho * h_q * (config.viscosity_linear * c * (-tr_d)
                                         + config.viscosity_quadratic * h_q * tr_d**2), 0.0)
    # The stability monitor: the grid's CFL number.  The explicit update integrates the
    # nodes, each with the mass and stiffness of the particles of its support (a 3 x 3-cell
    # patch), so a node's wave speed is its particles' mass-weighted rms sound speed: a few
    # particles an impact overshot toward the Hugoniot's singularity keep a relief modulus
    # several times their neighbours' without making the grid unstable
    # (benchmarks/README.md, "Particle-grid transfers").  A stress-free particle (no pressure,
    # no strength: a splash grain far below its initial density, where sqrt(4G/3rho) would
    # read km/s) carries no wave at all.  The speed is read back at the particles and added to
    # theirs: a nearly empty node's own velocity means nothing.
    carries = (p_new > 0) | (params.yield_shear_stress(p_new) > 0)
    c2 = jnp.where(carries, c**2, 0.0)
    ones = jnp.ones((1,), dtype)
    c2_nodes = p2g(lay, base, (m * c2[:, None, None])[..., None], ones)
    c_nodes = safe_sqrt(c2_nodes * inv_m.reshape(lay.rows, lay.cols, 1))
    c_grid = jnp.sum(w * g2p(lay, base, c_nodes, ones)[..., 0], axis=(1, 2))
    speed = jax.lax.stop_gradient(c_grid + safe_sqrt(jnp.sum(v_new**2, axis=-1)))
    cfl = jnp.max(speed) * dt / lay.h_min

    particles = eqx.tree_at(
        lambda t: (t.x, t.v, t.C, t.rho, t.history, t.s, t.p), P,
        (x_new, v_new, C_new, rho, history, s_new, p_new + q))
    return State(particles=particles, drive=drive.advance(state.drive, force, dt),
                 step=state.step + 1, force=force, cfl=cfl,
                 grid_mass=_TWO_PI * jnp.sum(g_m), contact_pressure=pressure)
