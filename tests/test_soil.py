"""Verification ladder step 1: the soil model (docs/design.md)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpen import SandParams, soil
from helpers import central_difference, with_field

P = SandParams()
CONSTANTS = ("M", "n", "A", "B", "G", "alpha")


def _agrees_to_printed_digits(value, printed: str, unit: float = 1.0):
    """The specification this project started from prints its check numbers rounded (e.g. 10.89 MPa): ``value`` must round to the
    printed figure, i.e. lie within half a unit of its last printed digit."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    half_ulp = 0.5 * 10.0 ** (-decimals)
    assert abs(float(value) / unit - float(printed)) <= half_ulp * (1 + 1e-9), (value, printed)


def test_check_numbers():
    p = soil.loading_pressure(jnp.array([1860.0, 2150.0]), P)
    _agrees_to_printed_digits(p[0], "10.89", 1e6)
    _agrees_to_printed_digits(p[1], "250.33", 1e6)
    (r1, r2, r3, r4), (p1, p2, p3, p4) = soil.bezier_control_points(P)
    _agrees_to_printed_digits(r2, "1971.6")
    _agrees_to_printed_digits(r3, "2021.0")
    _agrees_to_printed_digits(p2, "31.59", 1e6)
    _agrees_to_printed_digits(p3, "78.03", 1e6)
    c = jnp.sqrt(soil.loading_slope(jnp.array([1860.0, 2150.0]), P))
    _agrees_to_printed_digits(c[0], "430.7")
    _agrees_to_printed_digits(c[1], "1155.7")
    # and, to 1e-4 relative where the printed figure has five or more digits
    np.testing.assert_allclose([p[1], r2, r3, c[0], c[1]], [250.33e6, 1971.6, 2021.0, 430.7, 1155.7],
                               rtol=1e-4)


@pytest.mark.parametrize("rho_j", [1860.0, 2150.0])
def test_c1_at_junctions(rho_j):
    d = 1e-7 * rho_j
    left, right = soil.loading_pressure(jnp.array([rho_j - d, rho_j + d]), P)
    assert abs(right - left) / float(soil.loading_pressure(rho_j, P)) < 1e-5
    sl, sr = soil.loading_slope(jnp.array([rho_j - d, rho_j + d]), P)
    np.testing.assert_allclose(sl, sr, rtol=1e-5)
    # the closed-form slope equals the numerical derivative on each side
    for sgn in (-1, 1):
        x = rho_j + sgn * 10 * d
        fd = central_difference(lambda r: soil.loading_pressure(r, P), x, rel_step=1e-8)
        np.testing.assert_allclose(soil.loading_slope(x, P), fd, rtol=1e-6)


def test_loading_monotone_and_zero_in_tension():
    rho_sing = float(P.rho0 / (1 - 1 / P.B))
    r = jnp.linspace(float(P.rho0), 0.99 * rho_sing, 20001)
    with pytest.raises(ValueError, match="Hugoniot"):
        soil.loading_pressure(r, P)  # outside jit: the check refuses past the safe strain
    p = jax.jit(soil.loading_pressure)(r, P)  # inside jit: the documented limiter
    assert np.all(np.diff(np.asarray(p)) > 0)
    assert np.all(np.asarray(jax.jit(soil.loading_slope)(r[1:], P)) > 0)
    assert float(soil.loading_pressure(jnp.array([1500.0, 1760.0]), P).max()) == 0.0


def test_unloading_continuous_and_residual_density():
    for rho_max in (1800.0, 1900.0, 2100.0, 2300.0):
        d = 1e-6
        p_star = soil.loading_pressure(rho_max, P)
        np.testing.assert_allclose(soil.pressure(rho_max - d, rho_max, P), p_star, rtol=1e-6)
        np.testing.assert_allclose(soil.pressure(rho_max, rho_max, P), p_star, rtol=1e-12)
        r = jnp.linspace(float(P.rho0), rho_max, 40001)
        p = np.asarray(soil.pressure(r, rho_max, P))
        assert np.all(np.diff(p) >= 0)
        assert np.max(np.abs(np.diff(p))) < 2e-3 * float(p_star)  # continuous
        zero = r[p == 0.0]
        rho_residual = float(zero.max())
        assert float(P.rho0) < rho_residual < rho_max
        # unloading is stiffer than loading at the turning point
        assert soil.sound_speed(rho_max - 1e-3, rho_max, P) > soil.sound_speed(rho_max, rho_max, P)


