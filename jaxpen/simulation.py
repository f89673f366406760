"""``simulate``: one penetration run, a differentiable function of the soil constants, the
impact velocity and the friction coefficient; and its :class:`Result`."""

from __future__ import annotations

import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import soil, validation
from .soil import AbstractSoil
from .bodies import AbstractNose
from .config import SimConfig, layout
from .mpm.state import Dynamic, init_state
from .mpm.step import step

__all__ = ["simulate", "Result", "UnstableRunError", "ContactPressure", "Snapshots"]

# A run is flagged unstable when the CFL number it reached passes this.
_CFL_LIMIT = 1.0


class UnstableRunError(RuntimeError):
    """Raised by :meth:`Result.check` for a run that produced NaN or broke the CFL limit."""


class ContactPressure(eqx.Module):
    """Contact-pressure profile along the body surface (``config.outputs.pressure_bins > 0``).

    Attributes:
        distance: bin centres, m, (n_bins,): arc length along the generatrix from the tip (the
            vertex, on the axis), covering the whole head and one body radius of the cylinder
            behind it (``0 .. nose.head_arc_length + nose.radius``; a flat face is
            ``0 .. R``, its cylinder ``R .. 2R``).
        area: each bin's lateral surface area over the full circle ``∫ 2π r ds``, m², (n_bins,).
        pressure: normal contact pressure, Pa, (n_out, n_bins): per output interval the mean
            over its steps of the normal contact force (normal impulse per node / dt), summed
            per bin and divided by the bin's ``area``.
        dynamic_pressure: ``ρ0 V²/2`` with the body velocity V at each sample, Pa, (n_out,).
    """

    distance: Float[Array, " n_bins"]
    area: Float[Array, " n_bins"]
    pressure: Float[Array, "n_out n_bins"]
    dynamic_pressure: Float[Array, " n_out"]

    def dimensionless(self, rho0=None, velocity=None):
        """``p / (ρ0 V²/2)`` (n_out, n_bins); by default with the run's ``ρ0`` and the body
        velocity at each sample, else with the given ``rho0`` (kg/m³) and ``velocity`` (m/s,
        scalar or per sample)."""
        if rho0 is None and velocity is None:
            q = self.dynamic_pressure
        else:
            if rho0 is None or velocity is None:
                raise ValueError("give both rho0 and velocity, or neither")
            q = 0.5 * jnp.asarray(rho0) * jnp.asarray(velocity) ** 2
            q = jnp.broadcast_to(q, self.dynamic_pressure.shape)
        return self.pressure / q[..., None]


class Snapshots(eqx.Module):
    """Particle snapshots (``config.outputs.snapshot_times``), e.g. for :func:`jaxpen.vtk.write_series`.

    Attributes:
        t: snapshot times, s, (n_snap,): the end of the output interval nearest to each
            requested time.
        r, z: particle positions, m, (n_snap, N).
        density: kg/m³, (n_snap, N).
        pressure: Pa, including the artificial viscosity, (n_snap, N).
        velocity: (v_r, v_z), m/s, (n_snap, N, 2).
        mass: per-radian particle masses (constant), kg/rad, (N,).
    """

    t: Float[Array, " n_snap"]
    r: Float[Array, "n_snap N"]
    z: Float[Array, "n_snap N"]
    density: Float[Array, "n_snap N"]
    pressure: Float[Array, "n_snap N"]
    velocity: Float[Array, "n_snap N 2"]
    mass: Float[Array, " N"]


def _snapshot_indices(config: SimConfig) -> np.ndarray:
    """Output index (sample k ends at (k + 1) · output_interval) nearest each snapshot time."""
    n_out = layout(config).n_out
    t = np.asarray(config.outputs.snapshot_times, dtype=float)
    return np.clip(np.round(t / config.output_interval).astype(int) - 1, 0, n_out - 1)


