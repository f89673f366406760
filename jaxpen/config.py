"""Static configuration of a penetration run (:class:`SimConfig`) and the quantities derived
from it (grid, time step, step counts).

Everything here is structure: changing a field recompiles the solver.  Soil constants, the
impact velocity and the friction coefficient are dynamic (traced) and live elsewhere.  The
checks of a configuration (:func:`config_problems`, :func:`validate_config`, the limits they
state) live here beside it; :mod:`jaxpen.validation` re-exports them for the commands.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from .bodies import AbstractNose, FlatNose
from .drives import AbstractDrive, ConstantVelocity
from .mpm.contact import AbstractContact, ParticlePenalty
from .mpm.grid import RadialGrading, RadialMap
from .mpm.transfer_schemes import FMPM, AbstractTransfer, BodyCut
from .rod import MeasuringRod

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

    Every field is structure: a change recompiles.  SI units; what each choice costs and why
    the defaults are what they are: ``docs/design.md`` and ``benchmarks/README.md``.

    Attributes:
        nose, drive: the body's nose (its radius R sets ``h = R / cells_per_radius``) and how
            it moves (:class:`~jaxpen.ConstantVelocity`, :class:`~jaxpen.FreeFlight`).
        cells_per_radius: grid cells across R.
        container_radius, soil_depth, headroom: the sand's radius (slip side wall) and depth
            (slip bottom) and the empty space above it, m (defaults 4R, 12R, 2R).
        duration, output_interval: simulated time and the time between force samples (each
            the mean over its interval), s.
        particles_per_cell: material points per cell along each axis (default 3: with 2 the
            uniaxial piston's face stress drifts away from the exact shock's as the cells
            shrink; with 3 it holds within 1 % at 16 and 32 cells/R).
        dt, cfl, max_velocity, wave_speed: a fixed time step, s, or ``None`` for ``cfl`` of
            the CFL limit ``h / (wave_speed + max_velocity)`` (m/s; ``wave_speed`` ``None``:
            the paper's sand's behind a piston shock at ``max_velocity``).
        soil_time_step: step at ``cfl`` of the run's own soil's limit (traced, so forces are
            differentiable through the step); ``wave_speed`` must then bound that soil's.
        travel: ``None`` (default: every run lasts ``duration``) or a distance, m: each run
            ends where a body at its impact velocity V has covered it, at ``travel / V``
            (``Result.test_end``), and skips the output intervals after that (their samples
            repeat the last one), so that one compiled program serves every velocity in
            ``[travel / duration, max_velocity]`` at each run's own cost.  Each run then steps
            at its own velocity's step ``cfl · h / (c(V) + V)`` (``c`` the run's soil's with
            ``soil_time_step``, else ``wave_speed`` or the paper's sand's at V), and a sample
            spans the whole number of steps closest to ``output_interval`` at the paper's
            sand's step at V: the runs sample as a one-velocity configuration would.
        viscosity_linear, viscosity_quadratic: artificial bulk viscosity
            ``q = rho h (c1 c |tr D| + c2 h (tr D)²)`` on compression only (defaults 1 and 2:
            the linear term at 1 damps the shock's density overshoot, which the sand's stiff
            relief branch would turn into a stress deficit behind it).
        contact: an :class:`~jaxpen.AbstractContact` (default :class:`~jaxpen.ParticlePenalty`).
        transfer: an :class:`~jaxpen.AbstractTransfer` (default ``FMPM(6, affine=True)``,
            whose forces do not depend on the step; :class:`~jaxpen.APIC`, ``PICFLIP``).
        body_cut, radial_grading: ``None`` (default) or a :class:`~jaxpen.BodyCut` (soil off
            the body's nodes), a :class:`~jaxpen.RadialGrading` (cells growing toward the wall).
        grid_frame: ``"container"`` (default: the grid is fixed to the container, the body
            moves through it) or ``"body"`` (the grid moves with the body, the inverse
            experiment's frame: the tip and a flat face stay on a grid line and the cylinder
            ``r = R`` on a node row at every step; the grid extends upward by the deepest
            reach, and the container's bottom, fixed in the soil, acts at the nodes at or
            below it).  Only the grid moves: the particles, the body and the forces stay in
            the container's frame, so no inertial force appears, in free flight either.
        volumetric: the density rate: ``"particle"`` (default: each particle's own) or
            ``"cell"`` (the mean dilatation of its cell, against locking; behind a shock it
            leaves alternate rows of particles about ±4 % apart in density).
        mass_floor: nodes lighter than ``mass_floor · h³`` kg/rad are empty.
        dtype: ``"float64"`` (needs ``jax_enable_x64``) or ``"float32"``.
        outputs: what a run records besides its force (:class:`Outputs`).
    """

    nose: AbstractNose = eqx.field(static=True, default=FlatNose(0.01))
    drive: AbstractDrive = eqx.field(static=True, default=ConstantVelocity())
    cells_per_radius: int = eqx.field(static=True, default=10)
    container_radius: float = eqx.field(static=True, default=0.04, converter=_static_float)
    soil_depth: float = eqx.field(static=True, default=0.12, converter=_static_float)
    headroom: float = eqx.field(static=True, default=0.02, converter=_static_float)
    duration: float = eqx.field(static=True, default=150e-6, converter=_static_float)
    output_interval: float = eqx.field(static=True, default=1e-6, converter=_static_float)
    particles_per_cell: int = eqx.field(static=True, default=3)
    dt: float | None = eqx.field(static=True, default=None,
                                 converter=lambda x: None if x is None else _static_float(x))
    max_velocity: float = eqx.field(static=True, default=300.0, converter=_static_float)
    wave_speed: float | None = eqx.field(
        static=True, default=None, converter=lambda x: None if x is None else _static_float(x))
    cfl: float = eqx.field(static=True, default=0.5, converter=_static_float)
    soil_time_step: bool = eqx.field(static=True, default=False)
    travel: float | None = eqx.field(
        static=True, default=None, converter=lambda x: None if x is None else _static_float(x))
    viscosity_linear: float = eqx.field(static=True, default=1.0, converter=_static_float)
    viscosity_quadratic: float = eqx.field(static=True, default=2.0, converter=_static_float)
    contact: AbstractContact = eqx.field(static=True, default=ParticlePenalty())
    volumetric: str = eqx.field(static=True, default="particle")
    mass_floor: float = eqx.field(static=True, default=1e-9, converter=_static_float)
    transfer: AbstractTransfer = eqx.field(static=True, default=FMPM(6, affine=True))
    body_cut: BodyCut | None = eqx.field(static=True, default=None)
    radial_grading: RadialGrading | None = eqx.field(static=True, default=None)
    grid_frame: str = eqx.field(static=True, default="container")
    dtype: str = eqx.field(static=True, default="float64")
    outputs: Outputs = eqx.field(static=True, default=Outputs())

    @property
    def h(self) -> float:
        """Grid spacing, m."""
        return self.nose.radius / self.cells_per_radius

    def validate(self, velocity=None) -> None:
        """Raise ``ValueError`` (saying what to change) for an unusable configuration.

        ``velocity`` (m/s, scalar or array) is checked too when it is concrete.  The checks
        (geometry, resolution, time, velocity range and travel) are :func:`config_problems`,
        shared with the commands (:mod:`jaxpen.validation`); below
        :data:`MIN_CELLS_PER_RADIUS` cells per radius a :class:`CoarseResolutionWarning` is
        issued.
        """
        validate_config(self, velocity)


