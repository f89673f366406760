"""Analytic relations of the source paper (docs/design.md, "Analytic relations"), differentiable in JAX.

* :func:`uniaxial_stress` — compressive axial stress ``sigma(rho) = p(rho) + q(rho)`` on the
  monotonic uniaxial-strain loading path;
* :func:`piston_shock` — the single shock driven by a piston at constant speed into sand at rest
  (the paper's (3.5)–(3.6));
* :func:`quasi_steady_force` — the paper's (3.1) for a flat end or a hemisphere;
* :func:`cone_drag_coefficient` — the paper's (3.2) with the shock density from (3.3) ("seed") or
  from (3.6) ("refined").

Every function is differentiable with respect to every field of :class:`~jaxpen.soil.SandParams`
and vmaps over its velocity argument.  The uniaxial path, the piston shock and the wave-speed bound
take any soil model (:class:`~jaxpen.soil.AbstractSoil`: its loading curve, strength, shear
modulus and relief slope); the penetration relations (3.1)–(3.3) are the paper's, for its sand.  Root solves use ``optimistix.root_find`` with
``optimistix.Bisection``; their derivatives come from the implicit function theorem (optimistix'
default ``ImplicitAdjoint``), never from unrolling the iterations.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from .._util import is_traced
from ..soil import AbstractSoil, SandParams

__all__ = [
    "ShockState",
    "uniaxial_stress",
    "uniaxial_deviator",
    "piston_shock",
    "max_wave_speed",
    "wave_speed",
    "loading_density",
    "quasi_steady_force",
    "cone_drag_coefficient",
    "cone_coefficient_from_density",
    "cone_piston_speed",
]

#: Number of grid intervals in ``ln(rho/rho0)`` used to locate the minimiser of the deviator's
#: inf-convolution (see :func:`uniaxial_deviator`); the minimiser is then refined (Hermite cubic),
#: so this only has to resolve the basin, not the value.
_Q_GRID = 256

_ROOT_RTOL = 1e-15
#: optimistix' Bisection stops only when both the bracket (kg/m³: the unknown is always a
#: density) and |residual| are below this, so every residual is written dimensionless (relative
#: to its target): a residual in Pa or m²/s² never falls below 1e-11 and the search would run
#: to ``max_steps`` (it did: 256 halvings where ~47 reach the tolerance)
_ROOT_ATOL = 1e-11


def _is_concrete(*xs) -> bool:
    return not is_traced(*xs)


# ----------------------------------------------------------------------------------------------
# Uniaxial-strain loading path
# ----------------------------------------------------------------------------------------------

def _deviator_cap(y, params):
    """Cap on ``q = |s_zz|`` at ``ln(rho/rho0) = y``: ``J2 = 3/4 q² <= k²`` -> ``q <= 2k/sqrt 3``
    with ``k = yield_shear_stress(p)`` (Grigoryan's sand: ``(2/3)(2 alpha p + b)`` without a
    yield cap); its derivative ``dq_cap/dy = (2/sqrt 3) k'(p) f'(rho) rho`` (``k'`` by one
    forward-mode tangent of the model's strength); and ``p`` (Pa)."""
    rho = params.rho0 * jnp.exp(y)
    p, dp_drho = params.loading_curve(rho)
    k, dk_dp = jax.jvp(params.yield_shear_stress, (p,), (jnp.ones_like(p),))
    scale = 2.0 / math.sqrt(3.0)
    return scale * k, scale * dk_dp * dp_drho * rho, p


def uniaxial_deviator(rho: ArrayLike, params: AbstractSoil) -> Array:
    # (docstring below; the work is jitted once per shape: op-by-op dispatch of the 257-point
    # grid and its refinement would be ~100x slower)
    return _uniaxial_deviator_jit(jnp.asarray(rho, dtype=jnp.result_type(float)), params)[0]


def _uniaxial_deviator(rho, params):
    """Deviator magnitude ``q = |s_zz|`` (Pa) after monotonic uniaxial compression from ``rho0``
    to ``rho`` (kg/m³, any shape); 0 for ``rho <= rho0``.

    The rate law is ``dq/dy = k = (4/3) G`` while ``q < c(y)`` and ``q = c(y)`` (the yield cap)
    otherwise, with ``y = ln(rho/rho0)`` and ``q(0) = 0``.  Its exact solution is the
    inf-convolution

        ``q(x) = k x + min(0, min_{0 <= y <= x} [c(y) - k y])``

    (the largest function that starts at 0, never grows faster than ``k`` and never exceeds the
    cap).  With ``b = 0`` the cap binds first (``c'(0) = 0 < k``) and releases where
    ``c'(y*) = k``, after which ``q`` grows elastically from ``c(y*)``.

    Method: ``g(y) = c(y) - k y`` is sampled on ``_Q_GRID + 1`` equally spaced points of
    ``[0, x]`` (with the closed-form ``g'``); the minimiser is refined inside the grid interval
    where ``g'`` changes sign by bisection of ``g'`` to round-off.  The minimiser is
    held fixed under differentiation (``stop_gradient``): by the envelope theorem that gives the
    exact first derivatives with respect to ``rho`` and every parameter.  The end point ``y = x``
    (cap binding now) and the elastic branch (``min = 0``) are candidates of the ``min`` with
    their full gradients.  Accuracy: round-off in ``q`` and ~1e-9 in its
    gradients; compared with an explicit capped integration of 1e5 steps and
    with finite differences in the tests.
    """
    rho = jnp.asarray(rho, dtype=jnp.result_type(float))
    k = (4.0 / 3.0) * params.G
    x = jnp.log(jnp.maximum(rho, params.rho0) / params.rho0)
    frac = jnp.linspace(0.0, 1.0, _Q_GRID + 1)
    y_grid = x[..., None] * frac  # (..., N+1)
    c_grid, dc_grid, p_grid = _deviator_cap(y_grid, params)
    g_grid = c_grid - k * y_grid

    # Locate the minimiser without gradient: the grid's argmin, then the interval next to it
    # where g' = c' - k (closed form) changes sign.  The envelope-theorem gradient below needs
    # g'(y_ref) ~ 0 to round-off.
    g_ng = jax.lax.stop_gradient(g_grid)
    d_ng = jax.lax.stop_gradient(dc_grid - k)
    x_ng = jax.lax.stop_gradient(x)
    h = x_ng / _Q_GRID
    take = lambda a, i: jnp.take_along_axis(a, i[..., None], axis=-1)[..., 0]  # noqa: E731
    jm = jnp.argmin(g_ng, axis=-1)
    j = jnp.clip(jnp.where(take(d_ng, jm) > 0, jm - 1, jm), 0, _Q_GRID - 1)  # interval [j, j+1]
    bracket = (take(d_ng, j) <= 0) & (take(d_ng, j + 1) > 0)
    # Bisection of g' = c' - k inside the bracketing interval.  A polynomial interpolant of g is
    # not enough: for n < 2 the power law's p'' ~ eps^(n-2) is singular at eps = 0, and the cap
    # often releases in the first grid intervals (measured: 5 % errors in d sigma/d alpha at
    # n = 1.26).  50 halvings reach round-off; no gradient flows through the search.
    params_ng = jax.tree_util.tree_map(jax.lax.stop_gradient, params)
    k_ng = jax.lax.stop_gradient(k)

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        up = _deviator_cap(mid, params_ng)[1] - k_ng > 0
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, 50, halve, (j * h, (j + 1) * h))
    t_root = jnp.where(bracket, (0.5 * (lo + hi)) / jnp.where(h > 0, h, 1.0) - j, 0.0)
    y_ref = jnp.clip((j + t_root) * h, 0.0, x_ng)
    # a minimiser at the end point y = x means the cap binds now: keep y = x *with* its
    # gradient there (q = c(x), dq/dx = c'(x)); an interior one is held fixed (envelope theorem)
    y_ref = jnp.where(y_ref >= x_ng, x, jax.lax.stop_gradient(y_ref))
    g_ref = _deviator_cap(y_ref, params)[0] - k * y_ref

    g_min = jnp.minimum(jnp.min(g_grid, axis=-1), g_ref)
    # also return p(rho) from the grid's end point (rho0 exp(x) = rho to 1 ulp): one fewer
    # evaluation of the loading curve to compile inside the root solves
    return k * x + jnp.minimum(g_min, 0.0), p_grid[..., -1]


