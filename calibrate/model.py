"""Forward models: soil constants → predicted value of every row of a :class:`TestSet`.

A model turns a test set into a pure function ``predict(params) -> Float[Array, "n_rows"]``
(SI units, the row order of the test set) that ``jax.jit`` and ``jax.jacfwd`` see through.

* :class:`MPMModel` (``"mpm"``): each test run with :func:`jaxpen.simulate` at constant velocity
  (the inverse experiment), for its own duration and depth, the time step following the trial
  constants; the quantities read with :mod:`jaxpen.signals`.  Each run is a compiled program of
  its own, and a prediction runs them side by side (:mod:`calibrate._parallel`).
* :class:`ExtrapolatedModel`: two MPM resolutions Richardson-extrapolated to a finer one.
* :class:`AnalyticModel` (``"analytic"``): the paper's closed forms, for Grigoryan's sand only:
  the flat-nose peak ``piston_shock(V).stress × π R²``, the quasi-steady force of a flat end or
  a hemisphere from (3.1), a cone's drag coefficient from (3.2) with the shock density of (3.6)
  and its force ``Cx ½ ρ0 V² π R²``.  It has no hemisphere peak: such rows are skipped.
* :class:`PistonModel` (``"piston"``): the flat-nose peak alone.

The surrogates fit in seconds and give the MPM fit its starting point; they have their own
biases, so constants fitted with them are not the solver's.  What each can identify:
docs/calibration.md.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxpen import analytic
from jaxpen.soil import SandParams
from jaxpen.soil import AbstractSoil

from . import runstore
from ._parallel import ParallelPrediction, join
from .data import Measurement, TestSet

__all__ = ["Model", "AnalyticModel", "PistonModel", "MPMModel", "ExtrapolatedModel",
           "richardson_weight", "make_model", "MODELS"]


#: :meth:`Model.covering_key` of keys that no one compilation serves.
NO_COVER = object()


def _row_groups(tests: TestSet) -> dict:
    """The row indices of ``tests`` by test configuration ``(nose, half_angle_deg, radius)``,
    in the order the configurations first appear."""
    groups: dict = {}
    for i, m in enumerate(tests):
        groups.setdefault(m.configuration, []).append(i)
    return groups


class Model(abc.ABC):
    """A forward model.  Subclasses define :meth:`unsupported` and either
    :meth:`_group_predictor` (rows grouped by configuration, the default :meth:`predictor`) or
    :meth:`predictor` itself."""

    name: str = "model"
    #: whether evaluating on a fine velocity grid (for plots) is cheap
    cheap: bool = True
    #: the soil models it can predict with (``None``: any :class:`AbstractSoil`)
    soil_models: tuple[type, ...] | None = None

    @property
    def label(self) -> str:
        """The model's short name, with its resolution if it has one (``"mpm4"``): a stage's
        name and folder."""
        res = getattr(self, "resolution", None)
        return self.name + (f"{res}" if res is not None else "")

    @classmethod
    def predicts_with(cls, soil: AbstractSoil) -> bool:
        """Whether this model can predict with ``soil``'s model."""
        return cls.soil_models is None or isinstance(soil, cls.soil_models)

    @classmethod
    def check_soil(cls, soil: AbstractSoil) -> None:
        """``ValueError`` if this model cannot predict with ``soil``'s model."""
        if not cls.predicts_with(soil):
            names = ", ".join(c.__name__ for c in cls.soil_models)
            raise ValueError(f"model '{cls.name}' predicts with {names} only (got "
                             f"{type(soil).__name__}); use the 'mpm' or 'piston' model")

    @abc.abstractmethod
    def unsupported(self, m: Measurement) -> str | None:
        """``None`` if the model predicts ``m``, else why not (one line)."""

    def _group_predictor(self, config, quantities, velocities, key=None) -> Callable:
        """``params -> values`` for rows sharing ``config = (nose, half_angle_deg, radius)``,
        with per-row ``quantities`` (tuple of str) and ``velocities`` (m/s, numpy), compiled
        for the static ``key`` of :meth:`static_key`."""
        raise NotImplementedError(f"{type(self).__name__} defines neither _group_predictor "
                                  "nor predictor")

    def static_key(self, tests: TestSet, params: AbstractSoil):
        """What of the compiled model depends on the (concrete) constants, hashable: ``None``
        for a model whose structure does not (the MPM model's time step does)."""
        return None

    def headroom_key(self, key):
        """The key a fit compiles when ``key`` is not covered yet: ``key`` itself, or one
        that covers more trials than it (see :meth:`MPMModel.headroom_key`)."""
        return key

    def covering_key(self, keys):
        """A static key whose compilation predicts, for the constants of every one of
        ``keys``, what their own would, or :data:`NO_COVER` (the default: equal keys cover
        each other).  A fit reuses a compilation for any trial it covers, and compiles once
        for a set of points (a difference Jacobian)."""
        keys = list(keys)
        return keys[0] if all(k == keys[0] for k in keys) else NO_COVER

    def describe(self) -> dict:
        return {"name": self.name}

    def predictor(self, tests: TestSet, key=None) -> Callable[[AbstractSoil], jax.Array]:
        """``predict(params) -> values`` (shape ``(len(tests),)``, SI) for supported rows,
        built for the static ``key`` (:meth:`static_key` of the constants it will see).

        Raises:
            ValueError: some row is not supported (drop them first with :meth:`supported`).
        """
        self._refuse_unsupported(tests)
        parts = []
        for config, idx in _row_groups(tests).items():
            rows = [tests.rows[i] for i in idx]
            # (a model without a static key need not take the argument)
            fn = self._group_predictor(config, tuple(m.quantity for m in rows),
                                       np.array([m.velocity for m in rows]),
                                       **({} if key is None else {"key": key}))
            parts.append((np.array(idx), fn))
        n = len(tests)

        def predict(params: AbstractSoil) -> jax.Array:
            out = jnp.zeros(n, dtype=jnp.result_type(float))
            for idx, fn in parts:
                out = out.at[idx].set(fn(params))
            return out

        return predict

    def _refuse_unsupported(self, tests: TestSet) -> None:
        bad = [(m.line, m.label(), self.unsupported(m)) for m in tests
               if self.unsupported(m) is not None]
        if bad:
            raise ValueError(f"model '{self.name}' cannot predict {len(bad)} row(s), e.g. line "
                             f"{bad[0][0]} ({bad[0][1]}): {bad[0][2]}")

    def supported(self, tests: TestSet) -> np.ndarray:
        """Boolean mask of the rows this model can predict."""
        return np.array([self.unsupported(m) is None for m in tests], dtype=bool)


