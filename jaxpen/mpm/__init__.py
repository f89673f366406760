"""Axisymmetric material point method, private to :mod:`jaxpen`.

One concept per module: ``state`` (the pytrees carried by the time loop), ``shapes``
(quadratic B-spline stencils with the axis mirror), ``transfers`` (particle-to-grid and
grid-to-particle) and ``step`` (the one pure step function).  The body-soil contact is a
swappable part of the configuration, :mod:`jaxpen.contact`.  Users call
:func:`jaxpen.simulate`.
"""

from .state import Dynamic, Particles, State, init_state
from .step import step

__all__ = ["Dynamic", "Particles", "State", "init_state", "step"]
