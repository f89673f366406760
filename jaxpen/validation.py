"""Validation of what a user can give, before any compute: one place per input kind, shared by
the Python API (:meth:`SimConfig.validate`, :func:`jaxpen.simulate`), the ``jaxpen`` command and
``jaxpen-calibrate``.  The soil constants check themselves (:func:`jaxpen.soil.check_params`).

Every check raises ``ValueError`` with one line that names the input, its value and the fix.
The stated limits (SI units):

* impact velocity in :data:`VELOCITY_RANGE` = [1, 2000] m/s, and a run long enough for the body
  to cross :data:`MIN_TRAVEL_CELLS` (a quarter) of a cell (far shorter, the force record is the
  first-contact impulse of one cell of soil: ``--velocity 1e-6`` gave Cx = 1.3e9);
* Coulomb friction in [0, :data:`FRICTION_MAX` = 2];
* body radius in :data:`RADIUS_RANGE` = [1 mm, 1 m] (a continuum of sand needs a body much
  larger than a grain; above 1 m is taken for a unit mistake); cone half-angle in
  :data:`HALF_ANGLE_RANGE` = [5°, 85°]; a free-flight body heavier than the one-cell slab of
  soil it first strikes (``rho0 π R² h``; lighter, it stops within a step and flies back);
* cells per radius >= :data:`MIN_CELLS_PER_RADIUS` = 3 in the commands (the Python API warns
  below it): at 1 cell the flat-nose peak at 276 m/s read 2236 kN against 507 kN at 3;
* the commands refuse a run whose estimated memory exceeds :data:`MEMORY_BUDGET` (8 GiB)
  unless ``--force``.

Inside ``jit`` / ``vmap`` (traced velocity or friction) the same ranges are enforced with
``equinox.error_if``: an out-of-range value raises at run time instead of giving a number.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "VELOCITY_RANGE", "FRICTION_MAX", "RADIUS_RANGE", "HALF_ANGLE_RANGE", "MIN_CELLS_PER_RADIUS",
    "MIN_TRAVEL_CELLS", "MEMORY_BUDGET", "BYTES_PER_PARTICLE", "BASE_MEMORY", "THROUGHPUT",
    "HINTS", "CoarseResolutionWarning",
    "number", "check_velocity", "check_friction", "config_problems", "validate_config",
    "check_run", "Cost", "estimate_cost", "check_memory", "quasi_steady_note",
    "check_output_file", "check_output_dir", "check_distinct", "diagnose_instability",
    "OneLineParser", "arg_number",
]

#: Impact velocities the soil model is meant for, m/s.  Below 1 m/s the penetration is
#: quasi-static (gravity and bearing capacity, which the model omits, govern it); above 2 km/s
#: the linear shock adiabat D = A + B·U is extrapolated far beyond the tests it was fitted to.
VELOCITY_RANGE = (1.0, 2000.0)
#: Largest Coulomb friction coefficient accepted (sand on steel is 0.2–0.6).
FRICTION_MAX = 2.0
#: Body radii accepted, m.
RADIUS_RANGE = (1e-3, 1.0)
#: Cone half-angles accepted, degrees: a 5° cone is 11 radii long with a needle tip no
#: practical grid resolves (Cx 49.8 at 0.5°); above 85° use a flat nose.
HALF_ANGLE_RANGE = (5.0, 85.0)
#: Fewest cells per body radius that the commands accept (the Python API warns below it).
MIN_CELLS_PER_RADIUS = 3
#: The body must cross at least this fraction of a cell, ``velocity × duration >= h / 4``: a
#: floor against runs orders of magnitude too short (R = 5 m for 20 µs crossed 0.3 % of a cell
#: and read 4.3e13 N); a quasi-steady value needs far more (:func:`quasi_steady_note`).
MIN_TRAVEL_CELLS = 0.25
#: Memory budget of one command (bytes); above it ``jaxpen`` and ``jaxpen-calibrate`` refuse
#: to start unless ``--force``.
MEMORY_BUDGET = 8 * 2**30
#: Peak memory per material point of a forward run, bytes: 1.28 kB measured (float64, CPU,
#: 49 k → 307 k particles; the issue's 7.7 M particles took 9 GB), rounded up; half in float32.
BYTES_PER_PARTICLE = {"float64": 1300, "float32": 650}
#: Memory of the process before the particles (JAX, compiled code), bytes.
BASE_MEMORY = 0.4e9
#: Forward-run throughput for the time estimate, particle-steps/s: the 2-core CPU of
#: benchmarks/README.md (4.09 M, float64); a GPU is faster.
THROUGHPUT = 4.0e6


#: The fix appended to an out-of-range option of the commands.
HINTS = {
    "velocity": "the soil model's range (quasi-static below 1 m/s, beyond its fitted shock "
                "adiabat above 2 km/s)",
    "radius": "give it in metres (1 cm = 0.01); a continuum of sand needs a body >> a grain",
    "half_angle": "a thinner cone is a needle no practical grid resolves, a blunter one is a "
                  "flat nose (--nose flat)",
    "friction": "a Coulomb coefficient (sand on steel 0.2-0.6, 0 = frictionless)",
    "cells_per_radius": f"below {MIN_CELLS_PER_RADIUS} cells per radius the forces are "
                        "resolution-bound (flat nose, 276 m/s: peak 2236 kN at 1, 507 kN at 3)",
}


class CoarseResolutionWarning(UserWarning):
    """A run below :data:`MIN_CELLS_PER_RADIUS` cells per radius (allowed in the Python API for
    quick tests; its forces are resolution-bound)."""


# ----------------------------------------------------------------------------------------------
# Numbers
# ----------------------------------------------------------------------------------------------

def _fmt_range(lo, hi, lo_open, hi_open, unit):
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}{right}" + (f" {unit}" if unit else "")


def number(name: str, value, lo=None, hi=None, *, lo_open=False, hi_open=False, unit="",
           hint="") -> float:
    """``float(value)`` if it is a finite number in the range, else ``ValueError`` naming
    ``name``, the value, the range (``unit`` its SI unit) and ``hint``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number{f' in {unit}' if unit else ''}, got "
                         f"{value!r}") from None
    ok = math.isfinite(x)
    if ok and lo is not None:
        ok = x > lo if lo_open else x >= lo
    if ok and hi is not None:
        ok = x < hi if hi_open else x <= hi
    if not ok:
        raise ValueError(f"{name} = {x:g} is outside {_fmt_range(lo, hi, lo_open, hi_open, unit)}"
                         + (f"; {hint}" if hint else ""))
    return x


