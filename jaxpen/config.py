"""Static configuration of a penetration run (:class:`SimConfig`) and the quantities derived
from it (grid, time step, step counts).

Everything here is structure: changing a field recompiles the solver.  Soil constants, the
impact velocity and the friction coefficient are dynamic (traced) and live elsewhere.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from .bodies import AbstractNose, FlatNose
from .drives import AbstractDrive, ConstantVelocity
from .contact import AbstractContact, ParticlePenalty
from .transfer import APIC, AbstractTransfer

__all__ = ["SimConfig", "Outputs"]


def _static_float(x):
    """Plain Python float for a static field: a NumPy or JAX scalar would hash by identity
    (a recompile per new object) and makes equinox warn; non-numbers are left for
    :meth:`SimConfig.validate` to report."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return x


class Outputs(eqx.Module):
    """What a run records besides its force history (static: a change recompiles; none of it
    changes the physics).

    Attributes:
        pressure_bins: number of arc-length bins of the contact-pressure profile
            (``Result.contact_pressure``); 0 (default) records none and costs nothing.  The
            bins split the generatrix from the tip over the head plus one radius of cylinder.
        snapshot_times: times (s, within ``[0, duration]``) of particle snapshots
            (``Result.snapshots``), each taken at the end of the nearest output interval;
            ``()`` (default) records none.
    """

    pressure_bins: int = eqx.field(static=True, default=0)
    snapshot_times: tuple[float, ...] = eqx.field(
        static=True, default=(), converter=lambda ts: tuple(float(t) for t in np.ravel(ts)))


