"""A tabulated soil: a measured loading curve ``p(eps)``, a constant-modulus relief line and
Drucker–Prager strength — the form that users of commercial hydrocodes' soil-and-foam models
have data for (a table of pressure against volumetric strain from a uniaxial or hydrostatic
test, an unloading modulus, a friction line).

It is the second implementation of :class:`jaxpen.soil.AbstractSoil`, and so runs through
every solver (MPM, 1D column, exact shock, wave-speed bound) and through the calibration without
any of them knowing it.  The law (docs/design.md, "A second soil model"):

* loading: ``p = f(eps)`` piecewise linear through ``(0, 0)`` and the table points
  ``(strain[k], pressure[k])``, with the compaction strain ``eps = 1 - rho0/rho``; past the last
  point the last segment continues (a run may overshoot a little), but the exact shock refuses a
  state past the table (:meth:`TabulatedSoil.density_limit`);
* relief and reloading: the line ``p = p_max - c_unload² (rho_max - rho)`` from the turning point
  down to ``p = 0`` (loose soil below, free to separate);
* strength: ``sqrt(J2) <= min(cohesion + friction p, yield_cap)``, 0 in tension; radial return.
"""

from __future__ import annotations

import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import equinox as eqx

from .._util import as_float_array as _array
from .interface import AbstractSoil, batch_problems, register_soil

__all__ = ["TabulatedSoil", "TabulatedHistory"]


# The default table: the paper's sand loading curve (jaxpen.SandParams) sampled at 12 strains and
# rounded to 4 digits -- so that the two models can be compared on the same problems.
_DEFAULT_STRAIN = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.18, 0.21, 0.24, 0.27, 0.30)
_DEFAULT_PRESSURE = (1.837e6, 6.396e6, 13.34e6, 24.46e6, 43.56e6, 75.05e6, 148.6e6, 245.5e6,
                     375.6e6, 587.4e6, 958.8e6, 1684e6)


class TabulatedHistory(eqx.Module):
    """Per-point history of the tabulated soil: the turning point of the relief line.

    Attributes:
        rho_max: largest density reached, kg/m³.
        p_max: the loading curve there, Pa.
    """

    rho_max: Float[Array, "..."]
    p_max: Float[Array, "..."]