# ----------------------------------------------------------------------------------------------
# Derived static quantities
# ----------------------------------------------------------------------------------------------

def max_wave_speed(config: SimConfig) -> float:
    """The wave speed the time step is sized for, m/s: ``config.wave_speed`` if given, else
    :func:`jaxpen.analytic.max_wave_speed` of the paper's sand at ``config.max_velocity``."""
    if config.wave_speed is not None:
        return config.wave_speed
    from .reference.analytic import default_max_wave_speed
    return default_max_wave_speed(config.max_velocity)


def cfl_time_step(config: SimConfig, wave_speed=None, velocity=None):
    """The step ``cfl · h / (c + V)``, s, for the wave speed ``c`` (m/s; a number or a traced
    array; default the static estimate :func:`max_wave_speed` of ``config``) and the body
    speed ``V`` (m/s, the same kinds; default ``config.max_velocity``)."""
    c = max_wave_speed(config) if wave_speed is None else wave_speed
    v = config.max_velocity if velocity is None else velocity
    return config.cfl * smallest_cell(config) / (c + v)


def limit_step(config: SimConfig, dt=None):
    """The CFL-limit step ``h_min / (c + max_velocity)`` of a run (its step at cfl 1), s: the
    grid's own time scale, which the step taken does not change.  With
    ``config.soil_time_step`` it is the trial soil's, ``dt / cfl`` of the run's traced step
    ``dt``; otherwise the static estimate of :func:`max_wave_speed`, whatever ``config.dt``."""
    if steps_per_run(config):
        if dt is None:
            raise ValueError("limit_step of a run with its own step needs its traced step dt")
        return dt / config.cfl
    return cfl_time_step(config) / config.cfl