def test_unloading_law_is_swappable():
    def vertical(rho, rho_max, p_max, slope_max, params):
        return jnp.where(rho >= rho_max - 1.0, p_max, 0.0), jnp.zeros_like(rho)

    assert soil.pressure(1990.0, 2000.0, P, unloading=vertical) == 0.0
    # past the largest density reached the law is the loading curve's (two compiled
    # programs: equal to round-off, bit for bit only at some optimisation levels)
    assert float(soil.pressure(2010.0, 2000.0, P, unloading=vertical)) == pytest.approx(
        float(soil.loading_pressure(2010.0, P)), rel=1e-15)


def _random_deviators(key, n):
    s = jax.random.normal(key, (n, 3)) * 1e6
    return jnp.stack([s[:, 0], s[:, 1], -(s[:, 0] + s[:, 1]), s[:, 2]], axis=-1)


def test_radial_return_bounds_and_direction():
    s = _random_deviators(jax.random.PRNGKey(0), 500)
    p = jnp.abs(jax.random.normal(jax.random.PRNGKey(1), (500,))) * 1e6
    out = soil.radial_return(s, p, P)
    j2 = soil.second_invariant(out)
    assert np.all(j2 <= soil.yield_limit(p, P) * (1 + 1e-12))
    cos = jnp.sum(out * s, -1) / (jnp.linalg.norm(out, axis=-1) * jnp.linalg.norm(s, axis=-1))
    np.testing.assert_allclose(cos, 1.0, rtol=1e-12)
    inside = soil.second_invariant(s) <= soil.yield_limit(p, P)
    np.testing.assert_array_equal(out[inside], s[inside])
    # tension carries no shear
    assert np.all(soil.radial_return(s, -p, P) == 0.0)


def test_rigid_spin_keeps_invariants():
    s = _random_deviators(jax.random.PRNGKey(2), 50)
    w = 3e4  # 1/s
    L = jnp.broadcast_to(jnp.array([[0.0, w], [-w, 0.0]]), (50, 2, 2))
    out = s
    for _ in range(100):
        out = soil.deviator_update(out, L, jnp.zeros(50), 1e-6, P)
    np.testing.assert_allclose(soil.second_invariant(out), soil.second_invariant(s), rtol=1e-12)
    np.testing.assert_allclose(out[:, 0] + out[:, 1] + out[:, 2], 0.0, atol=1e-6)
    assert float(jnp.max(jnp.abs(out - s))) > 1e3  # it did rotate


def test_deviator_update_uniaxial_elastic():
    # uniaxial compression rate: ds_zz = 2G (D_zz - D_zz/3) dt = (4/3) G D_zz dt
    L = jnp.array([[0.0, 0.0], [0.0, -100.0]])
    out = soil.deviator_update(jnp.zeros(4), L, 0.0, 1e-7, P)
    np.testing.assert_allclose(out[1], 4 / 3 * 150e6 * -100.0 * 1e-7, rtol=1e-12)
    np.testing.assert_allclose(out[0], out[2])
    np.testing.assert_allclose(jnp.sum(out[:3]), 0.0, atol=1e-9)


def test_invalid_params_name_the_field():
    for kw, field in [(dict(n=-1.0), "n"), (dict(M=0.0), "M"), (dict(rho1=1700.0), "rho1"),
                      (dict(rho4=1800.0), "rho4"), (dict(B=6.0), "B"), (dict(G=-1.0), "G"),
                      (dict(alpha=-0.1), "alpha"), (dict(bezier_a=0.3, bezier_b=0.3), "bezier")]:
        with pytest.raises(ValueError, match=field):
            SandParams(**kw)