def _is_traced(x) -> bool:
    from ._util import is_traced  # (jax is imported when first needed)
    return is_traced(x)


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


def check_friction(friction) -> np.ndarray:
    """Concrete Coulomb friction coefficient(s) in ``[0, FRICTION_MAX]``."""
    f = np.asarray(friction, dtype=float)
    if f.size and not np.all(np.isfinite(f) & (f >= 0) & (f <= FRICTION_MAX)):
        bad = f[~(np.isfinite(f) & (f >= 0) & (f <= FRICTION_MAX))].ravel()[0]
        raise ValueError(f"friction = {bad:g} is outside [0, {FRICTION_MAX:g}]; it is "
                         + HINTS["friction"])
    return f


# ----------------------------------------------------------------------------------------------
# Configuration (geometry, resolution, time)
# ----------------------------------------------------------------------------------------------

_FLOAT_FIELDS = ("container_radius", "soil_depth", "headroom", "duration", "output_interval",
                 "max_velocity", "cfl", "viscosity_linear", "viscosity_quadratic")


def _travel_problem(config, v_min) -> str | None:
    travel = v_min * config.duration
    need = MIN_TRAVEL_CELLS * config.h
    if travel >= need:
        return None
    return (f"at {v_min:g} m/s the body moves {travel:.3g} m in duration {config.duration:g} s, "
            f"{travel / config.h:.2g} of a cell (h = {config.h:.3g} m): the force record would be "
            f"the first-contact impulse of one cell of soil; lengthen the duration to >= "
            f"{need / v_min:.3g} s (or raise the velocity or the resolution)")