def steps_per_run(config: SimConfig) -> bool:
    """Whether each run takes a step of its own (a traced value): the trial soil's
    (``soil_time_step``), or its velocity's (``travel`` without a fixed ``dt``)."""
    return config.soil_time_step or (config.travel is not None and config.dt is None)


def nominal_step(config: SimConfig, velocity):
    """The step of a ``travel`` run at ``velocity`` (m/s; a number, an array or traced) in
    the soil the configuration is sized for, s: ``cfl · h_min / (c + V)`` with ``c``
    ``config.wave_speed`` when the step is not the trial soil's, else the paper's sand's at V
    (:func:`jaxpen.analytic.wave_speed`).  It sets how many steps a sample spans
    (:func:`sample_steps`), the same for every trial soil."""
    import jax.numpy as jnp
    from .reference.analytic import default_max_wave_speed, wave_speed
    from .soil import SandParams
    fixed = config.wave_speed is not None and not config.soil_time_step
    if isinstance(velocity, (float, int, np.ndarray)):  # concrete: the compiled bound's numbers
        v = np.asarray(velocity, float)
        c = (np.full_like(v, config.wave_speed) if fixed
             else np.vectorize(default_max_wave_speed)(v))
    else:
        v = jnp.asarray(velocity)
        paper = jax.tree_util.tree_map(lambda x: jnp.asarray(x, v.dtype), SandParams())
        c = jnp.asarray(config.wave_speed, v.dtype) if fixed else wave_speed(v, paper)
    return cfl_time_step(config, c, v)


def sample_steps(config: SimConfig, velocity):
    """Steps per output sample of a ``travel`` run at ``velocity`` (m/s; traced or an array):
    the whole number closest to ``output_interval / nominal_step``, at least 1 and at most
    ``layout(config).steps_per_output`` (int32)."""
    import jax.numpy as jnp
    if config.dt is not None:
        return jnp.asarray(layout(config).steps_per_output, jnp.int32)
    s = jnp.round(config.output_interval / nominal_step(config, velocity))
    return jnp.clip(s, 1, layout(config).steps_per_output).astype(jnp.int32)


def smallest_cell(config: SimConfig) -> float:
    """The smallest cell size, m: ``h``, or a refined radial grading's ``h / refinement``."""
    grading = config.radial_grading
    return config.h if grading is None else config.h / grading.refinement