_uniaxial_deviator_jit = jax.jit(_uniaxial_deviator)
uniaxial_deviator.__doc__ = _uniaxial_deviator.__doc__


def uniaxial_stress(rho: ArrayLike, params: AbstractSoil) -> Array:
    """Compressive axial stress ``sigma = p + q`` (Pa, compression positive) on the monotonic
    uniaxial-strain loading path from the stress-free state (docs/design.md).

    Args:
        rho: density, kg/m³, any shape (0 stress for ``rho <= rho0``).
        params: soil constants.

    Returns:
        ``sigma`` with the shape of ``rho``, Pa.  ``p`` is the soil model's loading curve and
        ``q = |s_zz|`` is :func:`uniaxial_deviator`.
    """
    rho = jnp.asarray(rho, dtype=jnp.result_type(float))
    params.check_density(rho)  # a clear error past the model's density limit (concrete only)
    return _uniaxial_stress_jit(rho, params)


def _uniaxial_stress(rho, params):
    q, p = _uniaxial_deviator(rho, params)
    return p + q


_uniaxial_stress_jit = jax.jit(_uniaxial_stress)


# ----------------------------------------------------------------------------------------------
# Piston shock
# ----------------------------------------------------------------------------------------------

class ShockState(eqx.Module):
    """State behind a steady shock in uniaxial strain (sand ahead at rest, stress-free).

    Attributes:
        density: density behind the shock, kg/m³.
        stress: compressive axial stress behind the shock, Pa (compression positive).
        shock_speed: shock speed relative to the sand ahead, m/s.
        particle_velocity: velocity behind the shock (= the piston speed), m/s.
    """

    density: Float[Array, "..."]
    stress: Float[Array, "..."]
    shock_speed: Float[Array, "..."]
    particle_velocity: Float[Array, "..."]