class Result(eqx.Module):
    """Time series of a run, sampled every ``config.output_interval`` (n_out samples).

    Attributes:
        t: sample times (end of each output interval), s, shape (n_out,).
        force: resistance on the body (N, full circle, positive opposing penetration): the mean
            of the per-step contact force over each output interval, so nothing aliases.
        depth: tip penetration below the initial free surface at ``t``, m.
        velocity: body velocity at ``t``, m/s.
        rod_force: axial force at the measuring rod's gauge station, N, compression positive,
            the mean over each output interval like ``force`` (``None``: rigid body).
        contact_pressure: contact-pressure profile, a :class:`ContactPressure`
            (``None``: ``config.outputs.pressure_bins == 0``).
        max_cfl: largest CFL number ``(c + |v|) dt / h_min`` reached over each interval, ``c``
            the grid's sound speed at each particle: its nodes' mass-weighted rms sound speed
            of the particles that carry stress, read back at the particle.
        total_mass: soil mass on the grid at ``t`` (full circle), kg.
        soil_momentum: axial momentum of the soil at ``t`` (full circle), kg·m/s.
        has_nan: a NaN appeared by ``t`` (bool).
        unstable: NaN or CFL above 1 by ``t`` (bool).
        nose: the nose of the run (static).
        rho0: initial soil density, kg/m³.
        snapshots: particle snapshots, a :class:`Snapshots` (``None``: no
            ``config.outputs.snapshot_times``).
        test_end: the test's end, s, for a run that records past it: ``config.duration`` for
            one that steps at its soil's own step (``config.soil_time_step``; the samples after
            it are the overrun of the static step count), ``config.travel / V`` for a
            ``travel`` run (after it the samples repeat the last); no part of the test, the
            peak force is sought before it (:func:`jaxpen.signals.peak_force`); ``None``: the
            whole record.
    """

    t: Float[Array, " n_out"]
    force: Float[Array, " n_out"]
    depth: Float[Array, " n_out"]
    velocity: Float[Array, " n_out"]
    rod_force: Float[Array, " n_out"] | None
    contact_pressure: ContactPressure | None
    max_cfl: Float[Array, " n_out"]
    total_mass: Float[Array, " n_out"]
    soil_momentum: Float[Array, " n_out"]
    has_nan: Bool[Array, " n_out"]
    unstable: Bool[Array, " n_out"]
    rho0: Float[Array, ""]
    nose: AbstractNose = eqx.field(static=True)
    snapshots: Snapshots | None = None
    test_end: Float[Array, ""] | None = None

    def check(self, params: AbstractSoil | None = None) -> "Result":
        """Return ``self``; raise :class:`UnstableRunError` if any sample is flagged unstable.

        The message names the most likely cause from what the run saw
        (:func:`jaxpen.validation.diagnose_instability`): a CFL number above 1 before the first
        NaN (the time step), or a NaN at a low CFL number (the input); ``params``, the run's
        soil constants, lets it name a non-finite or non-monotone soil exactly.
        """
        if np.asarray(self.unstable).any():
            raise UnstableRunError(validation.diagnose_instability(self, params, _CFL_LIMIT))
        return self


def simulate(config: SimConfig, params: AbstractSoil | None = None, velocity=276.0,
             friction=0.0, progress=False, run_time_checks=True) -> Result:
    """Run a penetration of ``config.nose`` into the sand.

    Args:
        config: static configuration (a new one recompiles).
        params: the soil model with its constants (traced), any
            :class:`~jaxpen.soil.AbstractSoil`; default the paper's sand.
        velocity: impact (or constant) body speed, m/s, in ``validation.VELOCITY_RANGE``,
            <= ``config.max_velocity`` and crossing half a cell within ``config.duration``.
        friction: Coulomb friction coefficient between body and soil (traced), in
            ``[0, validation.FRICTION_MAX]``.
        progress: ``True``: show a tqdm bar over the output samples; or a meter of your own,
            any object with tqdm's ``n`` (samples done) and ``update(k)`` (``k`` more done),
            of total ``layout(config).n_out``; ``False`` (default): none.  A host callback per
            output interval ticks it; the result is then computed before ``simulate``
            returns.
        run_time_checks: ``False``: a traced velocity or friction gets no run-time range
            check (``equinox.error_if`` is a host callback, and JAX's persistent compilation
            cache cannot store a program that has one): for a program whose caller checks
            them before each run (``SimConfig.validate(velocity)``,
            :func:`jaxpen.validation.check_friction`).  Concrete ones are checked either way.

    Returns:
        A :class:`Result`.  ``jax.vmap`` over ``velocity`` or ``params`` and ``jax.jvp`` /
        ``jax.grad`` with respect to every field of ``params`` and ``friction`` work; reverse
        mode checkpoints one output interval at a time (memory ~ n_out states).

    Raises:
        ValueError: before anything runs, for an unusable configuration, a concrete velocity
            or friction out of range, or soil constants too stiff for the time step
            (:func:`jaxpen.validation.check_run`).  A traced velocity or friction out of range
            (inside ``jit`` / ``vmap``) raises at run time through ``equinox.error_if``.
    """
    params = soil.SandParams() if params is None else params
    velocity, friction = validation.check_run(config, params, velocity, friction,
                                              run_time=run_time_checks)
    dtype = jnp.dtype(config.dtype)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)
    args = (config, params, jnp.asarray(velocity, dtype), jnp.asarray(friction, dtype))
    if progress is False or progress is None:
        return _simulate(*args, jnp.zeros((), jnp.int32), False)
    n_out = layout(config).n_out
    own = progress is True
    if own:
        from tqdm.auto import tqdm
        meter = tqdm(total=n_out, desc="simulate", unit="µs",
                     unit_scale=config.output_interval * 1e6, leave=False)
    else:
        meter = progress
    # The meter is looked up by a traced ticket (the callback is fixed at compile time, the
    # meter is not): a new meter never recompiles, and concurrent runs tick their own.
    ticket = next(_TICKETS)
    _METERS[ticket] = meter
    try:
        return jax.block_until_ready(_simulate(*args, jnp.asarray(ticket, jnp.int32), True))
    finally:
        del _METERS[ticket]
        if own:
            meter.close()