class Layout(NamedTuple):
    """Grid and time stepping derived from a :class:`SimConfig` (all static)."""

    h: float  # grid spacing (with radial grading: the smallest, in r; always that in z), m
    n_r: int  # cells in r: nodes i = 0..n_r at r = i h, plus ghosts i = -1 (mirror), n_r + 1
    n_z: int  # cells in z: nodes j = 0..n_z at z = z_lo + j h, plus ghosts j = -1, n_z + 1
    z_lo: float  # top of the grid (z = -headroom; grid_frame 'body': at the start), m
    dt: float  # time step, s (with soil_time_step: the shortest the run may take)
    steps_per_output: int  # (travel: the most, at max_velocity)
    n_out: int  # output samples
    particles: np.ndarray  # initial particle positions (N, 2), m
    particle_area: float | np.ndarray  # r–z area of one particle (graded: of each, (N,)), m²
    radial: RadialMap | None = None  # the map r(xi) of a graded grid; None: r = h xi
    n_steps: int = 0  # steps of a run (travel: the most any run takes, whole TRAVEL_BLOCKs)

    def node_radius(self, i):
        """Radius of node (or logical coordinate) ``i``, m."""
        return i * self.h if self.radial is None else self.radial.radius(i)

    @property
    def h_min(self) -> float:
        """The smallest cell size, m (the step's): a graded grid's uniform radial cells are
        ``h / refinement``, never larger than ``h``."""
        return self.h if self.radial is None else self.radial.h

    @property
    def wall_radius(self) -> float:
        """The container's radius (the last node row), m."""
        return float(self.node_radius(self.n_r))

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
    radial = None
    if config.radial_grading is not None:
        radial = config.radial_grading.radial_map(h, config.nose.radius, config.container_radius)
        n_r = radial.n_r
    else:
        n_r = int(round(config.container_radius / h))
    n_soil = int(round(config.soil_depth / h))
    headroom = config.headroom
    if config.grid_frame == "body":  # the grid rises with the body through the soil
        headroom += deepest_reach(config)[0]
    n_head = int(math.ceil(headroom / h - 1e-9))
    z_lo = -n_head * h
    n_z = n_head + n_soil
    if config.dt is None:
        dt_max = cfl_time_step(config)
    else:
        dt_max = config.dt
    if config.travel is not None and config.dt is None:
        steps_per_output, n_out, n_steps = _travel_sampling(config)
        dt = dt_max
    else:
        steps_per_output = max(1, int(math.ceil(config.output_interval / dt_max - 1e-9)))
        dt = config.output_interval / steps_per_output
        n_out = max(1, int(round(config.duration / config.output_interval)))
        n_steps = n_out * steps_per_output
        if config.travel is not None:
            n_steps = TRAVEL_BLOCK * math.ceil(n_steps / TRAVEL_BLOCK)
    ppc = config.particles_per_cell
    # Particles at the Gauss-like centres of ppc × ppc sub-cells: never on r = 0.
    # (graded: the sub-cells of the logical coordinate, each particle the area of its own)
    frac = (np.arange(ppc) + 0.5) / ppc
    xi = (np.arange(n_r)[:, None] + frac[None, :]).ravel()
    zz = (np.arange(n_soil)[:, None] + frac[None, :]).ravel() * h
    if radial is None:
        rr, width = xi * h, np.full_like(xi, h / ppc)
    else:  # at the middle of its sub-cell in r, so that the mass rho0 A r is the sub-cell's
        inner, outer = radial.radius(xi - 0.5 / ppc), radial.radius(xi + 0.5 / ppc)
        rr, width = 0.5 * (inner + outer), outer - inner
    R, Z = np.meshgrid(rr, zz, indexing="ij")
    particles = np.stack([R.ravel(), Z.ravel()], axis=-1)
    area = (h / ppc) ** 2 if radial is None else np.repeat(width * h / ppc, len(zz))
    return Layout(h=h, n_r=n_r, n_z=n_z, z_lo=z_lo, dt=dt, steps_per_output=steps_per_output,
                  n_out=n_out, particles=particles, particle_area=area, radial=radial,
                  n_steps=n_steps)


#: ``SimConfig.grid_frame``: the grid fixed to the container, or moving with the body
GRID_FRAMES = ("container", "body")
#: velocities at which :func:`_travel_sampling` sizes a ``travel`` configuration's record
_TRAVEL_GRID = 9
#: a ``travel`` run steps in blocks of this many, each block past the test's end skipped at
#: once (``Layout.n_steps`` a whole number of blocks)
TRAVEL_BLOCK = 16


