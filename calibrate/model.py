"""Forward models: soil constants → predicted value of every row of a :class:`TestSet`.

A model turns a test set into a pure function ``predict(params) -> Float[Array, "n_rows"]``
(SI units, the row order of the test set) that ``jax.jit`` and ``jax.jacfwd`` see through.

* :class:`MPMModel` (``"mpm"``): each test condition run with :func:`jaxpen.simulate` at
  ``resolution`` cells per radius, constant velocity (the inverse experiment), for its own
  duration and depth; velocities of one nose with similar durations are batched with
  ``jax.vmap``; the time step is sized for the trial constants (a ladder of wave speeds); the
  quantities are read with :mod:`jaxpen.signals` (filter width
  :data:`jaxpen.signals.DEFAULT_FILTER_WIDTH`).  See ``docs/calibration.md``.
* :class:`AnalyticModel` (``"analytic"``): the paper's closed forms — flat-nose peak
  ``= piston_shock(V).stress × π R²`` (first-impact contact pressure: the exact uniaxial-strain shock);
  quasi-steady force of a flat end or a hemisphere from (3.1) with ``Cx = 1``; a cone's drag
  coefficient from (3.2) with the shock density of (3.6) ("refined") and its force
  ``Cx ½ ρ0 V² π R²`` (a fully immersed cone at constant speed: peak and quasi-steady read
  alike).  It has no hemisphere peak: such rows are skipped (reported).
* :class:`PistonModel` (``"piston"``): the flat-nose peak alone (the compressibility part).

Fast surrogates fit in seconds and give the full MPM fit its starting point; they are
*models*, with their own biases: constants fitted with them are not those of the MPM solver.

What the surrogates can identify (twin experiments on R = 1 cm bodies at 100–400 m/s with a
stated 4 % uncertainty; singular values of the Jacobian of the normalised residuals w.r.t.
ln(constants), where < 1 means "known to worse than ±100 %"):

* ``piston`` (7 flat-nose peaks): A and B (the shock states lie on the Bézier junction and the
  Hugoniot) and n (through the junction's start point); M, G, alpha are not (singular values
  0.05, 0.003, 2e-5).  Noise-free data recover A, B, n to 1e-9 with the others fixed.
* ``analytic`` (49 rows: flat peaks and quasi-steady forces, hemisphere quasi-steady forces,
  cone peaks and drag coefficients): alpha to ±2 % (the (3.1) quasi-steady forces), then
  n, A, B to ±6–9 % once M and G are held; M and G are not (singular values 0.12 and 0.016,
  i.e. ±800 % and ±6000 %).  Noise-free data recover all six (the model is exact), but that
  says nothing about real data.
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
from jaxpen.soil_model import AbstractSoil

from .data import Measurement, TestSet

__all__ = ["Model", "AnalyticModel", "PistonModel", "MPMModel", "ExtrapolatedModel",
           "richardson_weight", "make_model", "MODELS"]


#: :meth:`Model.covering_key` of keys that no one compilation serves.
NO_COVER = object()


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
        groups: dict = {}
        for i, m in enumerate(tests):
            groups.setdefault(m.configuration, []).append(i)
        parts = []
        for config, idx in groups.items():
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
    would compile one copy per nose.  Compilation dominates a surrogate fit (measured on the
    bundled twin_analytic.csv, four noses, ``jacfwd`` over four constants: 15.8 s to compile
    with a solve per nose, 9.4 s with one).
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

    Each test runs only as long and as deep as it needs: its duration is the time to travel
    ``nose.length + 2 diameters`` (the quasi-steady window of :mod:`jaxpen.signals`) plus
    ``margin`` (10 %), capped at ``max_duration``; the soil is as deep as its own travel plus
    eight radii.  Velocities of one nose run together (``jax.vmap``) only while the slowest of
    the batch needs at most ``batch_spread`` times the duration of the fastest, so that a
    100 m/s test does not make the 400 m/s tests of its nose run four times too long.  The
    default, 1, runs every velocity on its own: on a CPU a vmapped batch costs what its runs
    cost one after another, and each member runs for the slowest one's duration in the soil
    depth that the fastest one's travel over that duration needs.  Measured on 2 CPU cores, the
    demo's cone at 200, 300 and 400 m/s, 4 cells per radius: one batch 18.6 s forward and
    128 s for ``jacfwd`` over three constants, three runs 8.5 s and 57 s; compilation
    6-18 s either way.  A larger spread (fewer compilations) pays on an accelerator.

    The time step follows the trial constants and each test's own velocity: it is ``cfl`` of
    the CFL limit of the trial soil's fastest wave (:func:`jaxpen.analytic.wave_speed` at the
    batch's fastest body, not the test set's), computed inside the run
    (``SimConfig(soil_time_step=True)``), so the predictions are continuous and differentiable
    in the constants through the step as well.  The number of steps is static: it is sized
    for that wave speed rounded up to the next level of a geometric ladder (ratio
    ``wave_speed_ratio``), and the run covers as much more than its duration as the level
    exceeds the soil's speed.  Constants that stay on one level share one compilation; a fit
    that moves to stiffer sand moves up the ladder (a recompilation, made a level higher than
    it needs so that the next trials reuse it, :meth:`headroom_key`) and never ends a run
    early; any compilation whose levels cover a trial serves it (:meth:`covering_key`).  Before,
    the step itself was sized for the level: the predictions then jumped where the constants
    crossed a level (at 4 and 7 cells per radius extrapolated, by 2.5 % on the flat nose's
    400 m/s rows where A crosses 437 m/s), and the fit stopped at such a cliff.  Without a
    ``key`` (:meth:`predictor`), the step is sized for the paper's sand, statically.

    The record is sampled every whole number of steps closest to 1 µs for the paper's sand at
    the batch's velocity, the same number on every level, and the step is exactly ``cfl`` of the
    trial soil's limit, not rounded down to a divisor of 1 µs.  The longer the step, the closer
    the coarse forces are to converged: every step's particle-to-grid-to-particle transfer
    smooths the velocity field a little, a numerical viscosity ~ h²/dt.  At 4 cells per radius
    (flat nose, 200 m/s) the quasi-steady force grows from 57 to 105 kN as the step shrinks from
    750 to 77 ns, and with PIC transfers from 260 to 575 kN between 500 and 125 ns; the contact,
    the soil's hysteresis and the artificial viscosity are not the cause
    (``benchmarks/README.md``).  At ``cfl`` 0.7 the nine demo tests at the truth are half as far
    from the data (χ² 1205 against 2292 at 4 cells per radius, 193 against 352 at 7, measured
    with the level's step).  It is not the default because the trial soil's bound does not hold:
    a flat nose's impact shock overshoots (2.2 × the 1D shock stress at 7 cells per radius,
    400 m/s, soft constants n 1.668, A 221, α 0.382), the soil keeps the density it reached,
    and its relief waves then take the largest CFL number, as a multiple of ``cfl``, at 400 m/s
    to 1.35, 1.76 and 2.00 at 4, 7 and 16 cells per radius with those constants (1.05, 1.27 and
    1.50 with the paper's; ``benchmarks/time_step.py --parts cfl``).  At 0.5 the demo's
    resolutions stay below 0.9, but the soft constants at 16 cells per radius reach 1.00: such a
    run is flagged unstable and the fit names it and rejects the step.

    A flat nose's edge is rounded by a quarter circle of ``flat_edge_fillet`` (default 0.5)
    grid cells, :func:`jaxpen.bodies.rounded_flat_nose`.  The fillet shrinks with the cell, so
    the limit is the sharp nose; what it changes is how the coarse runs get there.  With the
    sharp edge, at 4 cells per radius the face is never relieved from its edge within the peak's
    time (the soil dragged through the grid confines it like a wider piston), the peak is a later
    event than at 16 cells per radius, and the forces converge irregularly (the order from 4 and
    7 to 16 cells per radius 0.2-0.4 for the peaks).  With half a cell, the demo's nine tests at
    the truth, extrapolated from 4 and 7 to 16 cells per radius at order 2, lie within 4 % of the
    sharp-edged 16 cells per radius values (χ² against the data 16 instead of 78; the flat rows
    were 3-15 % high).  One cell over-corrects (5-11 % low).  The fraction was chosen from these
    two tries against the twin's flat rows.  Independently of the twin (flat nose, 276 m/s, 4-16
    cells per radius), the fillet lowers the error at every resolution and keeps the limit: the
    first-order extrapolations from 12 and 16 cells per radius are 52.6 and 120.3 kN
    (quasi-steady, peak) with it, 49.8 and 120.0 kN without (``benchmarks/README.md``).

    Peak forces use the filter width ``filter_width`` (s), which must match the measuring bar.

    Args:
        resolution: cells per nose radius.
        filter_width: Gaussian filter width, s, for peak and quasi-steady forces.
        max_duration: upper bound on the simulated time, s (cost control; a slow test whose
            window is not reached gets the clipped window of ``signals.default_window``).
        batch_spread: largest ratio of durations within one vmapped batch (default 1: one
            run per velocity).
        wave_speed_ratio: ratio between the wave-speed levels of the time step (> 1).
        cfl: the step as a fraction of the CFL limit of the level, in (0, 1] (default 0.5,
            as ``SimConfig``'s).
        flat_edge_fillet: radius of the quarter circle that rounds a flat nose's edge, in grid
            cells (default 0.5; 0: the sharp edge).
        config_overrides: extra ``SimConfig`` fields, e.g. ``container_radius``, or
            ``dtype="float32"``: the runs in single precision, 1.5 x faster on 2 CPU cores
            (the demo's nine tests: 31 s against 45-53 s at 6 cells per radius, 10.2 s
            against 15.0 s at 4), predictions as float64's to 4e-4 (0.01 of the demo's data
            uncertainties), ``jacfwd`` to 2.5 % (Frobenius norm; it is only 1.15 x faster).
            The residuals and the fit stay float64.
    """

    name = "mpm"
    cheap = False
    margin = 0.1

    def __init__(self, resolution: int = 6, filter_width: float | None = None,
                 max_duration: float = 400e-6, batch_spread: float = 1.0,
                 wave_speed_ratio: float = 1.15, cfl: float = 0.5,
                 flat_edge_fillet: float = 0.5, **config_overrides):
        from jaxpen import signals
        if not batch_spread >= 1.0:
            raise ValueError(f"batch_spread = {batch_spread!r} must be >= 1")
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
                "batch_spread": self.batch_spread, "wave_speed_ratio": self.wave_speed_ratio,
                "cfl": self.cfl, "time_step": "the trial soil's (soil_time_step)",
                "flat_edge_fillet_cells": self.flat_edge_fillet,
                **{k: repr(v) for k, v in self.config_overrides.items()}}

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

    def duration(self, nose, velocity: float) -> float:
        """Simulated time a test at ``velocity`` (m/s) needs, s."""
        travel = (1.0 + self.margin) * (nose.length + 4.0 * nose.radius)
        return min(travel / float(velocity), self.max_duration)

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
        more steps (the record's overrun past the test's end): in the demo about 5 s per
        evaluation of its 4 and 7 cells per radius pair, where a recompilation took about
        55 s."""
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

    def config(self, nose_kind, half_angle, radius, velocities, wave_speed=None):
        """The static ``SimConfig`` for one nose and a batch of velocities (m/s); the time
        step is sized for ``wave_speed`` (m/s; ``None``: the paper's sand)."""
        import jaxpen
        from jaxpen.config import cfl_time_step
        nose = self.nose(nose_kind, half_angle, radius)
        duration = self.duration(nose, float(np.min(velocities)))
        v_max = float(np.max(velocities))
        h = radius / self.resolution
        kw = dict(nose=nose, drive=jaxpen.ConstantVelocity(), cells_per_radius=self.resolution,
                  duration=duration, max_velocity=v_max, wave_speed=wave_speed, cfl=self.cfl,
                  soil_time_step=wave_speed is not None,
                  soil_depth=max(12.0 * radius, v_max * duration + 8 * radius + 4 * h))
        kw.update(self.config_overrides)
        config = jaxpen.SimConfig(**kw)
        if "output_interval" in self.config_overrides or config.dt is not None:
            return config
        # The step at the limit itself: the output interval a whole number of steps, the one
        # closest to SimConfig's 1 µs (a record still sampled finer than the 2 µs filter).  With
        # the trial soil's step that number is the paper's sand's, on every level: the record's
        # sampling then changes continuously with the constants, and a level only its length
        # (the peaks moved by up to 4 % where a level changed the number).
        dt = cfl_time_step(config)
        reference = cfl_time_step(dataclasses.replace(config, wave_speed=None))
        steps = max(1, round(1e-6 / (reference if config.soil_time_step else dt)))
        return jaxpen.SimConfig(**{**kw, "output_interval": steps * dt})

    def _group_predictor(self, config, quantities, velocities, key=None):
        import jaxpen
        from jaxpen.observables import OBSERVABLES
        nose_kind, half_angle, radius = config
        nose = self.nose(nose_kind, half_angle, radius)
        width = self.filter_width
        batches = [(vs, self.config(nose_kind, half_angle, radius, vs,
                                    wave_speed=self.batch_wave_speed(key, vs)))
                   for vs in self.batches(nose, velocities)]
        unique = np.concatenate([vs for vs, _ in batches])
        inverse = np.array([int(np.flatnonzero(unique == v)[0]) for v in velocities])

        # only the observables these rows need, read from each run by the registry
        needed = sorted(set(quantities), key=list(OBSERVABLES).index)
        column = np.array([needed.index(x) for x in quantities])

        def quantities_of(result):
            return jnp.stack([OBSERVABLES[name].read(result, width) for name in needed])

        def fn(params):
            parts = []
            for vs, cfg in batches:
                results = jax.vmap(lambda vel, c=cfg: jaxpen.simulate(c, params, vel))(
                    jnp.asarray(vs))
                values = jax.vmap(quantities_of)(results)
                # An unstable run gives NaN: the fit names the test and rejects the step.
                bad = jnp.any(results.unstable, axis=-1)
                parts.append(jnp.where(bad[:, None], jnp.nan, values))
            values = jnp.concatenate(parts)[inverse]  # (rows, needed)
            return values[np.arange(len(quantities)), column]

        return fn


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

    ``predict = F_fine + w (F_fine - F_coarse)`` with ``w`` from :func:`richardson_weight`:
    the force the solver would give at ``target_resolution`` cells per radius (``None``: the
    continuum, for measurements) if its error were ``C N^-order`` at ``N`` cells per radius.
    Each prediction costs one run at each resolution (at 4 and 7 cells per radius the coarse
    run adds a fifth to the fine one's cost), and the extrapolation is differentiable like
    the runs.

    Why: at the 4-8 cells per radius a calibration can afford, the solver's forces are 6-80 %
    above those at 16 cells per radius, and a fit through a single resolution moves the
    constants to absorb that bias (the demo's A: 202 m/s against a true 500 at 7 cells per
    radius).  The bias shrinks with the resolution in a regular way for the hemisphere and the
    cone (at about order 2 between 4 and 7 cells per radius), not for the flat nose, whose
    forces converge unevenly: at 4 cells per radius its face is never relieved from the edge
    within the peak's time, so its coarse and fine peaks are different events
    (benchmarks/README.md).  The order is
    an assumption: :func:`calibrate.stages.extrapolation_check` measures how much the fitted
    constants depend on it (``order`` against ``alternative_order``), and that is their
    discretisation uncertainty.

    Args:
        coarse, fine: the two :class:`MPMModel` (``coarse.resolution < fine.resolution``).
        order: the assumed order of convergence ``p`` (default 1: the scheme's asymptotic
            order).
        alternative_order: the order the answer's dependence on ``p`` is measured against
            (default 2 for ``order < 1.5``, else 1).
        target_resolution: cells per radius extrapolated to; ``None`` (default): the
            continuum.  In a twin experiment whose data the solver made at ``N_data`` cells
            per radius, ``N_data``: the model that made the data is the one to recover.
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

        def predict(params: AbstractSoil) -> jax.Array:
            f2 = fine(params)
            return f2 + w * (f2 - coarse(params))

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
