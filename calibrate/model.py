"""Forward models: soil constants → predicted value of every row of a :class:`TestSet`.

A model turns a test set into a pure function ``predict(params) -> Float[Array, "n_rows"]``
(SI units, the row order of the test set) that ``jax.jit`` and ``jax.jacfwd`` see through.

* :class:`MPMModel` (``"mpm"``): each test condition run with :func:`jaxpen.simulate` at
  ``resolution`` cells per radius, constant velocity (the inverse experiment); the velocities
  that share a nose are batched with ``jax.vmap``; the quantities are read with
  :mod:`jaxpen.signals` (filter width :data:`jaxpen.signals.DEFAULT_FILTER_WIDTH`).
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
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxpen import analytic
from jaxpen.soil import SandParams

from .data import Measurement, TestSet

__all__ = ["Model", "AnalyticModel", "PistonModel", "MPMModel", "make_model", "MODELS",
           "mpm_available"]


def mpm_available() -> bool:
    """Whether the MPM solver (``jaxpen.simulate``) is installed in this tree."""
    import jaxpen
    return hasattr(jaxpen, "simulate") and hasattr(jaxpen, "SimConfig")


class Model(abc.ABC):
    """A forward model.  Subclasses define :meth:`unsupported` and :meth:`_group_predictor`."""

    name: str = "model"
    #: whether evaluating on a fine velocity grid (for plots) is cheap
    cheap: bool = True

    @abc.abstractmethod
    def unsupported(self, m: Measurement) -> str | None:
        """``None`` if the model predicts ``m``, else why not (one line)."""

    @abc.abstractmethod
    def _group_predictor(self, config, quantities, velocities) -> Callable:
        """``params -> values`` for rows sharing ``config = (nose, half_angle_deg, radius)``,
        with per-row ``quantities`` (tuple of str) and ``velocities`` (m/s, numpy)."""

    def describe(self) -> dict:
        return {"name": self.name}

    def predictor(self, tests: TestSet) -> Callable[[SandParams], jax.Array]:
        """``predict(params) -> values`` (shape ``(len(tests),)``, SI) for supported rows.

        Raises:
            ValueError: some row is not supported (drop them first with :meth:`supported`).
        """
        bad = [(m.line, m.label(), self.unsupported(m)) for m in tests
               if self.unsupported(m) is not None]
        if bad:
            raise ValueError(f"model '{self.name}' cannot predict {len(bad)} row(s), e.g. line "
                             f"{bad[0][0]} ({bad[0][1]}): {bad[0][2]}")
        groups: dict = {}
        for i, m in enumerate(tests):
            groups.setdefault(m.configuration, []).append(i)
        parts = []
        for config, idx in groups.items():
            rows = [tests.rows[i] for i in idx]
            fn = self._group_predictor(config, tuple(m.quantity for m in rows),
                                       np.array([m.velocity for m in rows]))
            parts.append((np.array(idx), fn))
        n = len(tests)

        def predict(params: SandParams) -> jax.Array:
            out = jnp.zeros(n, dtype=jnp.result_type(float))
            for idx, fn in parts:
                out = out.at[idx].set(fn(params))
            return out

        return predict

    def supported(self, tests: TestSet) -> np.ndarray:
        """Boolean mask of the rows this model can predict."""
        return np.array([self.unsupported(m) is None for m in tests], dtype=bool)


def _dynamic_pressure_area(v, radius, params):
    """``½ ρ0 V² π R²``, N per unit Cx."""
    return 0.5 * params.rho0 * v**2 * jnp.pi * radius**2


class AnalyticModel(Model):
    """The paper's analytic relations (see the module docstring)."""

    name = "analytic"

    def __init__(self, cone_method: str = "refined"):
        self.cone_method = cone_method

    def describe(self):
        return {"name": self.name, "cone_method": self.cone_method}

    def unsupported(self, m):
        if m.nose == "hemisphere" and m.quantity == "peak_force":
            return "no analytic peak force for a hemisphere; use --model mpm"
        if m.nose in ("flat", "hemisphere") and m.quantity == "drag_coefficient":
            return ("drag_coefficient rows are for cones here; give the flat / hemisphere "
                    "force instead")
        return None

    def _group_predictor(self, config, quantities, velocities):
        nose, half_angle, radius = config
        v = jnp.asarray(velocities)
        q = np.asarray(quantities)
        is_peak, is_qs = q == "peak_force", q == "quasi_steady_force"
        method = self.cone_method

        def fn(params):
            if nose == "cone":
                cx = analytic.cone_drag_coefficient(v, half_angle, params, method=method)
                force = cx * _dynamic_pressure_area(v, radius, params)
                return jnp.where(is_peak | is_qs, force, cx)
            qs = analytic.quasi_steady_force(v, nose, params, radius=radius)
            if nose == "flat" and is_peak.any():
                peak = analytic.piston_shock(v, params).stress * jnp.pi * radius**2
                return jnp.where(is_peak, peak, qs)
            return qs

        return fn