# --- gradients ---------------------------------------------------------------------------

def _functions():
    s0 = jnp.array([2e6, -5e6, 3e6, 1.5e6])
    L = jnp.array([[120.0, 40.0], [-30.0, -400.0]])
    return {
        "loading_pressure": lambda q: soil.loading_pressure(jnp.array([1800.0, 1950.0, 2300.0]), q),
        "pressure": lambda q: soil.pressure(jnp.array([1800.0, 2190.0, 2250.0]), 2260.0, q),
        "radial_return": lambda q: soil.radial_return(s0, 2e6, q),
        "deviator_update": lambda q: soil.deviator_update(s0, L, 60.0, 1e-5, q,
                                                          p=soil.loading_pressure(1950.0, q)),
    }


@pytest.mark.parametrize("fname", list(_functions()))
def test_gradients_match_finite_differences(fname):
    """Forward mode (the Jacobian in the six calibrated constants) and reverse mode (the
    gradient of the outputs' sum) against central differences, constant by constant; one
    jitted program per mode serves all six (eagerly, every constant re-traced its own)."""
    f = _functions()[fname]
    x0 = jnp.array([float(getattr(P, name)) for name in CONSTANTS])

    def g(x):
        return f(P.replace(**dict(zip(CONSTANTS, x))))

    value = jax.jit(g)
    forward = np.asarray(jax.jit(jax.jacfwd(g))(x0))  # (outputs, constants)
    reverse = np.asarray(jax.jit(jax.grad(lambda x: jnp.sum(g(x))))(x0))
    for i, name in enumerate(CONSTANTS):
        fd = central_difference(lambda v: value(x0.at[i].set(v)), float(x0[i]), rel_step=1e-6)
        scale = max(float(np.max(np.abs(fd))), 1e-300)
        np.testing.assert_allclose(forward[..., i], fd, rtol=1e-6, atol=1e-6 * scale,
                                   err_msg=name)
        np.testing.assert_allclose(reverse[i], np.sum(fd), rtol=1e-6, atol=1e-6 * scale,
                                   err_msg=name)


def test_gradients_finite_at_stress_free_state():
    def total(q):
        a = soil.loading_pressure(jnp.array([1700.0, 1760.0]), q).sum()
        b = soil.pressure(jnp.array([1760.0]), 1760.0, q).sum()
        c = soil.radial_return(jnp.zeros(4), 0.0, q).sum()
        d = soil.deviator_update(jnp.zeros(4), jnp.zeros((2, 2)), 0.0, 1e-6, q, p=0.0).sum()
        e = soil.sound_speed(1760.0, 1760.0, q)
        return a + b + c + d + e

    grads = jax.grad(total)(P)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(leaf))
    gs = jax.grad(lambda s: soil.radial_return(s, 0.0, P).sum())(jnp.zeros(4))
    assert np.all(np.isfinite(gs))


def test_vmap_and_jit():
    rho = jnp.linspace(1700.0, 2400.0, 64)
    ref = soil.pressure(rho, 2400.0, P)
    np.testing.assert_allclose(jax.jit(soil.pressure)(rho, 2400.0, P), ref, rtol=1e-13)
    np.testing.assert_allclose(jax.vmap(soil.pressure, (0, None, None))(rho, 2400.0, P), ref,
                               rtol=1e-13)
    Ms = jnp.array([1.5e9, 2.1e9, 2.7e9])
    batch = jax.vmap(lambda m: soil.loading_pressure(1850.0, with_field(P, "M", m)))(Ms)
    loop = [soil.loading_pressure(1850.0, P.replace(M=float(m))) for m in Ms]
    np.testing.assert_allclose(batch, loop, rtol=1e-13)


def test_loading_diagram_figure(tmp_path):
    from jaxpen.plots import loading_diagram
    fig = loading_diagram(P)
    fig.savefig(tmp_path / "fig1.png")
    assert (tmp_path / "fig1.png").stat().st_size > 10_000
