"""Axisymmetric material point method (DESIGN.md §4–5), private to :mod:`jaxpen`.

One concept per module: ``state`` (the pytrees carried by the time loop), ``shapes``
(quadratic B-spline stencils with the axis mirror), ``contact`` (rigid-body node contact) and
``step`` (the one pure step function).  Users call :func:`jaxpen.simulate`.
"""

from .state import Dynamic, Particles, State, init_state
from .step import step

__all__ = ["Dynamic", "Particles", "State", "init_state", "step"]
