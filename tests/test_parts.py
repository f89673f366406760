"""The MPM's parts on their own: shape functions, the transfers (partition of unity, momentum,
the axis mirror, scatter and gather as transposes), the compile count of a parameter sweep and
the progress meter passed in."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen.config import layout
from jaxpen.mpm.shapes import stencil
from jaxpen.mpm.transfers import g2p, p2g

CFG = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3, container_radius=0.015,
                       soil_depth=0.02, headroom=0.004, duration=6e-6, output_interval=1e-6)
LAY = layout(CFG)


def _particles(n=300, seed=0):
    """Random points over the whole soil, a tenth of them within a cell of the axis."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(1e-5, LAY.n_r * LAY.h, n)
    r[: n // 10] = rng.uniform(1e-5, LAY.h, n // 10)
    z = rng.uniform(0.0, 0.02, n)
    return jnp.asarray(np.stack([r, z], axis=-1))


def _nodes():
    """Coordinates of the stored nodes (rows i = 0..n_r+1, cols j = -1..n_z+1), m."""
    i = np.arange(LAY.rows)[:, None]
    c = np.arange(LAY.cols)[None, :]
    r = np.broadcast_to(i * LAY.h, (LAY.rows, LAY.cols))
    z = np.broadcast_to(LAY.z_lo + (c - 1) * LAY.h, (LAY.rows, LAY.cols))
    return jnp.asarray(r), jnp.asarray(z)


def _weights(x):
    st = stencil(x, LAY)
    w = st["wr"][:, :, None] * st["wz"][:, None, :]
    dNr = st["dwr"][:, :, None] * st["wz"][:, None, :]
    dNz = st["wr"][:, :, None] * st["dwz"][:, None, :]
    return st, w, dNr, dNz


def test_quadratic_splines_are_a_partition_of_unity_and_reproduce_linear_fields():
    x = _particles()
    st, w, dNr, dNz = _weights(x)
    np.testing.assert_allclose(jnp.sum(w, axis=(1, 2)), 1.0, rtol=1e-14)
    np.testing.assert_allclose(jnp.sum(dNr, axis=(1, 2)), 0.0, atol=1e-10 / LAY.h)
    np.testing.assert_allclose(jnp.sum(dNz, axis=(1, 2)), 0.0, atol=1e-10 / LAY.h)
    xr = x[:, 0, None, None] + st["dxr"][:, :, None]  # node coordinates of the stencil
    xz = x[:, 1, None, None] + st["dxz"][:, None, :]
    np.testing.assert_allclose(jnp.sum(w * xr, axis=(1, 2)), x[:, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(jnp.sum(w * xz, axis=(1, 2)), x[:, 1], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(jnp.sum(dNr * xr, axis=(1, 2)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(jnp.sum(dNz * xz, axis=(1, 2)), 1.0, rtol=1e-12)


def test_scatter_conserves_mass_and_axial_momentum():
    x = _particles()
    st, w, _, _ = _weights(x)
    rng = np.random.default_rng(1)
    m = jnp.asarray(rng.uniform(0.5, 2.0, x.shape[0]))
    vz = jnp.asarray(rng.normal(size=x.shape[0]))
    values = jnp.stack([m[:, None, None] * w, (m * vz)[:, None, None] * w], axis=-1)
    grid = p2g(LAY, st["base"], values, jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(jnp.sum(grid[..., 0]), jnp.sum(m), rtol=1e-13)
    np.testing.assert_allclose(jnp.sum(grid[..., 1]), jnp.sum(m * vz), rtol=1e-12)
    assert float(jnp.min(grid[..., 0])) >= 0.0


def test_axis_mirror_gathers_linear_fields_exactly_next_to_the_axis():
    """The mirror node column (r = -h) reads ``(-v_r, v_z)`` of r = +h: a field odd in r
    (``v_r = a r``) and one even in r (``v_z = b + c z``) come back exactly at every particle,
    the ones within a cell of the axis included."""
    x = _particles()
    st, w, dNr, dNz = _weights(x)
    r, z = _nodes()
    a, b, c = 3.0, -2.0, 50.0
    field = jnp.stack([a * r, b + c * z], axis=-1)
    g = g2p(LAY, st["base"], field, jnp.array([-1.0, 1.0]))
    v = jnp.sum(w[..., None] * g, axis=(1, 2))
    np.testing.assert_allclose(v[:, 0], a * x[:, 0], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(v[:, 1], b + c * x[:, 1], rtol=1e-12)
    # and its gradient: dv_r/dr = a, dv_z/dz = c, no cross terms
    np.testing.assert_allclose(jnp.sum(dNr * g[..., 0], axis=(1, 2)), a, rtol=1e-11)
    np.testing.assert_allclose(jnp.sum(dNz * g[..., 1], axis=(1, 2)), c, rtol=1e-11)
    np.testing.assert_allclose(jnp.sum(dNz * g[..., 0], axis=(1, 2)), 0.0, atol=1e-9)


def test_scatter_and_gather_are_transposes():
    """``<p2g(values), grid> = <values, g2p(grid)>`` with the same axis signs: the gather is the
    adjoint of the scatter, mirror included (what makes the particle forces and the grid
    accelerations one discrete operator)."""
    x = _particles()
    st = stencil(x, LAY)
    rng = np.random.default_rng(2)
    values = jnp.asarray(rng.normal(size=(x.shape[0], 3, 3, 2)))
    grid = jnp.asarray(rng.normal(size=(LAY.rows, LAY.cols, 2)))
    sign = jnp.array([-1.0, 1.0])
    lhs = jnp.sum(p2g(LAY, st["base"], values, sign) * grid)
    rhs = jnp.sum(values * g2p(LAY, st["base"], grid, sign))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)


def test_a_sweep_over_dynamic_inputs_compiles_once():
    """Soil constants, velocity and friction are traced: a sweep over them traces the run
    once (for each soil model: a new model is a new pytree structure)."""
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def force(params, velocity, friction):
        return jaxpen.simulate(CFG, params, velocity, friction).force

    # (arrays: filter_jit holds Python numbers static)
    for k, (v, f) in enumerate(((200.0, 0.0), (250.0, 0.2), (276.0, 0.4))):
        force(jaxpen.SandParams(G=1e8 * (k + 1), alpha=0.3 + 0.1 * k), jnp.asarray(v),
              jnp.asarray(f))

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def force_tabulated(params, velocity):
        return jaxpen.simulate(CFG, params, velocity).force

    for friction in (0.4, 0.6):
        force_tabulated(jaxpen.TabulatedSoil(friction=friction), jnp.asarray(276.0))


def test_progress_meter_is_passed_in():
    class Meter:
        def __init__(self):
            self.n = 0
            self.calls = 0

        def update(self, k):
            self.n += k
            self.calls += 1

    first, second = Meter(), Meter()
    a = jaxpen.simulate(CFG, None, 250.0, progress=first)
    b = jaxpen.simulate(CFG, None, 250.0, progress=second)
    assert first.n == second.n == LAY.n_out and first.calls >= 1
    np.testing.assert_array_equal(a.force, b.force)
    plain = jaxpen.simulate(CFG, None, 250.0)
    np.testing.assert_array_equal(plain.force, a.force)


@pytest.mark.parametrize("soil", [jaxpen.SandParams(), jaxpen.TabulatedSoil()])
def test_compress_history_matches_the_state_it_starts_from(soil):
    """Both models start stress-free at rho0 and load along their loading curve."""
    rho0 = jnp.full((4,), soil.rho0)
    hist = soil.initial_history(rho0)
    rho = jnp.array([1800.0, 1900.0, 2100.0, 2200.0])
    p, slope, new = soil.compress(rho, hist)
    p_load, s_load = soil.loading_curve(rho)
    np.testing.assert_allclose(p, p_load, rtol=1e-14)
    np.testing.assert_allclose(slope, s_load, rtol=1e-14)
    np.testing.assert_allclose(new.rho_max, rho)
