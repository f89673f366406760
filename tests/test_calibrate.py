"""calibrate.fit: transforms, the Jacobian against finite differences, resume = uninterrupted,
and twin experiments with the fast surrogates (what each can identify)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calibrate
from calibrate.data import Measurement, TestSet
from calibrate.fit import _compiled
from calibrate.space import TRANSFORMS, ParameterSpace
from calibrate.model import Model
from jaxpen import SandParams, soil

from helpers import LONG_RUN_OPTIONS

TRUE = {k: float(getattr(SandParams(), k)) for k in ("M", "n", "A", "B", "G", "alpha")}
START = {k: v * f for (k, v), f in zip(TRUE.items(), (1.3, 0.7, 1.3, 0.7, 1.3, 0.7))}


class ToyModel(Model):
    """Cheap to compile: area × loading pressure at a velocity-dependent density, plus an
    alpha- and G-dependent term, so that all six constants matter."""

    name = "toy"

    def unsupported(self, m):
        return None

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)

        def fn(p):
            rho = p.rho0 * (1.0 + 0.35 * v / 400.0)   # power law, Bézier and Hugoniot
            # distinct velocity dependences keep all six identifiable
            return (np.pi * 1e-4 * soil.loading_pressure(rho, p)
                    + 1e-4 * p.G * jnp.sqrt(v / 400.0) + 3e4 * p.alpha * (v / 400.0) ** 3)

        return fn


def toy_tests(noise=0.0, velocities=tuple(np.linspace(50.0, 550.0, 21))):
    rows = tuple(Measurement("flat", 0.0, 0.01, float(v), "peak_force", 1.0, 1.0, "synthetic")
                 for v in velocities)
    clean = np.asarray(ToyModel().predictor(TestSet(rows))(SandParams()))
    y = clean * (1 + noise * np.random.default_rng(1).standard_normal(clean.shape))
    return TestSet(tuple(Measurement(m.nose, 0.0, 0.01, m.velocity, m.quantity, float(a),
                                     float(0.03 * a), "synthetic") for m, a in zip(rows, y)))


@pytest.mark.parametrize("name", sorted(TRANSFORMS))
def test_transforms_round_trip(name):
    space = ParameterSpace([name])
    base = float(getattr(space.base, name))
    spec = space.specs[name]
    values = [base * f for f in (0.2, 1.0, 3.0)] if spec[0] == "log" else list(
        spec[1] + (spec[2] - spec[1]) * np.array([1e-3, 0.37, 0.999]))
    if base == 0:  # cohesion: default 0 is outside a log transform
        values = [1e3, 1e5, 1e7]
    for x in values:
        u = space.to_unconstrained({name: x})
        back = float(space.to_physical(jnp.asarray(u))[name])
        assert back == pytest.approx(x, rel=1e-10)
        assert float(space.to_unconstrained({name: back})[0]) == pytest.approx(u[0], abs=1e-8)
    if spec[0] == "logit":
        with pytest.raises(ValueError, match="outside the fitting bounds"):
            space.to_unconstrained({name: spec[2] + 1.0})
    # every u maps into the physical range
    for u in (-30.0, 0.0, 30.0):
        x = float(space.to_physical(jnp.array([u]))[name])
        assert x > 0 if spec[0] == "log" else spec[1] <= x <= spec[2]


def test_B_is_capped_below_the_hugoniot_singularity():
    space = ParameterSpace(["B"], base=SandParams(rho4=2500.0))
    eps4 = 1 - 1760.0 / 2500.0
    assert space.specs["B"][2] == pytest.approx(0.98 / eps4)


PISTON_VELOCITIES = (100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0)


def piston_twin():
    """Noise-free flat-nose peaks of the paper's sand (piston model), 4 % stated uncertainty."""
    rows = tuple(Measurement("flat", 0.0, 0.01, v, "peak_force", 1.0, 1.0, "synthetic")
                 for v in PISTON_VELOCITIES)
    y = np.asarray(jax.jit(calibrate.make_model("piston").predictor(TestSet(rows)))(SandParams()))
    return TestSet(tuple(Measurement("flat", 0.0, 0.01, m.velocity, m.quantity, float(a),
                                     float(0.04 * a), "synthetic") for m, a in zip(rows, y)))


def _assert_jacobian_is_central_differences(tests, model, names):
    """The jacfwd Jacobian the fit uses (in the transformed space u, all six constants free)
    against central differences of the residuals of the same compiled program, for ``names``."""
    space = ParameterSpace(calibrate.DEFAULT_FREE)
    _, _, _, jac = _compiled(tests, model, space)
    u = jnp.asarray(space.to_unconstrained(START))
    J = np.asarray(jac(u)[1])
    h = 1e-5
    for i, name in enumerate(space.free):
        if name not in names:
            continue
        e = jnp.zeros_like(u).at[i].set(h)
        fd = (np.asarray(jac(u + e)[0]) - np.asarray(jac(u - e)[0])) / (2 * h)
        scale = np.max(np.abs(J[:, i])) + 1e-300
        assert np.max(np.abs(J[:, i] - fd)) / scale < 2e-5, name


