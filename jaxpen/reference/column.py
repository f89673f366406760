"""1D explicit Lagrangian column in uniaxial strain (docs/design.md, "The 1D verification column"): a piston driven into sand.

A staggered von Neumann–Richtmyer scheme: node positions and velocities (leapfrog, velocities at
half steps), cell-centred soil state (density, the soil model's history, deviator).  The soil
model is any :class:`~jaxpen.soil.AbstractSoil` (default Grigoryan's sand): pressure on
the loading / relief branch from its history (``compress``), the Jaumann deviator update (no
spin in 1D) and radial return onto its strength (``deviator_update``).  Shocks are captured with a linear + quadratic artificial bulk viscosity
acting on compression only.

Geometries (``geometry=``):

* ``"planar"``: motion along z, uniaxial strain; the deviator has ``s_zz`` and
  ``s_rr = s_thth = -s_zz / 2``.  Masses and momenta per unit area.
* ``"cylindrical"``: radial motion, plane strain along the axis; the piston is an expanding
  cylindrical cavity of initial radius ``inner_radius``.  Per radian and unit length.
* ``"spherical"``: radial motion; both hoop components equal (the ``s_zz`` slot of the deviator
  holds the second hoop component ``s_phiphi``).  Per steradian.

Time step: fixed, ``dt = cfl * dx / c_max`` with ``c_max`` a static estimate (the soil model's
default constants at the largest piston speed ``max_velocity``; see :func:`time_step`), so that ``dt`` and the step count
never depend on traced values and jit / vmap / jvp / finite differences all see the same scheme.
The largest Courant number actually met is returned (``ColumnResult.max_courant``) and a warning
is raised when a concrete run breaks CFL.

No ``jax.grad`` inside the step: the soil model's slopes are closed form.
"""

from __future__ import annotations

import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import is_traced, safe_sqrt
from ..soil import AbstractSoil, SandParams

__all__ = ["ColumnConfig", "ColumnResult", "piston", "time_step", "front_position",
           "plateau_mean"]

_GEOMETRY_POWER = {"planar": 0, "cylindrical": 1, "spherical": 2}


class ColumnConfig(eqx.Module):
    """Static settings of a column run (Python numbers only: they fix shapes and step counts).

    Attributes:
        cells: number of cells.
        length: initial length of the column, m.
        steps: number of time steps.
        dt: time step, s.
        geometry: ``"planar"``, ``"cylindrical"`` or ``"spherical"``.
        inner_radius: initial radius of the piston (cavity) for curved geometries, m.
        linear_viscosity: ``c_l`` of ``Q = rho (c_q du² + c_l c |du|)`` (compression only).
        quadratic_viscosity: ``c_q`` of the same.
        snapshots: number of profile snapshots (their steps are a traced input, so runs that
            differ only in snapshot or velocity-change times share one compilation).
    """

    cells: int = eqx.field(static=True)
    length: float = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    geometry: str = eqx.field(static=True)
    inner_radius: float = eqx.field(static=True)
    linear_viscosity: float = eqx.field(static=True)
    quadratic_viscosity: float = eqx.field(static=True)
    snapshots: int = eqx.field(static=True)


class ColumnResult(eqx.Module):
    """Output of :func:`piston`.

    Attributes:
        t: time of each step, s, shape ``(steps,)``.
        face_stress: compressive axial (radial) stress on the piston face, Pa, ``(steps,)``: the
            stress of the first cell, viscosity included, that acts during each step.
        impulse: cumulative piston impulse ``sum dt * face_stress`` after each step, Pa·s
            (per unit area / radian / steradian times ``r_piston^k``), ``(steps,)``.
        snapshot_times: times of the profile snapshots, s, ``(S,)``.
        positions: cell-centre positions at the snapshots, m, ``(S, cells)``.
        density: cell densities at the snapshots, kg/m³, ``(S, cells)``.
        stress: compressive axial (radial) stress incl. viscosity, Pa, ``(S, cells)``.
        velocity: node velocities (half step after the snapshot time), m/s, ``(S, cells + 1)``.
        mass: total mass ``sum rho V`` at the snapshots, kg (per unit area / radian /
            steradian), ``(S,)``.
        initial_mass: the same at t = 0, scalar.
        momentum: momentum of the free nodes (all but the piston and far-wall nodes) at the
            snapshots, kg m/s per unit area (planar), ``(S,)``.
        snapshot_impulse: ``impulse`` at the snapshot steps, ``(S,)``.
        max_courant: largest ``c dt / dx`` met (elastic wave speed plus viscous part).
        dt: the time step, s.
    """

    t: Float[Array, " steps"]
    face_stress: Float[Array, " steps"]
    impulse: Float[Array, " steps"]
    snapshot_times: Float[Array, " S"]
    positions: Float[Array, "S cells"]
    density: Float[Array, "S cells"]
    stress: Float[Array, "S cells"]
    velocity: Float[Array, "S nodes"]
    mass: Float[Array, " S"]
    initial_mass: Float[Array, ""]
    momentum: Float[Array, " S"]
    snapshot_impulse: Float[Array, " S"]
    max_courant: Float[Array, ""]
    dt: float = eqx.field(static=True)