def _bisect_root(fn, lower, upper, args):
    """Scalar root of increasing, dimensionless ``fn(y, args)`` on ``[lower, upper]``; IFT
    derivatives."""
    solver = optx.Bisection(rtol=_ROOT_RTOL, atol=_ROOT_ATOL, flip=False)
    adjoint = optx.ImplicitAdjoint()  # derivatives by the implicit function theorem
    sol = optx.root_find(fn, solver, 0.5 * (lower + upper), args,
                         # ~50 halvings reach atol from an interval of ~1e3 kg/m³
                         options=dict(lower=lower, upper=upper), max_steps=256, throw=False,
                         adjoint=adjoint)
    return sol.value


def _rayleigh_residual(rho, args):
    u, params = args  # dimensionless (see _ROOT_ATOL): the Rayleigh line over U²
    return _uniaxial_stress(rho, params) * (1.0 / params.rho0 - 1.0 / rho) / u**2 - 1.0


def _check_positive(name, value):
    if _is_concrete(value):
        v = np.asarray(value)
        if v.size and not np.all(v > 0):
            raise ValueError(f"{name} must be > 0 (got {v.min():g}); it is a speed of "
                             "compression into the sand, in m/s")


def _piston_shock_scalar(u, params):
    lower = params.rho0
    upper = params.density_limit()
    rho = _bisect_root(_rayleigh_residual, lower, upper, (u, params))
    # the stress from the Rayleigh line itself, sigma = U² rho0 rho / (rho - rho0): equal to
    # sigma(rho) at the root (to ~1e-14 relative), identically so along the solution, hence with
    # the same derivatives -- and one fewer copy of sigma(rho) to compile
    sigma = u**2 * params.rho0 * rho / (rho - params.rho0)
    return ShockState(density=rho, stress=sigma, shock_speed=sigma / (params.rho0 * u),
                      particle_velocity=jnp.asarray(u, dtype=rho.dtype) + 0.0 * rho)


