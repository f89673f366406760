"""Predictions made of separate compiled programs, run side by side (calibrate._parallel)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calibrate
from calibrate import _parallel
from calibrate.data import Measurement, TestSet
from jaxpen.soil import SandParams

R = 0.01


def _toy():
    """Three programs of the constants, assembled into four rows."""
    programs = (jax.jit(lambda p: jnp.stack([p.A, p.n])), jax.jit(lambda p: p.alpha * p.A[None]),
                jax.jit(lambda p: jnp.sin(p.n)[None]))
    return _parallel.ParallelPrediction(programs, (1.0, 3.0, 2.0),
                                        lambda outs: jnp.concatenate(outs))


def test_side_by_side_gives_what_one_after_the_other_gives(monkeypatch):
    predict, p = _toy(), SandParams()
    expected = np.array([p.A, p.n, p.alpha * p.A, np.sin(p.n)])
    for n in ("1", "2", "3"):
        monkeypatch.setenv(_parallel.WORKERS_ENV, n)
        np.testing.assert_array_equal(np.asarray(predict(p)), expected)
    # traced constants run the programs in order, through jit and jacfwd alike
    np.testing.assert_allclose(np.asarray(jax.jit(predict)(p)), expected, rtol=1e-15)
    J = jax.jacfwd(lambda a: predict(p.replace(A=a)))(jnp.asarray(p.A))
    np.testing.assert_allclose(np.asarray(J), [1.0, 0.0, p.alpha, 0.0], rtol=1e-15)


def test_joined_predictions_run_in_one_pool():
    a, b = _toy(), _toy()
    joined = _parallel.join((a, b), lambda parts: parts[1] - 2.0 * parts[0])
    assert len(joined.programs) == 6 and joined.costs == a.costs + b.costs
    p = SandParams()
    np.testing.assert_allclose(np.asarray(joined(p)), -np.asarray(a(p)), rtol=1e-15)


def test_a_bad_worker_count_is_refused(monkeypatch):
    monkeypatch.setenv(_parallel.WORKERS_ENV, "two")
    with pytest.raises(ValueError, match="whole number of runs side by side"):
        _parallel.workers()
    monkeypatch.setenv(_parallel.WORKERS_ENV, "0")
    with pytest.raises(ValueError, match="at least 1"):
        _parallel.workers()
    monkeypatch.setenv(_parallel.WORKERS_ENV, "3")
    assert _parallel.workers() == 3
    monkeypatch.delenv(_parallel.WORKERS_ENV)
    assert _parallel.workers() >= 1


def _rows(*specs):
    return TestSet(tuple(Measurement(nose, 0.0, R, v, q, 1.0, 1.0, "x") for nose, v, q in specs))


def test_the_mpm_model_compiles_one_program_per_run_and_shares_it(monkeypatch):
    """One program per batch of velocities, the same object for every prediction that runs
    that batch (a subset of the rows, the extrapolation's coarse member), and the same values
    whether the runs go side by side or one after the other."""
    model = calibrate.MPMModel(resolution=3, max_duration=6e-6, dtype="float32")
    tests = _rows(("flat", 300.0, "peak_force"), ("flat", 200.0, "peak_force"),
                  ("hemisphere", 300.0, "peak_force"))
    key = model.static_key(tests, SandParams())
    whole = model.predictor(tests, key)
    # (both flat runs last max_duration: one batch)
    assert len(whole.programs) == 2
    part = model.predictor(TestSet(tests.rows[2:]), key)
    assert len(part.programs) == 1 and part.programs[0] in whole.programs
    ext = calibrate.ExtrapolatedModel(model, calibrate.MPMModel(resolution=5, dtype="float32"))
    pair = ext.predictor(tests, ext.static_key(tests, SandParams()))
    assert pair.programs[:2] == whole.programs
    values = {}
    for n in ("1", "2"):
        monkeypatch.setenv(_parallel.WORKERS_ENV, n)
        values[n] = np.asarray(whole(SandParams()))
    assert np.all(np.isfinite(values["1"])) and np.all(values["1"] > 0)
    np.testing.assert_array_equal(values["1"], values["2"])