def _travel_sampling(config: SimConfig) -> tuple[int, int, int]:
    """``(steps per sample, samples, steps)`` of a ``travel`` configuration: the most steps a
    sample spans (at ``max_velocity``), and the most samples and steps any run needs, over
    velocities from ``travel / duration`` to ``max_velocity``, each stepping at least at the
    shortest step ``config.wave_speed`` allows at its velocity.  Between two of the
    velocities sampled the need is below the slower one's (a run's length over its step
    falls with V, and its steps per sample never fall), so the largest of them bounds every
    velocity.  The steps per sample are rounded as if 1e-3 lower, in case the run's own
    rounding (of the traced, float32 step) falls on the other side of a half, and two
    samples more cover the traced step's own rounding."""
    most = max(1, int(round(config.output_interval / float(nominal_step(config,
                                                                        config.max_velocity)))))
    v = np.geomspace(config.travel / config.duration, config.max_velocity, _TRAVEL_GRID)
    steps = np.clip(np.round(config.output_interval / np.asarray(nominal_step(config, v),
                                                                  float) - 1e-3), 1, most)
    shortest = cfl_time_step(config, velocity=v)
    length = np.ceil((config.travel / v) / shortest)  # steps of each run, at most
    samples = int(np.max(np.ceil(length / steps))) + 2
    n_steps = int(np.max(length)) + 3 * most
    return most, samples, TRAVEL_BLOCK * math.ceil(n_steps / TRAVEL_BLOCK)


# ----------------------------------------------------------------------------------------------
# Checks (what SimConfig.validate refuses; jaxpen.validation re-exports them)
# ----------------------------------------------------------------------------------------------

#: Impact velocities the soil model is meant for, m/s.  Below 1 m/s the penetration is
#: quasi-static (gravity and bearing capacity, which the model omits, govern it); above 2 km/s
#: the linear shock adiabat D = A + B·U is extrapolated far beyond the tests it was fitted to.
VELOCITY_RANGE = (1.0, 2000.0)
#: Body radii accepted, m.
RADIUS_RANGE = (1e-3, 1.0)
#: ``SimConfig.volumetric``: the density rate, each particle's own or its cell's mean.
DENSITY_RATES = ("cell", "particle")
#: Cone half-angles accepted, degrees: a 5° cone is 11 radii long with a needle tip no
#: practical grid resolves (Cx 49.8 at 0.5°); above 85° use a flat nose.
HALF_ANGLE_RANGE = (5.0, 85.0)
#: Fewest cells per body radius that the commands accept (the Python API warns below it).
MIN_CELLS_PER_RADIUS = 3
#: The body must cross at least this fraction of a cell, ``velocity × duration >= h / 4``: a
#: floor against runs orders of magnitude too short (R = 5 m for 20 µs crossed 0.3 % of a cell
#: and read 4.3e13 N); a quasi-steady value needs far more (:func:`jaxpen.validation.quasi_steady_note`).
MIN_TRAVEL_CELLS = 0.25
_HALF_ANGLE_HINT = ("a thinner cone is a needle no practical grid resolves, a blunter one is a "
                    "flat nose (--nose flat)")


class CoarseResolutionWarning(UserWarning):
    """A run below :data:`MIN_CELLS_PER_RADIUS` cells per radius (allowed in the Python API for
    quick tests; its forces are resolution-bound)."""


def check_velocity(velocity, max_velocity: float | None = None) -> np.ndarray:
    """Concrete impact velocities (m/s, scalar or array): finite, in :data:`VELOCITY_RANGE`
    and ``<= max_velocity``.  Returns them as a float array."""
    v = np.asarray(velocity, dtype=float)
    lo, hi = VELOCITY_RANGE
    if v.size == 0:
        raise ValueError("no velocity given")
    if np.any(~np.isfinite(v)):
        raise ValueError(f"velocity must be a finite number of m/s (got {v[~np.isfinite(v)][0]})")
    if np.any(v <= 0):
        raise ValueError(f"velocity must be > 0 m/s (got min {np.min(v):g}); the body moves "
                         "into the soil along +z")
    if np.min(v) < lo or np.max(v) > hi:
        bad = np.min(v) if np.min(v) < lo else np.max(v)
        raise ValueError(f"velocity {bad:g} m/s is outside the soil model's range [{lo:g}, "
                         f"{hi:g}] m/s (quasi-static below, beyond the fitted shock adiabat "
                         "above)")
    if max_velocity is not None and np.max(v) > max_velocity:
        raise ValueError(f"velocity {np.max(v):g} m/s is above config.max_velocity "
                         f"{max_velocity:g} m/s; raise max_velocity (smaller dt)")
    return v