def _dynamic_pressure_area(v, radius, params):
    """``½ ρ0 V² π R²``, N per unit Cx."""
    return 0.5 * params.rho0 * v**2 * jnp.pi * radius**2


class AnalyticModel(Model):
    """The paper's analytic relations (see the module docstring)."""

    name = "analytic"
    soil_models = (SandParams,)  # the paper's relations (3.1)-(3.3) are for its sand

    def __init__(self, cone_method: str = "refined"):
        self.cone_method = cone_method

    def describe(self):
        return {"name": self.name, "cone_method": self.cone_method}

    #: the observables the closed forms give
    QUANTITIES = ("peak_force", "quasi_steady_force", "drag_coefficient")

    def unsupported(self, m):
        if m.quantity not in self.QUANTITIES:
            return f"the analytic relations give no {m.quantity}; use --model mpm"
        if m.nose not in ("flat", "hemisphere", "cone"):
            return f"the analytic relations have no {m.nose} nose; use --model mpm"
        if m.nose == "hemisphere" and m.quantity == "peak_force":
            return "no analytic peak force for a hemisphere; use --model mpm"
        if m.nose in ("flat", "hemisphere") and m.quantity == "drag_coefficient":
            return ("drag_coefficient rows are for cones here; give the flat / hemisphere "
                    "force instead")
        return None

    def predictor(self, tests: TestSet, key=None) -> Callable[[AbstractSoil], jax.Array]:
        self._refuse_unsupported(tests)
        return _closed_forms(tests, self.cone_method)


