"""SandParams refuses non-finite constants and a loading curve that is not strictly increasing,
exactly (the densities and the largest admissible M), before any run."""

import math
import re

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpen.soil.interface import constant_names
from jaxpen import soil
from jaxpen.soil import SandParams

FIELDS = list(constant_names(SandParams))


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_field_must_be_finite(field, bad):
    if field == "yield_cap" and bad == math.inf:
        assert float(SandParams(yield_cap=bad).yield_cap) == math.inf  # "no cap" is allowed
        return
    with pytest.raises(ValueError, match=rf"^invalid SandParams: {field} must be a finite number"):
        SandParams(**{field: bad})


def test_issue_case_alpha_inf_and_infinite_moduli():
    for field in ("alpha", "M", "G"):
        with pytest.raises(ValueError, match=f"{field} must be a finite number"):
            SandParams(**{field: float("inf")})


def test_stiff_power_law_names_the_densities_and_the_largest_M():
    with pytest.raises(ValueError) as err:
        SandParams(M=21e9)
    msg = str(err.value)
    assert "\n" not in msg
    assert "dp/drho < 0 on 1961–2049 kg/m^3" in msg  # the issue's numbers
    m_max = float(re.search(r"use M < ([0-9.e+]+) Pa", msg).group(1))
    # the bound is exact: just below it the curve is monotone, just above it is not
    SandParams(M=m_max * (1 - 1e-5))
    with pytest.raises(ValueError, match="not monotone"):
        SandParams(M=m_max * (1 + 1e-5))


def test_the_reported_interval_is_where_the_solver_slope_is_negative():
    bad = eqx.tree_at(lambda p: p.M, SandParams(), jnp.asarray(21e9))  # bypasses the check
    msg = soil.params_problems(bad)[0]
    lo, hi = (float(x) for x in re.search(r"on (\d+)–(\d+) kg", msg).groups())
    rho = np.linspace(1860.0, 2150.0, 2901)
    slope = np.asarray(soil.loading_slope(rho, bad))
    neg = rho[slope < 0]
    assert abs(neg.min() - lo) < 1.0 and abs(neg.max() - hi) < 1.0
    with pytest.raises(ValueError, match="not monotone"):
        soil.check_params(bad)


def test_weak_hugoniot_is_refused_and_overflow_is_named():
    with pytest.raises(ValueError, match=r"not monotone.*A = 50 m/s"):
        SandParams(A=50.0)
    with pytest.raises(ValueError, match="overflows"):
        SandParams(M=1e308, n=0.5)


def test_default_and_paper_like_soils_pass():
    assert soil.params_problems(SandParams()) == []
    assert soil.params_problems(SandParams(M=1.5e9, n=2.0, A=600.0, B=2.0)) == []


def test_a_batch_is_checked_member_by_member():
    ok = SandParams(M=jnp.array([1.5e9, 2.1e9]))
    assert np.shape(ok.M) == (2,)
    with pytest.raises(ValueError, match=r"batch member \(1,\): .*not monotone"):
        SandParams(M=jnp.array([2.1e9, 21e9]))
    with pytest.raises(ValueError, match=r"batch member \(0,\): G must be a finite"):
        SandParams(G=jnp.array([np.nan, 1e8]))
