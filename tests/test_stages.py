"""The MPM model's per-test plan (durations, batches, time step from the trial constants),
unstable tests named, and the multi-fidelity chain (discretisation uncertainty, resume)."""

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import calibrate
import jaxpen
from calibrate.data import Measurement, TestSet
from calibrate.fit import _Evaluator
from calibrate.space import ParameterSpace
from calibrate.model import Model
from jaxpen import SandParams, analytic
from jaxpen.config import layout

R = 0.01


# ---- the MPM model's plan ------------------------------------------------------------------

def test_each_velocity_runs_only_as_long_as_it_needs():
    assert calibrate.MPMModel().batch_spread == 1.0  # by default every velocity on its own
    model = calibrate.MPMModel(resolution=4, batch_spread=1.5, program_per_nose=False)
    nose = model.nose("flat", 0.0, R)  # its edge rounded by half a cell: length h/2
    assert nose.length == pytest.approx(0.5 * R / 4)
    d = {v: model.duration(nose, v) for v in (100.0, 150.0, 400.0, 600.0)}
    # the window ends after nose length + 2 diameters of travel; 10 % margin
    assert d[400.0] == pytest.approx(1.1 * (nose.length + 4 * R) / 400.0)
    assert d[150.0] == pytest.approx(4 * d[600.0])
    assert d[100.0] == model.max_duration  # capped
    batches = model.batches(nose, [100.0, 200.0, 400.0, 390.0])
    # fastest first; a batch never runs more than batch_spread × its fastest member's time
    assert [list(b) for b in batches] == [[400.0, 390.0], [200.0], [100.0]]
    for b in batches:
        assert model.duration(nose, b.min()) <= model.batch_spread * model.duration(nose, b.max())
    cfg = model.config("flat", 0.0, R, batches[0])
    assert cfg.duration == pytest.approx(d[400.0] * 400.0 / 390.0)
    assert cfg.max_velocity == 400.0
    # the soil is as deep as the batch's own travel needs (4.4 R + 8 R + 4 cells), not the
    # 400 m/s body's travel over the 100 m/s test's duration (16 R + 8 R)
    for b in batches:
        assert model.config("flat", 0.0, R, b).soil_depth <= 14.0 * R
    assert calibrate.MPMModel(resolution=4, batch_spread=5.0, program_per_nose=False).batches(
        nose, [100.0, 400.0])[0].size == 2


def test_one_program_runs_every_velocity_of_a_nose_each_as_long_as_its_test():
    """By default a nose's velocities share one configuration (``SimConfig.travel``: each run
    ends at its own test's end), sized for the slowest and the fastest; a velocity that
    ``max_duration`` cuts short runs on its own, and vmapped batches need one program per
    batch."""
    model = calibrate.MPMModel(resolution=4)
    rows = [("flat", 0.0, v) for v in (100.0, 200.0, 400.0)] + [("cone", 30.0, 300.0)]
    tests = TestSet(tuple(Measurement(k, a, R, v, "peak_force", 1.0, 1.0, "x")
                          for k, a, v in rows))
    runs = model.runs(tests, None)
    assert [float(vs[0]) for _, vs, _ in runs] == [400.0, 200.0, 100.0, 300.0]
    flat = model.nose("flat", 0.0, R)
    shared, alone = runs[0][0], runs[2][0]
    assert runs[1][0] is shared and shared.travel == pytest.approx(model.travel(flat))
    assert shared.duration == pytest.approx(model.travel(flat) / 200.0)
    assert shared.max_velocity == 400.0
    assert shared.soil_depth <= 14.0 * R  # as deep as one test's travel needs
    assert alone.travel is None and alone.duration == model.max_duration  # cut short: alone
    assert runs[3][0].travel is not None and runs[3][0].nose != shared.nose
    assert [rows for _, _, rows in runs] == [[2], [1], [0], [3]]
    own = calibrate.MPMModel(resolution=4, program_per_nose=False).runs(tests, None)
    assert len({cfg for cfg, _, _ in own}) == 4
    with pytest.raises(ValueError, match="program_per_nose"):
        calibrate.MPMModel(resolution=4, batch_spread=1.5)


def test_time_step_follows_the_trial_constants():
    model = calibrate.MPMModel(resolution=4)
    soft, stiff = SandParams(), SandParams(A=1500.0)
    c_soft = analytic.max_wave_speed(400.0, soft)
    c_stiff = analytic.max_wave_speed(400.0, stiff)
    assert c_stiff > 1.4 * c_soft
    level_soft = model.wave_speed_level(400.0, soft)
    level_stiff = model.wave_speed_level(400.0, stiff)
    assert c_soft <= level_soft < c_soft * model.wave_speed_ratio
    assert c_stiff <= level_stiff
    # nearby constants share a level (one compilation)
    assert model.wave_speed_level(400.0, SandParams(A=501.0)) == level_soft
    # each test is sized for its own velocity, not the set's fastest: a 200 m/s test keeps the
    # longer step it would have on its own
    tests = TestSet(tuple(Measurement("flat", 0.0, R, v, "peak_force", 1.0, 1.0, "x")
                          for v in (200.0, 400.0)))
    key = model.static_key(tests, soft)
    assert key == ((200.0, model.wave_speed_level(200.0, soft)), (400.0, level_soft))
    assert key[0][1] < level_soft
    assert model.batch_wave_speed(key, np.array([200.0])) == key[0][1]
    assert model.batch_wave_speed(key, np.array([400.0, 200.0])) == level_soft
    assert model.batch_wave_speed(1234.0, np.array([200.0])) == 1234.0
    dt = {c: layout(model.config("flat", 0.0, R, np.array([400.0]), wave_speed=c)).dt
          for c in (level_soft, level_stiff)}
    assert dt[level_stiff] < dt[level_soft]
    # a run with the stiff soil is refused when the step is sized for the soft one, and
    # accepted when sized for its own level
    cfg_soft = model.config("flat", 0.0, R, np.array([400.0]), wave_speed=level_soft)
    with pytest.raises(ValueError, match="wave_speed"):
        jaxpen.simulate(eqx_replace(cfg_soft, duration=2e-6), SandParams(A=4000.0), 400.0)
    cfg_own = model.config("flat", 0.0, R, np.array([400.0]),
                           wave_speed=model.wave_speed_level(400.0, SandParams(A=4000.0)))
    res = jaxpen.simulate(eqx_replace(cfg_own, duration=2e-6, soil_depth=0.05,
                                      container_radius=0.02, radial_grading=None),
                          SandParams(A=4000.0), 400.0)
    assert not bool(res.unstable.any())