class _State(eqx.Module):
    x: Array        # node positions (N+1,)
    v: Array        # node velocities at the previous half step (N+1,)
    s: Array        # deviators (N, 4)
    history: object  # the soil model's history variables (a pytree), leading axis N
    t_axial: Array  # total axial / radial stress, tension positive (N,)
    t_hoop: Array   # total hoop stress, tension positive (N,)
    impulse: Array  # ()
    courant: Array  # ()


# ----------------------------------------------------------------------------------------------
# Static time step
# ----------------------------------------------------------------------------------------------

def time_step(dx: float, *, cfl: float = 0.5, max_velocity: float = 500.0,
              max_wave_speed: float | None = None, linear_viscosity: float = 1.0,
              quadratic_viscosity: float = 2.0, model: type = SandParams) -> float:
    """Fixed time step (s) for cells of size ``dx`` (m).

    ``dt = cfl * dx / (c (1 + c_l) + 2 c_q U_max)``: the elastic speed ``c`` (``max_wave_speed``,
    default :func:`jaxpen.analytic.default_max_wave_speed` of the soil ``model``'s default
    constants at ``max_velocity``) plus the usual von Neumann–Richtmyer allowance for the
    viscous terms, with ``|du| <= U_max`` across a cell.  The default never depends on the
    constants of a run, so finite differences in them see one scheme.
    """
    if max_wave_speed is None:
        from .analytic import default_max_wave_speed  # analytic is not needed otherwise
        c = default_max_wave_speed(float(max_velocity), model)
    else:
        c = float(max_wave_speed)
    return cfl * dx / (c * (1.0 + linear_viscosity) + 2.0 * quadratic_viscosity * max_velocity)


# ----------------------------------------------------------------------------------------------
# The step
# ----------------------------------------------------------------------------------------------

def _volumes(x, k):
    """Cell volumes from node positions: per unit area (k=0), radian (1), steradian (2)."""
    if k == 0:
        return x[1:] - x[:-1]
    return (x[1:] ** (k + 1) - x[:-1] ** (k + 1)) / (k + 1)


def _nodal_forces(x, t_axial, t_hoop, k):
    """Internal force on each node (N+1,) from cell stresses (tension positive).

    Planar: ``f_i = T_i - T_{i-1}``.  Curved: ``rho a = d(sigma_rr)/dr + k (sigma_rr -
    sigma_hoop) / r`` integrated over each half cell, ``f_i = r_i^k (T_i - T_{i-1}) +
    sum_halves k r_c^(k-1) (dr_c / 2) (T_rr - T_hoop)_c`` (zero for a hydrostatic state).
    """
    pad = jnp.zeros((1,), t_axial.dtype)
    right = jnp.concatenate([t_axial, pad])   # stress of the cell to the right of node i
    left = jnp.concatenate([pad, t_axial])    # ... to the left
    if k == 0:
        return right - left
    rc = 0.5 * (x[1:] + x[:-1])
    half = 0.5 * (x[1:] - x[:-1]) * k * rc ** (k - 1) * (t_axial - t_hoop)
    return x**k * (right - left) + jnp.concatenate([half, pad]) + jnp.concatenate([pad, half])