def simulate_sweep(config: SimConfig, params: AbstractSoil | None = None, velocities=(276.0,),
                   friction=0.0) -> Result:
    """:func:`simulate` at each of a concrete set of velocities, vmapped in one program.

    The velocities (m/s, a 1D array or sequence, as for :func:`simulate`) and ``friction``
    are checked here, before anything is traced, so the compiled program carries no run-time
    check: ``equinox.error_if`` is a host callback, and JAX's persistent compilation cache
    cannot store a program that has one.  ``params`` may be traced (``jit``, ``grad`` or
    ``jacfwd`` over the constants).

    Returns:
        A :class:`Result` whose fields gain a leading axis of ``len(velocities)``.

    Raises:
        ValueError: as :func:`simulate`, for any of the velocities.
    """
    params = soil.SandParams() if params is None else params
    velocities = np.atleast_1d(np.asarray(velocities, dtype=float))
    if velocities.ndim != 1 or validation._is_traced(friction):
        raise ValueError("simulate_sweep takes a concrete 1D array of velocities and a concrete "
                         "friction; for traced ones vmap simulate itself")
    validation.check_run(config, params, velocities, friction)
    dtype = jnp.dtype(config.dtype)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)
    ticket = jnp.zeros((), jnp.int32)
    return jax.vmap(lambda v: _simulate(config, params, v, jnp.asarray(friction, dtype), ticket,
                                        False))(jnp.asarray(velocities, dtype))


def time_step(config: SimConfig, params: AbstractSoil, velocity=None) -> Array:
    """The step a run takes, s (a traced scalar of ``config.dtype``): ``layout(config).dt``,
    or with ``config.soil_time_step`` ``cfl · h / (c + max_velocity)`` for the wave speed ``c``
    of ``params`` themselves (:func:`jaxpen.analytic.wave_speed`), continuous and
    differentiable in the constants.  The latter is at least the layout's step when
    ``config.wave_speed`` bounds ``c`` (checked before a concrete run), so the run's
    ``layout(config)`` step count then covers at least ``config.duration``.  A ``travel``
    configuration steps at its run's own ``velocity`` (m/s) instead of ``max_velocity``: ``c``
    then that velocity's, the soil's own with ``soil_time_step``
    (:func:`jaxpen.config.nominal_step` otherwise)."""
    from .config import cfl_time_step, nominal_step, steps_per_run
    from .reference.analytic import wave_speed
    dtype = jnp.dtype(config.dtype)
    if not steps_per_run(config):
        return jnp.asarray(layout(config).dt, dtype)
    if config.travel is None:
        c = wave_speed(jnp.asarray(config.max_velocity, dtype), params)
        return cfl_time_step(config, c).astype(dtype)
    if velocity is None:
        raise ValueError("a travel configuration steps at its run's velocity: give it")
    v = jnp.asarray(velocity, dtype)
    if not config.soil_time_step:
        return nominal_step(config, v).astype(dtype)
    return cfl_time_step(config, wave_speed(v, params), v).astype(dtype)


_METERS: dict = {}
_TICKETS = itertools.count(1)


def _progress_tick(ticket, k):
    # Under vmap the callback runs once per batch member: advance to the furthest sample seen.
    meter = _METERS.get(int(np.max(np.asarray(ticket))))
    if meter is not None:
        done = int(np.max(np.asarray(k))) + 1
        if done > meter.n:
            meter.update(done - meter.n)