def config_problems(config, velocity=None) -> list[str]:
    """Every problem of a :class:`~jaxpen.SimConfig` (and of a concrete ``velocity``, m/s), one
    line each, saying what to change.  Empty: the configuration is usable."""
    import jax

    from .bodies import AbstractNose
    from .drives import AbstractDrive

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
                        f"{HALF_ANGLE_RANGE[1]:g}]°; " + HINTS["half_angle"])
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
    reach = config.max_velocity * config.duration + 4 * h
    if config.soil_depth < reach:
        problems.append(
            f"soil_depth {config.soil_depth:g} m is too short: the body can reach {reach:g} m "
            "(max_velocity × duration + 4 cells); deepen the soil or shorten the duration")
    if not 0 < config.cfl <= 1:
        problems.append(f"cfl must lie in (0, 1] (got {config.cfl:g})")
    if config.viscosity_linear < 0 or config.viscosity_quadratic < 0:
        problems.append("artificial-viscosity coefficients must be >= 0")
    from .transfer import AbstractTransfer
    if not isinstance(config.transfer, AbstractTransfer):
        problems.append(f"transfer must be a jaxpen transfer (APIC(), PICFLIP(flip=0.95), "
                        f"FMPM(order=3)), got {config.transfer!r}")
    else:
        problems.extend(config.transfer.problems())
    if not 0 < config.max_velocity <= hi:
        problems.append(f"max_velocity must lie in (0, {hi:g}] m/s (got {config.max_velocity:g})")
    from .contact import AbstractContact, ParticlePenalty
    if not isinstance(config.contact, AbstractContact):
        problems.append(f"contact must be a jaxpen contact (ParticlePenalty(), NodeBandContact(), "
                        f"ParticleDetectedNodeContact()), got {config.contact!r}")
    elif isinstance(config.contact, ParticlePenalty):
        c = config.contact
        if not (0 < c.stiffness <= 1.0 and c.damping >= 0 and 0 <= c.half_size <= 1.0):
            problems.append(f"ParticlePenalty needs 0 < stiffness <= 1 (omega dt; stable below 2 "
                            f"with the soil's own stiffness), damping >= 0 and 0 <= half_size <= 1 "
                            f"(got {c!r})")
    if config.volumetric not in ("cell", "particle"):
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
    from .rod import MeasuringRod
    if config.soil_time_step and isinstance(config.drive, MeasuringRod):
        problems.append("soil_time_step needs a rigid body (ConstantVelocity or FreeFlight): "
                        "the measuring rod's sub-steps per soil step are static; use "
                        "soil_time_step=False with a rod")
    if config.soil_time_step and config.dt is not None:
        problems.append(f"soil_time_step steps at cfl of the soil's own limit, and dt = "
                        f"{config.dt:g} s fixes the step: give one of them (dt=None or "
                        "soil_time_step=False)")
    if not problems and config.dt is not None:
        from .config import cfl_time_step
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
                travel = _travel_problem(config, float(np.min(v)))
                if travel:
                    problems.append(travel)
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