def piston_shock(velocity: ArrayLike, params: AbstractSoil) -> ShockState:
    """Shock driven by a piston at constant ``velocity`` (m/s, > 0) into soil at rest.

    Solves ``sigma(rho) (1/rho0 - 1/rho) = U²`` (the paper's (3.6) with ``u0 = sigma0 = 0``) for
    the density behind the shock by bisection on ``[rho0, params.density_limit()]`` (the
    residual is increasing in ``rho`` for a loading curve that is convex enough to carry a
    single shock), then ``D = sigma / (rho0 U)``.

    Args:
        velocity: piston speed ``U``, m/s, scalar or any shape (vmapped element-wise).
        params: the soil model with its constants (a single, unbatched one).

    Returns:
        :class:`ShockState` with fields of the shape of ``velocity``.

    Raises:
        ValueError: (concrete inputs only) ``velocity <= 0``, or a shock density past the
            model's density limit (Grigoryan's sand: the Hugoniot's safe strain ``0.95/B``,
            where it switches to its limiter; a tabulated soil: the last tabulated density).
    """
    u = jnp.asarray(velocity, dtype=jnp.result_type(float))
    _check_positive("velocity", u)
    if _is_concrete(u, params) and u.size:
        lim = params.density_limit()
        sig_lim = _uniaxial_stress_jit(lim, params)  # jitted: eager dispatch costs ~1 s
        u_max = float(jnp.sqrt(sig_lim * (1.0 / params.rho0 - 1.0 / lim)))
        if float(jnp.max(u)) >= u_max:
            raise ValueError(
                f"piston speed {float(jnp.max(u)):g} m/s drives the soil past its density limit "
                f"(rho = {float(lim):.1f} kg/m^3, reached at U = {u_max:.1f} m/s): "
                f"{params.density_limit_hint()}")
    out = _piston_shock_batch(u.reshape(-1), params)
    return jax.tree_util.tree_map(lambda a: a.reshape(u.shape), out)


_piston_shock_batch = jax.jit(jax.vmap(_piston_shock_scalar, in_axes=(0, None)))


@functools.lru_cache(maxsize=64)
def default_max_wave_speed(max_velocity: float, model: type = SandParams) -> float:
    """:func:`max_wave_speed` of a soil model's default constants (default: the paper's
    sand), cached per velocity and model, m/s."""
    return max_wave_speed(float(max_velocity), model())


def max_wave_speed(max_velocity: float, params: AbstractSoil | None = None) -> float:
    """The fastest wave in soil struck by a body at up to ``max_velocity`` (m/s), m/s.

    The P-wave of the relief branch just behind a piston shock at ``max_velocity``:
    ``sqrt(params.relief_slope(rho*) + 4G / (3 rho*))`` (Grigoryan's sand:
    ``c0² + gamma_c² f'(rho*)``, the unloading bulk slope of
    :func:`jaxpen.soil.two_segment_unloading` at the turning point, plus shear).  The shock
    density ``rho*`` is taken without strength, which puts it higher (a bound from above).
    Every explicit solver of the project sizes its time step with this one function.

    Concrete numbers (a Python float), also when called while tracing; :func:`wave_speed`
    is the same bound as a traced, differentiable array.

    Args:
        max_velocity: body speed, m/s (> 0).
        params: the soil model with its constants (default the paper's sand).
    """
    params = SandParams() if params is None else params
    with jax.ensure_compile_time_eval():
        v = float(max_velocity)
        top, p_top, c = (float(x) for x in _bound_and_top_state(v, params))
        if p_top * (1.0 / float(params.rho0) - 1.0 / top) - v * v <= 0:
            raise ValueError(f"no shock state below the density limit of "
                             f"{type(params).__name__} for {v:g} m/s: "
                             f"{params.density_limit_hint()}")
        return c