def _travel_run(config, dynamic, state0, velocity, gauge, momentum_of, nan_in, snaps0,
                take_snapshots, ticket, progress):
    """The record of a ``travel`` run (:attr:`SimConfig.travel`), as :func:`_simulate`'s.

    It steps in blocks of :data:`~jaxpen.config.TRAVEL_BLOCK` to its test's end ``travel / V``
    and skips every block after it at once (a conditional per step would copy the state at
    every step); its steps' forces are then averaged into samples of
    :func:`~jaxpen.config.sample_steps` steps each, and the samples after the end repeat the
    last one.  Returns the per-sample ``(force, depth, velocity, max_cfl, grid mass, soil
    momentum, has_nan, rod force, contact pressure)``, the snapshots, the sample spacing (s)
    and the test's end (s).
    """
    from .config import TRAVEL_BLOCK, sample_steps
    lay = layout(config)
    drive = config.drive
    n_bins = config.outputs.pressure_bins
    snap_idx = _snapshot_indices(config)
    per_sample = sample_steps(config, velocity)
    test_end = config.travel / velocity
    samples = jnp.clip(jnp.ceil(test_end / (per_sample * dynamic.dt)), 1,
                       lay.n_out).astype(jnp.int32)
    # at most lay.n_steps (config._travel_sampling); the last block's steps after it are taken
    # and their records dropped: they are no part of the test
    n_steps = samples * per_sample
    # the step that closes each snapshot's sample (a sample past the end: the last step)
    snap_steps = jnp.minimum((jnp.asarray(snap_idx) + 1) * per_sample, n_steps) - 1

    def record(state, nan):
        return (state.force, gauge(state), state.cfl,
                state.contact_pressure if n_bins else None, drive.position(state.drive),
                drive.velocity(state.drive), state.grid_mass, momentum_of(state), nan)

    def one_step(carry, i):
        state, nan, snaps = carry
        state = step(config, dynamic, state)
        nan = nan | nan_in(state, state.force)
        if len(snap_idx):
            snaps = take_snapshots(snaps, state, i == snap_steps)
        return (state, nan, snaps), record(state, nan)

    @jax.checkpoint
    def block(carry, first):
        def run(carry):
            return jax.lax.scan(one_step, carry, first + jnp.arange(TRAVEL_BLOCK))

        def hold(carry):  # past the test's end: no step taken, the record dropped below
            out = record(carry[0], carry[1])
            return carry, jax.tree_util.tree_map(
                lambda x: jnp.broadcast_to(x, (TRAVEL_BLOCK,) + jnp.shape(x)), out)
        carry, out = jax.lax.cond(first < n_steps, run, hold, carry)
        if progress:
            done = jnp.where(first + TRAVEL_BLOCK >= n_steps, lay.n_out,
                             (first + TRAVEL_BLOCK) // per_sample)
            jax.debug.callback(_progress_tick, ticket, done - 1)
        return carry, out

    (_, _, snaps), steps = jax.lax.scan(block, (state0, jnp.zeros((), bool), snaps0),
                                        jnp.arange(0, lay.n_steps, TRAVEL_BLOCK))
    steps = jax.tree_util.tree_map(lambda x: x.reshape((lay.n_steps,) + x.shape[2:]), steps)
    force, rod, cfl, pressure, depth, vel, mass, momentum, nan = steps
    i = jnp.arange(lay.n_steps)
    sample = jnp.where(i < n_steps, i // per_sample, lay.n_out)  # (lay.n_out: dropped)
    held = jnp.minimum(jnp.arange(lay.n_out), samples - 1)  # past the end: the last sample
    end = (held + 1) * per_sample - 1  # each sample's last step

    def mean(x):
        total = jax.ops.segment_sum(x, sample, lay.n_out + 1)[:lay.n_out]
        return (total / per_sample.astype(x.dtype))[held]

    cfl = jax.ops.segment_max(cfl, sample, lay.n_out + 1)[:lay.n_out][held]
    return (mean(force), depth[end], vel[end], cfl, mass[end], momentum[end], nan[end],
            mean(rod), mean(pressure) if n_bins else None, snaps, per_sample * dynamic.dt,
            test_end)


@functools.partial(jax.jit, static_argnums=(0, 5))
def _simulate(config: SimConfig, params, velocity, friction, ticket, progress=False) -> Result:
    lay = layout(config)
    dt = time_step(config, params, velocity)
    dynamic = Dynamic(params=params, friction=friction, dt=dt)
    state0 = init_state(config, params, velocity)
    drive = config.drive

    has_rod = drive.rod_force(state0.drive) is not None
    n_bins = config.outputs.pressure_bins
    snap_idx = _snapshot_indices(config)
    n_snap = len(snap_idx)
    def gauge(state):
        return drive.rod_force(state.drive) if has_rod else jnp.zeros((), state.force.dtype)

    def particle_fields(P):
        return (P.x[:, 0], P.x[:, 1], P.rho, P.p, P.v)

    def momentum_of(state):
        P = state.particles
        return 2 * np.pi * jnp.sum(P.mass * P.v[:, 1])

    def nan_in(state, force):
        P = state.particles
        return jnp.isnan(force) | jnp.any(jnp.isnan(P.rho)) | jnp.any(jnp.isnan(P.x))

    snaps0 = (tuple(jnp.zeros((n_snap,) + a.shape, a.dtype)
                    for a in particle_fields(state0.particles)) if n_snap else None)

    def take_snapshots(snaps, state, hit):
        return tuple(jnp.where(hit.reshape((n_snap,) + (1,) * a.ndim), a[None], buf)
                     for a, buf in zip(particle_fields(state.particles), snaps))

    if config.travel is None:
        test_end = config.duration if config.soil_time_step else None
        spacing = lay.steps_per_output * dt  # the output interval, s (config's, or the soil's)

        def one_step(carry, _):
            state, f_sum, rod_sum, cfl_max, p_sum = carry
            state = step(config, dynamic, state)
            if n_bins:
                p_sum = p_sum + state.contact_pressure
            return (state, f_sum + state.force, rod_sum + gauge(state),
                    jnp.maximum(cfl_max, state.cfl), p_sum), None

        @jax.checkpoint
        def interval(state):
            zero = jnp.zeros((), state.force.dtype)
            p0 = jnp.zeros((n_bins,), state.force.dtype) if n_bins else None
            (state, f_sum, rod_sum, cfl_max, p_sum), _ = jax.lax.scan(
                one_step, (state, zero, zero, zero, p0), None, length=lay.steps_per_output)
            n = lay.steps_per_output
            return state, f_sum / n, rod_sum / n, cfl_max, (p_sum / n if n_bins else None)

        def outer(carry, k):
            state, nan_seen, snaps = carry
            state, force, rod, cfl, pressure = interval(state)
            if progress:
                jax.debug.callback(_progress_tick, ticket, k)
            nan = nan_seen | nan_in(state, force)
            if n_snap:
                snaps = take_snapshots(snaps, state, k == jnp.asarray(snap_idx))
            out = (force, drive.position(state.drive), drive.velocity(state.drive), cfl,
                   state.grid_mass, momentum_of(state), nan, rod, pressure)
            return (state, nan, snaps), out

        (_, _, snaps), (force, depth, vel, cfl, mass, momentum, nan, rod_force, pressure) = \
            jax.lax.scan(outer, (state0, jnp.zeros((), bool), snaps0), jnp.arange(lay.n_out),
                         length=lay.n_out)
    else:
        (force, depth, vel, cfl, mass, momentum, nan, rod_force, pressure, snaps, spacing,
         test_end) = _travel_run(config, dynamic, state0, velocity, gauge, momentum_of, nan_in,
                                 snaps0, take_snapshots, ticket, progress)
    t = jnp.arange(1, lay.n_out + 1, dtype=force.dtype) * spacing
    unstable = nan | (jax.lax.cummax(cfl) > _CFL_LIMIT)
    contact_pressure = None
    if n_bins:
        from .mpm.contact import pressure_bins
        centres, _, area = pressure_bins(config.nose, n_bins)
        contact_pressure = ContactPressure(
            distance=jnp.asarray(centres, force.dtype), area=jnp.asarray(area, force.dtype),
            pressure=pressure, dynamic_pressure=0.5 * params.rho0 * vel**2)
    snapshots = None
    if n_snap:
        r, z, rho, p, v = snaps
        snapshots = Snapshots(t=jnp.asarray(snap_idx + 1, force.dtype) * spacing,
                              r=r, z=z, density=rho, pressure=p, velocity=v,
                              mass=state0.particles.mass)
    return Result(t=t, force=force, depth=depth, velocity=vel, rod_force=rod_force if has_rod else None,
                  contact_pressure=contact_pressure, max_cfl=cfl, total_mass=mass,
                  soil_momentum=momentum, has_nan=nan, unstable=unstable, rho0=params.rho0,
                  nose=config.nose, snapshots=snapshots,
                  test_end=None if test_end is None else jnp.asarray(test_end, force.dtype))