def _closed_forms(tests: TestSet, cone_method: str) -> Callable[[AbstractSoil], jax.Array]:
    """``predict(params)`` for rows the closed forms give (flat peaks, flat and hemisphere
    quasi-steady forces, cone forces and drag coefficients).

    Every row that needs a shock (a flat peak at ``U = V``, a cone by the refined method at
    ``U = V sin β``) shares one vmapped :func:`~jaxpen.analytic.piston_shock`, and the seed
    method's cones one :func:`~jaxpen.analytic.cone_drag_coefficient`: each root solve in a
    trace is compiled on its own, with its implicit-function adjoint, so one solve per nose
    would compile one copy per nose, and compilation dominates a surrogate fit
    (benchmarks/README.md, the test suite).
    """
    rows = tests.rows
    n = len(rows)
    nose = np.array([m.nose for m in rows])
    quantity = np.array([m.quantity for m in rows])
    v = np.array([m.velocity for m in rows], dtype=float)
    radius = np.array([m.radius for m in rows], dtype=float)
    half_angle = np.array([m.half_angle_deg for m in rows], dtype=float)
    cone = np.flatnonzero(nose == "cone")
    flat_peak = np.flatnonzero((nose == "flat") & (quantity == "peak_force"))
    quasi_steady = {kind: np.flatnonzero((nose == kind) & (quantity == "quasi_steady_force"))
                    for kind in ("flat", "hemisphere")}
    refined = cone_method == "refined"  # any other method: cone_drag_coefficient's own
    # the shock rows: flat peaks first, then (refined) the cones
    shock_speed = np.concatenate(
        [v[flat_peak],
         np.asarray(analytic.cone_piston_speed(v[cone], half_angle[cone])) if refined else []])
    cone_force = np.isin(quantity[cone], ("peak_force", "quasi_steady_force"))

    def predict(params: AbstractSoil) -> jax.Array:
        out = jnp.zeros(n, dtype=jnp.result_type(float))
        for kind, idx in quasi_steady.items():
            if idx.size:
                out = out.at[idx].set(analytic.quasi_steady_force(v[idx], kind, params,
                                                                  radius=radius[idx]))
        if shock_speed.size:
            shock = analytic.piston_shock(jnp.asarray(shock_speed), params)
            out = out.at[flat_peak].set(shock.stress[:flat_peak.size] * jnp.pi
                                        * radius[flat_peak] ** 2)
        if cone.size:
            cx = (analytic.cone_coefficient_from_density(shock.density[flat_peak.size:],
                                                         half_angle[cone], params)
                  if refined else analytic.cone_drag_coefficient(
                      v[cone], half_angle[cone], params, method=cone_method))
            force = cx * _dynamic_pressure_area(v[cone], radius[cone], params)
            out = out.at[cone].set(jnp.where(cone_force, force, cx))
        return out

    return predict


class PistonModel(Model):
    """Flat-nose peak force ``= piston_shock(V).stress × π R²`` only (1D uniaxial shock)."""

    name = "piston"

    def unsupported(self, m):
        if m.nose == "flat" and m.quantity == "peak_force":
            return None
        return "the piston model predicts flat-nose peak forces only; use --model analytic or mpm"

    def predictor(self, tests: TestSet, key=None) -> Callable[[AbstractSoil], jax.Array]:
        self._refuse_unsupported(tests)
        return _closed_forms(tests, "refined")  # flat peaks only: one shock solve for all