def _time_step_problem(config, params) -> str | None:
    """The time step is sized for one wave speed (the paper's sand unless
    ``config.wave_speed``): refuse a stiffer soil that would break the CFL limit (estimated)
    before running it."""
    from .analytic import max_wave_speed
    from .config import layout
    import dataclasses

    from .soil import SandParams
    # (the defaults as declared: constructing a soil here could trace under jit)
    defaults = {f.name: np.asarray(f.default) for f in dataclasses.fields(params)}
    values = {f: np.asarray(getattr(params, f)) for f in defaults}
    if any(values[f].ndim > defaults[f].ndim for f in defaults):
        return None  # a batch of constants (vmap): checked member by member elsewhere
    lay = layout(config)
    if config.soil_time_step:
        from .config import cfl_time_step, max_wave_speed as bound_of
        c = max_wave_speed(config.max_velocity, params)
        bound = bound_of(config)
        if c > bound * (1.0 + 1e-6):
            return (f"these soil constants carry waves at ~{c:.0f} m/s, faster than the "
                    f"{bound:.0f} m/s that config.wave_speed sizes the number of steps for: "
                    f"with soil_time_step the run would end before config.duration; set "
                    f"config.wave_speed >= {c:.0f} (jaxpen.analytic.max_wave_speed)")
        dt = cfl_time_step(config, c)
        reach = config.max_velocity * lay.n_out * lay.steps_per_output * dt + 4 * lay.h
        if reach > config.soil_depth:
            return (f"with soil_time_step these soil constants take steps of {dt:.3g} s, "
                    f"{bound / c:.3g} x the number of steps' own, and the body can reach "
                    f"{reach:g} m, past soil_depth {config.soil_depth:g} m: deepen the soil, "
                    "shorten the duration or set config.wave_speed closer to "
                    f"{c:.0f} m/s (jaxpen.analytic.max_wave_speed)")
        return None
    if type(params) is SandParams and all(np.array_equal(values[f], defaults[f])
                                          for f in defaults):
        return None  # the paper's sand: the default time step is sized for it
    c = max_wave_speed(config.max_velocity, params)
    cfl = lay.dt * (c + config.max_velocity) / lay.h
    if cfl <= 1.0:
        return None
    sized = ("the paper's sand" if config.wave_speed is None
             else f"waves at {config.wave_speed:.0f} m/s")
    return (f"these soil constants carry waves at ~{c:.0f} m/s, and the time step "
            f"{lay.dt:.3g} s (sized for {sized}) gives an estimated CFL number "
            f"{cfl:.2f} > 1: the run would go unstable; set config.wave_speed >= {c:.0f} "
            f"(jaxpen.analytic.max_wave_speed), lower config.cfl to <= "
            f"{config.cfl / cfl:.3g} or set config.dt <= {lay.dt / cfl:.3g} s")


def _mass_problem(config, params) -> str | None:
    """A free-flight body lighter than the one-cell slab of soil under it (``rho0 π R² h``)
    stops within a step, and the explicit update throws it back."""
    from .drives import FreeFlight
    if not isinstance(config.drive, FreeFlight):
        return None
    mass = config.drive.mass
    slab = float(np.max(np.asarray(params.rho0))) * math.pi * config.nose.radius**2 * config.h
    if mass >= slab:
        return None
    return (f"free-flight mass {mass:g} kg is below the {slab:.3g} kg of the one-cell slab of "
            f"soil under the body (rho0 π R² h): it would stop within a step and fly back; give "
            f"a mass >= {slab:.3g} kg or raise the resolution")