@jax.jit
def _bound_and_top_state(max_velocity, params):
    # compiled once per soil model: every run's checks ask for the bound, which op by op
    # costs ~0.15 s of dispatch (three 1001-point searches)
    top = params.density_limit() * (1.0 - 1e-6)
    return top, params.loading_curve(top)[0], wave_speed(max_velocity, params)


def wave_speed(max_velocity: ArrayLike, params: AbstractSoil) -> Array:
    """:func:`max_wave_speed` as a traced array, m/s: continuous and differentiable in the
    soil constants (and in ``max_velocity``, m/s), for a time step that follows a trial soil
    inside ``jit``, ``vmap`` and ``jacfwd`` (``SimConfig(soil_time_step=True)``).

    The strength-free shock density ``rho*`` solves the Rayleigh line ``p(rho) (1/rho0 -
    1/rho) = V²`` by three nested 1001-point grids over ``[rho0, density_limit]`` (1e-9 of
    the range), found on the constants' values; its derivative is the implicit one,
    ``-(dg/dθ) / (dg/drho)``, by one Newton step whose value is zero.  Past the density
    limit (no shock state) the result is NaN: :func:`max_wave_speed` names that case.
    """
    v = jnp.asarray(max_velocity)
    frozen, v_frozen = jax.lax.stop_gradient((params, v))

    def rayleigh(rho, soil, speed):  # increasing in rho
        return soil.loading_curve(rho)[0] * (1.0 / soil.rho0 - 1.0 / rho) - speed**2

    lo = jnp.asarray(frozen.rho0, dtype=jnp.result_type(frozen.rho0, float))
    hi = jnp.asarray(frozen.density_limit(), lo.dtype) * (1.0 - 1e-6)
    found = rayleigh(hi, frozen, v_frozen) > 0
    s = jnp.linspace(0.0, 1.0, 1001, dtype=lo.dtype)
    for _ in range(3):
        grid = lo + (hi - lo) * s
        k = jnp.maximum(jnp.argmax(rayleigh(grid, frozen, v_frozen) > 0), 1)
        lo, hi = grid[k - 1], grid[k]
    rho_s = 0.5 * (lo + hi)
    # value rho_s; tangent -(dg/dtheta + dg/dV) / (dg/drho), the implicit one
    g = rayleigh(rho_s, params, v)
    slope = jax.grad(rayleigh)(rho_s, frozen, v_frozen)
    rho_s = rho_s - (g - jax.lax.stop_gradient(g)) / slope
    relief = params.relief_slope(rho_s)
    c = jnp.sqrt(relief + 4.0 * params.G / (3.0 * rho_s))
    return jnp.where(found, c, jnp.nan)


def _loading_residual(rho, args):
    p_target, params = args  # dimensionless (see _ROOT_ATOL)
    return params.loading_curve(rho)[0] / p_target - 1.0


def loading_density(pressure: ArrayLike, params: SandParams) -> Array:
    """Inverse of the loading curve: the density (kg/m³) with ``loading_pressure(rho) = p``.

    Bisection on ``[rho0, hugoniot_limit_density]``; derivatives by the implicit function
    theorem.  ``pressure`` in Pa, > 0, any shape.
    """
    p = jnp.asarray(pressure, dtype=jnp.result_type(float))
    _check_positive("pressure", p)
    if _is_concrete(p, params) and p.size:
        p_lim = float(params.loading_curve(params.density_limit())[0])
        if float(jnp.max(p)) >= p_lim:
            raise ValueError(f"pressure {float(jnp.max(p)):g} Pa is past the Hugoniot's safe "
                             f"strain (p = {p_lim:g} Pa); lower the velocity or B")

    return _loading_density_batch(p.reshape(-1), params).reshape(p.shape)


def _loading_density_scalar(p, params):
    return _bisect_root(_loading_residual, params.rho0, params.density_limit(),
                        (p, params))


_loading_density_batch = jax.jit(jax.vmap(_loading_density_scalar, in_axes=(0, None)))


# ----------------------------------------------------------------------------------------------
# Penetration estimates (docs/design.md, "Analytic relations")
# ----------------------------------------------------------------------------------------------