class MPMModel(Model):
    """Every test run with the MPM solver at constant velocity (the inverse experiment).

    A test runs only as long as it needs to travel ``nose.length + 2 diameters`` (the
    quasi-steady window) plus 10 %, in soil as deep as that travel plus eight radii; every
    velocity of a nose runs in one compiled program that ends each run there
    (``SimConfig.travel``), so a nose costs one compilation, not one per velocity.  Its time
    step is ``cfl`` of the CFL limit of the trial soil's fastest wave at its velocity, computed
    inside the run (``SimConfig(soil_time_step=True)``), so the predictions are continuous and
    differentiable in the constants; only the number of steps is static, sized for a ladder of
    wave speeds (:meth:`static_key`, :meth:`headroom_key`, :meth:`covering_key`).  It runs APIC
    on the uniform grid (with the solver's default transfer the demo's fit stalled short of the
    truth: docs/calibration.md) with 2 × 2 particles per cell (:data:`COARSE_PARTICLES`; the
    solver's 3 × 3 cost 2.25 times as much), and rounds a flat nose's edge by
    ``flat_edge_fillet`` cells, which vanishes with the cell.  Both constants come from
    verification runs, not from data: ``cfl`` 0.5 is the longest step that keeps the flat
    nose's overshooting impact within the CFL limit (``benchmarks/time_step.py --parts cfl``);
    the half-cell fillet takes the flat nose at 276 m/s from 4 and 7 cells/R closest to the
    sharp edge at 16 (``convergence.py --fillets``).

    Args:
        resolution: cells per nose radius.
        filter_width: Gaussian filter width of the force record, s (default
            :data:`jaxpen.signals.DEFAULT_FILTER_WIDTH`); it must match the measuring bar's.
        max_duration: longest simulated time per test, s (cost control).
        batch_spread: largest ratio of durations run as one vmapped batch (default 1: one run
            per velocity, the fastest on a CPU).
        program_per_nose: one compiled program runs every velocity of a nose, each run as
            long as its own test (``SimConfig.travel``), instead of one program per velocity
            (``False``; and with ``batch_spread`` > 1, whose vmapped batches compute every
            member for the longest one's time).  Velocities whose tests ``max_duration`` cuts
            short get programs of their own.
        wave_speed_ratio: ratio between the rungs of the wave-speed ladder (> 1).
        cfl: the step as a fraction of the CFL limit, in (0, 1] (default 0.5).
        flat_edge_fillet: the flat edge's radius in grid cells, in [0, resolution) (0: sharp).
        config_overrides: further ``SimConfig`` fields, e.g. ``dtype="float32"`` (1.5 x faster,
            predictions within 4e-4; the fit stays float64) or ``transfer=jaxpen.FMPM(6,
            affine=True)`` (the solver's default).

    Raises:
        ValueError: an argument outside its range.
    """

    name = "mpm"
    cheap = False
    margin = 0.1

    def __init__(self, resolution: int = 6, filter_width: float | None = None,
                 max_duration: float = 400e-6, batch_spread: float = 1.0,
                 wave_speed_ratio: float = 1.15, cfl: float = 0.5,
                 flat_edge_fillet: float = 0.5, program_per_nose: bool = True,
                 **config_overrides):
        from jaxpen import signals
        if not batch_spread >= 1.0:
            raise ValueError(f"batch_spread = {batch_spread!r} must be >= 1")
        if program_per_nose and batch_spread > 1.0:
            raise ValueError(f"batch_spread = {batch_spread!r} runs vmapped batches, each member "
                             "for its batch's longest time, and program_per_nose runs each "
                             "velocity on its own: give program_per_nose=False with it")
        self.program_per_nose = bool(program_per_nose)
        if not wave_speed_ratio > 1.0:
            raise ValueError(f"wave_speed_ratio = {wave_speed_ratio!r} must be > 1")
        if not 0.0 < cfl <= 1.0:
            raise ValueError(f"cfl = {cfl!r} must lie in (0, 1]: the step as a fraction of the "
                             "CFL limit (0.5 is the default)")
        self.resolution = int(resolution)
        self.filter_width = signals.DEFAULT_FILTER_WIDTH if filter_width is None else filter_width
        self.max_duration = float(max_duration)
        self.batch_spread = float(batch_spread)
        self.wave_speed_ratio = float(wave_speed_ratio)
        self.cfl = float(cfl)
        if not 0.0 <= flat_edge_fillet < resolution:
            raise ValueError(f"flat_edge_fillet = {flat_edge_fillet!r} cells must lie in "
                             f"[0, resolution = {resolution}): the edge's radius in grid cells "
                             "(0: the sharp edge)")
        self.flat_edge_fillet = float(flat_edge_fillet)
        self.config_overrides = dict(config_overrides)

    def describe(self):
        return {"name": self.name, "resolution": self.resolution,
                "filter_width_s": self.filter_width, "max_duration_s": self.max_duration,
                "batch_spread": self.batch_spread, "program_per_nose": self.program_per_nose,
                "wave_speed_ratio": self.wave_speed_ratio,
                "cfl": self.cfl, "time_step": "the trial soil's (soil_time_step)",
                "flat_edge_fillet_cells": self.flat_edge_fillet, "transfer": "APIC()",
                **COARSE_PARTICLES, **{k: repr(v) for k, v in self.config_overrides.items()}}

    def unsupported(self, m):
        return None

    def nose(self, nose_kind, half_angle, radius):
        """The :mod:`jaxpen` nose of a test configuration: a flat nose with its edge rounded
        by ``flat_edge_fillet`` cells."""
        from jaxpen.bodies import rounded_flat_nose
        from jaxpen.problems import make_nose
        if nose_kind == "flat":  # (a zero fillet gives the sharp FlatNose)
            return rounded_flat_nose(radius, self.flat_edge_fillet * radius / self.resolution)
        return make_nose(nose_kind, radius, half_angle)

    def travel(self, nose) -> float:
        """The distance a test's body travels, m: the quasi-steady window's end (the nose's
        length and two diameters) and 10 %."""
        return (1.0 + self.margin) * (nose.length + 4.0 * nose.radius)

    def duration(self, nose, velocity: float) -> float:
        """Simulated time a test at ``velocity`` (m/s) needs, s."""
        return min(self.travel(nose) / float(velocity), self.max_duration)

    def cut_short(self, nose, velocity: float) -> bool:
        """Whether ``max_duration`` ends a test at ``velocity`` (m/s) before its travel."""
        return self.travel(nose) / float(velocity) > self.max_duration

    def batches(self, nose, velocities) -> list[np.ndarray]:
        """The velocities (m/s) split into vmapped batches of similar duration, fastest
        first."""
        order = sorted({float(v) for v in velocities}, reverse=True)
        out, current = [], []
        for v in order:
            if current and self.duration(nose, v) > self.batch_spread * self.duration(
                    nose, current[0]):
                out.append(np.array(current))
                current = []
            current.append(v)
        out.append(np.array(current))
        return out

    def wave_speed_level(self, max_velocity: float, params: AbstractSoil) -> float:
        """The wave speed (m/s) the time step is sized for: the trial soil's fastest wave
        rounded up to the ladder ``1000 m/s × wave_speed_ratio^k``."""
        from jaxpen import analytic
        return self._level(self._rung(analytic.max_wave_speed(max_velocity, params)))

    def _rung(self, speed: float) -> int:
        """The ladder's rung ``k`` of a wave speed (m/s) at or above it."""
        return math.ceil(math.log(speed / 1000.0) / math.log(self.wave_speed_ratio) - 1e-9)

    def _level(self, rung: int) -> float:
        return float(1000.0 * self.wave_speed_ratio ** rung)

    def headroom_key(self, key):
        """``key`` one rung higher for every velocity: the compilation a fit makes when it
        needs a new one, so that the next trials (a stiffer or softer soil moves the rungs of
        some velocities by one) reuse it.  It costs each run up to ``wave_speed_ratio`` - 1
        more steps (the record's overrun past the test's end), far less than a recompilation
        (docs/calibration.md)."""
        if not isinstance(key, tuple):
            return key
        return tuple((v, self._level(self._rung(level) + 1)) for v, level in key)

    def static_key(self, tests: TestSet, params: AbstractSoil):
        """The time-step level of every test velocity for these (concrete) constants:
        ``((velocity, level), ...)`` (m/s), each batch then sized for its fastest member.

        Each test gets the step its own velocity needs, as it would run on its own (and as
        ``scripts/make_twin_data.py`` made the twin data).  A step sized for the fastest test
        of the set instead would run a 200 m/s test with the step of a 400 m/s one, and at 4
        cells per radius that changes its forces by 10-15 % (the coarse forces are not converged
        in the time step: each step's transfer smooths the velocity field)."""
        velocities = sorted({float(m.velocity) for m in tests})
        return tuple((v, self.wave_speed_level(v, params)) for v in velocities)

    def covering_key(self, keys):
        """The highest level of every velocity over ``keys``: a level sets only the number of
        steps (the step itself is the trial soil's), so a higher one predicts the same forces
        over a longer record (``Result.test_end``)."""
        keys = list(keys)
        if any(not isinstance(k, tuple) for k in keys) or len({tuple(v for v, _ in k)
                                                                for k in keys}) != 1:
            return super().covering_key(keys)
        return tuple((v, max(dict(k)[v] for k in keys)) for v, _ in keys[0])

    @staticmethod
    def batch_wave_speed(key, velocities):
        """The wave speed (m/s) a batch is sized for: its fastest member's level in ``key``
        (``None``: the paper's sand; a number: that speed for every batch)."""
        if key is None or isinstance(key, (int, float)):
            return key
        return max(dict(key)[float(v)] for v in velocities)

    def config(self, nose_kind, half_angle, radius, velocities, wave_speed=None,
               shared=False):
        """The static ``SimConfig`` for one nose and a batch of velocities (m/s); the time
        step is sized for ``wave_speed`` (m/s; ``None``: the paper's sand).  ``shared``: the
        one program of every velocity given, each run ending at its own test's end
        (``SimConfig.travel``; none of them cut short by ``max_duration``)."""
        import jaxpen
        from jaxpen.config import cfl_time_step
        nose = self.nose(nose_kind, half_angle, radius)
        duration = self.duration(nose, float(np.min(velocities)))
        v_max = float(np.max(velocities))
        h = radius / self.resolution
        travel = self.travel(nose) if shared else None
        if shared and self.cut_short(nose, np.min(velocities)):
            raise ValueError(f"max_duration {self.max_duration:g} s cuts the test at "
                             f"{float(np.min(velocities)):g} m/s short: it runs on its own")
        reach = travel if shared else v_max * duration
        kw = dict(nose=nose, drive=jaxpen.ConstantVelocity(), cells_per_radius=self.resolution,
                  duration=duration, max_velocity=v_max, wave_speed=wave_speed, cfl=self.cfl,
                  soil_time_step=wave_speed is not None, travel=travel,
                  soil_depth=max(12.0 * radius, reach + 8 * radius + 4 * h),
                  container_radius=4.0 * radius,
                  # APIC on the uniform grid: with the default transfer the fit stalled (class
                  # docstring)
                  transfer=jaxpen.APIC(), **COARSE_PARTICLES)
        kw.update(self.config_overrides)
        config = jaxpen.SimConfig(**kw)
        if "output_interval" in self.config_overrides or config.dt is not None or shared:
            return config  # (a shared program samples each run as the rule below does)
        # The step at the limit itself: the output interval a whole number of steps, the one
        # closest to SimConfig's 1 µs (a record still sampled finer than the 2 µs filter).  With
        # the trial soil's step that number is the paper's sand's, on every level: the record's
        # sampling then changes continuously with the constants, and a level only its length
        # (the peaks moved by up to 4 % where a level changed the number).
        dt = cfl_time_step(config)
        reference = cfl_time_step(dataclasses.replace(config, wave_speed=None))
        steps = max(1, round(1e-6 / (reference if config.soil_time_step else dt)))
        return jaxpen.SimConfig(**{**kw, "output_interval": steps * dt})

    def predictor(self, tests: TestSet, key=None) -> ParallelPrediction:
        """``predict(params) -> values`` as one compiled program per batch of velocities of a
        nose (:meth:`batches`), run side by side (:mod:`calibrate._parallel`); each program is
        shared by every prediction in the process that runs the same batch (a subset of the
        rows, the same rows at another step of the fit)."""
        from jaxpen.observables import OBSERVABLES
        self._refuse_unsupported(tests)
        programs, costs = [], []
        slots = []  # per row: (row, program, velocity in its batch, observable in its output)
        for k, (cfg, vs, rows) in enumerate(self.runs(tests, key)):
            # only the observables these rows need, in the registry's order
            needed = tuple(sorted({tests.rows[i].quantity for i in rows},
                                  key=list(OBSERVABLES).index))
            programs.append(self._program(cfg, tuple(float(v) for v in vs), needed))
            # cells (~ N^2) x steps (~ N x duration), for the order the runs start in
            costs.append(len(vs) * self.resolution ** 3
                         * self.duration(cfg.nose, float(np.min(vs))))
            slots += [(i, k, int(np.flatnonzero(vs == tests.rows[i].velocity)[0]),
                       needed.index(tests.rows[i].quantity)) for i in rows]
        row, program, member, column = (np.array(a) for a in zip(*slots))
        n = len(tests)

        def assemble(outputs):
            out = jnp.zeros(n, dtype=jnp.result_type(float))
            for k, values in enumerate(outputs):
                mine = program == k
                out = out.at[row[mine]].set(values[member[mine], column[mine]])
            return out

        return ParallelPrediction(tuple(programs), tuple(costs), assemble)

    def runs(self, tests: TestSet, key=None) -> list[tuple]:
        """What an evaluation of ``tests`` runs: ``(config, velocities, rows)`` per nose
        configuration and batch of velocities (:meth:`batches`), its step sized for ``key``
        (:meth:`batch_wave_speed`), ``rows`` the indices of the rows it predicts."""
        out = []
        for (nose_kind, half_angle, radius), idx in _row_groups(tests).items():
            nose = self.nose(nose_kind, half_angle, radius)
            velocities = [tests.rows[i].velocity for i in idx]
            alone = velocities
            if self.program_per_nose:  # one program; a run of each velocity, fastest first
                full = np.array(sorted({float(v) for v in velocities
                                        if not self.cut_short(nose, v)}, reverse=True))
                alone = [v for v in velocities if v not in full]
                if full.size:
                    cfg = self.config(nose_kind, half_angle, radius, full, shared=True,
                                      wave_speed=self.batch_wave_speed(key, full))
                    out += [(cfg, np.array([v]),
                             [i for i in idx if tests.rows[i].velocity == v]) for v in full]
            for vs in (self.batches(nose, alone) if alone else []):
                cfg = self.config(nose_kind, half_angle, radius, vs,
                                  wave_speed=self.batch_wave_speed(key, vs))
                out.append((cfg, vs, [i for i in idx if tests.rows[i].velocity in vs]))
        return out

    def _program(self, config, velocities: tuple[float, ...], needed: tuple[str, ...]):
        """The jitted ``params -> (len(velocities), len(needed))`` observables of one batch,
        NaN for an unstable run (the fit names the test and rejects the step); one per process
        for each batch, observables and filter width."""
        import jaxpen
        from jaxpen.observables import OBSERVABLES
        cache_key = (config, velocities, needed, self.filter_width)
        if cache_key not in _PROGRAMS:
            if len(_PROGRAMS) >= _MAX_PROGRAMS:
                _PROGRAMS.pop(next(iter(_PROGRAMS)))  # the oldest
            width = self.filter_width

            def observables(result):  # NaN for an unstable run
                values = jnp.stack([OBSERVABLES[name].read(result, width) for name in needed])
                return jnp.where(jnp.any(result.unstable), jnp.nan, values)

            # the velocities checked before the program runs, not in it: it then has no host
            # callback, and JAX's persistent cache can keep it
            if config.travel is not None:  # the nose's program, at one of its velocities
                shared_key = (config, None, needed, self.filter_width)
                if shared_key not in _PROGRAMS:
                    def shared(params, velocity):
                        return observables(jaxpen.simulate(config, params, velocity,
                                                           run_time_checks=False))[None]
                    _PROGRAMS[shared_key] = jax.jit(shared)
                program = _PROGRAMS[shared_key]
                (v,) = velocities
                config.validate(velocity=v)
                at = jnp.asarray(v, config.dtype)
                _PROGRAMS[cache_key] = runstore.stored(lambda params: program(params, at),
                                                       repr(cache_key))
                return _PROGRAMS[cache_key]

            def run(params):  # (simulate_sweep checks the velocities)
                return jax.vmap(observables)(jaxpen.simulate_sweep(config, params, velocities))

            # the store (off unless a command turns it on) reads a result it has kept
            _PROGRAMS[cache_key] = runstore.stored(jax.jit(run), repr(cache_key))
        return _PROGRAMS[cache_key]