def _cell_update(cfg: ColumnConfig, params: AbstractSoil, x_old, x_new, s, history, mass):
    """Soil update of every cell over one step: density, history, deviator, viscosity."""
    k = _GEOMETRY_POWER[cfg.geometry]
    vol_old, vol_new = _volumes(x_old, k), _volumes(x_new, k)
    rho = mass / vol_new
    p, slope, history = params.compress(rho, history)

    # logarithmic strain increments (exact for a constant rate over the step): in planar
    # geometry d ln(width) = -d ln(rho), so s_zz follows dq = (4/3) G d ln(rho) exactly, as in
    # the analytic path of jaxpen.analytic.uniaxial_deviator.
    width_old, width_new = x_old[1:] - x_old[:-1], x_new[1:] - x_new[:-1]
    d_axial = jnp.log(width_new / width_old)
    zero = jnp.zeros_like(d_axial)
    if k == 0:
        d_rr, d_zz, d_tt = zero, d_axial, zero
    else:
        rc_old, rc_new = 0.5 * (x_old[1:] + x_old[:-1]), 0.5 * (x_new[1:] + x_new[:-1])
        d_hoop = jnp.log(rc_new / rc_old)
        d_rr, d_tt = d_axial, d_hoop
        d_zz = d_hoop if k == 2 else zero
    grad = jnp.stack([jnp.stack([d_rr, zero], -1), jnp.stack([zero, d_zz], -1)], -2)
    # dt = 1 with increments in place of rates: the update is linear in dt * D (no spin).
    s = params.deviator_update(s, grad, d_tt, 1.0, p=p)

    # artificial bulk viscosity on compression only: du = width * d ln(V) / dt
    dlnv = jnp.log(vol_new / vol_old)
    du = width_new * dlnv / cfg.dt
    comp = du < 0
    c_bulk = safe_sqrt(slope)
    q_visc = jnp.where(comp, rho * (cfg.quadratic_viscosity * du**2
                                    + cfg.linear_viscosity * c_bulk * jnp.abs(du)), 0.0)

    axial = 1 if k == 0 else 0
    t_axial = -(p + q_visc) + s[:, axial]
    t_hoop = -(p + q_visc) + s[:, 2]
    # Courant number: elastic (bulk + shear) speed plus the viscous allowance
    c_el = safe_sqrt(jnp.maximum(slope, 0.0) + 4.0 * params.G / (3.0 * rho))
    c_eff = c_el * (1.0 + cfg.linear_viscosity) + 2.0 * cfg.quadratic_viscosity * jnp.abs(du)
    courant = jnp.max(c_eff * cfg.dt / width_new)
    return s, history, t_axial, t_hoop, rho, courant


def _step(cfg: ColumnConfig, params, node_mass, cell_mass, u_now, state: _State):
    k = _GEOMETRY_POWER[cfg.geometry]
    f = _nodal_forces(state.x, state.t_axial, state.t_hoop, k)
    v = state.v + cfg.dt * f / node_mass
    v = v.at[0].set(u_now).at[-1].set(0.0)  # piston; rigid far wall
    face = -state.t_axial[0]
    x_new = state.x + cfg.dt * v
    s, history, t_axial, t_hoop, _, courant = _cell_update(
        cfg, params, state.x, x_new, state.s, state.history, cell_mass)
    impulse = state.impulse + cfg.dt * face * state.x[0] ** k
    new = _State(x=x_new, v=v, s=s, history=history, t_axial=t_axial, t_hoop=t_hoop,
                 impulse=impulse, courant=jnp.maximum(state.courant, courant))
    return new, face


def _snapshot(cfg, state, cell_mass):
    k = _GEOMETRY_POWER[cfg.geometry]
    rho = cell_mass / _volumes(state.x, k)
    node_mass = _node_masses(cell_mass)
    return dict(positions=0.5 * (state.x[1:] + state.x[:-1]), density=rho,
                stress=-state.t_axial, velocity=state.v,
                mass=jnp.sum(rho * _volumes(state.x, k)),
                momentum=jnp.sum(node_mass[1:-1] * state.v[1:-1]), impulse=state.impulse)


def _node_masses(cell_mass):
    pad = jnp.zeros((1,), cell_mass.dtype)
    return 0.5 * (jnp.concatenate([cell_mass, pad]) + jnp.concatenate([pad, cell_mass]))