def test_time_step_is_the_stated_fraction_of_the_cfl_limit():
    """The MPM model steps at ``cfl`` of the trial soil's own CFL limit exactly
    (``soil_time_step``), its level's only counting the steps; the record is sampled every
    whole number of steps closest to 1 µs for the paper's sand, the same number on every level,
    not at a divisor of 1 µs: every step's transfer smooths the velocity field, so fewer steps
    are both cheaper and closer to converged (benchmarks/README.md), and a level must change
    nothing but the record's length."""
    from jaxpen.config import cfl_time_step
    stiff = SandParams().replace(A=700.0)
    for cfl in (0.7, 0.45):
        model = calibrate.MPMModel(resolution=4, cfl=cfl)
        assert model.describe()["cfl"] == cfl
        for v in (200.0, 400.0):
            own = R / 4 / (analytic.max_wave_speed(v, SandParams()) + v)  # h / (c + V)
            steps = round(1e-6 / (cfl * own))
            assert steps >= 1 and abs(steps * cfl * own - 1e-6) <= 0.5 * cfl * own
            for params in (SandParams(), stiff):
                c = model.wave_speed_level(v, params)
                assert c >= analytic.max_wave_speed(v, params)
                cfg = model.config("flat", 0.0, R, np.array([v]), wave_speed=c)
                lay = layout(cfg)
                assert cfg.soil_time_step and cfg.wave_speed == c
                assert lay.dt == pytest.approx(cfl * R / 4 / (c + v), rel=1e-12)
                assert lay.dt == pytest.approx(cfl_time_step(cfg), rel=1e-12)
                assert lay.steps_per_output == steps
                assert cfg.output_interval == pytest.approx(steps * lay.dt, rel=1e-12)
                limit = R / 4 / (analytic.max_wave_speed(v, params) + v)
                step = float(jaxpen.simulation.time_step(cfg, params))
                assert step == pytest.approx(cfl * limit, rel=1e-9) and step >= lay.dt
    # an explicit output interval is kept (and the step rounded down to fit it, as SimConfig does)
    cfg = calibrate.MPMModel(resolution=4, output_interval=1e-6).config("flat", 0.0, R, np.array([200.0]))
    assert cfg.output_interval == 1e-6
    for bad in (0.0, 1.2):
        with pytest.raises(ValueError, match="cfl"):
            calibrate.MPMModel(resolution=4, cfl=bad)

def eqx_replace(cfg, **kw):
    import dataclasses
    return dataclasses.replace(cfg, **kw)


def test_one_wave_speed_bound_for_every_solver():
    from jaxpen import column
    from jaxpen.config import max_wave_speed
    c = analytic.max_wave_speed(300.0)
    assert max_wave_speed(jaxpen.SimConfig(max_velocity=300.0)) == c
    assert analytic.default_max_wave_speed(300.0) == c
    assert column.time_step(1e-3, max_velocity=300.0) == column.time_step(
        1e-3, max_velocity=300.0, max_wave_speed=c)
    assert max_wave_speed(jaxpen.SimConfig(wave_speed=5000.0)) == 5000.0
    # the unloading P-wave just behind the strength-free shock
    p = SandParams()
    rho = float(analytic.piston_shock(300.0, p.replace(alpha=0.0, cohesion=0.0,
                                                       G=1e-6)).density)
    slope = float(jaxpen.soil.loading_slope(rho, p))
    expect = math.sqrt(float(p.c0) ** 2 + float(p.gamma_c) ** 2 * slope + 4 * float(p.G) / (3 * rho))
    assert c == pytest.approx(expect, rel=1e-4)


# ---- unstable tests are named ----------------------------------------------------------------

class Blows(Model):
    """Force ∝ A; a NaN (an "unstable run") for the 300 m/s test once A > 600."""

    name = "blows"

    def unsupported(self, m):
        return None

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)

        def fn(p):
            f = p.A * v * 100.0
            return jnp.where((v == 300.0) & (p.A > 600.0), jnp.nan, f)

        return fn


def _rows(values, velocities=(200.0, 300.0)):
    return TestSet(tuple(Measurement("flat", 0.0, R, v, "peak_force", float(y), 0.01 * float(y),
                                     "synthetic") for v, y in zip(velocities, values)))


def test_unstable_tests_are_named():
    tests = _rows([700.0 * 200 * 100, 700.0 * 300 * 100])
    ev = _Evaluator(tests, Blows(), ParameterSpace(["A"]))
    r = ev.residuals(np.array([math.log(700.0 / 500.0)]))
    assert ev.unstable_rows(r) == [tests.rows[1].label()]
    with pytest.raises(ValueError, match="unstable.*300"):
        calibrate.fit(tests, Blows(), free=["A"], start={"A": 700.0}, progress=False)
    # a fit that wanders into the unstable region rejects those steps and says which test
    res = calibrate.fit(tests, Blows(), free=["A"], start={"A": 400.0}, progress=False,
                        max_iter=15)
    flagged = [h for h in res.history if h.get("unstable")]
    assert flagged and all(h["unstable"] == [tests.rows[1].label()] for h in flagged)
    assert all(not h["accepted"] for h in flagged)
    assert res.params["A"] <= 600.0


