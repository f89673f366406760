"""Richardson extrapolation and the observed order (jaxpen.convergence) on synthetic series."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpen.convergence import continuum_limit, grid_convergence_index, observed_order, richardson


@pytest.mark.parametrize("p", [0.7, 1.0, 2.0])
def test_observed_order_recovers_a_power_law_with_unequal_ratios(p):
    cells = [4, 6, 8, 12, 16]
    values = [50.0 + 30.0 * (1.0 / c) ** p for c in cells]
    order, limit = observed_order(values, cells)
    np.testing.assert_allclose(order, p, rtol=1e-9)
    np.testing.assert_allclose(limit, 50.0, rtol=1e-9)


def test_observed_order_refuses_non_monotone_series():
    assert np.isnan(observed_order([60.0, 62.0, 61.0], [8, 12, 16])[0])
    with pytest.raises(ValueError, match="three increasing"):
        observed_order([1.0, 2.0], [8, 12])


def test_richardson_is_exact_for_its_order_and_differentiable():
    f = lambda c, a: a * (50.0 + 30.0 / c)  # noqa: E731  first order in h = 1/c
    np.testing.assert_allclose(richardson(f(6, 1.0), f(8, 1.0), (6, 8)), 50.0, rtol=1e-12)
    np.testing.assert_allclose(richardson(f(6, 1.0), f(8, 1.0), (6, 8)),
                               4 * f(8, 1.0) - 3 * f(6, 1.0), rtol=1e-12)
    g = jax.grad(lambda a: richardson(f(6, a), f(8, a), (6, 8)))(jnp.asarray(2.0))
    np.testing.assert_allclose(g, 50.0, rtol=1e-12)
    second = (50.0 + 30.0 / 36, 50.0 + 30.0 / 64)
    np.testing.assert_allclose(richardson(*second, (6, 8), order=2), 50.0, rtol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        richardson(1.0, 2.0, (8, 6))


def test_grid_convergence_index_is_the_safety_factor_times_the_finest_runs_distance_to_the_limit():
    cells = (12, 16, 24)
    values = [55.0 + 900.0 * (1.0 / c) ** 2.3 for c in cells]
    p, limit = observed_order(values, cells)
    gci = grid_convergence_index(values[1], values[2], cells[1:], p)
    np.testing.assert_allclose(gci, 1.25 * (values[2] - limit), rtol=1e-9)
    # an assumed order: the larger safety factor, whichever side the series comes from
    falling = grid_convergence_index(values[2], values[1], cells[1:], 1.0, observed=False)
    np.testing.assert_allclose(falling, 3.0 * abs(values[2] - values[1]) / 0.5, rtol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        grid_convergence_index(1.0, 2.0, (16, 12), 1.0)
    with pytest.raises(ValueError, match="order"):
        grid_convergence_index(1.0, 2.0, (12, 16), 0.0)


def test_the_continuum_limit_takes_an_observed_order_in_its_range_else_the_finest_pairs_first():
    cells = (8, 12, 16)
    second = [55.0 + 900.0 * (1.0 / c) ** 2.0 for c in cells]
    limit, order, observed, gci = continuum_limit(second, cells)
    assert observed and order == pytest.approx(2.0, rel=1e-9)
    np.testing.assert_allclose(limit, 55.0, rtol=1e-9)
    np.testing.assert_allclose(gci, 1.25 * (second[2] - 55.0), rtol=1e-8)
    # an order past the range (3.5): not trusted, so the finest pair at first order, and the
    # assumed order's safety factor
    steep = [55.0 + 9e4 * (1.0 / c) ** 3.5 for c in cells]
    limit, order, observed, gci = continuum_limit(steep, cells)
    assert not observed and order == 1.0
    np.testing.assert_allclose(limit, richardson(steep[1], steep[2], (12, 16)), rtol=1e-12)
    np.testing.assert_allclose(gci, grid_convergence_index(steep[1], steep[2], (12, 16), 1.0,
                                                           observed=False), rtol=1e-12)
    assert continuum_limit(steep, cells, order_range=(0.5, 4.0))[2]  # a wider range takes it
    assert not continuum_limit([60.0, 62.0, 61.0], cells)[2]  # not monotone
    assert not continuum_limit(second[1:], cells[1:])[2]  # two runs: always assumed
    with pytest.raises(ValueError, match="at least two"):
        continuum_limit([1.0], [8])
