"""The soil-model seam (docs/design.md, "Soil models"): the interface, and the second model
(:class:`jaxpen.TabulatedSoil`) on the verification rungs that apply to it — its loading and
relief law, the exact shock against a closed form, the 1D column and the MPM plateau against
the exact shock, gradients against central differences, and a calibration through it."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calibrate
import jaxpen
from calibrate.data import Measurement, TestSet
from jaxpen import SandParams, TabulatedSoil, analytic, column
from jaxpen.soil.interface import AbstractSoil, SOIL_MODELS, load_soil, soil_from_dict

T = TabulatedSoil()


def test_interface_is_abstract_and_both_models_are_registered():
    with pytest.raises(TypeError):
        AbstractSoil()
    assert SOIL_MODELS["grigoryan"] is SandParams and SOIL_MODELS["tabulated"] is TabulatedSoil
    for cls in SOIL_MODELS.values():
        soil = cls()
        assert set(type(soil).default_free) <= set(type(soil).fit_transforms)
        assert type(soil_from_dict(soil.to_dict())) is cls


def test_soil_files_round_trip_and_bad_ones_are_named(tmp_path):
    path = tmp_path / "soil.json"
    path.write_text(json.dumps({"model": "tabulated", "friction": 0.4}))
    soil = load_soil(path)
    assert isinstance(soil, TabulatedSoil) and float(soil.friction) == 0.4
    with pytest.raises(ValueError, match='unknown soil model "clay"'):
        soil_from_dict({"model": "clay"})
    with pytest.raises(ValueError, match="has no constant alpha"):
        soil_from_dict({"model": "tabulated", "alpha": 0.3})
    with pytest.raises(ValueError, match="does not exist"):
        load_soil(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="c_unload"):
        soil_from_dict({"model": "tabulated", "c_unload": 500.0})


@pytest.mark.parametrize("change,match", [
    (dict(strain=tuple(np.asarray(T.strain)[::-1])), "strain must increase"),
    (dict(pressure=(2e6, 1e6) + (3e6,) * 10), "pressure must increase"),
    (dict(strain=(0.1,), pressure=(1e6, 2e6)), "tables of one length"),
    (dict(G=-1.0), "G must be >= 0"),
    (dict(rho0=float("nan")), "rho0 must be finite"),
    (dict(c_unload=1000.0), "steepest loading segment"),
])
def test_unusable_tables_are_refused_with_the_fix(change, match):
    with pytest.raises(ValueError, match=match):
        T.replace(**change)


def test_a_batch_of_constants_is_checked_member_by_member():
    ok = T.replace(friction=jnp.array([0.3, 0.5]))
    assert ok.problems() == []
    with pytest.raises(ValueError, match=r"batch member \(1,\)"):
        T.replace(G=jnp.array([1e8, -1.0]))


def test_loading_curve_passes_through_the_table_and_is_linear_between():
    rho = float(T.rho0) / (1.0 - np.asarray(T.strain))
    p, slope = T.loading_curve(jnp.asarray(rho))
    np.testing.assert_allclose(p, T.pressure, rtol=1e-12)
    # midway between two points (in strain) the pressure is the mean
    eps_mid = 0.5 * (T.strain[3] + T.strain[4])
    p_mid = T.loading_curve(T.rho0 / (1.0 - eps_mid))[0]
    np.testing.assert_allclose(p_mid, 0.5 * (T.pressure[3] + T.pressure[4]), rtol=1e-12)
    # below rho0: no tension; the slope is dp/deps * rho0 / rho²
    assert float(T.loading_curve(0.99 * T.rho0)[0]) == 0.0
    h = 1e-3
    r0 = 1990.0  # inside a segment (2000 kg/m³ is the table point eps = 0.12)
    fd = (T.loading_curve(r0 + h)[0] - T.loading_curve(r0 - h)[0]) / (2 * h)
    np.testing.assert_allclose(T.loading_curve(r0)[1], fd, rtol=1e-8)


def test_relief_line_retraces_and_opens_without_tension():
    rho_max = 2200.0
    hist = T.initial_history(jnp.full((3,), T.rho0))
    p_peak, _, hist = T.compress(jnp.full((3,), rho_max), hist)
    rho = jnp.array([rho_max - 10.0, rho_max - 200.0, rho_max - 5.0])
    p, slope, hist2 = T.compress(rho, hist)
    c2 = float(T.c_unload) ** 2
    np.testing.assert_allclose(p[0], p_peak[0] - c2 * 10.0, rtol=1e-12)
    assert float(p[1]) == 0.0 and float(slope[1]) == 0.0  # loose: no tension
    np.testing.assert_allclose(hist2.rho_max, rho_max)
    # reloading retraces the line back to the turning point, then follows the loading curve
    p_back, _, _ = T.compress(jnp.full((3,), rho_max), hist2)
    np.testing.assert_allclose(p_back, p_peak, rtol=1e-12)
    assert np.all(np.asarray(p) <= np.asarray(T.loading_curve(rho)[0]))


def _strength_free_shock(u, soil):
    """Closed form for ``G = 0``: ``p(eps) eps / rho0 = U²`` with ``p`` linear on a segment."""
    xs = np.concatenate([[0.0], np.asarray(soil.strain)])
    ps = np.concatenate([[0.0], np.asarray(soil.pressure)])
    target = float(soil.rho0) * u**2
    for k in range(len(xs) - 1):
        s = (ps[k + 1] - ps[k]) / (xs[k + 1] - xs[k])
        b = ps[k] - s * xs[k]
        eps = (-b + math.sqrt(b * b + 4 * s * target)) / (2 * s)
        if xs[k] <= eps <= xs[k + 1]:
            return float(soil.rho0) / (1.0 - eps), b + s * eps
    raise AssertionError("no shock inside the table")


@pytest.mark.parametrize("u", [80.0, 276.0, 400.0])
def test_exact_shock_of_a_strength_free_table_is_the_closed_form(u):
    soil = T.replace(G=0.0)
    rho, p = _strength_free_shock(u, soil)
    shock = analytic.piston_shock(u, soil)
    np.testing.assert_allclose(shock.density, rho, rtol=1e-12)
    np.testing.assert_allclose(shock.stress, p, rtol=1e-10)


def test_exact_shock_with_strength_and_its_gradients():
    """The shared uniaxial path (strength by a forward-mode tangent of the model's
    yield_shear_stress) adds the deviator; gradients w.r.t. the table and the friction match
    central differences."""
    free = analytic.piston_shock(276.0, T.replace(G=0.0)).stress
    full = analytic.piston_shock(276.0, T).stress
    assert float(full) > float(free)

    def sigma(x):
        soil = T.replace(friction=x[0], pressure=T.pressure * x[1])
        return analytic.piston_shock(276.0, soil).stress

    x0 = jnp.array([float(T.friction), 1.0])
    g = jax.jit(jax.grad(sigma))(x0)
    for i, h in enumerate((1e-5, 1e-6)):
        e = jnp.zeros(2).at[i].set(h)
        fd = (sigma(x0 + e) - sigma(x0 - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5)


def test_past_the_table_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="extend the table"):
        analytic.piston_shock(1500.0, T)


def test_column_converges_to_the_exact_shock():
    """Verification rung 2 with the second model: the 1D column's plateau and shock position
    at 276 m/s against the exact shock (the same checks as for the sand)."""
    shock = analytic.piston_shock(276.0, T)
    errs = []
    for cells in (50, 200):
        r = column.piston(276.0, T, cells=cells)
        plateau = float(column.plateau_mean(r, 25e-6))
        level = 0.5 * (float(T.rho0) + float(shock.density))
        x_s = float(column.front_position(r.positions[-1], r.density[-1], level))
        errs.append((plateau / float(shock.stress) - 1.0,
                     x_s / (float(shock.shock_speed) * float(r.snapshot_times[-1])) - 1.0))
        assert float(r.max_courant) < 1.0
    errs = np.abs(np.array(errs))
    assert np.all(errs[-1] < 0.01), errs
    assert errs[-1, 1] < errs[0, 1], errs  # the shock position converges


def test_column_jvp_in_the_table_and_the_friction_matches_central_differences():
    def plateau(x):
        soil = T.replace(friction=x[0], pressure=T.pressure * x[1])
        return column.plateau_mean(column.piston(276.0, soil, cells=40), 25e-6)

    x0 = jnp.array([float(T.friction), 1.0])
    for i, h in enumerate((1e-4, 1e-5)):
        e = jnp.zeros(2).at[i].set(1.0)
        _, tangent = jax.jvp(plateau, (x0,), (e,))
        fd = (plateau(x0 + h * e) - plateau(x0 - h * e)) / (2 * h)
        np.testing.assert_allclose(tangent, fd, rtol=1e-4)


def test_mpm_piston_plateau_matches_the_exact_shock():
    """Verification rung 3 with the second model: the wide flat piston (uniaxial strain) of
    the sand's rung, h = 1 mm."""
    R = 0.004
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=4,
                           soil_depth=0.05, headroom=0.004, duration=30e-6, output_interval=1e-6,
                           cfl=0.4, wave_speed=analytic.max_wave_speed(300.0, T))
    res = jaxpen.simulate(cfg, T, 276.0).check(T)
    stress = np.asarray(res.force) / (np.pi * R**2)
    plateau = stress[np.asarray(res.t) > 10e-6].mean()
    exact = float(analytic.piston_shock(276.0, T).stress)
    assert abs(plateau / exact - 1) < 0.05, (plateau, exact)