def _nose_geometry(nose, radius):
    """``(l, d)`` of (3.1) in metres: flat end -> compacted core ``l = R``, ``d = 2R``;
    hemisphere -> separation at 60°, ``l = R (1 - cos 60°)``, ``d = 2 R sin 60°``."""
    if isinstance(nose, str):
        kind = nose.lower()
        if radius is None:
            raise ValueError(f'nose="{nose}" needs radius=... (m)')
    else:
        kind = {"FlatNose": "flat", "Hemisphere": "hemisphere"}.get(type(nose).__name__)
        if kind is None:
            raise ValueError(f"quasi_steady_force supports FlatNose and Hemisphere noses, got "
                             f"{type(nose).__name__}; for a cone use cone_drag_coefficient")
        if radius is not None:
            raise ValueError("give the radius either on the nose object or as radius=, not both")
        radius = nose.radius
    radius = jnp.asarray(radius, dtype=jnp.result_type(float))
    _check_positive("radius", radius)
    if kind == "flat":
        return radius, 2.0 * radius
    if kind == "hemisphere":
        sep = np.deg2rad(60.0)
        return radius * (1.0 - np.cos(sep)), 2.0 * radius * np.sin(sep)
    raise ValueError(f'nose must be "flat" or "hemisphere" (got "{nose}")')


def quasi_steady_force(velocity: ArrayLike, nose, params: SandParams,
                       drag_coefficient: ArrayLike = 1.0, *, radius: ArrayLike | None = None
                       ) -> Array:
    """Quasi-steady resistance force of the paper's (3.1), N:
    ``F = Cx (1 + 4 alpha l/d) S rho0 V² / 2`` with ``S = pi d² / 4``.

    Args:
        velocity: penetration speed ``V``, m/s, any shape.
        nose: ``"flat"`` or ``"hemisphere"`` (then ``radius=`` in m), or an object of class
            ``FlatNose`` / ``Hemisphere`` with a ``.radius`` attribute (m).
        params: soil constants (uses ``rho0`` and ``alpha``).
        drag_coefficient: ``Cx`` (the paper uses 1).
        radius: nose radius ``R``, m, when ``nose`` is a string.

    Returns:
        ``F`` (N), the shape of ``velocity`` broadcast with ``radius`` / ``drag_coefficient``.
        Flat end: compacted core ``l = R, d = 2R``; hemisphere: flow separation at 60°,
        ``l = 0.5 R, d = sqrt(3) R``.
    """
    v = jnp.asarray(velocity, dtype=jnp.result_type(float))
    l, d = _nose_geometry(nose, radius)
    area = np.pi * d**2 / 4.0
    return drag_coefficient * (1.0 + 4.0 * params.alpha * l / d) * area * params.rho0 * v**2 / 2.0


def cone_coefficient_from_density(density: ArrayLike, half_angle_deg: ArrayLike,
                                  params: SandParams, friction_angle_deg: float = 30.0) -> Array:
    """``Cx`` of a cone from the shock density, the paper's (3.2) divided by its ``S``.

    The paper's (3.2) reads ``p = (2 sin²β / b) [b a^(ν/2) - (a^(ν/2-1) - 1)/(ν-2)
    + (a^(ν/2) - 1)/ν] S`` with ``S = pi h² tan²β`` the cross-section of the cone at depth ``h``,
    and calls the bracketed expression a "constant dimensionless contact pressure"; its ``Cx``
    is "(3.2) divided by the cross-section area".  This project reads (3.2) as the resistance
    force in units of ``rho0 V² / 2``, so

        ``Cx = F / (½ rho0 V² S) = (2 sin²β / b) [b a^(ν/2) - (a^(ν/2-1) - 1)/(ν-2)
        + (a^(ν/2) - 1)/ν]``,

    with ``b = rho0/rho``, ``a = 1/(1 - b)``, ``ν = 2 sin φ / (1 + sin φ)``, ``φ`` the friction
    angle (30° in the paper), normalised with ``rho0`` as in the paper's (3.4).  ``V`` enters only
    through ``rho``.  (An interpretation of a garbled formula: docs/design.md.)

    Args:
        density: shock density, kg/m³ (> rho0), any shape.
        half_angle_deg: cone half-angle ``β``, degrees.
        params: soil constants (uses ``rho0``).
        friction_angle_deg: ``φ``, degrees.
    """
    beta = jnp.deg2rad(jnp.asarray(half_angle_deg, dtype=jnp.result_type(float)))
    sin_phi = np.sin(np.deg2rad(friction_angle_deg))
    nu = 2.0 * sin_phi / (1.0 + sin_phi)
    rho = jnp.asarray(density, dtype=jnp.result_type(float))
    b = params.rho0 / rho
    a = 1.0 / (1.0 - b)
    bracket = (b * a ** (nu / 2) - (a ** (nu / 2 - 1) - 1.0) / (nu - 2.0)
               + (a ** (nu / 2) - 1.0) / nu)
    return 2.0 * jnp.sin(beta) ** 2 / b * bracket