# ---- the multi-fidelity chain ----------------------------------------------------------------

class Discretised(Model):
    """A model with a first-order discretisation error: force = A v (1 + 0.4/N) at "N cells"."""

    name = "discretised"

    def __init__(self, resolution):
        self.resolution = resolution

    def describe(self):
        return {"name": self.name, "resolution": self.resolution}

    def unsupported(self, m):
        return None

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)
        k = 1.0 + 0.4 / self.resolution
        return lambda p: p.A * v * k * (1.0 + 0.1 * p.alpha * v / 300.0)


def _chain():
    return [calibrate.Stage(Discretised(4), max_iter=30), calibrate.Stage(Discretised(8), max_iter=30)]


def _data():
    v = np.array([100.0, 200.0, 300.0, 400.0])
    # "measured" = the converged model (N -> infinity) with A = 500, alpha = 0.6
    y = 500.0 * v * (1.0 + 0.1 * 0.6 * v / 300.0)
    return TestSet(tuple(Measurement("flat", 0.0, R, float(a), "peak_force", float(b),
                                     0.01 * float(b), "synthetic") for a, b in zip(v, y)))


def test_discretisation_uncertainty_is_the_shift_between_the_finest_two(tmp_path):
    tests = _data()
    staged = calibrate.fit_stages(tests, _chain(), free=("A",), start={"A": 400.0},
                                  state_dir=str(tmp_path), progress=False)
    a4, a8 = (s["params"]["A"] for s in staged.stages)
    # A (1 + 0.4/N) = 500: the fit absorbs the discretisation error
    assert a4 == pytest.approx(500.0 / 1.1, rel=1e-6) and a8 == pytest.approx(500.0 / 1.05, rel=1e-6)
    assert staged.shift["A"] == pytest.approx(abs(a8 - a4))
    # both fits converged clear of any edge: the linearised shift agrees with the measured one
    # to second order (a Gauss-Newton step in ln A of a model linear in A), and the
    # uncertainty is the larger of the two
    check = staged.resolution_check
    assert check["resolutions"] == (4, 8)
    assert check["linearised_shift"]["A"] == pytest.approx(staged.shift["A"], rel=0.03)
    assert staged.discretisation["A"] == max(staged.shift["A"], check["linearised_shift"]["A"])
    # at a4 both models ran: the finer moves every prediction by (k8/k4 - 1) / 1 % uncertainty
    np.testing.assert_allclose(check["prediction_change"], 100.0 * (1.05 / 1.1 - 1.0), rtol=1e-6)
    assert check["rows"] == [m.label() for m in tests]
    assert not staged.final.ended_on_edge
    # for N2 = 2 N1 the shift is the error left at N2 to leading order: here 0.91 of it, the
    # rest second order (the model's error is 10 % at N1 = 4)
    assert abs(a8 - 500.0) == pytest.approx(staged.discretisation["A"], rel=0.12)
    assert staged.combined["A"] >= staged.discretisation["A"]
    # the first-order Richardson value of the constant is closer still
    assert abs(staged.extrapolated["A"] - 500.0) < 0.1 * abs(a8 - 500.0)
    # noise-free, consistent data: the statistical error is tiny beside the discretisation one
    assert staged.final.stderr["A"] < 1e-3 * staged.discretisation["A"]
    record = json.loads((tmp_path / "stages.json").read_text())
    assert [s["name"] for s in record["done"]] == ["discretised4", "discretised8"]
    out = staged.to_json(tests)
    assert out["discretisation_uncertainty"]["A"] == staged.discretisation["A"]


class Undershooting(Discretised):
    """Forces too low at coarse resolution: force = A v / (1 + 0.4/N), so the fitted A falls
    with N."""

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)
        return lambda p: p.A * v / (1.0 + 0.4 / self.resolution)


def _lowest_usable_A():
    """The smallest A of the paper's sand whose loading curve is monotone (bisection)."""
    def usable(a):
        try:
            SandParams(A=a)  # concrete constants are checked on construction
            return True
        except ValueError:
            return False
    lo, hi = 1.0, 500.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if usable(mid) else (mid, hi)
    return hi


def test_a_fit_held_on_the_edge_of_the_usable_soils_does_not_hide_its_shift(tmp_path):
    # The finer model wants an A below the lowest usable one (the monotone loading curve), the
    # coarser one an A above it: the fine fit stops on the edge and the two fitted values
    # understate the shift; the linearised shift, taken where both models ran, does not.
    a_min = _lowest_usable_A()
    a_star = a_min / 1.075  # a4 = 1.1 a* = 1.023 a_min (usable), a8 = 1.05 a* = 0.977 a_min
    v = np.array([100.0, 200.0, 300.0, 400.0])
    tests = TestSet(tuple(Measurement("flat", 0.0, R, float(a), "peak_force", a_star * float(a),
                                      0.01 * a_star * float(a), "synthetic") for a in v))
    chain = [calibrate.Stage(Undershooting(4), max_iter=30),
             calibrate.Stage(Undershooting(8), max_iter=30)]
    staged = calibrate.fit_stages(tests, chain, free=("A",), start={"A": 250.0},
                                  state_dir=str(tmp_path), progress=False)
    a4, a8 = (s["params"]["A"] for s in staged.stages)
    true_shift = (1.1 - 1.05) * a_star
    assert a4 == pytest.approx(1.1 * a_star, rel=1e-6)
    assert a_min <= a8 < a4 and "edge of the usable soils" in staged.stages[1]["message"]
    assert staged.final.ended_on_edge and "not monotone" in staged.final.message
    assert staged.shift["A"] < 0.6 * true_shift
    lin = staged.resolution_check["linearised_shift"]["A"]
    assert lin == pytest.approx(true_shift, rel=0.05)
    assert staged.discretisation["A"] == lin
    assert staged.combined["A"] >= lin


