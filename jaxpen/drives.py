"""How the body moves: drives are static configuration with pure ``init`` / ``advance``.

A drive owns its own state pytree (``DriveState`` here; a measuring rod will carry its bar's
fields).  The solver needs only ``position(state)`` (tip ``z``, m), ``velocity(state)`` (axial
body velocity, m/s, positive into the soil) and ``advance(state, force, dt)``, where ``force`` is
the soil's resistance in N, positive opposing penetration.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["AbstractDrive", "DriveState", "ConstantVelocity", "FreeFlight"]


class DriveState(eqx.Module):
    """Rigid-body state: tip position ``z`` (m) and axial velocity (m/s)."""

    position: Float[Array, ""]
    velocity: Float[Array, ""]


class AbstractDrive(eqx.Module):
    """Interface of a drive.  Subclasses are final."""

    @abc.abstractmethod
    def init(self, velocity, position=0.0):
        """Drive state at impact: body speed ``velocity`` (m/s), tip at ``position`` (m)."""

    @abc.abstractmethod
    def advance(self, state, force, dt):
        """State after one step ``dt`` (s) under the resistance ``force`` (N)."""

    def position(self, state) -> Array:
        """Tip position ``z``, m."""
        return state.position

    def velocity(self, state) -> Array:
        """Axial body velocity, m/s."""
        return state.velocity

    def rod_force(self, state):
        """Force read at a gauge (N), or ``None`` for a rigid body."""
        return None


class ConstantVelocity(AbstractDrive):
    """The body is pushed at its initial speed whatever the resistance (the paper's
    "penetration at a constant rate" and the inverse experiment)."""

    def init(self, velocity, position=0.0):
        v = jnp.asarray(velocity)
        return DriveState(position=jnp.asarray(position, v.dtype) + jnp.zeros_like(v), velocity=v)

    def advance(self, state, force, dt):
        return DriveState(position=state.position + dt * state.velocity, velocity=state.velocity)


class FreeFlight(AbstractDrive):
    """A rigid body of mass ``mass`` (kg) decelerated by the soil: ``m dV/dt = -F``.

    Symplectic Euler: the velocity first, then the position with the new velocity.  The work
    of ``F`` over a step with the mean of the old and new velocities equals the loss of kinetic
    energy exactly.
    """

    mass: float

    def __init__(self, mass: float):
        mass = float(mass)
        if not mass > 0:
            raise ValueError(f"FreeFlight mass must be > 0 kg (got {mass:g})")
        self.mass = mass

    def init(self, velocity, position=0.0):
        v = jnp.asarray(velocity)
        return DriveState(position=jnp.asarray(position, v.dtype) + jnp.zeros_like(v), velocity=v)

    def advance(self, state, force, dt):
        v = state.velocity - dt * force / self.mass
        return DriveState(position=state.position + dt * v, velocity=v)