def test_fit_jacobian_equals_central_differences():
    _assert_jacobian_is_central_differences(toy_tests(), ToyModel(), calibrate.DEFAULT_FREE)


class NaNTangentModel(ToyModel):
    """The toy, whose fastest test has a finite force with NaN tangents (0 × the derivative of
    a square root at 0, along every constant), as float32 forward tangents can come out."""

    name = "toy-nan-tangent"

    def _group_predictor(self, config, quantities, velocities):
        toy = super()._group_predictor(config, quantities, velocities)
        v = jnp.asarray(velocities)
        return lambda p: toy(p) + jnp.where(v == v.max(), 0.0 * jnp.sqrt(p.A - p.A), 0.0)


def test_a_jacobian_with_non_finite_tangents_is_refused_naming_tests_and_the_fix():
    tests = toy_tests(velocities=(100.0, 300.0, 500.0))
    with pytest.raises(FloatingPointError, match=r"tests flat 500 m/s peak_force; constants n, A\).*float64"):
        calibrate.fit(tests, NaNTangentModel(), free=("n", "A"), progress=False, max_iter=2,
                      jacobian="exact")
    # the same model by differences: its forces are finite, and so is the fit
    r = calibrate.fit(tests, NaNTangentModel(), free=("n", "A"), progress=False, max_iter=2,
                      jacobian="difference")
    assert np.all(np.isfinite(list(r.params.values())))


def test_steps_out_of_the_usable_soils_are_refused_without_an_iteration():
    """Data a fifth as strong as the toy's sand want a Hugoniot so soft (A alone free) that the
    loading curve stops being monotone: the LM refuses each trial past that edge before
    running it and retries with more damping within the same iteration, so it converges onto
    the edge (1 % further is unusable) within its budget."""
    weak = TestSet(tuple(dataclasses.replace(m, value=0.2 * m.value,
                                             uncertainty=0.2 * m.uncertainty)
                         for m in toy_tests()))
    r = calibrate.fit(weak, ToyModel(), free=("A",), progress=False, max_iter=60)
    assert r.converged and any(h.get("refusals") for h in r.history)
    assert all(h["accepted"] for h in r.history)  # no iteration spent on a refused trial
    assert not SandParams().replace(A=r.params["A"]).problems()
    with pytest.raises(ValueError, match="not monotone"):
        SandParams().replace(A=0.99 * r.params["A"])
    # a refusal costs no run and says nothing of the quadratic model: the damping it needed is
    # not carried into the next iteration (an accepted step lowers the earned damping)
    lams = [h["lam"] for h in r.history]
    for before, h in zip(lams, r.history[1:]):
        if h.get("refusals") and h["accepted"]:
            assert h["lam"] <= before * (1 + 1e-12)


def test_noise_free_toy_twin_recovers_all_six_tightly():
    r = calibrate.fit(toy_tests(), ToyModel(), start=START, progress=False, max_iter=100)
    for k, v in TRUE.items():
        assert r.params[k] == pytest.approx(v, rel=1e-7), k
    assert r.converged


@pytest.mark.parametrize("optimizer,k,total", [("lm", 3, 40), ("adam", 7, 25), ("lbfgs", 4, 12)])
def test_resume_equals_an_uninterrupted_run(tmp_path, optimizer, k, total):
    tests = toy_tests(noise=0.03)
    kw = dict(model=ToyModel(), start=START, optimizer=optimizer, progress=False)
    full = calibrate.fit(tests, max_iter=total, state_dir=str(tmp_path / "full"), **kw)

    # "interrupt" after k saved iterations (an exception from inside the loop) ...
    class Stop(Exception):
        pass

    def stop_at_k(it, u, loss):
        if it == k:
            raise Stop

    with pytest.raises(Stop):
        calibrate.fit(tests, max_iter=total, state_dir=str(tmp_path / "cut"), callback=stop_at_k,
                      **kw)
    saved = json.loads((tmp_path / "cut" / "fit_state.json").read_text())
    assert saved["iteration"] == k
    # ... and resume
    resumed = calibrate.fit(tests, max_iter=total, state_dir=str(tmp_path / "cut"), resume=True,
                            **kw)
    assert resumed.iterations == full.iterations
    np.testing.assert_allclose(resumed.u, full.u, rtol=1e-12, atol=1e-14)
    assert resumed.loss == pytest.approx(full.loss, rel=1e-12)