def test_the_linearised_shift_goes_no_further_than_one_lm_step():
    # a constant the data barely determine (a tiny Jacobian) asks for a huge Gauss-Newton step;
    # the check takes it only as far as one LM step may go
    from calibrate.fit import MAX_STEP
    from calibrate.stages import resolution_check
    rows = ["a", "b"]
    prev = {"params": {"A": 500.0}, "residuals": [0.0, 0.0], "jacobian_u": [[1e-6], [1e-6]],
            "model": {"name": "m", "resolution": 4}, "rows": rows}
    last = {"params": {"A": 480.0}, "residuals_start": [1.0, 1.0], "start": {"A": 500.0},
            "model": {"name": "m", "resolution": 8}, "rows": rows}
    check = resolution_check([prev, last], SandParams())
    space = ParameterSpace(("A",), SandParams())
    u = space.to_unconstrained({"A": 500.0})
    reach = abs(float(space.to_physical(jnp.asarray(u - MAX_STEP))["A"]) - 500.0)
    assert check["linearised_shift"]["A"] == pytest.approx(reach, rel=1e-12)
    np.testing.assert_allclose(check["prediction_change"], [-1.0, -1.0])
    # other rows, or a finer stage that did not start where the coarser one ended: no check
    assert resolution_check([prev, dict(last, rows=["a", "c"])], SandParams()) is None
    assert resolution_check([prev, dict(last, start={"A": 490.0})], SandParams()) is None


def test_richardson_weight():
    # first order, 4 and 7 cells: to the continuum 4/3, to 16 cells (1/7 - 1/16) / (1/4 - 1/7)
    assert calibrate.richardson_weight(4, 7) == pytest.approx(4.0 / 3.0)
    assert calibrate.richardson_weight(4, 7, target=16) == pytest.approx(0.75)
    assert calibrate.richardson_weight(4, 8, order=2.0) == pytest.approx(1.0 / 3.0)
    for bad in ((7, 4), (4, 7, 1.0, 6), (4, 7, 0.0)):
        with pytest.raises(ValueError, match="coarse < fine < target"):
            calibrate.richardson_weight(*bad)
    with pytest.raises(TypeError, match="resolution"):
        calibrate.ExtrapolatedModel(calibrate.AnalyticModel(), Discretised(8))


def test_an_extrapolated_stage_removes_a_first_order_error_and_measures_its_order(tmp_path):
    # data: the model at 16 "cells" (a twin experiment at the data's own resolution); the
    # extrapolation of 4 and 8 to 16 is exact for this first-order error, so the fit recovers
    # the truth, where 8 alone is 2.4 % off
    v = np.array([100.0, 200.0, 300.0, 400.0])
    y = 500.0 * v * (1.0 + 0.4 / 16) * (1.0 + 0.1 * 0.6 * v / 300.0)
    tests = TestSet(tuple(Measurement("flat", 0.0, R, float(a), "peak_force", float(b),
                                      0.01 * float(b), "synthetic") for a, b in zip(v, y)))
    model = calibrate.ExtrapolatedModel(Discretised(4), Discretised(8), target_resolution=16)
    assert model.family == "discretised" and model.resolutions == (4, 8)
    chain = [calibrate.Stage(Discretised(4), max_iter=30),
             calibrate.Stage(model, max_iter=30, jacobian="broyden")]
    staged = calibrate.fit_stages(tests, chain, free=("A",), start={"A": 400.0},
                                  state_dir=str(tmp_path), progress=False, ftol=1e-14,
                                  xtol=1e-12)
    assert staged.stages[1]["name"] == "discretised4-8-to-16"
    assert staged.params["A"] == pytest.approx(500.0, rel=1e-6)
    assert staged.final.jacobian_kind == "broyden"  # started from the coarse stage's Jacobian
    check = staged.resolution_check
    assert check["kind"] == "extrapolated" and check["orders"] == (1.0, 2.0)
    assert check["resolutions"] == (4, 8) and check["target_resolution"] == 16.0
    # at the answer (one more coarse run) 8 moves every prediction by (k8 - k4) A v, in units
    # of the 1 % uncertainty of the data, k16 A v
    assert len(staged.stages[1]["coarse_residuals"]) == len(tests)
    np.testing.assert_allclose(check["prediction_change"], 100.0 * (1.05 - 1.1) / 1.025,
                               rtol=1e-6)
    # order 2 instead of 1: F = F8 + w2 (F8 - F4), w2 = (8^-2 - 16^-2) / (4^-2 - 8^-2) = 1/4,
    # i.e. the factor 1.05 - 0.05 / 4 = 1.0375 instead of 1.025: A would fall by 1.2 %
    k_alt = 1.05 - 0.05 / 4
    exact_alt = 500.0 * (1.0 - 1.025 / k_alt)
    assert check["linearised_shift"]["A"] == pytest.approx(exact_alt, rel=0.03)
    assert staged.discretisation["A"] == check["linearised_shift"]["A"]
    # the fine model alone would fit A = 500 × 1.025 / 1.05
    assert check["fine_alone_shift"]["A"] == pytest.approx(500.0 * (1 - 1.025 / 1.05), rel=0.03)
    assert staged.combined["A"] >= staged.discretisation["A"]
    out = staged.to_json(tests)
    assert out["resolution_check"]["kind"] == "extrapolated"
    from calibrate.report import discretisation_notes
    notes = "\n".join(discretisation_notes(staged))
    assert "extrapolated to 16 cells/R assuming order 1" in notes
    assert "from order 1 to 2" in notes


class SecondOrderError(Discretised):
    """Force = A v (1 + 0.4/N + 1.6/N²): first-order extrapolation leaves a part behind."""

    name = "second"

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)
        k = 1.0 + 0.4 / self.resolution + 1.6 / self.resolution ** 2
        return lambda p: p.A * v * k