@eqx.filter_jit
def _run(cfg: ColumnConfig, velocity, velocity_after, change_step, snapshot_steps,
         params: AbstractSoil):
    k = _GEOMETRY_POWER[cfg.geometry]
    dtype = jnp.result_type(float)
    r0 = cfg.inner_radius if k else 0.0
    x0 = r0 + jnp.linspace(0.0, cfg.length, cfg.cells + 1, dtype=dtype)
    cell_mass = params.rho0 * _volumes(x0, k)
    node_mass = _node_masses(cell_mass)
    # the end nodes have prescribed velocities; give them unit mass to avoid 0/0
    node_mass_safe = node_mass.at[0].set(1.0).at[-1].set(1.0)
    velocity = jnp.asarray(velocity, dtype)
    velocity_after = jnp.asarray(velocity_after, dtype)
    v0 = jnp.zeros_like(x0).at[0].set(velocity)
    zeros = jnp.zeros((cfg.cells,), dtype)
    state = _State(x=x0, v=v0, s=jnp.zeros((cfg.cells, 4), dtype),
                   history=params.initial_history(jnp.full((cfg.cells,), params.rho0, dtype) + zeros),
                   t_axial=zeros, t_hoop=zeros, impulse=jnp.zeros((), dtype),
                   courant=jnp.zeros((), dtype))
    initial_mass = jnp.sum(cell_mass)

    snaps = snapshot_steps
    template = _snapshot(cfg, state, cell_mass)
    buffers = jax.tree_util.tree_map(
        lambda a: jnp.zeros((cfg.snapshots,) + a.shape, a.dtype), template)

    def body(carry, n):
        state, buffers = carry
        u_now = jnp.where(n >= change_step, velocity_after, velocity)
        state, face = _step(cfg, params, node_mass_safe, cell_mass, u_now, state)
        hit = snaps == n  # this step's end is a snapshot (a few compares per step)
        snap = _snapshot(cfg, state, cell_mass)
        buffers = jax.tree_util.tree_map(
            lambda buf, new: jnp.where(hit.reshape((-1,) + (1,) * new.ndim), new[None], buf),
            buffers, snap)
        return (state, buffers), (face, state.impulse)

    (state, buffers), (face, impulse) = jax.lax.scan(body, (state, buffers),
                                                     jnp.arange(cfg.steps))
    t = jnp.arange(cfg.steps, dtype=dtype) * cfg.dt
    snap_t = (snapshot_steps.astype(dtype) + 1.0) * cfg.dt
    return ColumnResult(t=t, face_stress=face, impulse=impulse, snapshot_times=snap_t,
                        positions=buffers["positions"], density=buffers["density"],
                        stress=buffers["stress"], velocity=buffers["velocity"],
                        mass=buffers["mass"], initial_mass=initial_mass,
                        momentum=buffers["momentum"], snapshot_impulse=buffers["impulse"],
                        max_courant=state.courant, dt=cfg.dt)


