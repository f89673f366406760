"""The space the soil constants are fitted in: the free constants of a soil model mapped to an
unconstrained vector ``u`` (``log(x/x_ref)`` for positive constants, ``logit`` between bounds for
the others), so that every ``u`` is a physical soil.  Each soil model names the constants it can
fit and their transforms (``AbstractSoil.fit_transforms``)."""

from __future__ import annotations

from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxpen.soil import AbstractSoil, SandParams

__all__ = ["ParameterSpace", "DEFAULT_FREE", "TRANSFORMS"]

#: The soil constants the calibration fits by default (the paper's M, n, A, B, G, alpha).
DEFAULT_FREE = SandParams.default_free

#: ``name -> ("log", x_ref)`` or ``("logit", lo, hi)``: the fitting space of Grigoryan's sand
#: (each soil model carries its own, ``AbstractSoil.fit_transforms``).
TRANSFORMS = SandParams.fit_transforms

class ParameterSpace:
    """Map between the free constants (physical units) and the unconstrained vector ``u``.

    Args:
        free: names of the free constants of the soil model, e.g. ``("M", "n", "A", "B")``
            (the model's ``fit_transforms`` name the ones it can fit).
        base: the soil whose other constants stay fixed (default the paper's sand); any
            :class:`~jaxpen.soil.AbstractSoil`.
        bounds: optional overrides ``{name: (lo, hi)}`` (logit) or ``{name: None}`` (log).
    """

    def __init__(self, free: Sequence[str], base: AbstractSoil | None = None,
                 bounds: dict | None = None):
        self.base = SandParams() if base is None else base
        transforms = type(self.base).fit_transforms
        free = tuple(free)
        unknown = [f for f in free if f not in transforms]
        if unknown:
            raise ValueError(f"cannot fit {', '.join(unknown)} of {type(self.base).__name__}: "
                             f"choose from {', '.join(transforms)}")
        if len(set(free)) != len(free):
            raise ValueError(f"free constants repeated: {','.join(free)}")
        if not free:
            raise ValueError("no free constants: give at least one, e.g. --free A,B")
        self.free = free
        self.specs = {}
        for name in free:
            spec = self.base.fit_transform(name)
            if bounds and name in bounds:
                b = bounds[name]
                spec = ("log", float(getattr(self.base, name))) if b is None else ("logit", *b)
                if name == "B" and spec[0] == "logit":  # still below the Hugoniot singularity
                    spec = ("logit", spec[1], min(spec[2], self.base.fit_transform("B")[2]))
            self.specs[name] = spec

    def describe(self) -> dict:
        return {n: list(s) for n, s in self.specs.items()}

    def _to_x(self, name, u):
        spec = self.specs[name]
        if spec[0] == "log":
            return spec[1] * jnp.exp(u)
        lo, hi = spec[1], spec[2]
        return lo + (hi - lo) * jax.nn.sigmoid(u)

    def _to_u(self, name, x):
        spec = self.specs[name]
        x = np.asarray(x, dtype=float)
        if spec[0] == "log":
            if not x > 0:
                raise ValueError(f"{name} = {x:g} must be > 0 to be fitted (log transform)")
            return float(np.log(x / spec[1]))
        lo, hi = spec[1], spec[2]
        if not lo < x < hi:
            raise ValueError(f"{name} = {x:g} lies outside the fitting bounds ({lo:g}, {hi:g}); "
                             "start inside them or change the bounds")
        y = (x - lo) / (hi - lo)
        return float(np.log(y) - np.log1p(-y))

    def to_physical(self, u) -> dict:
        """``{name: value}`` (physical units) of the vector ``u``; works on tracers."""
        return {n: self._to_x(n, u[i]) for i, n in enumerate(self.free)}

    def to_params(self, u) -> AbstractSoil:
        """The full soil (``base``'s model) for ``u``, other constants from ``base``;
        traceable."""
        x = self.to_physical(u)
        # Not ``base.replace``: that validates, and the fit must be able to hold a trial soil
        # that is not usable in order to name why (``_Evaluator.soil_problems``) and refuse it.
        return eqx.tree_at(lambda p: [getattr(p, n) for n in self.free], self.base,
                           [jnp.asarray(x[n], dtype=jnp.result_type(float)) for n in self.free])

    def to_unconstrained(self, values: dict | AbstractSoil) -> np.ndarray:
        """``u`` of the physical values (a dict or a soil; missing names from ``base``)."""
        get = (lambda n: getattr(values, n)) if isinstance(values, AbstractSoil) else (
            lambda n: values.get(n, getattr(self.base, n)))
        return np.array([self._to_u(n, get(n)) for n in self.free], dtype=float)

    def dx_du(self, u) -> np.ndarray:
        """``d x_i / d u_i`` (the transforms are separable), physical units per unit ``u``."""
        return np.array([float(jax.grad(lambda t, n=n: self._to_x(n, t))(jnp.asarray(u[i])))
                         for i, n in enumerate(self.free)])