def test_a_check_resolution_gives_a_second_extrapolation_pair(tmp_path):
    # continuum data A v; the model 4, 8 -> continuum at order 1 is k_e = 2 k8 - k4 = 1 - 1.6/32
    # (A fits 500 / 0.95); the pair 8, 16 is k_p = 2 k16 - k8 = 1 - 1.6/128 (A: 500 / 0.9875)
    v = np.array([100.0, 200.0, 300.0, 400.0])
    tests = TestSet(tuple(Measurement("flat", 0.0, R, float(a), "peak_force", 500.0 * float(a),
                                      5.0 * float(a), "synthetic") for a in v))
    working = calibrate.ExtrapolatedModel(SecondOrderError(4), SecondOrderError(8))
    chain = [calibrate.Stage(SecondOrderError(4), max_iter=30),
             calibrate.Stage(working, max_iter=30, jacobian="broyden",
                             check_model=SecondOrderError(16))]
    staged = calibrate.fit_stages(tests, chain, free=("A",), start={"A": 400.0},
                                  state_dir=str(tmp_path), progress=False, ftol=1e-14,
                                  xtol=1e-12)
    assert staged.params["A"] == pytest.approx(500.0 / 0.95, rel=1e-6)
    check = staged.resolution_check
    assert check["pair"] == (8, 16)
    # every prediction moves by (k_p - k_e) / k_e in units of the 1 % data uncertainty
    np.testing.assert_allclose(check["pair_change"], 100.0 * (0.9875 - 0.95) / 0.95,
                               rtol=1e-6)
    assert check["pair_shift"]["A"] == pytest.approx(500.0 / 0.95 - 500.0 / 0.9875, rel=0.05)
    assert staged.discretisation["A"] == max(check["pair_shift"]["A"],
                                             check["linearised_shift"]["A"])
    from calibrate.report import discretisation_notes
    assert "the pair 8, 16 cells/R" in "\n".join(discretisation_notes(staged))
    # the check ran once, at the answer, and is kept with the record: a resumed chain reuses it
    record = json.load(open(tmp_path / "stages.json"))
    assert record["done"][-1]["check_model"]["resolution"] == 16
    again = calibrate.fit_stages(tests, chain, free=("A",), start={"A": 400.0},
                                 state_dir=str(tmp_path), resume=True, progress=False,
                                 ftol=1e-14, xtol=1e-12)
    assert again.resolution_check["pair_shift"] == check["pair_shift"]


def test_a_check_resolution_needs_an_extrapolated_chain():
    from calibrate.stages import mpm_chain
    with pytest.raises(ValueError, match="check resolution 6"):
        mpm_chain((4, 7), check_resolution=6, target=float("inf"))
    with pytest.raises(ValueError, match="give a target"):
        mpm_chain((4, 7), check_resolution=10)
    stages = mpm_chain((3, 4, 7), target=float("inf"), check_resolution=10)
    assert [s.check_model.resolution if s.check_model else None for s in stages] == [None, 10]


def test_a_coarse_jacobian_is_scaled_to_the_finer_models_forces():
    # the same relative sensitivities: the coarse Jacobian's rows times F_fine / F_coarse is
    # the fine model's Jacobian exactly when the error is a factor (here 1 + 0.4 / N)
    tests = _data()
    start = {"A": 450.0, "alpha": 0.5}
    coarse = calibrate.fit(tests, Discretised(4), free=("A", "alpha"), start=start,
                           max_iter=0, progress=False)
    exact = calibrate.fit(tests, Discretised(8), free=("A", "alpha"), start=start,
                          max_iter=0, progress=False)
    kw = dict(free=("A", "alpha"), start=start, max_iter=0, progress=False, jacobian="broyden",
              initial_jacobian=coarse.jacobian_u)
    scaled = calibrate.fit(tests, Discretised(8), initial_jacobian_residuals=coarse.residuals,
                           **kw)
    unscaled = calibrate.fit(tests, Discretised(8), **kw)
    np.testing.assert_allclose(scaled.jacobian_u, exact.jacobian_u, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(unscaled.jacobian_u) / np.asarray(exact.jacobian_u),
                               1.1 / 1.05, rtol=1e-10)


def test_a_chain_resumes_across_stages(tmp_path):
    tests = _data()
    full = calibrate.fit_stages(tests, _chain(), free=("A", "alpha"), start={"A": 400.0},
                                progress=False)

    class Stop(Exception):
        pass

    calls = {"n": 0}
    in_second = full.stages[0]["iterations"] + 1

    def interrupt(it, u, loss):
        calls["n"] += 1
        if calls["n"] == in_second:  # the first iteration of the second stage
            raise Stop

    # interrupted in the second stage, after the first finished
    chain = _chain()
    first = calibrate.fit_stages(tests, chain[:1], free=("A", "alpha"), start={"A": 400.0},
                                 state_dir=str(tmp_path / "a"), progress=False)
    assert first.discretisation is None
    with pytest.raises(Stop):
        calibrate.fit_stages(tests, chain, free=("A", "alpha"), start={"A": 400.0},
                             state_dir=str(tmp_path / "b"), progress=False, callback=interrupt)
    record = json.loads((tmp_path / "b" / "stages.json").read_text())
    assert len(record["done"]) == 1
    resumed = calibrate.fit_stages(tests, chain, free=("A", "alpha"), start={"A": 400.0},
                                   state_dir=str(tmp_path / "b"), progress=False, resume=True)
    for n in ("A", "alpha"):
        assert resumed.params[n] == pytest.approx(full.params[n], rel=1e-10)
        assert resumed.discretisation[n] == pytest.approx(full.discretisation[n], rel=1e-8)
    # another chain's record is refused
    with pytest.raises(calibrate.StateMismatch, match="another chain"):
        calibrate.fit_stages(tests, chain[::-1], free=("A", "alpha"), start={"A": 400.0},
                             state_dir=str(tmp_path / "b"), progress=False, resume=True)


