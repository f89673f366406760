"""jaxpen — differentiable penetration of bodies of revolution into sand (Grigoryan's model)."""

from . import soil
from .soil import SandParams
from .bodies import AbstractNose, Cone, FlatNose, Hemisphere, Ogive, Profile
from .config import SimConfig
from .drives import AbstractDrive, ConstantVelocity, FreeFlight
from .simulation import Result, UnstableRunError, simulate

__all__ = [
    "AbstractNose", "Cone", "FlatNose", "Hemisphere", "Ogive", "Profile",
    "SimConfig", "AbstractDrive", "ConstantVelocity", "FreeFlight",
    "Result", "UnstableRunError", "simulate",
    "SandParams", "soil",
]
__version__ = "0.1.0"