def test_resume_refuses_the_state_of_another_fit(tmp_path):
    tests = toy_tests()
    calibrate.fit(tests, ToyModel(), free=("A", "B"), max_iter=2, state_dir=str(tmp_path),
                  progress=False)
    with pytest.raises(calibrate.StateMismatch):
        calibrate.fit(tests, ToyModel(), free=("A", "n"), state_dir=str(tmp_path), resume=True,
                      progress=False)


def test_piston_twin_identifies_A_B_n_only():
    """Flat-nose peaks (1D shock) at 100–400 m/s: the shock states lie on the Bézier junction
    and the Hugoniot, so A, B and (through the junction's start) n are identified; M, G and
    alpha are not (sensitivities ≲ 0.05 of the data's stated 4 % uncertainty)."""
    tests = piston_twin()
    model = calibrate.make_model("piston")
    # the Jacobian of the piston model over all six constants: one compilation for this check
    # and the six-constant fit below
    _assert_jacobian_is_central_differences(tests, model, calibrate.DEFAULT_FREE)
    r = calibrate.fit(tests, model, free=("A", "B", "n"), start=START, progress=False,
                      max_iter=50)
    for k in ("A", "B", "n"):
        assert r.params[k] == pytest.approx(TRUE[k], rel=1e-7), k
    assert not r.undetermined
    # With all six free, the near-null directions of the scaled Jacobian (singular value < 1:
    # worse than ±100 % at the stated 4 %) are made of M, G and alpha, never of A or B
    # (though the marginal errors of A and B then grow, through their correlation).
    r6 = calibrate.fit(tests, model, start=TRUE, progress=False, max_iter=0)
    named = {c for d in r6.undetermined if d["singular_value"] is not None
             for c in d["constants"]}
    assert {"M", "G", "alpha"} <= named and not {"A", "B"} & named


def test_analytic_twin_bundled_noisy_data():
    """The bundled surrogate twin (twin_analytic.csv, 4 % noise) with the analytic model: alpha (from the quasi-steady
    (3.1) forces) and A, B, n (peaks, cone drag) are recovered within 3 standard errors; M and G
    are reported undetermined when freed."""
    tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
    assert all(m.source.startswith("synthetic-analytic-twin") for m in tests)
    r = calibrate.fit(tests, "analytic", free=("n", "A", "B", "alpha"), start=START,
                      progress=False, max_iter=60)
    assert r.converged
    for k in ("n", "A", "B", "alpha"):
        assert abs(r.params[k] - TRUE[k]) < 3 * r.stderr[k], (k, r.params[k], r.stderr[k])
    assert r.stderr["alpha"] / TRUE["alpha"] < 0.03
    assert 0.5 < r.chi2_reduced < 2.0


def test_an_extrapolated_mpm_model_combines_its_two_runs_and_runs_in_float32():
    # each test at its own velocity's step, through the static key of both resolutions; the
    # coarse model's float64 runs also serve as the reference of its float32 twin (the runs in
    # single precision, the residuals, and so the fit, in double)
    rows = tuple(Measurement("flat", 0.0, 0.01, v, "peak_force", 1.0, 1.0, "grid")
                 for v in (200.0, 300.0))
    tests, space = TestSet(rows), ParameterSpace(("A",))
    u = jnp.asarray(space.to_unconstrained(SandParams()))
    coarse, fine, single = (calibrate.make_model("mpm", resolution=c, max_duration=20e-6, **kw)
                            for c, kw in ((2, {}), (3, {}), (2, dict(dtype="float32"))))
    ext = calibrate.ExtrapolatedModel(coarse, fine, order=1.0, target_resolution=6)
    f = {}
    for name, model in (("coarse", coarse), ("fine", fine), ("ext", ext), ("float32", single)):
        key = model.static_key(tests, SandParams())
        r = _compiled(tests, model, space, key)[2](u)
        assert r.dtype == jnp.float64
        f[name] = 1.0 - np.asarray(r)  # residual = (1 - model)/1
    w = (1 / 3 - 1 / 6) / (1 / 2 - 1 / 3)
    assert ext.weight == pytest.approx(w)
    np.testing.assert_allclose(f["ext"], f["fine"] + w * (f["fine"] - f["coarse"]), rtol=1e-12)
    assert not np.allclose(f["fine"], f["coarse"], rtol=1e-3)
    assert np.all(f["coarse"] > 1e3)
    np.testing.assert_allclose(f["float32"], f["coarse"], rtol=1e-3)
    assert not np.array_equal(f["float32"], f["coarse"])  # it did run in float32