def check_run(config, params, velocity, friction):
    """Everything :func:`jaxpen.simulate` checks before it runs; returns ``(velocity,
    friction)``.

    Concrete inputs are checked here (``ValueError``); traced ones (inside ``jit``, ``vmap``,
    ``grad``) pass through ``equinox.error_if``, which raises at run time if any value leaves its
    range, so that no out-of-range input ever gives a number.
    """
    import equinox as eqx
    import jax.numpy as jnp

    traced_v = _is_traced(velocity)
    validate_config(config, None if traced_v else velocity)
    if not _is_traced(params):
        problem = _time_step_problem(config, params) or _mass_problem(config, params)
        if problem:
            raise ValueError("invalid run: " + problem)
    lo, hi = VELOCITY_RANGE
    v_hi = min(hi, config.max_velocity)
    v_lo = max(lo, MIN_TRAVEL_CELLS * config.h / config.duration)
    if traced_v:
        v = jnp.asarray(velocity)
        velocity = eqx.error_if(
            velocity, ~(jnp.isfinite(v) & (v >= v_lo) & (v <= v_hi)),
            f"velocity outside [{v_lo:.4g}, {v_hi:g}] m/s (the soil model's range {lo:g}–{hi:g} "
            f"m/s, config.max_velocity, and at least {MIN_TRAVEL_CELLS:g} cell of travel in "
            "config.duration); check the velocities given to simulate")
    if _is_traced(friction):
        f = jnp.asarray(friction)
        friction = eqx.error_if(
            friction, ~(jnp.isfinite(f) & (f >= 0) & (f <= FRICTION_MAX)),
            f"friction outside [0, {FRICTION_MAX:g}]; check the friction given to simulate")
    else:
        check_friction(friction)
    return velocity, friction


# ----------------------------------------------------------------------------------------------
# Cost
# ----------------------------------------------------------------------------------------------

class Cost(NamedTuple):
    """Estimated cost of a run (or of a batch of ``batch`` runs in one vmap).

    Attributes:
        particles: material points of one run.
        steps: time steps of one run.
        memory: estimated peak memory, bytes.
        seconds: estimated wall time on the benchmark's 2-core CPU, s (compile excluded).
        batch: runs computed together.
    """

    particles: int
    steps: int
    memory: float
    seconds: float
    batch: int

    def summary(self) -> str:
        """One line, e.g. ``19200 particles × 1200 steps: ~0.4 GB, ~6 s (2-core CPU)``."""
        runs = f" × {self.batch} runs" if self.batch > 1 else ""
        return (f"{self.particles} particles × {self.steps} steps{runs}: ~{self.memory / 1e9:.2g} "
                f"GB memory, ~{_duration(self.seconds)} on a 2-core CPU "
                f"({THROUGHPUT / 1e6:g} M particle-steps/s; a GPU is faster)")


def _duration(s):
    if s < 120:
        return f"{s:.2g} s"
    if s < 7200:
        return f"{s / 60:.2g} min"
    return f"{s / 3600:.2g} h"


def estimate_cost(config, batch: int = 1, tangents: int = 0) -> Cost:
    """Particles, steps, memory (bytes) and time (s) of ``batch`` forward runs of ``config``
    (``tangents``: forward-mode tangents carried, e.g. the free constants of a jacfwd)."""
    from .config import layout
    lay = layout(config)
    n = len(lay.particles)
    steps = lay.n_out * lay.steps_per_output
    width = 1 + tangents
    per = BYTES_PER_PARTICLE["float32" if config.dtype == "float32" else "float64"]
    item = 4 if config.dtype == "float32" else 8
    snaps = len(config.outputs.snapshot_times) * n * 7 * item
    memory = BASE_MEMORY + batch * width * (n * per + snaps)
    return Cost(n, steps, memory, batch * width * n * steps / THROUGHPUT, batch)


def check_memory(cost: Cost, force: bool = False, budget: float = MEMORY_BUDGET) -> None:
    """``ValueError`` if ``cost.memory`` exceeds ``budget`` (bytes) and not ``force``."""
    if cost.memory > budget and not force:
        raise ValueError(f"the run needs ~{cost.memory / 1e9:.3g} GB ({cost.particles} particles"
                         f"{f' × {cost.batch} runs' if cost.batch > 1 else ''}), over the "
                         f"{budget / 2**30:g} GiB memory budget; lower the resolution, the "
                         "duration or the number of runs, or pass --force")