def test_a_broyden_stage_reuses_the_coarse_jacobian_and_reaches_the_same_answer(tmp_path):
    tests = _data()
    exact = calibrate.fit_stages(tests, _chain(), free=("A", "alpha"), start={"A": 400.0},
                                 progress=False)
    chain = [calibrate.Stage(Discretised(4), max_iter=30),
             calibrate.Stage(Discretised(8), max_iter=30, jacobian="broyden")]
    calls = {"jac": 0}
    import importlib
    fit_mod = importlib.import_module("calibrate.fit")
    original = fit_mod._Evaluator.residuals_and_jacobian

    def counting(self, u):
        if self.model.resolution == 8:
            calls["jac"] += 1
        return original(self, u)

    fit_mod._Evaluator.residuals_and_jacobian = counting
    try:
        staged = calibrate.fit_stages(tests, chain, free=("A", "alpha"), start={"A": 400.0},
                                      state_dir=str(tmp_path), progress=False, ftol=1e-14,
                                      xtol=1e-12)
    finally:
        fit_mod._Evaluator.residuals_and_jacobian = original
    assert calls["jac"] == 0  # the fine stage never ran jacfwd
    assert staged.final.jacobian_kind == "broyden"
    for n in ("A", "alpha"):
        assert staged.params[n] == pytest.approx(exact.params[n], rel=1e-6)
    # the saved state carries the updated Jacobian, so a resumed fit continues with it
    state = json.loads((tmp_path / "stage2-discretised8" / "fit_state.json").read_text())
    assert np.asarray(state["J"]).shape == (len(tests), 2)


def test_the_bundled_mpm_twin_is_labelled_synthetic_and_complete():
    tests = calibrate.load_tests(calibrate.data_path("twin.csv"))
    assert len(tests) == 18
    assert all(m.source.startswith("synthetic-mpm-twin") and "16 cells/radius" in m.source
               for m in tests)
    assert {(m.nose, m.velocity) for m in tests} == {
        (n, v) for n in ("flat", "hemisphere", "cone") for v in (200.0, 300.0, 400.0)}


def test_the_demos_stages():
    from calibrate.demo import DATA
    from calibrate.stages import mpm_chain
    DATA_RESOLUTION = DATA["twin"][1]
    plain = mpm_chain((4, 7))
    assert [(s.name, s.max_iter) for s in plain] == [("mpm4", 4), ("mpm7", 3)]
    assert all(s.jacobian == "broyden" and s.model.config_overrides == {"dtype": "float32"}
               for s in plain)
    # extrapolated: the coarser resolutions are fitted first; the working stage extrapolates
    # the two finest to the data's resolution with the given order, from a difference Jacobian;
    # max_iter: the iterations in all, in proportion to the default budgets 4 and 10
    ext = mpm_chain((4, 6, 8), target=DATA_RESOLUTION, order=2.0, max_iter=10)
    assert [(s.name, s.max_iter, s.jacobian) for s in ext] == [
        ("mpm4", 2, "broyden"), ("mpm6-8-to-16", 8, "difference")]
    assert all(s.refresh_jacobian for s in ext)  # a rejected step re-measures the Jacobian
    working = mpm_chain((4, 7), target=DATA_RESOLUTION, order=2.0)
    assert [(s.name, s.max_iter) for s in working] == [("mpm4-7-to-16", 10)]
    assert working[0].jacobian_model is working[0].model.coarse  # the cheap differences
    last = ext[-1].model
    assert last.resolutions == (6, 8) and last.order == 2.0 and last.alternative_order == 1.0
    assert last.target_resolution == DATA_RESOLUTION


def test_a_higher_time_step_level_covers_a_lower_one():
    """The MPM model's level sets only the number of steps (the step is the trial soil's own),
    so the highest level of each velocity serves every trial: ``covering_key``."""
    from calibrate.model import NO_COVER
    tests = calibrate.load_tests(calibrate.data_path("twin.csv"))
    model = calibrate.MPMModel(resolution=4)
    soft, stiff = SandParams().replace(A=430.0), SandParams().replace(A=700.0)
    k_soft, k_stiff = model.static_key(tests, soft), model.static_key(tests, stiff)
    assert k_soft != k_stiff
    both = model.covering_key([k_soft, k_stiff])
    assert both == tuple((v, max(a, b)) for (v, a), (_, b) in zip(k_soft, k_stiff))
    assert model.covering_key([both, k_soft]) == both
    assert model.covering_key([k_soft, k_soft]) == k_soft
    assert model.covering_key([k_soft, k_soft[:1]]) is NO_COVER  # other velocities
    # a new compilation is made a rung higher: it covers the next trials' rungs, bit for bit
    up = model.headroom_key(k_soft)
    assert [b / a for (_, a), (_, b) in zip(k_soft, up)] == pytest.approx(
        [model.wave_speed_ratio] * len(up), rel=1e-12)
    assert model.covering_key([up, model.static_key(tests, SandParams().replace(A=480.0))]) == up
    ext = calibrate.ExtrapolatedModel(model, calibrate.MPMModel(resolution=7),
                                      target_resolution=16)
    pair = ext.covering_key([ext.static_key(tests, soft), ext.static_key(tests, stiff)])
    assert pair == (both, both)
    assert calibrate.AnalyticModel().covering_key([None, None]) is None


class Levelled(Discretised):
    """Discretised(8) with a static key that rises with A, as the MPM model's level does, and
    predictions that do not depend on it; counts its compilations."""

    name = "levelled"
    builds: list = []

    def static_key(self, tests, params):
        return int(np.ceil(float(params.A) / 50.0))

    def covering_key(self, keys):
        return max(keys)

    def predictor(self, tests, key=None):
        Levelled.builds.append(key)
        return super().predictor(tests)


