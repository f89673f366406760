"""Grigoryan's model of soft soil (sand), as pure differentiable JAX functions, and
:class:`SandParams`, its implementation of the soil-model interface
:class:`jaxpen.soil.AbstractSoil` (the default soil of every solver).

Every function broadcasts over arrays of densities / pressures and is differentiable with
respect to every field of :class:`SandParams`.  Conventions (docs/design.md): SI units,
pressure ``p > 0`` in compression, deviator components stored along a trailing axis of
length 4 in the order ``(s_rr, s_zz, s_thth, s_rz)`` with ``s_thth = -(s_rr + s_zz)``.

The pieces (docs/design.md, "Soil model"):

* loading curve ``p = f(rho)``: power law ``M eps**n`` (``eps = 1 - rho0/rho``) up to ``rho1``,
  cubic Bézier junction (C¹ at both ends) up to ``rho4``, Hugoniot
  ``rho0 A² eps / (1 - B eps)²`` above;
* unloading / reloading ``p = f2(rho, rho_max)`` — a two-segment line whose modulus falls as
  the load falls.  **This law is an assumption of this project** (the source paper gives only
  its constants ``c0, gamma_c, gamma_p``); it lives in one swappable function,
  :func:`two_segment_unloading`;
* strength: ``J2 <= F(p) = (2 alpha p + b)² / 3`` with radial return;
* Jaumann deviator update with the axisymmetric hoop rate.

No ``jax.grad`` is used inside these functions: slopes are closed form, because the soil
model runs for every material point at every time step.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import as_float_array as _array, safe_sqrt
from .interface import AbstractSoil, radial_return as _radial_return, register_soil
from .interface import batch_problems, second_invariant

__all__ = [
    "SandParams",
    "SandHistory",
    "loading_pressure",
    "loading_slope",
    "loading_curve",
    "pressure",
    "sound_speed",
    "two_segment_unloading",
    "yield_limit",
    "yield_shear_stress",
    "second_invariant",
    "radial_return",
    "deviator_update",
    "hugoniot_limit_density",
    "check_density",
    "check_params",
    "params_problems",
    "bezier_control_points",
    "HUGONIOT_LIMIT_FRACTION",
]

#: Past ``eps = HUGONIOT_LIMIT_FRACTION / B`` the Hugoniot ``(1 - B eps)^-2`` is replaced by its
#: tangent line (a C¹, monotone continuation).  This is the documented limiter used inside jit;
#: outside jit :func:`check_density` raises instead.
HUGONIOT_LIMIT_FRACTION = 0.95

_BEZIER_NEWTON_STEPS = 12


class SandHistory(eqx.Module):
    """Per-point history of Grigoryan's sand (arrays of one shape, usually ``(N,)``).

    Attributes:
        rho_max: largest density reached, kg/m³ (the turning point of the relief line).
        p_max, slope_max: the loading curve ``f(rho_max)`` (Pa) and ``f'(rho_max)`` (m²/s²),
            carried so that the curve is evaluated once per point and step (its Bézier root
            solve dominates the cost of the soil model).
    """

    rho_max: Float[Array, "..."]
    p_max: Float[Array, "..."]
    slope_max: Float[Array, "..."]


@register_soil
class SandParams(AbstractSoil):
    """Constants of Grigoryan's sand model (SI units); defaults = the source paper's sand of
    natural moisture.  The default soil model of every solver (:class:`AbstractSoil`).

    Every field is a JAX array, so a new value never recompiles a jitted solver, and the whole
    object is a pytree that ``jax.grad`` / ``jax.vmap`` see through.  Construction from
    concrete numbers validates them (:func:`params_problems`: finite fields, signs, a loading
    curve with ``dp/drho > 0`` everywhere) and raises ``ValueError`` naming the offending
    field and the fix.

    Attributes:
        rho0: initial (bulk) density, kg/m³.
        M: power-law modulus of ``p = M eps**n``, Pa.
        n: power-law exponent (> 1 for a convex low-pressure curve), dimensionless.
        A: shock-adiabat intercept of ``D = A + B U``, m/s.
        B: shock-adiabat slope, dimensionless.
        rho1: density where the Bézier junction leaves the power law, kg/m³.
        rho4: density where the Bézier junction joins the Hugoniot, kg/m³.
        bezier_a: tangent-length parameter at ``rho1`` (the paper's alpha in (2.4)).
        bezier_b: tangent-length parameter at ``rho4`` (the paper's beta in (2.4)).
        G: shear modulus, Pa.
        alpha: tangent of the internal-friction angle in ``F(p)`` (2.5), dimensionless.
        cohesion: adhesion ``b`` in (2.5), Pa.
        c0: unloading sound speed at vanishing load, m/s.
        gamma_c: ratio of the two unloading moduli ``c_u² / c_2²`` (paper's gamma_c).
        gamma_p: the break of the unloading line sits at ``p_max / gamma_p``.
        yield_cap: optional cap on the yield shear stress ``sqrt(F)``, Pa (``inf`` = none).
    """

    rho0: Float[Array, ""] = eqx.field(converter=_array, default=1760.0)
    M: Float[Array, ""] = eqx.field(converter=_array, default=2.1e9)
    n: Float[Array, ""] = eqx.field(converter=_array, default=1.8)
    A: Float[Array, ""] = eqx.field(converter=_array, default=500.0)
    B: Float[Array, ""] = eqx.field(converter=_array, default=2.4)
    rho1: Float[Array, ""] = eqx.field(converter=_array, default=1860.0)
    rho4: Float[Array, ""] = eqx.field(converter=_array, default=2150.0)
    bezier_a: Float[Array, ""] = eqx.field(converter=_array, default=0.06)
    bezier_b: Float[Array, ""] = eqx.field(converter=_array, default=0.06)
    G: Float[Array, ""] = eqx.field(converter=_array, default=150e6)
    alpha: Float[Array, ""] = eqx.field(converter=_array, default=0.6)
    cohesion: Float[Array, ""] = eqx.field(converter=_array, default=0.0)
    c0: Float[Array, ""] = eqx.field(converter=_array, default=350.0)
    gamma_c: Float[Array, ""] = eqx.field(converter=_array, default=2.0)
    gamma_p: Float[Array, ""] = eqx.field(converter=_array, default=5.0)
    yield_cap: Float[Array, ""] = eqx.field(converter=_array, default=float("inf"))

    model_name: ClassVar[str] = "grigoryan"
    units: ClassVar[dict[str, str]] = {
        "rho0": "kg/m³", "M": "Pa", "A": "m/s", "rho1": "kg/m³", "rho4": "kg/m³", "G": "Pa",
        "cohesion": "Pa", "c0": "m/s", "yield_cap": "Pa"}
    #: ``log(x / x_ref)`` for positive constants, ``logit`` between bounds for the others;
    #: ``B``'s upper bound is capped below the Hugoniot singularity (:meth:`fit_transform`).
    fit_transforms: ClassVar[dict[str, tuple]] = {
        "rho0": ("log", 1760.0),
        "M": ("log", 2.1e9),
        "n": ("logit", 0.5, 5.0),
        "A": ("log", 500.0),
        "B": ("logit", 1.0, 4.5),
        "rho1": ("log", 1860.0),
        "rho4": ("log", 2150.0),
        "bezier_a": ("logit", 0.0, 0.5),
        "bezier_b": ("logit", 0.0, 0.5),
        "G": ("log", 150e6),
        "alpha": ("logit", 0.0, 3.0),
        "cohesion": ("log", 1e5),
        "c0": ("log", 350.0),
        "gamma_c": ("logit", 1.0, 20.0),
        "gamma_p": ("logit", 1.0, 50.0),
    }
    #: the paper's six constants
    default_free: ClassVar[tuple[str, ...]] = ("M", "n", "A", "B", "G", "alpha")

    # --- AbstractSoil ----------------------------------------------------------------------
    def loading_curve(self, rho):
        return _loading(rho, self)

    def initial_history(self, rho):
        rho = jnp.asarray(rho)
        zeros = jnp.zeros_like(rho)
        return SandHistory(rho_max=rho, p_max=zeros, slope_max=zeros)

    def compress(self, rho, history: SandHistory):
        # The loading curve at rho_max is carried, not re-evaluated: one curve per point.
        p_load, s_load = _loading(rho, self)
        loading = rho >= history.rho_max
        new = SandHistory(rho_max=jnp.where(loading, rho, history.rho_max),
                          p_max=jnp.where(loading, p_load, history.p_max),
                          slope_max=jnp.where(loading, s_load, history.slope_max))
        p, slope = _branch(rho, new, p_load, s_load, self, two_segment_unloading)
        return p, slope, new

    def relief_slope(self, rho_max):
        return self.c0**2 + self.gamma_c**2 * _loading(rho_max, self)[1]

    def yield_shear_stress(self, p):
        return yield_shear_stress(p, self)

    def density_limit(self):
        return hugoniot_limit_density(self)

    def problems(self):
        return params_problems(self)

    def density_limit_hint(self) -> str:
        return (f"it is the Hugoniot's safe strain eps = {HUGONIOT_LIMIT_FRACTION}/B (the shock "
                "adiabat is singular at eps = 1/B); lower the impact velocity or use a smaller B")

    def fit_transform(self, name: str) -> tuple:
        """The fitting space of constant ``name``; ``B`` stays below the Hugoniot singularity
        at ``rho4`` (``1 - B eps4 > 0``) of these constants."""
        spec = self.fit_transforms[name]
        if name == "B" and spec[0] == "logit":
            eps4 = 1.0 - float(self.rho0) / float(self.rho4)
            spec = ("logit", spec[1], min(spec[2], 0.98 / eps4))
        return spec


def params_problems(p: SandParams) -> list[str]:
    """Every physical constraint that the concrete constants ``p`` violate, one line each with
    the fix (empty: usable).  A batch of constants (fields with a leading axis, for ``vmap``) is
    checked member by member.  Traced constants (inside ``jit``) are not checked.

    Checked: every field finite (``yield_cap`` may be ``inf``); signs and orderings; the
    Hugoniot below its singularity at ``rho4``; and the loading curve strictly increasing,
    ``dp/drho > 0``, over every density a run can reach (``rho0`` to infinity, the Hugoniot's
    tangent-line limiter included) — exactly, from the Bernstein coefficients of the Bézier
    junction, the only piece that can fail.
    """
    return batch_problems(p, _member_problems)


def check_params(p: SandParams) -> None:
    """Raise ``ValueError`` (one line, naming the constant and the fix) for unusable constants;
    see :func:`params_problems` (:meth:`AbstractSoil.check`)."""
    p.check()


def _member_problems(v: dict) -> list[str]:
    out = []

    def need(cond, msg):
        if not bool(cond):
            out.append(msg)

    for name, x in v.items():
        if math.isnan(x) or (math.isinf(x) and not (name == "yield_cap" and x > 0)):
            out.append(f"{name} must be a finite number (got {x:g})")
    if out:
        return out
    for name in ("rho0", "M", "A", "c0"):
        need(v[name] > 0, f"{name} must be > 0 (got {v[name]:g})")
    need(v["n"] > 0, f"n must be > 0 (got {v['n']:g}); the paper's sand has n = 1.8")
    need(v["B"] > 0, f"B must be > 0 (got {v['B']:g})")
    need(v["rho1"] > v["rho0"], f"rho1 must exceed rho0 = {v['rho0']:g} kg/m^3 (got {v['rho1']:g})")
    need(v["rho4"] > v["rho1"], f"rho4 must exceed rho1 = {v['rho1']:g} kg/m^3 (got {v['rho4']:g})")
    eps4 = 1.0 - v["rho0"] / v["rho4"]
    need(1.0 - v["B"] * eps4 > 0,
         f"B = {v['B']:g} puts rho4 = {v['rho4']:g} past the Hugoniot singularity "
         f"(need 1 - B*eps4 > 0, eps4 = {eps4:.4f}); lower B or rho4")
    for name in ("bezier_a", "bezier_b"):
        need(v[name] > 0, f"{name} must be > 0 (got {v[name]:g})")
    need(v["G"] >= 0, f"G must be >= 0 Pa (got {v['G']:g}); G = 0 is shear-free sand")
    need(v["alpha"] >= 0, f"alpha must be >= 0 (got {v['alpha']:g})")
    need(v["cohesion"] >= 0, f"cohesion must be >= 0 Pa (got {v['cohesion']:g})")
    need(v["gamma_c"] >= 1, f"gamma_c must be >= 1 (got {v['gamma_c']:g})")
    need(v["gamma_p"] >= 1, f"gamma_p must be >= 1 (got {v['gamma_p']:g})")
    need(v["yield_cap"] > 0, f"yield_cap must be > 0 Pa or inf (got {v['yield_cap']:g})")
    if not out:
        rho1, rho2, rho3, rho4 = (v["rho1"], (1 + v["bezier_a"]) * v["rho1"],
                                  (1 - v["bezier_b"]) * v["rho4"], v["rho4"])
        need(_bernstein_quadratic_positive(rho2 - rho1, rho3 - rho2, rho4 - rho3),
             "bezier_a / bezier_b make the Bézier junction's rho(w) non-monotone "
             f"(rho2 = {rho2:.1f}, rho3 = {rho3:.1f} kg/m^3); use smaller values")
    if not out:
        out.extend(_loading_monotone_problems(v))
    return out


def _control_points_float(v: dict):
    """:func:`bezier_control_points` in float64 NumPy (whatever JAX's precision), for checks."""
    with np.errstate(all="ignore"):
        rho0, rho1, rho4, M, n, A, B = (np.float64(v[k]) for k in
                                        ("rho0", "rho1", "rho4", "M", "n", "A", "B"))
        eps1, eps4 = 1.0 - rho0 / rho1, 1.0 - rho0 / rho4
        p1 = M * eps1**n
        slope1 = M * n * eps1 ** (n - 1.0) * rho0 / rho1**2
        e = min(eps4, HUGONIOT_LIMIT_FRACTION / B)  # the tangent-line limiter past eps_lim
        d, k = 1.0 - B * e, rho0 * A**2
        dp4 = k * (1.0 + B * e) / d**3
        p4 = k * e / d**2 + dp4 * (eps4 - e)
        slope4 = dp4 * rho0 / rho4**2
        rho2, rho3 = (1.0 + v["bezier_a"]) * rho1, (1.0 - v["bezier_b"]) * rho4
        p2, p3 = p1 + slope1 * (rho2 - rho1), p4 - slope4 * (rho4 - rho3)
    return ((float(rho1), float(rho2), float(rho3), float(rho4)),
            (float(p1), float(p2), float(p3), float(p4)))


def _bernstein_quadratic_positive(d0, d1, d2) -> bool:
    """Whether ``d0 (1-w)² + 2 d1 w (1-w) + d2 w²`` is > 0 on all of [0, 1] (exact): iff
    ``d0, d2 > 0`` and ``d1 > -sqrt(d0 d2)``."""
    return d0 > 0 and d2 > 0 and d1 > -math.sqrt(d0 * d2)


def _loading_monotone_problems(v: dict) -> list[str]:
    """``dp/drho > 0`` on the whole loading curve, exactly.

    The power law (``M, n > 0``) and the Hugoniot below its singularity (``A, B > 0``, with its
    tangent-line continuation) are increasing by construction; on the Bézier junction
    ``dp/drho = p'(w) / rho'(w)`` with ``rho'(w) > 0`` checked before, so the sign is that of the
    Bernstein quadratic ``p'(w) / 3`` with coefficients ``p2 - p1, p3 - p2, p4 - p3``.  Where it
    dips below zero the densities are those of its roots; the fix names the largest ``M`` that
    keeps it positive (``p1, p2, p2 - p1`` scale with ``M``; the Hugoniot side does not).
    """
    (rho1, rho2, rho3, rho4), (p1, p2, p3, p4) = _control_points_float(v)
    if not all(math.isfinite(x) for x in (p1, p2, p3, p4)):
        return [f"the loading curve overflows at the Bézier junction (p1 = {p1:g}, p4 = {p4:g} "
                "Pa); M, A or rho0 is far too large"]
    d0, d1, d2 = p2 - p1, p3 - p2, p4 - p3
    if _bernstein_quadratic_positive(d0, d1, d2):
        return []
    # p'(w)/3 = a w² + b w + c < 0 between its two roots in (0, 1) (scaled: no overflow)
    scale = max(abs(d0), abs(d1), abs(d2))
    c, e1, e2 = d0 / scale, d1 / scale, d2 / scale
    a, b = c - 2 * e1 + e2, 2 * (e1 - c)
    disc = math.sqrt(max(b * b - 4 * a * c, 0.0))
    w_lo, w_hi = sorted(((-b - disc) / (2 * a), (-b + disc) / (2 * a))) if a else (0.0, 1.0)
    rc = (rho1, rho2, rho3, rho4)
    r_lo, r_hi = (float(_bernstein(np.asarray(rc), min(max(w, 0.0), 1.0))) for w in (w_lo, w_hi))
    # largest M with d1 + sqrt(d0 d2) > 0:  -a2 x² + s x + p3 > 0, x = sqrt(M)
    a2, s = p2 / v["M"], math.sqrt(d0 / v["M"] * d2)
    disc_m = s * s + 4 * a2 * p3
    if disc_m > 0:
        m_max = ((s + math.sqrt(disc_m)) / (2 * a2)) ** 2
        fix = f"use M < {m_max:.6g} Pa (or change n, A, B, rho1, rho4)"
    else:
        fix = (f"the Hugoniot's tangent at rho4 falls to p3 = {p3:.3g} Pa at rho3: lower "
               "bezier_b, or change A, B or rho4")
    return [f"the loading curve is not monotone: dp/drho < 0 on {r_lo:.0f}–{r_hi:.0f} kg/m^3 "
            f"(Bézier junction between rho1 = {rho1:g} and rho4 = {rho4:g} kg/m^3): the power law "
            f"(M = {v['M']:.4g} Pa, n = {v['n']:g}) reaches p1 = {p1:.4g} Pa at rho1, too high for "
            f"the Hugoniot (A = {v['A']:g} m/s, B = {v['B']:g}, p4 = {p4:.4g} Pa at rho4); {fix}"]


# ----------------------------------------------------------------------------------------------
# Loading curve
# ----------------------------------------------------------------------------------------------

def _strain(rho, params):
    return 1.0 - params.rho0 / rho


def _power_law(eps, params):
    """``M eps**n`` and ``dp/deps``; zero (with zero slope) for eps <= 0. Safe gradients."""
    pos = eps > 0
    e = jnp.where(pos, eps, 1.0)
    p = jnp.where(pos, params.M * e**params.n, 0.0)
    dp = jnp.where(pos, params.M * params.n * e ** (params.n - 1.0), 0.0)
    return p, dp


def _hugoniot(eps, params):
    """``rho0 A² eps / (1 - B eps)²`` and ``dp/deps``, with the tangent-line limiter past
    ``eps_lim = HUGONIOT_LIMIT_FRACTION / B``."""
    eps_lim = HUGONIOT_LIMIT_FRACTION / params.B
    k = params.rho0 * params.A**2

    def exact(e):
        d = 1.0 - params.B * e
        return k * e / d**2, k * (1.0 + params.B * e) / d**3

    beyond = eps > eps_lim
    p_in, dp_in = exact(jnp.where(beyond, eps_lim, eps))
    p = jnp.where(beyond, p_in + dp_in * (eps - eps_lim), p_in)
    return p, dp_in


def bezier_control_points(params: SandParams):
    """Control points ``(rho_i, p_i)``, i = 1..4, of the Bézier junction (docs/design.md).

    ``rho2 = (1 + bezier_a) rho1`` and ``rho3 = (1 - bezier_b) rho4`` (the paper's garbled
    "rho2 = 1 + alpha rho1"); ``p2``, ``p3`` lie on the tangents of the power law at ``rho1`` and
    of the Hugoniot at ``rho4``.  Returns two tuples of four scalars: densities (kg/m³) and
    pressures (Pa).
    """
    rho0 = params.rho0
    rho1, rho4 = params.rho1, params.rho4
    p1, dp1 = _power_law(1.0 - rho0 / rho1, params)
    p4, dp4 = _hugoniot(1.0 - rho0 / rho4, params)
    slope1 = dp1 * rho0 / rho1**2  # dp/drho = dp/deps * rho0 / rho²
    slope4 = dp4 * rho0 / rho4**2
    rho2 = (1.0 + params.bezier_a) * rho1
    rho3 = (1.0 - params.bezier_b) * rho4
    p2 = p1 + slope1 * (rho2 - rho1)
    p3 = p4 - slope4 * (rho4 - rho3)
    return (rho1, rho2, rho3, rho4), (p1, p2, p3, p4)


def _bernstein(c, w):
    u = 1.0 - w
    return u**3 * c[0] + 3 * w * u**2 * c[1] + 3 * w**2 * u * c[2] + w**3 * c[3]


def _bernstein_derivative(c, w):
    u = 1.0 - w
    return 3 * (u**2 * (c[1] - c[0]) + 2 * w * u * (c[2] - c[1]) + w**2 * (c[3] - c[2]))


def _bezier(rho, params):
    """Pressure and dp/drho on the Bézier junction for ``rho1 <= rho <= rho4``.

    ``rho(w) = rho`` is solved by safeguarded Newton steps (clipped to [0, 1]) without
    gradient, then one more Newton step with gradient: at convergence that last step carries
    exactly the implicit-function derivative ``dw = -(d rho(w)) / rho'(w)``.
    """
    rc, pc = bezier_control_points(params)
    rho_in = jnp.clip(rho, params.rho1, params.rho4)
    rc_ng = jax.tree_util.tree_map(jax.lax.stop_gradient, rc)
    target = jax.lax.stop_gradient(rho_in)
    w = (target - rc_ng[0]) / (rc_ng[3] - rc_ng[0])
    for _ in range(_BEZIER_NEWTON_STEPS):
        w = jnp.clip(w - (_bernstein(rc_ng, w) - target) / _bernstein_derivative(rc_ng, w), 0.0, 1.0)
    w = jax.lax.stop_gradient(w)
    w = w - (_bernstein(rc, w) - rho_in) / _bernstein_derivative(rc, w)
    p = _bernstein(pc, w)
    slope = _bernstein_derivative(pc, w) / _bernstein_derivative(rc, w)
    return p, slope


@jax.jit  # one program per shape: eagerly, op by op, each operation would compile apart
def _loading(rho, params):
    rho = jnp.asarray(rho)
    eps = _strain(rho, params)
    p_pow, dpe_pow = _power_law(eps, params)
    p_hug, dpe_hug = _hugoniot(eps, params)
    p_bez, slope_bez = _bezier(rho, params)
    deps_drho = params.rho0 / rho**2
    in_power = rho <= params.rho1
    in_hug = rho >= params.rho4
    p = jnp.where(in_power, p_pow, jnp.where(in_hug, p_hug, p_bez))
    slope = jnp.where(in_power, dpe_pow * deps_drho, jnp.where(in_hug, dpe_hug * deps_drho, slope_bez))
    return p, slope


def loading_pressure(rho: ArrayLike, params: SandParams) -> Array:
    """Pressure on the loading curve ``p = f(rho)`` (docs/design.md), Pa.

    Args:
        rho: density, kg/m³, any shape.  ``rho <= rho0`` gives 0 (no tension).
        params: soil constants.

    Returns:
        ``p`` with the shape of ``rho``, Pa.  Past the Hugoniot's safe strain
        ``HUGONIOT_LIMIT_FRACTION / B`` the curve continues along its tangent (documented
        limiter); called with concrete arrays outside jit, such densities raise ``ValueError``.
    """
    params.check_density(rho)
    return _loading(rho, params)[0]


def loading_slope(rho: ArrayLike, params: SandParams) -> Array:
    """``df/drho`` on the loading curve, m²/s² (the square of the loading sound speed)."""
    return _loading(rho, params)[1]


def loading_curve(rho: ArrayLike, params: SandParams) -> tuple[Array, Array]:
    """``(f(rho), df/drho)`` in one evaluation (Pa, m²/s²), for solvers that need both.

    No density check (use inside jit; the Hugoniot limiter applies past its safe strain).
    """
    return _loading(rho, params)


def hugoniot_limit_density(params: SandParams) -> Array:
    """Density (kg/m³) past which the Hugoniot limiter replaces ``(1 - B eps)^-2``."""
    return params.rho0 / (1.0 - HUGONIOT_LIMIT_FRACTION / params.B)


def check_density(rho, params: AbstractSoil) -> None:
    """Raise ``ValueError`` if any concrete density (kg/m³) lies past the model's density limit
    (for the sand the Hugoniot's safe strain); nothing for traced values
    (:meth:`AbstractSoil.check_density`)."""
    params.check_density(rho)


# ----------------------------------------------------------------------------------------------
# Unloading / reloading
# ----------------------------------------------------------------------------------------------

UnloadingLaw = Callable[..., tuple]


def two_segment_unloading(rho, rho_max, p_max, loading_slope_max, params: SandParams):
    """The project's reading of the paper's "two-segment" relief line (an ASSUMPTION).

    From the turning point ``(rho_max, p_max)`` with loading slope ``c_L² = f'(rho_max)``:
    ``c_u² = c0² + gamma_c² c_L²``; segment 1 of slope ``c_u²`` down to ``p_max / gamma_p``;
    segment 2 of slope ``c_u² / gamma_c`` down to ``p = 0`` at the residual density; zero
    below (loose sand, free to separate).  Reloading retraces the line.

    Args:
        rho, rho_max: current and maximum density, kg/m³ (``rho <= rho_max``).
        p_max, loading_slope_max: ``f(rho_max)`` (Pa) and ``f'(rho_max)`` (m²/s²).
        params: soil constants.

    Returns:
        ``(p, slope)``: pressure (Pa) and ``dp/drho`` (m²/s²) on the relief line.
    """
    cu2 = params.c0**2 + params.gamma_c**2 * loading_slope_max
    p_break = p_max / params.gamma_p
    rho_break = rho_max - (p_max - p_break) / cu2
    c2_sq = cu2 / params.gamma_c
    on_first = rho >= rho_break
    p1 = p_max - cu2 * (rho_max - rho)
    p2 = jnp.maximum(p_break - c2_sq * (rho_break - rho), 0.0)
    p = jnp.where(on_first, p1, p2)
    slope = jnp.where(on_first, cu2, jnp.where(p2 > 0, c2_sq, 0.0))
    return p, slope


def _branch(rho, history: SandHistory, p_load, s_load, params, unloading):
    """Pressure and slope on the current branch: the loading curve's ``(p_load, s_load)`` at
    ``rho`` where ``rho >= rho_max``, else the relief line from the turning point."""
    p_un, s_un = unloading(rho, history.rho_max, history.p_max, history.slope_max, params)
    loading = rho >= history.rho_max
    return jnp.where(loading, p_load, p_un), jnp.where(loading, s_load, s_un)


@functools.partial(jax.jit, static_argnames="unloading")
def _pressure_and_slope(rho, rho_max, params, unloading):
    rho = jnp.asarray(rho)
    rho_max = jnp.maximum(jnp.asarray(rho_max), params.rho0)
    p_load, s_load = _loading(rho, params)
    p_star, s_star = _loading(rho_max, params)
    return _branch(rho, SandHistory(rho_max, p_star, s_star), p_load, s_load, params, unloading)


def pressure(rho: ArrayLike, rho_max: ArrayLike, params: SandParams,
             unloading: UnloadingLaw = two_segment_unloading) -> Array:
    """Pressure (Pa) on the current branch: loading curve where ``rho >= rho_max``, else the
    relief / reloading line from ``rho_max`` (the maximum density reached, kg/m³).

    Continuous in ``rho`` and ``rho_max``.  ``unloading`` is the swappable relief law, a
    function ``(rho, rho_max, p_max, loading_slope_max, params) -> (p, dp/drho)`` such as
    :func:`two_segment_unloading`.
    """
    return _pressure_and_slope(rho, rho_max, params, unloading)[0]


def sound_speed(rho: ArrayLike, rho_max: ArrayLike, params: SandParams,
                unloading: UnloadingLaw = two_segment_unloading) -> Array:
    """Bulk sound speed ``sqrt(dp/drho)`` on the current branch, m/s (0 in loose sand)."""
    return safe_sqrt(_pressure_and_slope(rho, rho_max, params, unloading)[1])


# ----------------------------------------------------------------------------------------------
# Strength
# ----------------------------------------------------------------------------------------------

def yield_shear_stress(p: ArrayLike, params: SandParams) -> Array:
    """``sqrt(F(p)) = max(2 alpha p + b, 0) / sqrt(3)``, Pa, capped by ``params.yield_cap``.

    Written without a square root so that its gradient is finite at ``p = 0``.
    """
    k = jnp.maximum(2.0 * params.alpha * jnp.asarray(p) + params.cohesion, 0.0) / math.sqrt(3.0)
    return jnp.minimum(k, params.yield_cap)


def yield_limit(p: ArrayLike, params: SandParams) -> Array:
    """``F(p) = (2 alpha p + b)² / 3`` of (2.5), Pa²: the bound on ``J2``; 0 in tension."""
    return yield_shear_stress(p, params) ** 2


def radial_return(s: ArrayLike, p: ArrayLike, params: SandParams) -> Array:
    """Scale the deviator onto the yield surface where ``J2 > F(p)`` (the paper's
    normalisation), unchanged elsewhere.

    Args:
        s: deviator, shape ``(..., 4)``, Pa.
        p: pressure, shape ``(...)``, Pa.

    Returns:
        The returned deviator, shape ``(..., 4)``, Pa (:func:`jaxpen.soil.interface.radial_return`
        with the limit :func:`yield_shear_stress`).
    """
    return _radial_return(s, yield_shear_stress(p, params))


def deviator_update(s: ArrayLike, velocity_gradient: ArrayLike, hoop_rate: ArrayLike,
                    dt: ArrayLike, params: AbstractSoil, p: ArrayLike | None = None) -> Array:
    """One explicit step of the Jaumann deviator equation (docs/design.md), then radial return:
    :meth:`AbstractSoil.deviator_update` of ``params`` (any soil model), as a function.

    Args:
        s: deviator ``(..., 4)`` = (s_rr, s_zz, s_thth, s_rz), Pa.
        velocity_gradient: ``(..., 2, 2)``, ``L[i, j] = dv_i/dx_j`` with (r, z) ordering, 1/s.
        hoop_rate: ``D_thth = v_r / r``, shape ``(...)``, 1/s.
        dt: time step, s.
        params: soil constants (uses ``G`` and the strength).
        p: pressure (Pa) for the yield limit; ``None`` skips the return (elastic trial only).

    Returns:
        Updated deviator ``(..., 4)``, Pa.
    """
    return params.deviator_update(s, velocity_gradient, hoop_rate, dt, p)