def cone_piston_speed(velocity: ArrayLike, half_angle_deg: ArrayLike) -> Array:
    """Piston speed ``U = V sin β`` (m/s) of the refined cone method: the component of the
    penetration speed ``V`` (m/s) normal to the cone's surface, half-angle ``β`` in degrees
    (the paper prints ``V sin²β`` but squares ``V sin β``)."""
    return jnp.asarray(velocity) * jnp.sin(jnp.deg2rad(jnp.asarray(half_angle_deg)))


def cone_drag_coefficient(velocity: ArrayLike, half_angle_deg: ArrayLike, params: SandParams,
                          method: str = "seed", friction_angle_deg: float = 30.0) -> Array:
    """Drag coefficient ``Cx`` of a cone of half-angle ``β`` penetrating at ``V`` (docs/design.md).

    The shock density that (3.2) needs comes from

    * ``method="seed"``: the paper's (3.3) shock pressure ``p = rho0 tan²β V²``, then the density
      on the loading curve, ``loading_pressure(rho) = p`` (:func:`loading_density`);
    * ``method="refined"``: (3.6), ``sigma(rho) (1/rho0 - 1/rho) = V² sin²β`` with the uniaxial
      ``sigma`` of :func:`uniaxial_stress`, i.e. :func:`piston_shock` at ``U = V sin β`` (the
      paper prints ``U = V sin²β`` but squares ``V sin β``).

    Then :func:`cone_coefficient_from_density`.  Both root solves are bisections with
    implicit-function-theorem derivatives.

    Args:
        velocity: ``V``, m/s, > 0, any shape.
        half_angle_deg: ``β``, degrees, in (0, 90); broadcast with ``velocity``.
        params: soil constants.
        method: ``"seed"`` or ``"refined"``.
        friction_angle_deg: ``φ`` of ``ν``, degrees (the paper: 30).

    Returns:
        ``Cx`` (dimensionless), the broadcast shape of ``velocity`` and ``half_angle_deg``.
    """
    v = jnp.asarray(velocity, dtype=jnp.result_type(float))
    beta_deg = jnp.asarray(half_angle_deg, dtype=jnp.result_type(float))
    _check_positive("velocity", v)
    if _is_concrete(beta_deg):
        bd = np.asarray(beta_deg)
        if not np.all((bd > 0) & (bd < 90)):
            raise ValueError(f"half_angle_deg must lie in (0, 90) degrees (got {bd})")
    v, beta_deg = jnp.broadcast_arrays(v, beta_deg)
    beta = jnp.deg2rad(beta_deg)
    if method == "seed":
        rho = loading_density(params.rho0 * jnp.tan(beta) ** 2 * v**2, params)
    elif method == "refined":
        rho = piston_shock(cone_piston_speed(v, beta_deg), params).density
    else:
        raise ValueError(f'method must be "seed" or "refined" (got "{method}")')
    return cone_coefficient_from_density(rho, beta_deg, params, friction_angle_deg)