def quasi_steady_note(config, velocity) -> str | None:
    """A note when a run at ``velocity`` (m/s) cannot reach the quasi-steady depth window
    (``nose.length + 2 D`` of travel, :func:`jaxpen.signals.default_window`): its quasi-steady
    force and drag coefficient are then transient values."""
    nose = config.nose
    need = nose.length + 4.0 * nose.radius
    travel = float(velocity) * config.duration
    if travel >= need:
        return None
    return (f"the body travels at most {travel * 1e3:.3g} mm at {float(velocity):g} m/s, short of "
            f"the quasi-steady window (nose length + 2 diameters = {need * 1e3:.3g} mm): the "
            f"quasi-steady force and Cx are transient values; use a duration >= "
            f"{need / float(velocity):.3g} s for a quasi-steady value")


# ----------------------------------------------------------------------------------------------
# Output paths (checked before the run, so that no result is lost)
# ----------------------------------------------------------------------------------------------

def _probe_writable(folder, option, path):
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".jaxpen-write-test-"):
            pass
    except OSError as err:
        raise ValueError(f"{option} {path}: cannot write in folder {folder} "
                         f"({err.strerror or err}); choose a writable folder") from None


def check_output_file(path, option: str, suffixes: tuple[str, ...] | None = None) -> str:
    """Check that ``path`` can be written (its folder exists and is writable; it is not a
    folder); ``suffixes`` (e.g. ``(".png", ".pdf")``) restricts the extension.  Returns the
    absolute path.  Nothing is created."""
    if not str(path).strip():
        raise ValueError(f"{option}: empty file name")
    full = os.path.abspath(os.path.expanduser(str(path)))
    folder = os.path.dirname(full)
    if os.path.isdir(full):
        raise ValueError(f"{option} {path} is a folder; give a file name inside it, e.g. "
                         f"{os.path.join(str(path), 'out' + (suffixes[0] if suffixes else ''))}")
    if suffixes:
        ext = os.path.splitext(full)[1].lower()
        if ext not in suffixes:
            raise ValueError(f"{option} {path}: unsupported file type {ext or '(none)'!r}; use "
                             f"one of {', '.join(suffixes)}")
    if not os.path.exists(folder):
        raise ValueError(f"{option} {path}: folder {folder} does not exist; create it "
                         f"(mkdir -p {folder}) or choose another path")
    if not os.path.isdir(folder):
        raise ValueError(f"{option} {path}: {folder} is a file, not a folder")
    _probe_writable(folder, option, path)
    if os.path.exists(full) and not os.access(full, os.W_OK):
        raise ValueError(f"{option} {path} exists and is read-only; remove it or choose another "
                         "name")
    return full


def check_output_dir(path, option: str) -> str:
    """Check that folder ``path`` can be written: an existing writable folder, or a new one
    whose nearest existing parent is a writable folder (it is created later by the writer).
    Returns the absolute path.  Nothing is created."""
    if not str(path).strip():
        raise ValueError(f"{option}: empty folder name")
    full = os.path.abspath(os.path.expanduser(str(path)))
    if os.path.exists(full) and not os.path.isdir(full):
        raise ValueError(f"{option} {path} is a file, not a folder; give a folder name")
    probe = full
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ValueError(f"{option} {path}: {probe} is a file, so the folder cannot be created")
    _probe_writable(probe, option, path)
    return full


def check_distinct(paths: dict) -> None:
    """``paths`` maps option → path (``None`` skipped); refuse two options writing one file."""
    seen = {}
    for option, p in paths.items():
        if p is None:
            continue
        key = os.path.realpath(os.path.expanduser(str(p)))
        if key in seen:
            raise ValueError(f"{seen[key]} and {option} both write {p}; give them different paths")
        seen[key] = option


# ----------------------------------------------------------------------------------------------
# Unstable runs
# ----------------------------------------------------------------------------------------------

