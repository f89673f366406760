"""jaxpen — differentiable penetration of bodies of revolution into sand (Grigoryan's model)."""

from . import soil
from .soil import SandParams

__all__ = ["SandParams", "soil"]
__version__ = "0.1.0"
