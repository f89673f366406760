"""The loss profile along a fit's least-determined direction (calibrate.profile)."""

import json

import numpy as np
import pytest

import calibrate
from calibrate.profile import loss_profile


def test_the_profile_of_a_fit_is_its_bowl_near_the_answer(tmp_path):
    tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
    model = calibrate.AnalyticModel()
    result = calibrate.fit(tests, model, free=("n", "A", "alpha"),
                           start={"n": 1.6, "A": 450.0, "alpha": 0.55}, max_iter=30,
                           progress=False)
    profile = loss_profile(tests, model, result, steps=(-2.0, -0.05, 0.05, 2.0),
                           progress=False, out_dir=str(tmp_path))
    assert list(profile.steps) == [-2.0, -0.05, 0.0, 0.05, 2.0]
    assert profile.answer_chi2 == pytest.approx(2.0 * result.loss, rel=1e-9)  # loss: χ²/2
    v = np.array(list(profile.direction.values()))
    assert np.linalg.norm(v) == pytest.approx(1.0)
    # the direction is the least determined: its eigenvalue the smallest, sigma its error
    assert profile.eigenvalues[0] == min(profile.eigenvalues)
    assert profile.sigma == pytest.approx(profile.eigenvalues[0] ** -0.5)
    # at the optimum the linearised loss grows by t² (J^T r = 0 there)
    np.testing.assert_allclose(profile.chi2_linear - profile.answer_chi2, profile.steps ** 2,
                               atol=0.05)
    # close to the answer the model is its linearisation (the Jacobian is the model's) ...
    excess = profile.excess()
    assert np.all(np.abs(excess[1:3] - 1.0) < 0.1)
    # ... two standard errors away it is not: even the surrogate's n-alpha valley is lopsided
    # (the loss 2.2 x the bowl's on one side, 0.4 x on the other)
    assert np.all(np.isfinite(excess)) and abs(excess[0] - excess[-1]) > 0.5
    # the constants move along the direction, through the answer
    assert profile.params[2] == pytest.approx(result.params)
    saved = json.load(open(tmp_path / "loss_profile.json"))
    assert saved["steps"] == profile.steps.tolist()
    assert (tmp_path / "loss_profile.png").stat().st_size > 1000
    assert "least-determined direction" in profile.summary()


def test_a_profile_needs_a_jacobian():
    tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
    result = calibrate.fit(tests, "analytic", free=("A",), max_iter=0, progress=False)
    import dataclasses
    with pytest.raises(ValueError, match="no Jacobian"):
        loss_profile(tests, calibrate.AnalyticModel(), dataclasses.replace(result,
                                                                           jacobian_u=None))
