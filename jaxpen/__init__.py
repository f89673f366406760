"""jaxpen — differentiable penetration of bodies of revolution into sand (Grigoryan's model).

The public API; everything else lives in private or topical modules:

* soil models: the interface :class:`AbstractSoil` (:mod:`jaxpen.soil_model`), Grigoryan's
  sand :class:`SandParams` (:mod:`jaxpen.soil`, the default), :class:`TabulatedSoil` (a tabulated
  loading curve with Drucker–Prager strength); :func:`load_soil` reads one from JSON;
* the 2D axisymmetric MPM solver: :class:`SimConfig`, noses, drives, :func:`simulate`,
  :class:`Result`; presets of the paper's experiments in :mod:`jaxpen.problems`;
* body-soil contact (``SimConfig(contact=...)``): :class:`ParticlePenalty` (default),
  :class:`NodeBandContact`, :class:`ParticleDetectedNodeContact`, :mod:`jaxpen.contact`;
* particle-grid transfers (``SimConfig(transfer=...)``): :class:`APIC` (default),
  :class:`PICFLIP`, :class:`FMPM`, :mod:`jaxpen.transfer`;
* resolution studies: :mod:`jaxpen.convergence` (Richardson extrapolation, observed order);
* force signals: :mod:`jaxpen.signals`; analytic relations and the exact shock:
  :mod:`jaxpen.analytic`; the 1D verification column: :mod:`jaxpen.column`;
* scale-out: :func:`sharded_vmap`; ParaView output: :mod:`jaxpen.vtk`; figures:
  :mod:`jaxpen.plots`.
"""

from ._xla import apply_defaults as _apply_xla_defaults

_apply_xla_defaults()  # before anything starts a JAX backend (see jaxpen._xla)

from . import analytic, convergence, problems, signals, soil, soil_model
from .bodies import AbstractNose, Cone, FlatNose, Hemisphere, Ogive, Profile
from .config import Outputs, SimConfig
from .contact import AbstractContact, NodeBandContact, ParticleDetectedNodeContact, ParticlePenalty
from .drives import AbstractDrive, ConstantVelocity, FreeFlight
from .rod import MeasuringRod, RodProperties
from .sharding import sharded_vmap
from .simulation import Result, UnstableRunError, simulate
from .soil import SandParams
from .soil_model import AbstractSoil, load_soil
from .tabulated_soil import TabulatedSoil
from .transfer import APIC, FMPM, PICFLIP, AbstractTransfer

__all__ = [
    "AbstractNose", "Cone", "FlatNose", "Hemisphere", "Ogive", "Profile",
    "SimConfig", "Outputs", "AbstractContact", "ParticlePenalty", "ParticleDetectedNodeContact",
    "NodeBandContact", "AbstractTransfer", "APIC", "PICFLIP", "FMPM", "AbstractDrive", "ConstantVelocity", "FreeFlight", "MeasuringRod",
    "RodProperties", "Result", "UnstableRunError", "simulate", "sharded_vmap",
    "SandParams", "AbstractSoil", "TabulatedSoil", "load_soil", "soil", "soil_model", "analytic", "problems", "signals", "convergence",
]
__version__ = "0.1.0"