class SimConfig(eqx.Module):
    """Static configuration of a run (hashable; defaults fit the source paper's 20 mm rod).

    Attributes:
        nose: the body's nose (its ``radius`` R sets the grid spacing).
        drive: how the body moves (:class:`~jaxpen.ConstantVelocity`, :class:`~jaxpen.FreeFlight`).
        cells_per_radius: grid cells across R; spacing ``h = R / cells_per_radius``.
        container_radius: radius of the sand container (slip side wall), m.  Default 4R.
        soil_depth: depth of sand below the free surface ``z = 0`` (slip bottom), m.  Default
            12R: the shock's reflection from the bottom does not reach the body within 150 µs.
        headroom: empty space above the surface for the body and the ejecta, m.
        duration: simulated time, s.
        output_interval: time between outputs, s; each force sample is the mean over it.
        particles_per_cell: material points per cell along each axis (2 → 2×2).
        dt: fixed time step, s, or ``None`` for the CFL rule (rounded down so that a whole
            number of steps fits an output interval).
        max_velocity: largest body speed that the static CFL estimate covers, m/s.
        wave_speed: fastest soil wave the CFL step is sized for, m/s; ``None`` (default): that
            of the paper's sand behind a piston shock at ``max_velocity``
            (:func:`jaxpen.analytic.max_wave_speed`).  Give it for stiffer soils, e.g.
            ``analytic.max_wave_speed(max_velocity, params)``.
        cfl: safety factor on the CFL step ``h / (c_max + max_velocity)``.
        soil_time_step: ``False`` (default): the step is sized for ``wave_speed`` (a static
            number).  ``True``: the run steps at ``cfl`` of the CFL limit of its own soil
            constants, ``cfl · h / (c + max_velocity)`` with ``c`` their
            :func:`jaxpen.analytic.wave_speed` (traced), so that its forces are continuous and
            differentiable in the constants through the step too (a calibration's model); the
            static step sized for ``wave_speed``, which must bound ``c`` from above (checked
            before a concrete run), then only sets the number of steps, and the run covers
            ``n_out`` output intervals of ``steps_per_output`` of its own steps: at least
            ``duration``, as much longer as ``wave_speed`` exceeds ``c``.  Needs ``dt`` None.
        viscosity_linear, viscosity_quadratic: artificial bulk viscosity
            ``q = rho h (c1 c |tr D| + c2 h (tr D)²)`` on compression only (added to ``p`` in the
            stress, never to the history ``rho_max``).  Defaults (0.5, 2.0): the wide flat
            piston at 276 m/s then plateaus 4.5% (h = 1 mm) and 3.9% (h = 0.5 mm) below the
            exact 575.9 MPa; with (0.3, 1.5) 5.5%, with (0.1, 1.0) 7% (overshoots latched in
            ``rho_max`` and released along the steep unloading line).
        contact: the body–soil contact treatment, an :class:`~jaxpen.AbstractContact`
            (default :class:`~jaxpen.ParticlePenalty`: penalty forces on the particles that
            overlap the body; :class:`~jaxpen.NodeBandContact` is the earlier node contact).
        volumetric: ``"cell"`` (default): the volumetric strain rate that updates the density
            is the volume-weighted mean over the particles of each grid cell (mean dilatation,
            against volumetric locking of the nearly incompressible plastic flow: the
            unloading bulk modulus is ~100 × G); ``"particle"``: each particle's own.
        mass_floor: a node lighter than ``mass_floor · h³`` (kg/rad with h in m) is empty and
            takes no velocity; the default 1e-9 is ~1e-12 of a full node's mass.
        transfer: the particle–grid velocity transfer, an :class:`~jaxpen.AbstractTransfer`
            (default :class:`~jaxpen.APIC`; :class:`~jaxpen.PICFLIP`, :class:`~jaxpen.FMPM`).
        dtype: ``"float64"`` (default, needs ``jax_enable_x64``) or ``"float32"``.
        outputs: what a run records besides its force history (:class:`Outputs`: the
            contact-pressure profile, particle snapshots); default none.
    """

    nose: AbstractNose = eqx.field(static=True, default=FlatNose(0.01))
    drive: AbstractDrive = eqx.field(static=True, default=ConstantVelocity())
    cells_per_radius: int = eqx.field(static=True, default=10)
    container_radius: float = eqx.field(static=True, default=0.04, converter=_static_float)
    soil_depth: float = eqx.field(static=True, default=0.12, converter=_static_float)
    headroom: float = eqx.field(static=True, default=0.02, converter=_static_float)
    duration: float = eqx.field(static=True, default=150e-6, converter=_static_float)
    output_interval: float = eqx.field(static=True, default=1e-6, converter=_static_float)
    particles_per_cell: int = eqx.field(static=True, default=2)
    dt: float | None = eqx.field(static=True, default=None,
                                 converter=lambda x: None if x is None else _static_float(x))
    max_velocity: float = eqx.field(static=True, default=300.0, converter=_static_float)
    wave_speed: float | None = eqx.field(
        static=True, default=None, converter=lambda x: None if x is None else _static_float(x))
    cfl: float = eqx.field(static=True, default=0.5, converter=_static_float)
    soil_time_step: bool = eqx.field(static=True, default=False)
    viscosity_linear: float = eqx.field(static=True, default=0.5, converter=_static_float)
    viscosity_quadratic: float = eqx.field(static=True, default=2.0, converter=_static_float)
    contact: AbstractContact = eqx.field(static=True, default=ParticlePenalty())
    volumetric: str = eqx.field(static=True, default="cell")
    mass_floor: float = eqx.field(static=True, default=1e-9, converter=_static_float)
    transfer: AbstractTransfer = eqx.field(static=True, default=APIC())
    dtype: str = eqx.field(static=True, default="float64")
    outputs: Outputs = eqx.field(static=True, default=Outputs())

    @property
    def h(self) -> float:
        """Grid spacing, m."""
        return self.nose.radius / self.cells_per_radius

    def validate(self, velocity=None) -> None:
        """Raise ``ValueError`` (saying what to change) for an unusable configuration.

        ``velocity`` (m/s, scalar or array) is checked too when it is concrete.  The checks
        (geometry, resolution, time, velocity range and travel) live in
        :func:`jaxpen.validation.config_problems`, shared with the commands; below
        ``validation.MIN_CELLS_PER_RADIUS`` cells per radius a ``CoarseResolutionWarning`` is
        issued.
        """
        from . import validation
        validation.validate_config(self, velocity)