def piston(velocity: ArrayLike, params: AbstractSoil | None = None, *, cells: int = 200,
           length: float = 0.1, duration: float = 50e-6, geometry: str = "planar",
           inner_radius: float = 0.01, cfl: float = 0.5, max_velocity: float = 500.0,
           max_wave_speed: float | None = None, linear_viscosity: float = 1.0,
           quadratic_viscosity: float = 2.0, snapshot_times: tuple[float, ...] | None = None,
           change_time: float | None = None, velocity_after: ArrayLike = 0.0) -> ColumnResult:
    """Drive a piston at constant ``velocity`` into a column of sand at rest.

    Args:
        velocity: piston speed ``U``, m/s (> 0 into the sand), scalar; may be traced
            (jit / vmap / jvp).
        params: the soil model with its constants (default sand if ``None``); may be traced.
        cells: number of cells (static).
        length: column length, m (static).  The far end is a rigid wall: keep ``duration`` short
            enough that no wave reaches it.
        duration: simulated time, s (static); ``steps = ceil(duration / dt)``.
        geometry: ``"planar"`` (uniaxial strain), ``"cylindrical"`` or ``"spherical"``
            (expanding cavity of initial radius ``inner_radius``, m).
        cfl: Courant safety factor of :func:`time_step`.
        max_velocity, max_wave_speed: the largest piston speed the static time step allows
            for, m/s; an override of its wave-speed estimate, m/s (:func:`time_step`).
        linear_viscosity, quadratic_viscosity: ``c_l``, ``c_q`` of the bulk viscosity
            ``Q = rho (c_q du² + c_l c |du|)`` on compressing cells (``du`` the velocity jump,
            ``c`` the bulk sound speed).  ``c_l`` = 1 is larger than usual on purpose: the
            history latches any density overshoot behind the shock, which would leave the
            plateau on a relief line below the exact stress (docs/design.md).
        snapshot_times: times (s) of the profile snapshots; default 4 up to ``duration``.
        change_time, velocity_after: from ``change_time`` (s) on, the piston moves at
            ``velocity_after`` (m/s), e.g. to send a relief wave.

    Returns:
        :class:`ColumnResult`.  Warns (``RuntimeWarning``) when a concrete run broke CFL.
    """
    if geometry not in _GEOMETRY_POWER:
        raise ValueError(f'geometry must be one of {tuple(_GEOMETRY_POWER)} (got "{geometry}")')
    if not isinstance(cells, (int, np.integer)) or cells < 2:
        raise ValueError(f"cells must be a Python int >= 2 (got {cells!r}): it fixes shapes")
    if not (length > 0 and duration > 0 and inner_radius > 0):
        raise ValueError("length, duration and inner_radius must be > 0 (m, s, m)")
    params = SandParams() if params is None else params
    if not is_traced(velocity):
        u = np.asarray(velocity)
        if u.ndim:
            raise ValueError("velocity must be a scalar (vmap piston for a sweep)")
        if not u > 0:
            raise ValueError(f"velocity must be > 0 m/s into the sand (got {float(u):g})")
        if float(u) > max_velocity:
            raise ValueError(f"velocity {float(u):g} m/s exceeds max_velocity = {max_velocity:g} "
                             "m/s used for the time step; raise max_velocity")
    dx = float(length) / int(cells)
    dt = time_step(dx, cfl=cfl, max_velocity=max_velocity, max_wave_speed=max_wave_speed,
                   linear_viscosity=linear_viscosity, quadratic_viscosity=quadratic_viscosity,
                   model=type(params))
    steps = int(math.ceil(duration / dt))
    if snapshot_times is None:
        snapshot_times = tuple(duration * f for f in (0.25, 0.5, 0.75, 1.0))
    snap_steps = tuple(int(min(max(round(ts / dt) - 1, 0), steps - 1)) for ts in snapshot_times)
    change_step = steps + 1 if change_time is None else int(round(change_time / dt))
    cfg = ColumnConfig(cells=int(cells), length=float(length), steps=steps, dt=float(dt),
                       geometry=geometry, inner_radius=float(inner_radius),
                       linear_viscosity=float(linear_viscosity),
                       quadratic_viscosity=float(quadratic_viscosity),
                       snapshots=len(snap_steps))
    dtype = jnp.result_type(float)
    # arrays, not Python floats: filter_jit would treat a float as static and recompile
    result = _run(cfg, jnp.asarray(velocity, dtype), jnp.asarray(velocity_after, dtype),
                  jnp.asarray(change_step), jnp.asarray(snap_steps), params)
    if not is_traced(result.max_courant):
        cmax = float(result.max_courant)
        if not cmax <= 1.0:
            warnings.warn(f"column run broke CFL (Courant number {cmax:.2f} > 1): raise "
                          "max_velocity or max_wave_speed, or lower cfl", RuntimeWarning,
                          stacklevel=2)
    return result


# ----------------------------------------------------------------------------------------------
# Post-processing
# ----------------------------------------------------------------------------------------------

def front_position(positions: ArrayLike, values: ArrayLike, level: ArrayLike) -> Array:
    """Position (m) of the leading crossing of ``level`` in a profile, by linear interpolation:
    the last cell (largest position) with ``values >= level`` and its right neighbour.

    Args:
        positions: cell positions, increasing, ``(..., cells)``.
        values: profile (e.g. density), ``(..., cells)``; ``values >= level`` behind the front.
        level: crossing level (same units as ``values``).
    """
    x = jnp.asarray(positions)
    f = jnp.asarray(values) - level
    n = x.shape[-1]
    above = f >= 0
    idx = jnp.arange(n)
    i = jnp.max(jnp.where(above, idx, 0), axis=-1)
    i = jnp.minimum(i, n - 2)
    take = lambda a, j: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]  # noqa: E731
    x0, x1, f0, f1 = take(x, i), take(x, i + 1), take(f, i), take(f, i + 1)
    denom = jnp.where(f0 != f1, f0 - f1, 1.0)
    return x0 + (x1 - x0) * f0 / denom


def plateau_mean(result: ColumnResult, start: float, stop: float | None = None) -> Array:
    """Mean piston-face stress (Pa) over ``start <= t < stop`` (s; default to the end)."""
    t = result.t
    stop = jnp.inf if stop is None else stop
    w = ((t >= start) & (t < stop)).astype(result.face_stress.dtype)
    return jnp.sum(w * result.face_stress, axis=-1) / jnp.sum(w, axis=-1)
