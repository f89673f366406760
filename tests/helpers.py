"""Shared test helpers."""

import jax
import numpy as np

import jaxpen
from jaxpen import validation

#: The compiler options of a long forward run.  The suite compiles at LLVM's level 0
#: (conftest.py), which compiles a derivative program 2-3 times faster but runs a program
#: 3-4 times slower: a 40 µs run at 6 cells/R takes 4.4 s instead of 1.2 s, for 1.0 s of
#: compilation instead of 2.0.  Runs that long compile at level 2 instead.
LONG_RUN_OPTIONS = {"xla_backend_optimization_level": 2}


def simulate_long(config, params=None, velocity=276.0, friction=0.0):
    """``jaxpen.simulate(config, params, velocity, friction).check()``, compiled with
    :data:`LONG_RUN_OPTIONS`: the same program, checked before and after the run as
    ``simulate`` checks it (velocity in m/s, friction dimensionless)."""
    params = jaxpen.SandParams() if params is None else params
    velocity, friction = validation.check_run(config, params, velocity, friction)
    run = jax.jit(lambda p, v, f: jaxpen.simulate(config, p, v, f, run_time_checks=False),
                  compiler_options=LONG_RUN_OPTIONS)
    return run(params, velocity, friction).check(params)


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
