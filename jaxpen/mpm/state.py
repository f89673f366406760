"""Pytrees carried by the time loop: particles, the whole state, and the dynamic inputs."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PyTree

from ..soil import AbstractSoil
from ..config import SimConfig, layout


class Dynamic(eqx.Module):
    """Traced inputs of a run: the soil model with its constants (any
    :class:`~jaxpen.soil.AbstractSoil`), the Coulomb friction coefficient and the time
    step, s (the layout's, or with ``SimConfig(soil_time_step=True)`` the one that follows the
    soil constants)."""

    params: AbstractSoil
    friction: Float[Array, ""]
    dt: Float[Array, ""]


class Particles(eqx.Module):
    """Material points (N of them); masses and volumes are per radian.

    Attributes:
        x: positions (r, z), m, shape (N, 2).
        v: velocities (v_r, v_z), m/s, shape (N, 2).
        C: APIC affine velocity matrix ``C[i, j] ~ dv_i/dx_j``, 1/s, shape (N, 2, 2).
        mass: per-radian mass ``rho0 A_p r_p``, kg/rad, shape (N,).
        rho: density, kg/m³, shape (N,).
        history: the soil model's history variables (its
            :meth:`~jaxpen.soil.AbstractSoil.initial_history`: for Grigoryan's sand the
            largest density reached and the loading curve there), arrays of leading axis N.
        s: deviator (s_rr, s_zz, s_thth, s_rz), Pa, shape (N, 4).
        p: pressure including the artificial viscosity, Pa, shape (N,).
    """

    x: Float[Array, "N 2"]
    v: Float[Array, "N 2"]
    C: Float[Array, "N 2 2"]
    mass: Float[Array, " N"]
    rho: Float[Array, " N"]
    history: PyTree[Float[Array, " N"]]
    s: Float[Array, "N 4"]
    p: Float[Array, " N"]


class State(eqx.Module):
    """Everything the step function carries.

    ``force``, ``cfl`` and ``grid_mass`` are the last step's diagnostics (N, dimensionless,
    kg over the full circle), read by the time loop.  ``contact_pressure`` is the last step's
    contact pressure per arc-length bin (Pa, (pressure_bins,); ``None`` when
    ``config.outputs.pressure_bins == 0``).
    """

    particles: Particles
    drive: eqx.Module
    step: Int[Array, ""]
    force: Float[Array, ""]
    cfl: Float[Array, ""]
    grid_mass: Float[Array, ""]
    contact_pressure: Float[Array, " n_bins"] | None = None


def init_state(config: SimConfig, params: AbstractSoil, velocity) -> State:
    """Soil at rest filling ``0 <= z <= soil_depth``, the tip on the free surface."""
    lay = layout(config)
    dtype = jnp.dtype(config.dtype)
    x = jnp.asarray(lay.particles, dtype)
    n = x.shape[0]
    rho0 = jnp.asarray(params.rho0, dtype)
    mass = rho0 * jnp.asarray(lay.particle_area, dtype) * x[:, 0]  # graded: an array per particle
    zeros = jnp.zeros((n,), dtype)
    particles = Particles(
        x=x, v=jnp.zeros((n, 2), dtype), C=jnp.zeros((n, 2, 2), dtype), mass=mass,
        rho=zeros + rho0, history=params.initial_history(zeros + rho0),
        s=jnp.zeros((n, 4), dtype), p=zeros)
    velocity = jnp.asarray(velocity, dtype)
    zero = jnp.zeros((), dtype)
    return State(particles=particles, drive=config.drive.init(velocity, zero),
                 step=jnp.zeros((), jnp.int32), force=zero, cfl=zero,
                 grid_mass=2 * np.pi * jnp.sum(mass),
                 contact_pressure=(jnp.zeros((config.outputs.pressure_bins,), dtype)
                                   if config.outputs.pressure_bins > 0 else None))