# ----------------------------------------------------------------------------------------------
# Derived static quantities
# ----------------------------------------------------------------------------------------------

def max_wave_speed(config: SimConfig) -> float:
    """The wave speed the time step is sized for, m/s: ``config.wave_speed`` if given, else
    :func:`jaxpen.analytic.max_wave_speed` of the paper's sand at ``config.max_velocity``."""
    if config.wave_speed is not None:
        return config.wave_speed
    from .analytic import default_max_wave_speed
    return default_max_wave_speed(config.max_velocity)


def cfl_time_step(config: SimConfig, wave_speed=None):
    """The step ``cfl · h / (c + max_velocity)``, s, for the wave speed ``c`` (m/s; a number or
    a traced array); default the static estimate :func:`max_wave_speed` of ``config``."""
    c = max_wave_speed(config) if wave_speed is None else wave_speed
    return config.cfl * config.h / (c + config.max_velocity)


class Layout(NamedTuple):
    """Grid and time stepping derived from a :class:`SimConfig` (all static)."""

    h: float  # grid spacing, m
    n_r: int  # cells in r: nodes i = 0..n_r at r = i h, plus ghosts i = -1 (mirror), n_r + 1
    n_z: int  # cells in z: nodes j = 0..n_z at z = z_lo + j h, plus ghosts j = -1, n_z + 1
    z_lo: float  # top of the grid (z = -headroom), m
    dt: float  # time step, s (with soil_time_step: the shortest the run may take)
    steps_per_output: int
    n_out: int
    particles: np.ndarray  # initial particle positions (N, 2), m
    particle_area: float  # r–z area of one particle, m²

    @property
    def rows(self) -> int:
        """Node rows in r stored in grid arrays (i = 0..n_r + 1)."""
        return self.n_r + 2

    @property
    def cols(self) -> int:
        """Node columns in z stored (j = -1..n_z + 1, stored at j + 1)."""
        return self.n_z + 3


def layout(config: SimConfig) -> Layout:
    """Derived static quantities (cached per configuration; safe to call while tracing)."""
    with jax.ensure_compile_time_eval():
        return _layout(config)


@functools.lru_cache(maxsize=64)
def _layout(config: SimConfig) -> Layout:
    h = config.h
    n_r = int(round(config.container_radius / h))
    n_soil = int(round(config.soil_depth / h))
    n_head = int(math.ceil(config.headroom / h - 1e-9))
    z_lo = -n_head * h
    n_z = n_head + n_soil
    if config.dt is None:
        dt_max = cfl_time_step(config)
    else:
        dt_max = config.dt
    steps_per_output = max(1, int(math.ceil(config.output_interval / dt_max - 1e-9)))
    dt = config.output_interval / steps_per_output
    n_out = max(1, int(round(config.duration / config.output_interval)))
    ppc = config.particles_per_cell
    # Particles at the Gauss-like centres of ppc × ppc sub-cells: never on r = 0.
    frac = (np.arange(ppc) + 0.5) / ppc
    rr = (np.arange(n_r)[:, None] + frac[None, :]).ravel() * h
    zz = (np.arange(n_soil)[:, None] + frac[None, :]).ravel() * h
    R, Z = np.meshgrid(rr, zz, indexing="ij")
    particles = np.stack([R.ravel(), Z.ravel()], axis=-1)
    return Layout(h=h, n_r=n_r, n_z=n_z, z_lo=z_lo, dt=dt, steps_per_output=steps_per_output,
                  n_out=n_out, particles=particles, particle_area=(h / ppc) ** 2)