def test_a_stiffer_table_than_the_time_step_allows_is_refused():
    stiff = T.replace(c_unload=9000.0)  # CFL ~0.5 x 9300 / 3950 m/s > 1
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3, duration=6e-6)
    with pytest.raises(ValueError, match="wave_speed"):
        jaxpen.simulate(cfg, stiff, 276.0)


def test_calibration_through_the_second_model():
    """A twin: flat-nose peaks (exact shock, the piston model) of a table with friction 0.45;
    the fit recovers it from 0.69 with the table, G and c_unload held.  The analytic model
    (the paper's relations for its sand) refuses the table, before any compute."""
    truth = T.replace(friction=0.45)
    rows = tuple(Measurement("flat", 0.0, 0.01, v, "peak_force", 1.0, 1.0, "synthetic")
                 for v in (100.0, 200.0, 300.0, 400.0))
    model = calibrate.make_model("piston")
    y = np.asarray(jax.jit(model.predictor(TestSet(rows)))(truth))
    tests = TestSet(tuple(Measurement("flat", 0.0, 0.01, m.velocity, m.quantity, float(a),
                                      float(0.04 * a), "synthetic") for m, a in zip(rows, y)))
    r = calibrate.fit(tests, model, free=("friction",), base=T, progress=False, max_iter=30)
    assert r.params["friction"] == pytest.approx(0.45, rel=1e-6)
    assert isinstance(r.params_soil, TabulatedSoil)
    with pytest.raises(ValueError, match="cannot fit alpha of TabulatedSoil"):
        calibrate.fit(tests, model, free=("alpha",), base=T, progress=False)
    with pytest.raises(ValueError, match="predicts with SandParams only"):
        calibrate.fit(tests, "analytic", free=("friction",), base=T, progress=False)
