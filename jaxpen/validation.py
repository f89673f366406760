"""Validation of what a user can give, before any compute: one place per input kind, shared by
the Python API (:meth:`SimConfig.validate`, :func:`jaxpen.simulate`), the ``jaxpen`` command and
``jaxpen-calibrate``.  The soil constants check themselves (:func:`jaxpen.soil.check_params`),
and a :class:`~jaxpen.SimConfig` is checked beside its class (:func:`jaxpen.config.config_problems`,
re-exported here with the limits it states); this module imports them, never the reverse.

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
from typing import NamedTuple

import numpy as np

# The configuration's own checks and limits live beside SimConfig; re-exported here.
from .config import (HALF_ANGLE_RANGE, MIN_CELLS_PER_RADIUS, MIN_TRAVEL_CELLS, RADIUS_RANGE,
                     VELOCITY_RANGE, CoarseResolutionWarning, _HALF_ANGLE_HINT, cfl_time_step,
                     check_velocity, config_problems, deepest_reach, layout, slowest_velocity,
                     validate_config)

__all__ = [
    "VELOCITY_RANGE", "FRICTION_MAX", "RADIUS_RANGE", "HALF_ANGLE_RANGE", "MIN_CELLS_PER_RADIUS",
    "MIN_TRAVEL_CELLS", "MEMORY_BUDGET", "BYTES_PER_PARTICLE", "BASE_MEMORY", "THROUGHPUT",
    "ROUND_TRIP_COST",
    "HINTS", "CoarseResolutionWarning",
    "number", "check_velocity", "check_friction", "config_problems", "validate_config",
    "check_run", "Cost", "estimate_cost", "check_memory", "quasi_steady_note",
    "check_output_file", "check_output_dir", "check_distinct", "diagnose_instability",
    "OneLineParser", "arg_number",
]

#: Largest Coulomb friction coefficient accepted (sand on steel is 0.2–0.6).
FRICTION_MAX = 2.0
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
#: Cost of each particle-grid round trip past the first (``AbstractTransfer.round_trips``), in
#: APIC steps: 6 cells/R flat runs, float32, took 1.32 s with APIC, 2.22 s with
#: ``FMPM(4, affine=True)`` and 3.31 s with ``FMPM(8, affine=True)`` (benchmarks/README.md).
ROUND_TRIP_COST = 0.22


#: The fix appended to an out-of-range option of the commands.
HINTS = {
    "velocity": "the soil model's range (quasi-static below 1 m/s, beyond its fitted shock "
                "adiabat above 2 km/s)",
    "radius": "give it in metres (1 cm = 0.01); a continuum of sand needs a body >> a grain",
    "half_angle": _HALF_ANGLE_HINT,
    "friction": "a Coulomb coefficient (sand on steel 0.2-0.6, 0 = frictionless)",
    "cells_per_radius": f"below {MIN_CELLS_PER_RADIUS} cells per radius the forces are "
                        "resolution-bound (flat nose, 276 m/s: peak 2236 kN at 1, 507 kN at 3)",
}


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


def check_friction(friction) -> np.ndarray:
    """Concrete Coulomb friction coefficient(s) in ``[0, FRICTION_MAX]``."""
    f = np.asarray(friction, dtype=float)
    if f.size and not np.all(np.isfinite(f) & (f >= 0) & (f <= FRICTION_MAX)):
        bad = f[~(np.isfinite(f) & (f >= 0) & (f <= FRICTION_MAX))].ravel()[0]
        raise ValueError(f"friction = {bad:g} is outside [0, {FRICTION_MAX:g}]; it is "
                         + HINTS["friction"])
    return f


# ----------------------------------------------------------------------------------------------
# Runs (the configuration with the soil, the velocity and the friction)
# ----------------------------------------------------------------------------------------------

def _time_step_problem(config, params) -> str | None:
    """The time step is sized for one wave speed (the paper's sand unless
    ``config.wave_speed``): refuse a stiffer soil that would break the CFL limit (estimated)
    before running it."""
    from .reference.analytic import max_wave_speed
    import dataclasses

    from .soil import SandParams
    # (the defaults as declared: constructing a soil here could trace under jit)
    defaults = {f.name: np.asarray(f.default) for f in dataclasses.fields(params)}
    values = {f: np.asarray(getattr(params, f)) for f in defaults}
    if any(values[f].ndim > defaults[f].ndim for f in defaults):
        return None  # a batch of constants (vmap): checked member by member elsewhere
    lay = layout(config)
    if config.soil_time_step:
        from .config import max_wave_speed as bound_of
        c = max_wave_speed(config.max_velocity, params)
        bound = bound_of(config)
        if c > bound * (1.0 + 1e-6):
            return (f"these soil constants carry waves at ~{c:.0f} m/s, faster than the "
                    f"{bound:.0f} m/s that config.wave_speed sizes the number of steps for: "
                    f"with soil_time_step the run would end before config.duration; set "
                    f"config.wave_speed >= {c:.0f} (jaxpen.analytic.max_wave_speed)")
        dt = cfl_time_step(config, c)
        reach, _ = deepest_reach(config, dt)
        if reach > config.soil_depth:
            return (f"with soil_time_step these soil constants take steps of {dt:.3g} s, "
                    f"{bound / c:.3g} x the number of steps' own, and the body can reach "
                    f"{reach:g} m, past soil_depth {config.soil_depth:g} m: deepen the soil, "
                    "shorten the duration or set config.wave_speed closer to "
                    f"{c:.0f} m/s (jaxpen.analytic.max_wave_speed)")
        # the moving grid reaches higher by the bound's reach alone (layout is static): a
        # slower soil's longer steps would carry the grid's top past its 4 cells of margin
        # and the configured headroom down toward the soil
        if config.grid_frame == "body":
            sized, _ = deepest_reach(config)
            if reach - 4 * config.h > sized * (1.0 + 1e-9):
                return (f"with soil_time_step these soil constants take steps of {dt:.3g} s and "
                        f"the body can reach {reach:g} m, past the {sized:g} m that the grid "
                        "moving with it (grid_frame='body') is sized for: set config.wave_speed "
                        f"closer to {c:.0f} m/s (jaxpen.analytic.max_wave_speed), give "
                        "config.travel, or use grid_frame='container'")
        return None
    if type(params) is SandParams and all(np.array_equal(values[f], defaults[f])
                                          for f in defaults):
        return None  # the paper's sand: the default time step is sized for it
    c = max_wave_speed(config.max_velocity, params)
    cfl = lay.dt * (c + config.max_velocity) / lay.h_min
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


def check_run(config, params, velocity, friction, run_time: bool = True):
    """Everything :func:`jaxpen.simulate` checks before it runs; returns ``(velocity,
    friction)``.

    Concrete inputs are checked here (``ValueError``); traced ones (inside ``jit``, ``vmap``,
    ``grad``) pass through ``equinox.error_if``, which raises at run time if any value leaves its
    range, so that no out-of-range input ever gives a number; ``run_time=False`` leaves them to
    the caller, who checks them before each run.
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
    v_lo = slowest_velocity(config)
    if traced_v and run_time:
        v = jnp.asarray(velocity)
        velocity = eqx.error_if(
            velocity, ~(jnp.isfinite(v) & (v >= v_lo) & (v <= v_hi)),
            f"velocity outside [{v_lo:.4g}, {v_hi:g}] m/s (the soil model's range {lo:g}–{hi:g} "
            f"m/s, config.max_velocity, and at least {MIN_TRAVEL_CELLS:g} cell of travel, or "
            "config.travel, within config.duration); check the velocities given to simulate")
    if _is_traced(friction):
        if not run_time:
            return velocity, friction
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
                f"({THROUGHPUT / 1e6:g} M APIC particle-steps/s; a GPU is faster)")


def _duration(s):
    if s < 120:
        return f"{s:.2g} s"
    if s < 7200:
        return f"{s / 60:.2g} min"
    return f"{s / 3600:.2g} h"


def estimate_cost(config, batch: int = 1, tangents: int = 0) -> Cost:
    """Particles, steps, memory (bytes) and time (s) of ``batch`` forward runs of ``config``
    (``tangents``: forward-mode tangents carried, e.g. the free constants of a jacfwd)."""
    lay = layout(config)
    n = len(lay.particles)
    steps = lay.n_steps  # (a travel configuration: its slowest run's, at most)
    width = 1 + tangents
    per = BYTES_PER_PARTICLE["float32" if config.dtype == "float32" else "float64"]
    item = 4 if config.dtype == "float32" else 8
    snaps = len(config.outputs.snapshot_times) * n * 7 * item
    memory = BASE_MEMORY + batch * width * (n * per + snaps)
    per_step = 1.0 + ROUND_TRIP_COST * (config.transfer.round_trips - 1)
    return Cost(n, steps, memory, batch * width * n * steps * per_step / THROUGHPUT, batch)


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