def diagnose_instability(result, params=None, cfl_limit: float = 1.0) -> str:
    """One line naming the most likely cause of an unstable ``result`` from what the run saw.

    A CFL number above ``cfl_limit`` before the first NaN points at the time step; a NaN while
    the CFL number stayed low points at the input — with ``params`` (the run's soil constants)
    given, a non-finite or non-monotone soil is named exactly (its ``problems()``).
    """
    bad = np.asarray(result.unstable)
    n = bad.shape[-1]
    bad = bad.reshape(-1, n)
    rows = np.flatnonzero(bad.any(axis=1))
    if rows.size == 0:
        return "the run is stable"
    m = int(rows[0])
    nan = np.asarray(result.has_nan).reshape(-1, n)[m]
    cfl = np.asarray(result.max_cfl, dtype=float).reshape(-1, n)[m]
    t = np.broadcast_to(np.asarray(result.t, dtype=float).reshape(-1, n), bad.shape)[m]
    k = int(np.argmax(bad[m]))
    where = f" (batch member {m})" if bad.shape[0] > 1 else ""
    head = f"run went unstable from sample {k} (t = {t[k]:.3g} s){where}"
    seen = cfl[: k + 1][np.isfinite(cfl[: k + 1])]
    cfl_max = float(seen.max()) if seen.size else float("nan")
    soil_problems = params.problems() if params is not None else []
    if soil_problems:
        return f"{head}: the soil constants are the cause: {soil_problems[0]}"
    if cfl_max > cfl_limit or (nan[k] and cfl_max > 0.9 * cfl_limit):
        return (f"{head}: the CFL number reached {cfl_max:.3g} (limit {cfl_limit:g})"
                f"{' before the first NaN' if nan[k] else ''}: the time step is too long for the "
                "waves of this run (soil stiffer than the paper's sand, or a body faster than "
                "config.max_velocity); lower config.cfl or set a smaller config.dt")
    if nan[k]:
        low = f"the CFL number stayed at {cfl_max:.3g}" if seen.size else "no finite CFL number"
        cause = ("the inputs pass their checks, so this is a solver failure worth reporting; "
                 "raising the viscosity coefficients may help" if params is not None else
                 "most likely a NaN or non-physical input: check the soil constants with "
                 "params.problems() (or pass them: result.check(params))")
        return f"{head}: NaN while {low}, so not a time-step problem; {cause}"
    return (f"{head}: flagged unstable without a NaN and with CFL {cfl_max:.3g} <= "
            f"{cfl_limit:g}")


# ----------------------------------------------------------------------------------------------
# Command lines
# ----------------------------------------------------------------------------------------------

class _StoreOnce(argparse._StoreAction):
    """``store`` that refuses a second occurrence of the same option (argparse would silently
    keep the last: ``--free n,A --free alpha`` fitted alpha only)."""

    def __call__(self, parser, namespace, values, option_string=None):
        given = namespace.__dict__.setdefault("_given_options", {})
        if self.dest in given:
            raise argparse.ArgumentError(
                self, f"given twice ({given[self.dest]!r}, then {values!r}); give it once "
                      "(a list goes in one comma-separated value)")
        given[self.dest] = values
        super().__call__(parser, namespace, values, option_string)


class OneLineParser(argparse.ArgumentParser):
    """``argparse`` parser for the commands: every error is one line on stderr and exit code 2,
    and an option given twice is an error."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("action", "store", _StoreOnce)
        self.register("action", None, _StoreOnce)

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        ns.__dict__.pop("_given_options", None)
        return ns, rest

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message.splitlines()[0]}\n")
        raise SystemExit(2)


def arg_number(lo=None, hi=None, *, lo_open=False, hi_open=False, unit="", integer=False,
               hint=""):
    """An argparse ``type``: a finite number (an integer if ``integer``) in the range; ``hint``
    is appended to the error (the fix)."""

    def parse(text):
        try:
            x = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if integer else 'a number'}"
                f"{f' in {unit}' if unit else ''}, got {text!r}") from None
        try:
            number("value", x, lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is outside {_fmt_range(lo, hi, lo_open, hi_open, unit)}"
                + (f"; {hint}" if hint else "")) from None
        return x

    return parse