#: The particles of the calibration model's runs, unlike the solver's defaults: 2 × 2 per cell
#: with the cell's mean dilatation and the linear viscosity at 0.5.  The solver's 3 × 3
#: (verified on the uniaxial piston) cost 2.25 times as much per run; the bundled data and the
#: demo's numbers were made with these (``config_overrides`` replaces them).
COARSE_PARTICLES = {"particles_per_cell": 2, "volumetric": "cell", "viscosity_linear": 0.5}

#: the compiled batch programs of :meth:`MPMModel._program`, oldest first
_PROGRAMS: dict = {}
#: how many it keeps (the demo's 27 runs at 4, 7 and 10 cells/R, on 9 programs, one per nose)
_MAX_PROGRAMS = 128


def richardson_weight(coarse: float, fine: float, order: float = 1.0,
                      target: float | None = None) -> float:
    """The weight ``w`` of the Richardson estimate ``F_target = F_fine + w (F_fine - F_coarse)``
    for an error ``C N^-order`` at ``N`` cells per radius: ``w = (fine^-p - target^-p) /
    (coarse^-p - fine^-p)`` (``target=None``: the continuum, ``target^-p = 0``).

    For the first-order pair 4, 7: 1.33 to the continuum, 0.75 to 16 cells per radius."""
    if not (0 < coarse < fine) or (target is not None and not target > fine) or not order > 0:
        raise ValueError(f"need 0 < coarse < fine < target and order > 0 (got coarse={coarse}, "
                         f"fine={fine}, target={target}, order={order})")
    t = 0.0 if target is None else float(target) ** -order
    return (float(fine) ** -order - t) / (float(coarse) ** -order - float(fine) ** -order)