def test_a_difference_jacobian_stage_reaches_the_exact_answer_and_reuses_compilations(tmp_path):
    tests = _data()
    kw = dict(free=("A", "alpha"), start={"A": 420.0, "alpha": 0.5}, progress=False,
              ftol=1e-14, xtol=1e-12, max_iter=40)
    exact = calibrate.fit(tests, Discretised(8), **kw)
    import importlib
    fit_mod = importlib.import_module("calibrate.fit")
    fit_mod._COMPILED.clear()
    fit_mod._KEYS.clear()
    Levelled.builds.clear()
    original = fit_mod._Evaluator.residuals_and_jacobian
    fit_mod._Evaluator.residuals_and_jacobian = None  # never called: no jacfwd
    try:
        diff = calibrate.fit(tests, Levelled(8), jacobian="difference",
                             state_dir=str(tmp_path), **kw)
    finally:
        fit_mod._Evaluator.residuals_and_jacobian = original
    for n in ("A", "alpha"):
        assert diff.params[n] == pytest.approx(exact.params[n], rel=1e-6)
    assert diff.jacobian_kind == "broyden"
    # from A 420 (key 9) up to the answer 500 (key 10): no key compiled twice, and none below
    # one already compiled (the difference points and every lower trial reuse a higher one)
    assert Levelled.builds[0] == 9 and 10 in Levelled.builds
    assert Levelled.builds == sorted(set(Levelled.builds))
    state = json.loads((tmp_path / "fit_state.json").read_text())
    assert state["history"][0]["iteration"] == 1 and np.asarray(state["J"]).shape == (4, 2)
    with pytest.raises(ValueError, match="difference"):
        calibrate.fit(tests, Discretised(8), jacobian="difference", optimizer="adam",
                      **{k: v for k, v in kw.items() if k != "max_iter"})


def test_a_coarse_models_differences_start_the_jacobian_scaled_to_the_fitted_models_forces():
    # (a factor error 1 + 0.4 / N: the coarse differences, scaled, are the fine model's own)
    tests = _data()
    kw = dict(free=("A", "alpha"), start={"A": 450.0, "alpha": 0.5}, max_iter=0,
              progress=False, jacobian="difference")
    own = calibrate.fit(tests, Discretised(8), **kw)
    coarse = calibrate.fit(tests, Discretised(8), difference_model=Discretised(4), **kw)
    np.testing.assert_allclose(coarse.jacobian_u, own.jacobian_u, rtol=1e-8)
    exact = calibrate.fit(tests, Discretised(8), **{**kw, "jacobian": "exact"})
    # a forward difference of 1 % in u: within a few per cent of the local derivative here
    np.testing.assert_allclose(own.jacobian_u, exact.jacobian_u, rtol=0.03)


def test_the_chain_to_the_continuum():
    from calibrate.stages import MPM_RESOLUTIONS, mpm_chain
    (stage,) = mpm_chain(MPM_RESOLUTIONS, target=math.inf, order=1.0)
    assert isinstance(stage.model, calibrate.ExtrapolatedModel)
    assert stage.model.target_resolution is None and stage.name == "mpm4-7-to-inf"
    assert stage.model.resolutions == MPM_RESOLUTIONS and stage.model.order == 1.0
    assert (stage.max_iter, stage.jacobian) == (10, "difference")
    assert stage.jacobian_model is stage.model.coarse
    # an explicit Jacobian kind on every stage, differences then of the stage's own model
    ext = mpm_chain((4, 6, 8), target=math.inf, jacobian="exact", dtype=None, max_duration=2e-4)
    assert [(s.jacobian, s.jacobian_model) for s in ext] == [("exact", None)] * 2
    assert ext[0].model.config_overrides == {} and ext[0].model.max_duration == 2e-4
    for bad in (dict(target=math.inf, resolutions=(4,)), dict(target=6.0),
                dict(resolutions=(7, 4)), dict(max_iter=1, resolutions=(4, 6, 8))):
        with pytest.raises(ValueError):
            mpm_chain(**{"resolutions": MPM_RESOLUTIONS, **bad})


@pytest.mark.parametrize("total", [0, 3, 4, 5, 7, 11, 12, 100])
def test_the_iterations_split_over_the_stages_sum_to_the_total(total):
    from calibrate.stages import split_budget
    for budgets in ([5], [4, 3], [4, 5], [4, 4, 3], [4, 4, 4, 5], [10, 1, 1]):
        if 0 < total < len(budgets):
            with pytest.raises(ValueError, match="cannot give each"):
                split_budget(total, budgets)
            continue
        split = split_budget(total, budgets)
        assert sum(split) == total and len(split) == len(budgets)
        assert all(n >= 1 for n in split) if total else split == [0] * len(budgets)
    assert split_budget(12, [4, 4, 3]) == [4, 4, 4]  # the rest to the last, working stage
    assert split_budget(7, [4, 3]) == [4, 3] and split_budget(3, [10, 1, 1]) == [1, 1, 1]


def test_the_uncertainties_come_from_a_jacobian_at_the_answer():
    """With ``jacobian_at_answer`` a secant-updated fit reports the standard errors of forward
    differences at its answer (those of ``jacfwd`` there, to the differences' accuracy), and
    keeps the updated Jacobian's for comparison; ``mpm_chain`` asks it of its last stage."""
    tests = _data()
    kw = dict(free=("A", "alpha"), start={"A": 420.0, "alpha": 0.5}, progress=False,
              ftol=1e-14, xtol=1e-12, max_iter=40)
    exact = calibrate.fit(tests, Discretised(8), **kw)
    answer = calibrate.fit(tests, Discretised(8), jacobian="difference",
                           jacobian_at_answer=True, **kw)
    assert exact.jacobian_kind == "exact" and answer.jacobian_kind == "difference"
    assert answer.stderr_broyden is not None and set(answer.stderr_broyden) == {"A", "alpha"}
    for n in ("A", "alpha"):
        assert answer.params[n] == pytest.approx(exact.params[n], rel=1e-6)
        assert answer.stderr_stated[n] == pytest.approx(exact.stderr_stated[n], rel=0.02)
    from calibrate.stages import mpm_chain
    chain = mpm_chain((4, 7), target=16)
    assert [s.jacobian_at_answer for s in chain] == [True]
    assert [s.jacobian_at_answer for s in mpm_chain((4, 7))] == [False, True]