_FLOAT_FIELDS = ("container_radius", "soil_depth", "headroom", "duration", "output_interval",
                 "max_velocity", "cfl", "viscosity_linear", "viscosity_quadratic")


def slowest_velocity(config) -> float:
    """The slowest impact velocity a configuration runs, m/s: the body crosses
    :data:`MIN_TRAVEL_CELLS` of a cell within ``duration``, a ``travel`` run ends within it."""
    v = MIN_TRAVEL_CELLS * config.h / config.duration
    if config.travel is not None:
        v = max(v, config.travel / config.duration)
    return max(VELOCITY_RANGE[0], v)


def _travel_problem(config, v_min) -> str | None:
    moved = v_min * config.duration
    if config.travel is not None and v_min < config.travel / config.duration * (1 - 1e-9):
        return (f"at {v_min:g} m/s a run of travel {config.travel:g} m lasts "
                f"{config.travel / v_min:.3g} s, past duration {config.duration:g} s: lengthen "
                f"the duration to >= {config.travel / v_min:.3g} s (the slowest run's)")
    need = MIN_TRAVEL_CELLS * config.h
    if moved >= need:
        return None
    return (f"at {v_min:g} m/s the body moves {moved:.3g} m in duration {config.duration:g} s, "
            f"{moved / config.h:.2g} of a cell (h = {config.h:.3g} m): the force record would be "
            f"the first-contact impulse of one cell of soil; lengthen the duration to >= "
            f"{need / v_min:.3g} s (or raise the velocity or the resolution)")


def deepest_reach(config, dt=None) -> tuple[float, str]:
    """The deepest a run's tip can go plus 4 cells, m, and how that is reckoned: ``max_velocity
    × duration``; a ``travel`` run's travel plus two output intervals at ``max_velocity`` (it
    ends within one sample after it); with ``dt``, the step (s) a soil of its own takes, the
    static step count's ``max_velocity × n_out × steps per sample × dt``."""
    four = 4 * config.h
    if config.travel is not None:
        return (config.travel + 2 * config.max_velocity * config.output_interval + four,
                "travel + two output intervals at max_velocity")
    if dt is None:
        return config.max_velocity * config.duration + four, "max_velocity × duration"
    lay = layout(config)
    return (config.max_velocity * lay.n_out * lay.steps_per_output * dt + four,
            "max_velocity × the steps' time")


