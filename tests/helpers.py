"""Shared test helpers."""

import jax
import numpy as np


def central_difference(f, x, rel_step=1e-6, abs_step=None):
    """Central finite difference of scalar-or-array ``f`` at scalar ``x`` (float64)."""
    x = float(x)
    h = abs_step if abs_step is not None else rel_step * max(abs(x), 1e-30)
    return (np.asarray(f(x + h)) - np.asarray(f(x - h))) / (2 * h)


def with_field(params, name, value):
    """``params`` with field ``name`` set to ``value`` (may be a tracer): the soil's own
    ``replace``, which checks concrete values."""
    return params.replace(**{name: value})


def assert_close(a, b, rtol, atol=0.0, msg=""):
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.isfinite(a)), f"non-finite value {a} {msg}"
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=msg)


jax  # re-exported for convenience
