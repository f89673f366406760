"""Analytic relations (docs/design.md): uniaxial path, piston shock, (3.1), (3.2)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpen import SandParams, analytic, soil
from helpers import central_difference, with_field

P = SandParams()
CONSTANTS = ("A", "B", "M", "n", "G", "alpha")


def _agrees_to_printed_digits(value, printed: str, unit: float = 1.0):
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    half_ulp = 0.5 * 10.0 ** (-decimals)
    assert abs(float(value) / unit - float(printed)) <= half_ulp * (1 + 1e-9), (value, printed)


def _capped_euler(rho, params, steps=100_000):
    """Independent reference for q: explicit capped integration of dq = (4/3) G d ln(rho)."""
    x = np.log(rho / float(params.rho0))
    y = np.linspace(0.0, x, steps + 1)
    p = np.asarray(soil.loading_pressure(float(params.rho0) * np.exp(y), params))
    cap = 2.0 / np.sqrt(3.0) * np.asarray(soil.yield_shear_stress(p, params))
    k, h, q = 4.0 / 3.0 * float(params.G), x / steps, 0.0
    for c in cap[1:]:
        q = min(q + k * h, c)
    return q


# ---------------------------------------------------------------------------------------------
# uniaxial_stress
# ---------------------------------------------------------------------------------------------

def test_uniaxial_elastic_branch_when_cap_does_not_bind():
    params = P.replace(cohesion=20e6)  # cap (2/3) b = 13.3 MPa: elastic up to ln(rho/rho0) ~ 0.067
    rho = jnp.array([1761.0, 1780.0, 1820.0, 1860.0])
    x = np.log(np.asarray(rho) / 1760.0)
    q_el = 4.0 / 3.0 * 150e6 * x
    assert np.all(q_el < 2.0 / 3.0 * 20e6)
    np.testing.assert_allclose(analytic.uniaxial_stress(rho, params),
                               soil.loading_pressure(rho, params) + q_el, rtol=1e-13)


RHO = jnp.array([1765.0, 1800.0, 2050.0, 2300.0])  # one shape for all: one compilation


def test_uniaxial_cap_binds_at_low_pressure_then_releases():
    q = np.asarray(analytic.uniaxial_deviator(RHO, P))
    p = np.asarray(soil.loading_pressure(RHO, P))
    cap = 2.0 / 3.0 * 2 * 0.6 * p
    # b = 0: the cap (2/3)(2 alpha p) grows from 0 more slowly than (4/3) G ln(rho/rho0)
    np.testing.assert_allclose(q[:2], cap[:2], rtol=1e-12)
    # later it releases: below the cap, growing elastically, dsigma/drho = f' + (4/3) G / rho
    assert np.all(q[2:] < 0.5 * cap[2:])
    dsig = jax.vmap(jax.grad(analytic.uniaxial_stress), (0, None))(RHO, P)
    slope = np.asarray(soil.loading_slope(RHO, P))
    np.testing.assert_allclose(dsig[2:], slope[2:] + 4.0 / 3.0 * 150e6 / RHO[2:], rtol=1e-12)
    # while the cap binds: dsigma/drho = f' (1 + (4/3) alpha)
    np.testing.assert_allclose(dsig[:2], slope[:2] * (1 + 4.0 / 3.0 * 0.6), rtol=1e-12)
    assert float(analytic.uniaxial_stress(1700.0, P)) == 0.0


@pytest.mark.parametrize("rho", [1800.0, 1900.0, 2100.0, 2294.0])
def test_uniaxial_deviator_matches_capped_integration(rho):
    # explicit capped Euler has O(h) error at the release point: 1e5 steps -> ~1e-8 relative
    np.testing.assert_allclose(analytic.uniaxial_deviator(rho, P), _capped_euler(rho, P),
                               rtol=1e-7)


def _with_constants(theta, names=CONSTANTS, base=P):
    """``base`` with the fields ``names`` set from the vector ``theta`` (one compile for all)."""
    return eqx.tree_at(lambda q: tuple(getattr(q, k) for k in names), base,
                       tuple(theta[i] for i in range(len(names))))


def _theta(names=CONSTANTS, base=P):
    return jnp.array([float(getattr(base, k)) for k in names])


def _assert_close(a, b, rtol, atol):
    """``|a - b| <= atol + rtol |b|`` element-wise, ``atol`` an array (numpy's helper wants a
    scalar); reports the worst relative error."""
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.isfinite(a))
    bad = np.abs(a - b) > atol + rtol * np.abs(b)
    rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-300)
    assert not bad.any(), f"max rel err {rel.max():.3e}\n{a}\n{b}"


def _fd_columns(f, theta0, rel_step=1e-5):
    """Central differences of vector ``f`` w.r.t. each component of ``theta0`` -> (out, n)."""
    cols = []
    for i in range(theta0.shape[0]):
        h = rel_step * abs(float(theta0[i]))
        e = jnp.zeros_like(theta0).at[i].set(h)
        cols.append((np.asarray(f(theta0 + e)) - np.asarray(f(theta0 - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def test_uniaxial_vmap_and_gradients():
    rho = RHO
    np.testing.assert_allclose(jax.vmap(analytic.uniaxial_stress, (0, None))(rho, P),
                               analytic.uniaxial_stress(rho, P), rtol=1e-14)
    names = CONSTANTS + ("cohesion",)
    base = with_field(P, "cohesion", 1e5)
    theta0 = _theta(names, base)

    def f(theta):
        return analytic.uniaxial_stress(rho, _with_constants(theta, names, base))

    jac = np.asarray(jax.jacfwd(f)(theta0))
    fd = _fd_columns(f, theta0)
    scale = np.abs(np.asarray(f(theta0)))[:, None] / np.abs(np.asarray(theta0))[None, :]
    _assert_close(jac, fd, rtol=1e-6, atol=1e-9 * scale)
    # and with respect to the density itself (vmap of grad)
    drho = jax.vmap(jax.grad(analytic.uniaxial_stress), (0, None))(rho, P)
    for r, d in zip(np.asarray(rho), np.asarray(drho)):
        np.testing.assert_allclose(d, central_difference(lambda v: analytic.uniaxial_stress(v, P),
                                                         r, rel_step=1e-6), rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# piston_shock
# ---------------------------------------------------------------------------------------------

def test_piston_shock_check_numbers():
    s = analytic.piston_shock(276.0, P)
    _agrees_to_printed_digits(s.density, "2294")
    _agrees_to_printed_digits(s.stress, "575.9", 1e6)
    _agrees_to_printed_digits(s.shock_speed, "1185.6")
    # the state satisfies the jump conditions it was solved from
    rho0 = 1760.0
    np.testing.assert_allclose(float(s.stress) * (1 / rho0 - 1 / float(s.density)), 276.0**2,
                               rtol=1e-12)
    np.testing.assert_allclose(rho0 * float(s.shock_speed),  # mass: rho0 D = rho (D - U)
                               float(s.density) * (float(s.shock_speed) - 276.0), rtol=1e-12)


def test_piston_shock_vmap_and_validation():
    u = jnp.array([50.0, 100.0, 276.0, 400.0])
    batched = jax.vmap(lambda v: analytic.piston_shock(v, P))(u)
    direct = analytic.piston_shock(u, P)
    loop = [analytic.piston_shock(float(v), P) for v in u]
    for field in ("density", "stress", "shock_speed"):
        np.testing.assert_allclose(getattr(batched, field), [getattr(s, field) for s in loop],
                                   rtol=1e-12)
        np.testing.assert_allclose(getattr(direct, field), getattr(batched, field), rtol=1e-14)
    assert np.all(np.diff(np.asarray(batched.stress)) > 0)
    with pytest.raises(ValueError, match="velocity"):
        analytic.piston_shock(-1.0, P)
    with pytest.raises(ValueError, match="Hugoniot"):
        analytic.piston_shock(5000.0, P)


def test_piston_shock_gradients():
    # theta = (U, A, B, M, n, G, alpha): one compile for all columns, forward and reverse
    theta0 = jnp.concatenate([jnp.array([276.0]), _theta()])

    def state(theta):
        s = analytic.piston_shock(theta[0], _with_constants(theta[1:]))
        return jnp.stack([s.density, s.stress, s.shock_speed])

    fd = _fd_columns(state, theta0)  # (3 outputs, 7 inputs)
    scale = np.abs(np.asarray(state(theta0)))[:, None] / np.abs(np.asarray(theta0))[None, :]
    # reverse mode: every component of the stress gradient
    grad = np.asarray(jax.jit(jax.grad(lambda th: state(th)[1]))(theta0))  # one program
    _assert_close(grad, fd[1], rtol=1e-6, atol=1e-9 * scale[1])
    # forward mode: one jvp along a direction that moves every input by a different relative
    # amount (all three outputs), against the finite-difference directional derivative.  One
    # jvp rather than a 7-column jacfwd: the same check of the tangent rules, half the compile.
    direction = theta0 * jnp.array([0.3, -1.0, 0.7, 1.3, -0.5, 0.9, -1.1])
    _, jvp = jax.jvp(state, (theta0,), (direction,))
    h = 1e-5
    fd_dir = (np.asarray(state(theta0 + h * direction))
              - np.asarray(state(theta0 - h * direction))) / (2 * h)
    _assert_close(jvp, fd_dir, rtol=1e-6, atol=0.0)
    _assert_close(jvp, fd @ np.asarray(direction), rtol=1e-6, atol=0.0)


# ---------------------------------------------------------------------------------------------
# (3.1) quasi-steady force
# ---------------------------------------------------------------------------------------------

class FlatNose:  # stand-ins for jaxpen.bodies: only the class name and .radius matter
    def __init__(self, radius):
        self.radius = radius


class Hemisphere:
    def __init__(self, radius):
        self.radius = radius


def test_quasi_steady_force_values():
    R, V, rho0, a = 0.01, 276.0, 1760.0, 0.6
    flat = (1 + 4 * a * R / (2 * R)) * np.pi * (2 * R) ** 2 / 4 * rho0 * V**2 / 2
    l_h, d_h = R * (1 - np.cos(np.pi / 3)), 2 * R * np.sin(np.pi / 3)
    hemi = (1 + 4 * a * l_h / d_h) * np.pi * d_h**2 / 4 * rho0 * V**2 / 2
    np.testing.assert_allclose(analytic.quasi_steady_force(V, "flat", P, radius=R), flat,
                               rtol=1e-14)
    np.testing.assert_allclose(analytic.quasi_steady_force(V, FlatNose(R), P), flat, rtol=1e-14)
    np.testing.assert_allclose(analytic.quasi_steady_force(V, "hemisphere", P, radius=R), hemi,
                               rtol=1e-14)
    np.testing.assert_allclose(analytic.quasi_steady_force(V, Hemisphere(R), P, 1.3),
                               1.3 * hemi, rtol=1e-14)
    assert 45e3 < flat < 47e3  # the paper's (3.1): ~46 kN for this case
    with pytest.raises(ValueError):
        analytic.quasi_steady_force(V, "flat", P)
    with pytest.raises(ValueError, match="cone"):
        analytic.quasi_steady_force(V, type("Cone", (), {"radius": R})(), P)


def test_quasi_steady_force_gradients_and_vmap():
    V = jnp.array([100.0, 276.0, 400.0])
    out = jax.vmap(lambda v: analytic.quasi_steady_force(v, "flat", P, radius=0.01))(V)
    np.testing.assert_allclose(out, analytic.quasi_steady_force(V, "flat", P, radius=0.01),
                               rtol=1e-14)
    for name in ("alpha", "rho0"):
        x0 = float(getattr(P, name))

        def f(v):
            return analytic.quasi_steady_force(276.0, "hemisphere", with_field(P, name, v),
                                               radius=0.01)

        np.testing.assert_allclose(jax.grad(f)(x0), central_difference(f, x0), rtol=1e-7)
    dv = jax.grad(lambda v: analytic.quasi_steady_force(v, "flat", P, radius=0.01))(276.0)
    np.testing.assert_allclose(dv, 2 * float(out[1]) / 276.0, rtol=1e-13)


# ---------------------------------------------------------------------------------------------
# (3.2) cone drag coefficient
# ---------------------------------------------------------------------------------------------

def _cx_by_hand(rho, beta_deg, rho0=1760.0, phi_deg=30.0):
    beta, phi = np.deg2rad(beta_deg), np.deg2rad(phi_deg)
    nu = 2 * np.sin(phi) / (1 + np.sin(phi))
    b = rho0 / rho
    a = 1 / (1 - b)
    return 2 * np.sin(beta) ** 2 / b * (b * a ** (nu / 2) - (a ** (nu / 2 - 1) - 1) / (nu - 2)
                                        + (a ** (nu / 2) - 1) / nu)


@pytest.mark.parametrize("beta_deg", [30.0, 50.0])
def test_cone_drag_coefficient_values(beta_deg):
    V = 225.0
    beta = np.deg2rad(beta_deg)
    cx_seed = float(analytic.cone_drag_coefficient(V, beta_deg, P, method="seed"))
    rho_seed = float(analytic.loading_density(1760.0 * np.tan(beta) ** 2 * V**2, P))
    np.testing.assert_allclose(soil.loading_pressure(rho_seed, P),
                               1760.0 * np.tan(beta) ** 2 * V**2, rtol=1e-12)
    np.testing.assert_allclose(cx_seed, _cx_by_hand(rho_seed, beta_deg), rtol=1e-12)

    cx_ref = float(analytic.cone_drag_coefficient(V, beta_deg, P, method="refined"))
    rho_ref = float(analytic.piston_shock(V * np.sin(beta), P).density)
    sigma = float(analytic.uniaxial_stress(rho_ref, P))
    np.testing.assert_allclose(sigma * (1 / 1760.0 - 1 / rho_ref), (V * np.sin(beta)) ** 2,
                               rtol=1e-11)
    np.testing.assert_allclose(cx_ref, _cx_by_hand(rho_ref, beta_deg), rtol=1e-12)
    with pytest.raises(ValueError, match="method"):
        analytic.cone_drag_coefficient(V, beta_deg, P, method="other")
    with pytest.raises(ValueError, match="half_angle"):
        analytic.cone_drag_coefficient(V, 95.0, P)


@pytest.mark.parametrize("method", ["seed", "refined"])
def test_cone_drag_coefficient_gradients_and_vmap(method):
    V = jnp.array([150.0, 225.0, 400.0])
    batched = jax.vmap(lambda v: analytic.cone_drag_coefficient(v, 30.0, P, method=method))(V)
    direct = analytic.cone_drag_coefficient(V, 30.0, P, method=method)
    np.testing.assert_allclose(batched, direct, rtol=1e-13)
    theta0 = jnp.concatenate([jnp.array([225.0]), _theta()])  # V and the six constants

    def f(theta):
        return analytic.cone_drag_coefficient(theta[0], 30.0, _with_constants(theta[1:]),
                                              method=method)


    grad = np.asarray(jax.jit(jax.grad(f))(theta0))
    fd = _fd_columns(f, theta0)
    _assert_close(grad, fd, rtol=1e-6, atol=1e-9 * abs(float(f(theta0)))
                  / np.abs(np.asarray(theta0)))
    if method == "seed":  # the seed's density does not see the strength constants
        assert grad[5] == 0.0 and grad[6] == 0.0


def test_piston_shock_gradients_where_the_cap_releases_early():
    """Regression: with n < 2 the cap releases within the first grid intervals, where the power
    law's p'' is singular; the minimiser must still be found to round-off (was 5 % off in
    d sigma / d alpha at these constants, 30 % off the paper's)."""
    import equinox as eqx

    names = ("M", "n", "G", "alpha")
    base = SandParams().replace(M=2.73e9, n=1.26, A=650.0, B=1.68, G=195e6, alpha=0.42)
    theta0 = jnp.array([float(getattr(base, k)) for k in names])

    @jax.jit
    def stress(theta):
        q = eqx.tree_at(lambda p: [getattr(p, k) for k in names], base, list(theta))
        return analytic.piston_shock(276.0, q).stress

    jac = jax.jacfwd(stress)(theta0)  # one compilation for the four constants
    for i in range(len(names)):
        step = jnp.zeros(4).at[i].set(1e-5 * theta0[i])
        fd = (stress(theta0 + step) - stress(theta0 - step)) / (2 * step[i])
        np.testing.assert_allclose(jac[i], fd, rtol=1e-4, err_msg=names[i])