def test_mpm_model_predicts_and_differentiates_a_tiny_case():
    model = calibrate.make_model("mpm", resolution=2, max_duration=40e-6)
    rows = tuple(Measurement("flat", 0.0, 0.01, v, q, 1.0, 1.0, "grid")
                 for v in (200.0, 300.0) for q in ("peak_force", "quasi_steady_force"))
    tests = TestSet(rows)
    space = ParameterSpace(("A", "alpha"))
    _, _, res, jac = _compiled(tests, model, space)
    res = jax.jit(res, compiler_options=LONG_RUN_OPTIONS)  # (18 runs of it below)
    u = jnp.asarray(space.to_unconstrained(SandParams()))
    r, J = jac(u)
    assert np.all(np.isfinite(np.asarray(J)))
    values = -np.asarray(r) + 1.0  # residual = (1 - model)/1
    assert np.all(values > 1e3)    # forces of kN order
    h = 1e-4
    e = jnp.array([h, 0.0])
    fd = (np.asarray(res(u + e)) - np.asarray(res(u - e))) / (2 * h)
    # peaks: tight against the central difference.  The quasi-steady mean of a particle method
    # is rough in the constants: particles enter and leave contact and cells, and a difference
    # step that straddles such an event jumps (at this 2-cells-per-radius toy resolution the
    # central difference at 300 m/s lies between 79k and 99k for steps from 1e-3 to 1e-4, and
    # within 0.2 % of the derivative below 3e-5).  The events are isolated, so the median of
    # the central differences over eight steps from 1e-5 to 1e-3 is checked.
    peak = np.array([m.quantity == "peak_force" for m in rows])
    np.testing.assert_allclose(np.asarray(J)[peak, 0], fd[peak], rtol=1e-4)
    diffs = []
    for s in np.geomspace(1e-5, 1e-3, 8):
        e = jnp.array([s, 0.0])
        diffs.append((np.asarray(res(u + e)) - np.asarray(res(u - e))) / (2 * s))
    median = np.median(np.stack(diffs), axis=0)
    np.testing.assert_allclose(np.asarray(J)[~peak, 0], median[~peak], rtol=0.05)


def test_a_rejected_step_re_measures_a_misleading_secant_jacobian():
    # a Broyden fit from a Jacobian with alpha's column of the wrong sign: Broyden's update
    # corrects it only along the steps taken, so six iterations end far off; re-measuring it
    # by differences at the first rejected step reaches the exact-Jacobian fit's optimum
    tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
    free, start = ("n", "A", "alpha"), {"n": 1.5, "A": 420.0, "alpha": 0.5}
    exact = calibrate.fit(tests, "analytic", free=free, start=start, max_iter=40,
                          progress=False)
    J0 = calibrate.fit(tests, "analytic", free=free, start=start, max_iter=0,
                       progress=False).jacobian_u
    kw = dict(free=free, start=start, max_iter=6, progress=False, jacobian="broyden",
              initial_jacobian=np.asarray(J0) * np.array([1.0, 1.0, -1.0]))
    plain = calibrate.fit(tests, "analytic", **kw)
    refreshed = calibrate.fit(tests, "analytic", refresh_jacobian=True, **kw)
    assert plain.loss - exact.loss > 0.5
    assert refreshed.loss - exact.loss < 1e-3
    assert refreshed.params["n"] == pytest.approx(exact.params["n"], abs=1e-3)
    assert any(h.get("refreshed") for h in refreshed.history)
    assert not any(h.get("refreshed") for h in plain.history)


def test_max_accepted_stops_the_fit_after_that_many_accepted_steps():
    # the same path as an unlimited fit, cut after its first accepted step: the one-step
    # estimator of the demo's blind fit and of --one-more
    tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
    kw = dict(free=("n", "A", "alpha"), start={"n": 1.5, "A": 420.0, "alpha": 0.5},
              progress=False)
    one = calibrate.fit(tests, "analytic", max_iter=10, max_accepted=1, **kw)
    assert sum(bool(h["accepted"]) for h in one.history) == 1 and one.history[-1]["accepted"]
    assert not one.converged and "max_accepted" in one.message
    same = calibrate.fit(tests, "analytic", max_iter=one.iterations, **kw)
    assert same.params == one.params and same.loss == one.loss
    assert calibrate.fit(tests, "analytic", max_iter=one.iterations + 1,
                         **kw).iterations == one.iterations + 1
    for bad in (dict(max_accepted=0), dict(max_accepted=1.5),
                dict(max_accepted=1, optimizer="adam")):
        with pytest.raises(ValueError, match="max_accepted"):
            calibrate.fit(tests, "analytic", max_iter=3, **kw, **bad)


def test_the_demo_counts_a_step_as_taken_by_its_history_not_by_the_constants():
    # a rejected step leaves the constants where they were up to the round trip through u,
    # which can move their last digits: only an accepted step in the history counts
    from types import SimpleNamespace
    from calibrate.demo import _accepted
    assert not _accepted(SimpleNamespace(history=[{"accepted": False}, {"accepted": False}]))
    assert _accepted(SimpleNamespace(history=[{"accepted": False}, {"accepted": True}]))
    assert not _accepted(SimpleNamespace(history=[]))
