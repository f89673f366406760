"""``simulate``: one penetration run, a differentiable function of the soil constants, the
impact velocity and the friction coefficient; and its :class:`Result`."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import soil
from .bodies import AbstractNose
from .config import SimConfig, layout
from .mpm import Dynamic, init_state, step

__all__ = ["simulate", "Result", "UnstableRunError"]

# A run is flagged unstable when the CFL number it reached passes this.
_CFL_LIMIT = 1.0


class UnstableRunError(RuntimeError):
    """Raised by :meth:`Result.check` for a run that produced NaN or broke the CFL limit."""


class Result(eqx.Module):
    """Time series of a run, sampled every ``config.output_interval`` (n_out samples).

    Attributes:
        t: sample times (end of each output interval), s, shape (n_out,).
        force: resistance on the body (N, full circle, positive opposing penetration): the mean
            of the per-step contact force over each output interval, so nothing aliases.
        depth: tip penetration below the initial free surface at ``t``, m.
        velocity: body velocity at ``t``, m/s.
        rod_force: force at the rod gauge, N (``None``: rigid body).
        contact_pressure: contact-pressure profile (``None``: not recorded yet).
        max_cfl: largest CFL number reached over each interval.
        total_mass: soil mass on the grid at ``t`` (full circle), kg.
        soil_momentum: axial momentum of the soil at ``t`` (full circle), kg·m/s.
        has_nan: a NaN appeared by ``t`` (bool).
        unstable: NaN or CFL above 1 by ``t`` (bool).
        nose: the nose of the run (static).
        rho0: initial soil density, kg/m³.
    """

    t: Float[Array, " n_out"]
    force: Float[Array, " n_out"]
    depth: Float[Array, " n_out"]
    velocity: Float[Array, " n_out"]
    rod_force: Float[Array, " n_out"] | None
    contact_pressure: Float[Array, "n_out n_bins"] | None
    max_cfl: Float[Array, " n_out"]
    total_mass: Float[Array, " n_out"]
    soil_momentum: Float[Array, " n_out"]
    has_nan: Bool[Array, " n_out"]
    unstable: Bool[Array, " n_out"]
    rho0: Float[Array, ""]
    nose: AbstractNose = eqx.field(static=True)

    def check(self) -> "Result":
        """Return ``self``; raise :class:`UnstableRunError` if any sample is flagged unstable."""
        bad = np.asarray(self.unstable)
        if bad.any():
            first = int(np.argmax(bad.reshape(-1, bad.shape[-1]).any(axis=0)))
            raise UnstableRunError(
                f"run went unstable (NaN: {bool(np.asarray(self.has_nan).any())}, max CFL "
                f"{float(np.nanmax(np.asarray(self.max_cfl))):.3g}) from sample {first} "
                f"(t = {float(np.asarray(self.t).reshape(-1, bad.shape[-1])[0, first]):.3g} s); "
                "lower config.cfl or raise config.max_velocity / the viscosity coefficients")
        return self


def simulate(config: SimConfig, params: soil.SandParams | None = None, velocity=276.0,
             friction=0.0) -> Result:
    """Run a penetration of ``config.nose`` into the sand.

    Args:
        config: static configuration (a new one recompiles).
        params: soil constants (traced; default the paper's sand).
        velocity: impact (or constant) body speed, m/s, > 0 and <= ``config.max_velocity``.
        friction: Coulomb friction coefficient between body and soil (traced).

    Returns:
        A :class:`Result`.  ``jax.vmap`` over ``velocity`` or ``params`` and ``jax.jvp`` /
        ``jax.grad`` with respect to every field of ``params`` and ``friction`` work; reverse
        mode checkpoints one output interval at a time (memory ~ n_out states).

    Raises:
        ValueError: before anything runs, for an unusable configuration or a concrete velocity
            out of range.
    """
    params = soil.SandParams() if params is None else params
    concrete = not isinstance(velocity, jax.core.Tracer)
    config.validate(velocity if concrete else None)
    dtype = jnp.dtype(config.dtype)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)
    return _simulate(config, params, jnp.asarray(velocity, dtype), jnp.asarray(friction, dtype))


@functools.partial(jax.jit, static_argnums=0)
def _simulate(config: SimConfig, params, velocity, friction) -> Result:
    lay = layout(config)
    dynamic = Dynamic(params=params, friction=friction)
    state0 = init_state(config, params, velocity)
    drive = config.drive

    def one_step(carry, _):
        state, f_sum, cfl_max = carry
        state = step(config, dynamic, state)
        return (state, f_sum + state.force, jnp.maximum(cfl_max, state.cfl)), None

    @jax.checkpoint
    def interval(state):
        zero = jnp.zeros((), state.force.dtype)
        (state, f_sum, cfl_max), _ = jax.lax.scan(
            one_step, (state, zero, zero), None, length=lay.steps_per_output)
        return state, f_sum / lay.steps_per_output, cfl_max

    def outer(carry, _):
        state, nan_seen = carry
        state, force, cfl = interval(state)
        P = state.particles
        momentum = 2 * np.pi * jnp.sum(P.mass * P.v[:, 1])
        nan = nan_seen | jnp.isnan(force) | jnp.any(jnp.isnan(P.rho)) | jnp.any(jnp.isnan(P.x))
        out = (force, drive.position(state.drive), drive.velocity(state.drive), cfl,
               state.grid_mass, momentum, nan)
        return (state, nan), out

    _, (force, depth, vel, cfl, mass, momentum, nan) = jax.lax.scan(
        outer, (state0, jnp.zeros((), bool)), None, length=lay.n_out)
    t = jnp.arange(1, lay.n_out + 1, dtype=force.dtype) * config.output_interval
    unstable = nan | (jax.lax.cummax(cfl) > _CFL_LIMIT)
    return Result(t=t, force=force, depth=depth, velocity=vel, rod_force=None,
                  contact_pressure=None, max_cfl=cfl, total_mass=mass, soil_momentum=momentum,
                  has_nan=nan, unstable=unstable, rho0=params.rho0, nose=config.nose)