def config_problems(config, velocity=None) -> list[str]:
    """Every problem of a :class:`~jaxpen.SimConfig` (and of a concrete ``velocity``, m/s), one
    line each, saying what to change.  Empty: the configuration is usable."""
    problems = []
    if not isinstance(config.nose, AbstractNose):
        return [f"nose must be a jaxpen nose such as jaxpen.FlatNose(0.01) (got {config.nose!r})"]
    if not isinstance(config.drive, AbstractDrive):
        return [f"drive must be a jaxpen drive such as jaxpen.ConstantVelocity() "
                f"(got {config.drive!r})"]
    R = config.nose.radius
    hi = VELOCITY_RANGE[1]
    if not (math.isfinite(R) and RADIUS_RANGE[0] <= R <= RADIUS_RANGE[1]):
        problems.append(f"nose radius {R:g} m is outside [{RADIUS_RANGE[0]:g}, "
                        f"{RADIUS_RANGE[1]:g}] m; give it in metres (1 cm = 0.01)")
    beta = getattr(config.nose, "half_angle_deg", None)
    if beta is not None and not HALF_ANGLE_RANGE[0] <= beta <= HALF_ANGLE_RANGE[1]:
        problems.append(f"cone half-angle {beta:g}° is outside [{HALF_ANGLE_RANGE[0]:g}, "
                        f"{HALF_ANGLE_RANGE[1]:g}]°; " + _HALF_ANGLE_HINT)
    cpr = config.cells_per_radius
    if not (isinstance(cpr, (int, np.integer)) and not isinstance(cpr, bool) and cpr >= 1):
        problems.append(f"cells_per_radius must be an integer >= 1 "
                        f"(got {config.cells_per_radius!r})")
    if not (isinstance(config.particles_per_cell, (int, np.integer))
            and 1 <= config.particles_per_cell <= 8):
        problems.append(f"particles_per_cell must be an integer in [1, 8] "
                        f"(got {config.particles_per_cell!r})")
    for name in _FLOAT_FIELDS + (("dt",) if config.dt is not None else ()):
        x = getattr(config, name)
        if not isinstance(x, float) or not math.isfinite(x):
            problems.append(f"{name} must be a finite number (got {x!r})")
    times = config.outputs.snapshot_times
    if not all(isinstance(t, float) and math.isfinite(t) for t in times):
        problems.append(f"snapshot_times must be finite numbers of s (got {times})")
    if problems:
        return problems
    h = config.h
    if config.container_radius < R * (1 - 1e-9):
        problems.append(f"nose radius {R:g} m is wider than container_radius "
                        f"{config.container_radius:g} m; enlarge the container")
    if not config.duration > 0 or not 0 < config.output_interval <= config.duration:
        problems.append("need duration > 0 and 0 < output_interval <= duration "
                        f"(got {config.duration:g} s, {config.output_interval:g} s)")
    if config.headroom < 2 * h:
        problems.append(f"headroom {config.headroom:g} m must be >= 2 cells ({2 * h:g} m)")
    travel_ok = True
    if config.travel is not None:
        travel_ok = False
        if not (isinstance(config.travel, float) and math.isfinite(config.travel)
                and config.travel > 0):
            problems.append(f"travel must be None or a distance > 0 m (got {config.travel!r})")
        elif config.travel > config.max_velocity * config.duration * (1 + 1e-9):
            problems.append(f"travel {config.travel:g} m is longer than max_velocity × duration "
                            f"= {config.max_velocity * config.duration:g} m: no run would reach "
                            "its end; lengthen the duration or shorten the travel")
        elif config.travel < MIN_TRAVEL_CELLS * h:
            problems.append(f"travel {config.travel:g} m is below {MIN_TRAVEL_CELLS:g} of a "
                            f"cell (h = {h:.3g} m): lengthen it")
        else:
            travel_ok = True
    if travel_ok:
        depth, how = deepest_reach(config)
        if config.soil_depth < depth:
            problems.append(
                f"soil_depth {config.soil_depth:g} m is too short: the body can reach {depth:g} "
                f"m ({how} + 4 cells); deepen the soil or shorten the duration")
    if not 0 < config.cfl <= 1:
        problems.append(f"cfl must lie in (0, 1] (got {config.cfl:g})")
    if config.viscosity_linear < 0 or config.viscosity_quadratic < 0:
        problems.append("artificial-viscosity coefficients must be >= 0")
    if not isinstance(config.transfer, AbstractTransfer):
        problems.append(f"transfer must be a jaxpen transfer (APIC(), PICFLIP(flip=0.95), "
                        f"FMPM(order=3)), got {config.transfer!r}")
    else:
        problems.extend(config.transfer.problems())
    # the optional parts: None, or one of their class with its own checks
    for name, kind, example, context in (
            ("body_cut", BodyCut, "BodyCut(ramp=...)", ()),
            ("radial_grading", RadialGrading, "RadialGrading(...)",
             (R, h, config.container_radius))):
        part = getattr(config, name)
        if part is None:
            continue
        if not isinstance(part, kind):
            problems.append(f"{name} must be None or jaxpen.{example}, got {part!r}")
        else:
            problems.extend(part.problems(*context))
    if not 0 < config.max_velocity <= hi:
        problems.append(f"max_velocity must lie in (0, {hi:g}] m/s (got {config.max_velocity:g})")
    if config.grid_frame not in GRID_FRAMES:
        problems.append(f"grid_frame must be one of {GRID_FRAMES} (got {config.grid_frame!r})")
    if not isinstance(config.contact, AbstractContact):
        problems.append(f"contact must be a jaxpen contact (ParticlePenalty(), NodeBandContact(), "
                        f"ParticleDetectedNodeContact()), got {config.contact!r}")
    elif isinstance(config.contact, ParticlePenalty):
        c = config.contact
        # omega dt = stiffness x the step's fraction of the CFL limit, at most cfl (a fixed dt
        # is checked below to be within cfl of the limit), or 1/2 when the frequency follows the
        # step; kept <= 1: stable below 2 with the soil's own stiffness
        fraction = 0.5 if c.follows_step else config.cfl
        if not (0 < c.stiffness and c.stiffness * fraction <= 1.0 + 1e-12 and c.damping >= 0
                and 0 <= c.half_size <= 1.0):
            problems.append(f"ParticlePenalty needs 0 < stiffness with stiffness x (the step's "
                            f"fraction of the CFL limit, here {fraction:.3g}) <= 1 (omega dt; "
                            f"stable below 2 with the soil's own stiffness), damping >= 0 and "
                            f"0 <= half_size <= 1 (got {c!r})")
    if config.volumetric not in DENSITY_RATES:
        problems.append(f"volumetric must be 'cell' or 'particle' (got {config.volumetric!r})")
    if not (np.isfinite(config.mass_floor) and config.mass_floor >= 0):
        problems.append(f"mass_floor must be a finite number >= 0 (got {config.mass_floor!r})")
    if config.dtype not in ("float64", "float32"):
        problems.append(f"dtype must be 'float64' or 'float32' (got {config.dtype!r})")
    elif config.dtype == "float64" and not jax.config.jax_enable_x64:
        problems.append("dtype 'float64' needs jax.config.update('jax_enable_x64', True) before "
                        "any JAX work (or dtype='float32'); without it the run would be float32")
    bins = config.outputs.pressure_bins
    if not (isinstance(bins, (int, np.integer)) and bins >= 0):
        problems.append(f"pressure_bins must be an integer >= 0 (got {bins!r})")
    elif bins > 0:
        try:
            config.nose.head_arc_length
        except NotImplementedError:
            problems.append(f"pressure_bins needs a nose with an arc length; "
                            f"{type(config.nose).__name__} has none: set Outputs(pressure_bins=0)")
    bad = [t for t in times if not 0 <= t <= config.duration * (1 + 1e-9)]
    if bad:
        problems.append(f"snapshot_times {bad} lie outside [0, duration = {config.duration:g} s]; "
                        "request times within the run or lengthen the duration")
    if config.soil_time_step and isinstance(config.drive, MeasuringRod):
        problems.append("soil_time_step needs a rigid body (ConstantVelocity or FreeFlight): "
                        "the measuring rod's sub-steps per soil step are static; use "
                        "soil_time_step=False with a rod")
    if config.soil_time_step and config.dt is not None:
        problems.append(f"soil_time_step steps at cfl of the soil's own limit, and dt = "
                        f"{config.dt:g} s fixes the step: give one of them (dt=None or "
                        "soil_time_step=False)")
    if not problems and config.dt is not None:
        with jax.ensure_compile_time_eval():
            limit = cfl_time_step(config)
        if not 0 < config.dt <= limit:
            problems.append(f"dt = {config.dt:g} s is above the CFL limit {limit:g} s "
                            f"(cfl {config.cfl:g}); use dt <= {limit:g} or dt=None")
    if velocity is not None:
        try:
            v = check_velocity(velocity, config.max_velocity)
        except ValueError as err:
            problems.append(str(err))
        else:
            if not problems:
                short = _travel_problem(config, float(np.min(v)))
                if short:
                    problems.append(short)
    return problems


def validate_config(config, velocity=None) -> None:
    """Raise ``ValueError`` listing :func:`config_problems`; warn
    (:class:`CoarseResolutionWarning`) below :data:`MIN_CELLS_PER_RADIUS` cells per radius."""
    problems = config_problems(config, velocity)
    if problems:
        raise ValueError("invalid SimConfig: " + "; ".join(problems))
    if config.cells_per_radius < MIN_CELLS_PER_RADIUS:
        warnings.warn(f"{config.cells_per_radius} cells per radius is below the stated minimum "
                      f"{MIN_CELLS_PER_RADIUS}: forces are resolution-bound (the commands refuse "
                      "this)", CoarseResolutionWarning, stacklevel=3)