class PistonModel(Model):
    """Flat-nose peak force ``= piston_shock(V).stress × π R²`` only (1D uniaxial shock)."""

    name = "piston"

    def unsupported(self, m):
        if m.nose == "flat" and m.quantity == "peak_force":
            return None
        return "the piston model predicts flat-nose peak forces only; use --model analytic or mpm"

    def _group_predictor(self, config, quantities, velocities):
        _, _, radius = config
        v = jnp.asarray(velocities)
        return lambda params: analytic.piston_shock(v, params).stress * jnp.pi * radius**2


class MPMModel(Model):
    """Every test run with the MPM solver at constant velocity (the inverse experiment).

    For each nose configuration one static :class:`jaxpen.SimConfig` serves all its velocities
    (vmapped): duration long enough for the slowest test to travel ``nose.length + 2
    diameters + 10 %`` (the default quasi-steady window of :mod:`jaxpen.signals`), capped at
    ``max_duration``; the soil is made deep enough for the fastest.  Peak forces use the filter
    width ``filter_width`` (s), which must match the measuring bar.

    Args:
        resolution: cells per nose radius.
        filter_width: Gaussian filter width, s, for peak and quasi-steady forces.
        max_duration: upper bound on the simulated time, s (cost control; a slow test whose
            window is not reached gets the clipped window of ``signals.default_window``).
        config_overrides: extra ``SimConfig`` fields (e.g. ``container_radius``).
    """

    name = "mpm"
    cheap = False

    def __init__(self, resolution: int = 6, filter_width: float | None = None,
                 max_duration: float = 400e-6, **config_overrides):
        if not mpm_available():
            raise ValueError("model 'mpm' needs jaxpen.simulate, which is not available in this "
                             "installation; use --model analytic or piston")
        from jaxpen import signals
        self.resolution = int(resolution)
        self.filter_width = signals.DEFAULT_FILTER_WIDTH if filter_width is None else filter_width
        self.max_duration = float(max_duration)
        self.config_overrides = dict(config_overrides)

    def describe(self):
        return {"name": self.name, "resolution": self.resolution,
                "filter_width_s": self.filter_width, "max_duration_s": self.max_duration,
                **{k: repr(v) for k, v in self.config_overrides.items()}}

    def unsupported(self, m):
        return None

    def config(self, nose_kind, half_angle, radius, velocities):
        """The static ``SimConfig`` for one nose and a batch of velocities (m/s)."""
        import jaxpen
        nose = {"flat": lambda: jaxpen.FlatNose(radius),
                "hemisphere": lambda: jaxpen.Hemisphere(radius),
                "cone": lambda: jaxpen.Cone(radius, half_angle)}[nose_kind]()
        travel = 1.1 * (nose.length + 4.0 * radius)
        duration = min(travel / float(np.min(velocities)), self.max_duration)
        v_max = float(np.max(velocities))
        h = radius / self.resolution
        kw = dict(nose=nose, drive=jaxpen.ConstantVelocity(), cells_per_radius=self.resolution,
                  duration=duration, max_velocity=v_max,
                  soil_depth=max(12.0 * radius, v_max * duration + 8 * radius + 4 * h))
        kw.update(self.config_overrides)
        return jaxpen.SimConfig(**kw)

    def _group_predictor(self, config, quantities, velocities):
        import jaxpen
        from jaxpen import signals
        nose_kind, half_angle, radius = config
        unique, inverse = np.unique(velocities, return_inverse=True)
        cfg = self.config(nose_kind, half_angle, radius, unique)
        v = jnp.asarray(unique)
        q = np.asarray(quantities)
        width = self.filter_width

        def quantities_of(result):
            peak = signals.peak_force(result, width=width)
            qs = signals.quasi_steady_force(result, width=width)
            cx = signals.quasi_steady_drag_coefficient(result, width=width)
            return peak, qs, cx

        def fn(params):
            results = jax.vmap(lambda vel: jaxpen.simulate(cfg, params, vel))(v)
            peak, qs, cx = jax.vmap(quantities_of)(results)
            # an unstable run (NaN or CFL broken) gives NaN: the fit rejects such a step
            bad = jnp.any(results.unstable, axis=-1)
            peak, qs, cx = (jnp.where(bad, jnp.nan, x)[inverse] for x in (peak, qs, cx))
            return jnp.where(q == "peak_force", peak, jnp.where(q == "quasi_steady_force", qs, cx))

        return fn


MODELS = {"analytic": AnalyticModel, "piston": PistonModel, "mpm": MPMModel}


def make_model(name: str, resolution: int | None = None, **kwargs) -> Model:
    """Model by name: ``"mpm"`` (uses ``resolution``, cells per radius), ``"analytic"``,
    ``"piston"``."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; use one of {', '.join(MODELS)}")
    if name == "mpm":
        if resolution is not None:
            kwargs["resolution"] = resolution
        return MPMModel(**kwargs)
    return MODELS[name](**kwargs)