@pytest.mark.parametrize("velocity", [100.0, 300.0])
def test_traced_wave_speed_is_the_bound_and_its_gradient_the_implicit_one(velocity):
    """``analytic.wave_speed`` (the traced bound a soil-following time step uses) equals
    ``max_wave_speed`` and differentiates through the shock density it solves for: each
    constant's derivative against central differences (at 100 m/s the shock state lies on the
    power law, where n matters; at 300 m/s on the Hugoniot), under jit and vmap alike."""
    p = SandParams()
    # jitted: op by op, the three 1001-point searches dispatch ~200 small programs
    assert float(jax.jit(analytic.wave_speed)(velocity, p)) == pytest.approx(
        analytic.max_wave_speed(velocity, p), rel=1e-12)
    names = ["M", "n", "A", "B", "G"]
    x0 = jnp.array([float(getattr(p, k)) for k in names] + [velocity])

    def c(x):
        return analytic.wave_speed(x[-1], p.replace(**dict(zip(names, x[:-1]))))

    grad = np.asarray(jax.jit(jax.grad(c))(x0))
    assert np.all(np.isfinite(grad))
    c_jit = jax.jit(c)  # one compilation serves every difference (op by op each costs 0.15 s)
    for i, name in enumerate(names + ["velocity"]):
        fd = central_difference(lambda v: c_jit(x0.at[i].set(v)), float(x0[i]), rel_step=1e-4)
        # (atol: a millionth of the speed's own scale c / x, for the zero derivatives)
        np.testing.assert_allclose(grad[i], fd, rtol=2e-3, err_msg=name,
                                   atol=1e-6 * 3e3 / abs(float(x0[i])))
    assert (abs(grad[1]) > 0) == (velocity < 200.0)  # n only on the power law
    batch = jax.jit(jax.vmap(lambda A: analytic.wave_speed(velocity, p.replace(A=A))))(
        jnp.array([450.0, 500.0]))
    np.testing.assert_allclose(batch, [analytic.max_wave_speed(velocity, p.replace(A=a))
                                       for a in (450.0, 500.0)], rtol=1e-12)