class ExtrapolatedModel(Model):
    """The MPM solver at two resolutions, Richardson-extrapolated to a finer one.

    ``predict = F_fine + w (F_fine - F_coarse)`` with ``w`` from :func:`richardson_weight`: the
    force the solver would give at ``target_resolution`` cells per radius if its error were
    ``C N^-order``.  A prediction costs one run at each resolution, and it is differentiable
    like the runs.  Why: at the resolutions a calibration can afford the forces are well above
    their limits, and a fit through one resolution moves the constants to absorb that bias.
    The order is an assumption; :func:`calibrate.stages.extrapolation_check` measures how much
    the answer depends on it (docs/calibration.md).

    Args:
        coarse, fine: the two models with a ``resolution`` (``coarse.resolution <
            fine.resolution``), usually :class:`MPMModel`.
        order: the assumed order of convergence ``p`` (default 1).
        target_resolution: cells per radius extrapolated to; ``None``: the continuum (for
            measurements).  For twin data the solver made at ``N`` cells per radius, ``N``.
        alternative_order: the order the answer's dependence on ``p`` is measured against
            (default 2 for ``order < 1.5``, else 1).

    Raises:
        TypeError: a model without a resolution.
    """

    name = "extrapolated"
    cheap = False

    def __init__(self, coarse: Model, fine: Model, order: float = 1.0,
                 target_resolution: float | None = None, alternative_order: float | None = None):
        for m, which in ((coarse, "coarse"), (fine, "fine")):
            if not isinstance(getattr(m, "resolution", None), (int, float)):
                raise TypeError(f"{which} must be a model with a resolution, e.g. an MPMModel "
                                f"(got {type(m).__name__})")
        self.coarse, self.fine = coarse, fine
        #: whose Jacobian is a fair start for this one's (the same rows and constants)
        self.family = getattr(coarse, "family", coarse.name)
        self.order = float(order)
        self.alternative_order = float(alternative_order if alternative_order is not None
                                       else (2.0 if self.order < 1.5 else 1.0))
        self.target_resolution = None if target_resolution is None else float(target_resolution)
        self.weight, self.alternative_weight = (
            richardson_weight(coarse.resolution, fine.resolution, p, self.target_resolution)
            for p in (self.order, self.alternative_order))
        self.soil_models = fine.soil_models

    @property
    def resolutions(self) -> tuple[int, int]:
        return (self.coarse.resolution, self.fine.resolution)

    @property
    def label(self) -> str:
        """``"mpm4-7-to-16"`` (``...-to-inf``: the continuum): the stage's name and folder."""
        target = "inf" if self.target_resolution is None else f"{self.target_resolution:g}"
        return f"{self.family}{self.coarse.resolution}-{self.fine.resolution}-to-{target}"

    def describe(self):
        return {"name": self.name, "family": self.family, "coarse": self.coarse.describe(),
                "fine": self.fine.describe(), "order": self.order,
                "alternative_order": self.alternative_order,
                "target_resolution": self.target_resolution, "weight": self.weight,
                "alternative_weight": self.alternative_weight}

    def unsupported(self, m):
        return self.coarse.unsupported(m) or self.fine.unsupported(m)

    def static_key(self, tests: TestSet, params: AbstractSoil):
        return (self.coarse.static_key(tests, params), self.fine.static_key(tests, params))

    def headroom_key(self, key):
        return (self.coarse.headroom_key(key[0]), self.fine.headroom_key(key[1]))

    def covering_key(self, keys):
        keys = list(keys)
        coarse = self.coarse.covering_key([k[0] for k in keys])
        fine = self.fine.covering_key([k[1] for k in keys])
        return NO_COVER if NO_COVER in (coarse, fine) else (coarse, fine)

    def predictor(self, tests: TestSet, key=None) -> Callable[[AbstractSoil], jax.Array]:
        k1, k2 = (None, None) if key is None else key
        coarse = self.coarse.predictor(tests, k1)
        fine = self.fine.predictor(tests, k2)
        w = self.weight

        def extrapolate(f1, f2):
            return f2 + w * (f2 - f1)

        if isinstance(coarse, ParallelPrediction) and isinstance(fine, ParallelPrediction):
            # both resolutions' runs in one pool
            return join((coarse, fine), lambda parts: extrapolate(*parts))

        def predict(params: AbstractSoil) -> jax.Array:
            return extrapolate(coarse(params), fine(params))

        return predict


MODELS = {"analytic": AnalyticModel, "piston": PistonModel, "mpm": MPMModel}


def make_model(name: str, resolution: int | None = None, **kwargs) -> Model:
    """Model by name: ``"mpm"`` (uses ``resolution``, cells per radius), ``"analytic"``,
    ``"piston"``."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; use one of {', '.join(MODELS)}")
    if name == "mpm" and resolution is not None:
        kwargs["resolution"] = resolution
    return MODELS[name](**kwargs)