def test_difference_steps_are_a_standard_error_long_within_their_bounds():
    from calibrate.fit import DIFFERENCE_STEP, error_steps
    # normalised residuals: column j of J is 1 / sigma_j for uncorrelated constants
    J = np.vstack([np.diag([1 / 0.05, 1 / 0.2, 1 / 1e-4]), np.zeros((2, 3))])
    np.testing.assert_allclose(error_steps(J), [0.05, 0.2, DIFFERENCE_STEP])
    J[:, 1] = 0.0  # an undetermined constant: the step is capped, not infinite
    assert error_steps(J)[1] == 1.0
    # a correlated pair: the marginal errors, sqrt(diag((JᵀJ)⁻¹)), not 1 / |column|
    J = np.array([[1.0, 1.0], [1.0, 1.001], [0.0, 0.0]]) / 0.01
    expected = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    np.testing.assert_allclose(error_steps(J), np.minimum(expected, 1.0))


def test_a_fit_with_chi2_tol_stops_within_its_errors_of_the_optimum():
    """``chi2_tol`` ends a fit once a step and the Gauss-Newton step after it gain less than
    that in chi^2: fewer iterations than the round-off tolerances, the constants well within a
    standard error of the tight optimum; ``mpm_chain`` sets it on its stages."""
    tests = _data()
    kw = dict(free=("A", "alpha"), start={"A": 420.0, "alpha": 0.5}, max_iter=60,
              progress=False, ftol=1e-14, xtol=1e-14, gtol=1e-14)
    tight = calibrate.fit(tests, Discretised(8), **kw)
    loose = calibrate.fit(tests, Discretised(8), chi2_tol=0.1, **kw)
    assert loose.converged and "within its errors" in loose.message
    assert loose.iterations < tight.iterations
    assert 2 * (loose.loss - tight.loss) < 0.1
    for n in kw["free"]:  # (measured: 0.07 standard errors; sqrt(0.1) would be 0.32)
        assert abs(loose.params[n] - tight.params[n]) < 0.35 * tight.stderr_stated[n]
    from calibrate.fit import CONVERGED_CHI2
    from calibrate.stages import mpm_chain
    assert {s.chi2_tol for s in mpm_chain((4, 7), target=math.inf)} == {CONVERGED_CHI2}


def test_a_blind_prediction_fits_without_the_held_out_rows_and_propagates_the_covariance(
        tmp_path):
    """The held-out row is predicted by the last model at the answer of a fit that never saw it,
    its deviation in data uncertainties, and its standard error the constants' covariance
    propagated linearly (checked against the exact Jacobian of this linear-in-A model)."""
    tests = _data()
    noisy = TestSet(tuple(dataclasses.replace(m, value=m.value * (1 + 0.01 * e))
                          for m, e in zip(tests, (1.0, -1.2, 0.6, -0.3))))
    last = lambda m: m.velocity == 400.0  # noqa: E731
    blind = calibrate.predict_held_out(noisy, last, Discretised(8), free=("A", "alpha"),
                                       start={"A": 400.0}, state_dir=str(tmp_path),
                                       progress=False)
    assert [m.velocity for m in blind.rows] == [400.0]
    fitted = blind.fit
    assert len(fitted.residuals) == 3  # the fit saw the other three rows only
    p = SandParams().replace(A=fitted.params["A"], alpha=fitted.params["alpha"])
    expected = float(Discretised(8).predictor(TestSet(blind.rows))(p)[0])
    assert blind.predicted[0] == pytest.approx(expected, rel=1e-9)
    row = blind.rows[0]
    assert blind.deviation[0] == pytest.approx((row.value - expected) / row.uncertainty)
    # linear propagation with the exact derivatives of the prediction in A and alpha
    v, k = 400.0, 1.0 + 0.4 / 8
    grad = np.array([v * k * (1 + 0.1 * p.alpha * v / 300.0), p.A * v * k * 0.1 * v / 300.0])
    s = np.array([fitted.stderr["A"], fitted.stderr["alpha"]])
    cov = np.asarray(fitted.correlation) * np.outer(s, s)
    assert blind.predicted_stderr[0] == pytest.approx(float(np.sqrt(grad @ cov @ grad)),
                                                      rel=0.05)
    assert "(meas.-pred.)/unc." in blind.table()
    # from the fit of every row, with its Jacobian: the same optimum, by Broyden's update
    full = calibrate.fit(noisy, Discretised(8), free=("A", "alpha"), start={"A": 400.0},
                         progress=False)
    again = calibrate.predict_held_out(noisy, last, Discretised(8), free=("A", "alpha"),
                                       start=full.params, initial_jacobian=full.jacobian_u,
                                       progress=False, ftol=1e-14, xtol=1e-12)
    assert again.fit.jacobian_kind == "broyden"
    for n in ("A", "alpha"):
        assert again.fit.params[n] == pytest.approx(fitted.params[n], rel=1e-6)
    # the held-out rows' sensitivities from that Jacobian at the full answer: one run of them
    reused = calibrate.predict_held_out(noisy, last, Discretised(8), free=("A", "alpha"),
                                        start=full.params, initial_jacobian=full.jacobian_u,
                                        sensitivities_at_start=True, progress=False,
                                        ftol=1e-14, xtol=1e-12)
    assert reused.predicted[0] == pytest.approx(again.predicted[0], rel=1e-9)
    assert reused.predicted_stderr[0] == pytest.approx(again.predicted_stderr[0], rel=0.05)
    with pytest.raises(ValueError, match="sensitivities_at_start needs"):
        calibrate.predict_held_out(noisy, last, Discretised(8), sensitivities_at_start=True)
    with pytest.raises(ValueError, match="hold out some rows"):
        calibrate.predict_held_out(noisy, lambda m: True, Discretised(8))