@register_soil
class TabulatedSoil(AbstractSoil):
    """A soil given by a table of its loading curve, with Drucker–Prager strength (SI units).

    Defaults: the paper's sand's loading curve sampled at 12 strains, its shear modulus, and the
    Drucker–Prager line equal to Grigoryan's strength without cohesion
    (``friction = 2 alpha / sqrt 3`` with ``alpha = 0.6``); the relief line is stiffer than any
    loading segment.

    Attributes:
        rho0: initial (bulk) density, kg/m³.
        strain: compaction strains ``eps = 1 - rho0/rho`` of the table, increasing in (0, 1),
            shape (K,).
        pressure: the loading pressure at each strain, Pa, increasing and > 0, shape (K,).
        c_unload: relief / reloading sound speed ``sqrt(dp/drho)``, m/s; must exceed the
            steepest loading segment so that the relief line stays below the loading curve.
        G: shear modulus, Pa.
        friction: slope of the Drucker–Prager line ``d sqrt(J2) / dp``, dimensionless.
        cohesion: ``sqrt(J2)`` at zero pressure, Pa.
        yield_cap: cap on ``sqrt(J2)``, Pa (``inf`` = none).
    """

    rho0: Float[Array, ""] = eqx.field(converter=_array, default=1760.0)
    strain: Float[Array, " K"] = eqx.field(converter=_array, default=_DEFAULT_STRAIN)
    pressure: Float[Array, " K"] = eqx.field(converter=_array, default=_DEFAULT_PRESSURE)
    c_unload: Float[Array, ""] = eqx.field(converter=_array, default=3500.0)
    G: Float[Array, ""] = eqx.field(converter=_array, default=150e6)
    friction: Float[Array, ""] = eqx.field(converter=_array, default=2 * 0.6 / math.sqrt(3.0))
    cohesion: Float[Array, ""] = eqx.field(converter=_array, default=0.0)
    yield_cap: Float[Array, ""] = eqx.field(converter=_array, default=float("inf"))

    model_name: ClassVar[str] = "tabulated"
    units: ClassVar[dict[str, str]] = {
        "rho0": "kg/m³", "pressure": "Pa", "c_unload": "m/s", "G": "Pa", "cohesion": "Pa",
        "yield_cap": "Pa"}
    fit_transforms: ClassVar[dict[str, tuple]] = {
        "rho0": ("log", 1760.0),
        "c_unload": ("log", 3500.0),
        "G": ("log", 150e6),
        "friction": ("logit", 0.0, 3.0),
        "cohesion": ("log", 1e5),
    }
    default_free: ClassVar[tuple[str, ...]] = ("friction", "G", "c_unload")

    # --- the loading curve -----------------------------------------------------------------
    def _segment(self, eps):
        """Index ``k`` of the table segment ``[eps_k, eps_k+1]`` holding ``eps`` (with the
        implied first point ``(0, 0)``; the last segment continues past the table) and the
        segment's ends."""
        xs = jnp.concatenate([jnp.zeros((1,), self.strain.dtype), self.strain])
        ps = jnp.concatenate([jnp.zeros((1,), self.pressure.dtype), self.pressure])
        k = jnp.clip(jnp.searchsorted(xs, eps, side="right") - 1, 0, xs.shape[0] - 2)
        return xs[k], xs[k + 1], ps[k], ps[k + 1]

    def loading_curve(self, rho):
        rho = jnp.asarray(rho)
        eps = 1.0 - self.rho0 / rho
        x0, x1, p0, p1 = self._segment(eps)
        dp_deps = (p1 - p0) / (x1 - x0)
        on = eps > 0
        p = jnp.where(on, p0 + dp_deps * (eps - x0), 0.0)
        slope = jnp.where(on, dp_deps * self.rho0 / rho**2, 0.0)
        return p, slope

    # --- AbstractSoil ----------------------------------------------------------------------
    def initial_history(self, rho):
        rho = jnp.asarray(rho)
        return TabulatedHistory(rho_max=rho, p_max=jnp.zeros_like(rho))

    def compress(self, rho, history: TabulatedHistory):
        p_load, s_load = self.loading_curve(rho)
        loading = rho >= history.rho_max
        rho_max = jnp.where(loading, rho, history.rho_max)
        p_max = jnp.where(loading, p_load, history.p_max)
        cu2 = self.c_unload**2
        p_relief = p_max - cu2 * (rho_max - rho)
        open_ = p_relief <= 0  # loose soil: no tension
        p = jnp.where(loading, p_load, jnp.where(open_, 0.0, p_relief))
        slope = jnp.where(loading, s_load, jnp.where(open_, 0.0, cu2))
        return p, slope, TabulatedHistory(rho_max=rho_max, p_max=p_max)

    def relief_slope(self, rho_max):
        return self.c_unload**2 + 0.0 * jnp.asarray(rho_max)

    def yield_shear_stress(self, p):
        k = jnp.maximum(self.cohesion + self.friction * jnp.asarray(p), 0.0)
        return jnp.minimum(k, self.yield_cap)

    def density_limit(self):
        return self.rho0 / (1.0 - self.strain[-1])

    def density_limit_hint(self) -> str:
        return ("the state is past the last tabulated strain; extend the table (strain, "
                "pressure) or lower the impact velocity")

    def problems(self) -> list[str]:
        """Finite constants, signs, an increasing table inside (0, 1) and a relief line
        stiffer than every loading segment.  Concrete values only; a batch of constants (a
        leading axis, for ``vmap``) is checked member by member."""
        return batch_problems(self, _member_problems, tables=("strain", "pressure"))


def _member_problems(v: dict) -> list[str]:
    out = []
    strain, pressure = v["strain"], v["pressure"]
    if strain.ndim != 1 or pressure.shape != strain.shape or strain.size < 1:
        return [f"strain and pressure must be tables of one length >= 1 (got shapes "
                f"{strain.shape} and {pressure.shape})"]
    for name, x in v.items():
        if not np.all(np.isfinite(x)) and not (name == "yield_cap" and np.all(x > 0)):
            out.append(f"{name} must be finite (got {x})")
    if out:
        return out
    for name in ("rho0", "c_unload", "yield_cap"):
        if not v[name] > 0:
            out.append(f"{name} must be > 0 (got {float(v[name]):g})")
    for name in ("G", "friction", "cohesion"):
        if not v[name] >= 0:
            out.append(f"{name} must be >= 0 (got {float(v[name]):g})")
    if not (strain[0] > 0 and strain[-1] < 1 and np.all(np.diff(strain) > 0)):
        out.append(f"strain must increase strictly inside (0, 1) (got {strain.tolist()}); "
                   "it is the compaction strain 1 - rho0/rho")
    if not (pressure[0] > 0 and np.all(np.diff(pressure) > 0)):
        out.append(f"pressure must increase strictly from > 0 Pa (got {pressure.tolist()}); "
                   "a loading curve without a rise has no sound speed")
    if not out:
        xs, ps = np.concatenate([[0.0], strain]), np.concatenate([[0.0], pressure])
        # the steepest dp/drho of a segment is at its start: dp/deps (1 - eps)² / rho0
        steep = np.max(np.diff(ps) / np.diff(xs) * (1.0 - xs[:-1]) ** 2 / v["rho0"])
        if not v["c_unload"] ** 2 > steep:
            out.append(f"c_unload = {float(v['c_unload']):g} m/s is below the steepest "
                       f"loading segment ({math.sqrt(steep):.0f} m/s): the relief line would "
                       f"rise above the loading curve; use c_unload > {math.sqrt(steep):.0f}")
    return out
