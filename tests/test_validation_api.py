"""The Python API refuses bad input before any compute (jaxpen.validation): geometry,
resolution, velocity and friction ranges (also traced, inside jit / vmap), soil too stiff for the
time step, cost estimate, output paths, and the diagnosis of an unstable run.  Nothing here runs
the solver."""

import dataclasses
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen import problems, validation
from jaxpen.simulation import Result

TINY = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3,
                        container_radius=0.015, soil_depth=0.02, headroom=0.004,
                        duration=6e-6, output_interval=1e-6)
# eager vmap raises equinox's error; under jit XLA wraps it (JaxRuntimeError or ValueError)
RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError, ValueError)


def refused(match, config=TINY, params=None, velocity=200.0, friction=0.0):
    with pytest.raises(ValueError, match=match) as err:
        jaxpen.simulate(config, params, velocity, friction)
    assert "\n" not in str(err.value)
    return str(err.value)


@pytest.mark.parametrize("velocity, match", [
    (1e-6, r"velocity 1e-06 m/s is outside the soil model's range \[1, 2000\] m/s"),
    (3000.0, r"outside the soil model's range"),
    (float("nan"), "velocity must be a finite number"),
    (float("inf"), "velocity must be a finite number"),
    (-10.0, "velocity must be > 0"),
    (1.5, r"the body moves 9e-06 m .* lengthen the duration to >= 0.000278 s"),
])
def test_velocity_range_and_travel(velocity, match):
    refused(match, velocity=velocity)


@pytest.mark.parametrize("friction", [-0.5, 5.0, float("inf"), float("nan")])
def test_friction_range(friction):
    refused(r"friction = \S+ is outside \[0, 2\]", friction=friction)


def test_issue_geometry_cases():
    big = problems.constant_rate("flat", radius=5.0, cells_per_radius=3, duration=20e-6)
    refused(r"nose radius 5 m is outside \[0.001, 1\] m; give it in metres", big, velocity=276.0)
    wide = problems.constant_rate("flat", radius=0.5, cells_per_radius=3, duration=20e-6)
    refused(r"0.033 of a cell .* lengthen the duration", wide, velocity=276.0)
    refused(r"cone half-angle 1° is outside \[5, 85\]°",
            problems.constant_rate(jaxpen.Cone(0.01, 1.0), cells_per_radius=3, duration=30e-6))


@pytest.mark.parametrize("field, value", [
    ("duration", float("nan")), ("container_radius", float("inf")), ("cfl", float("nan")),
    ("soil_depth", "deep"), ("snapshot_times", (float("nan"),)),
])
def test_non_finite_config_fields(field, value):
    change = ({"outputs": jaxpen.Outputs(snapshot_times=value)} if field == "snapshot_times"
              else {field: value})
    refused(rf"{field} must be (a )?finite", dataclasses.replace(TINY, **change))


def test_flip_and_particles_per_cell_ranges():
    refused(r"flip=...\) must lie in \[0, 1\]",
            dataclasses.replace(TINY, transfer=jaxpen.PICFLIP(flip=2.0)))
    refused(r"order=...\) must be a whole number", dataclasses.replace(TINY, transfer=jaxpen.FMPM(order=0)))
    refused(r"transfer must be a jaxpen transfer", dataclasses.replace(TINY, transfer="apic"))
    refused(r"particles_per_cell must be an integer in \[1, 8\]",
            dataclasses.replace(TINY, particles_per_cell=0))


def test_below_minimum_resolution_warns_in_the_api():
    cfg = problems.constant_rate("flat", cells_per_radius=2, duration=30e-6)
    with pytest.warns(validation.CoarseResolutionWarning, match="below the stated minimum 3"):
        cfg.validate(276.0)


def test_soil_too_stiff_for_the_time_step_is_refused():
    stiff = jaxpen.SandParams(G=1e12)
    refused(r"estimated CFL number [0-9.]+ > 1: .* lower config.cfl to <=", params=stiff)


def test_too_light_free_flight_body_is_refused():
    light = dataclasses.replace(TINY, drive=jaxpen.FreeFlight(1e-6))
    refused(r"free-flight mass 1e-06 kg is below the 0.00023 kg", light)


# --- traced inputs: equinox.error_if, never a silent number ---------------------------------

def test_negative_velocity_inside_vmap_raises():
    with pytest.raises(RUNTIME_ERRORS, match=r"velocity outside \[69.44, 300\] m/s"):
        jax.vmap(lambda v: jaxpen.simulate(TINY, None, v))(jnp.array([200.0, -5.0]))


def test_friction_inside_vmap_raises():
    with pytest.raises(RUNTIME_ERRORS, match=r"friction outside \[0, 2\]"):
        jax.vmap(lambda f: jaxpen.simulate(TINY, None, 200.0, f))(jnp.array([0.3, 5.0]))


def test_traced_guard_under_jit():
    params = jaxpen.SandParams()
    guard = jax.jit(lambda v, f: validation.check_run(TINY, params, v, f))
    v, f = guard(200.0, 0.3)  # in range: the values pass through unchanged
    assert float(v) == 200.0 and float(f) == 0.3
    with pytest.raises(RUNTIME_ERRORS, match="velocity outside"):
        jax.block_until_ready(guard(1e308, 0.3))
    with pytest.raises(RUNTIME_ERRORS, match="friction outside"):
        jax.block_until_ready(guard(200.0, jnp.inf))


def test_a_sweep_checks_its_velocities_before_tracing_and_compiles_no_callback():
    """``simulate_sweep`` refuses a bad velocity of its concrete set up front, and its program,
    traced in the constants, has no host callback (what JAX's persistent cache cannot store),
    where vmapping ``simulate`` over traced velocities has its run-time checks."""
    with pytest.raises(ValueError, match="velocity must be > 0"):
        jaxpen.simulate_sweep(TINY, None, [200.0, -5.0])
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda f: jaxpen.simulate_sweep(TINY, None, [200.0], f))(0.3)
    params = jaxpen.SandParams()
    sweep = jax.jit(lambda G: jaxpen.simulate_sweep(TINY, params.replace(G=G),
                                                    [200.0, 250.0]).force)
    assert "callback" not in sweep.lower(params.G).as_text()
    traced = jax.jit(lambda v: jax.vmap(lambda x: jaxpen.simulate(TINY, params, x).force)(v))
    assert "callback" in traced.lower(jnp.array([200.0, 250.0])).as_text()


# --- cost -------------------------------------------------------------------------------------

def test_cost_estimate_and_memory_budget():
    cfg = problems.constant_rate("flat", cells_per_radius=8)
    cost = validation.estimate_cost(cfg)
    assert cost.particles == 32 * 96 * 9  # 4R × 12R, 3 × 3 particles per cell
    lay = jaxpen.config.layout(cfg)
    assert cost.steps == lay.n_out * lay.steps_per_output
    assert cost.memory == pytest.approx(validation.BASE_MEMORY + cost.particles * 1300)
    # the default FMPM(6) makes five round trips more per step than APIC
    per_step = 1 + 5 * validation.ROUND_TRIP_COST
    assert cost.seconds == pytest.approx(cost.particles * cost.steps * per_step
                                         / validation.THROUGHPUT)
    apic = validation.estimate_cost(dataclasses.replace(cfg, transfer=jaxpen.APIC()))
    assert apic.seconds == pytest.approx(cost.particles * cost.steps / validation.THROUGHPUT)
    assert "27648 particles" in cost.summary()
    sweep = validation.estimate_cost(cfg, batch=8)
    assert sweep.memory - validation.BASE_MEMORY == pytest.approx(8 * cost.particles * 1300)
    huge = validation.estimate_cost(problems.constant_rate("flat", cells_per_radius=200))
    assert huge.particles == 17_280_000 and huge.memory > validation.MEMORY_BUDGET
    with pytest.raises(ValueError, match=r"over the 8 GiB memory budget; .* or pass --force"):
        validation.check_memory(huge)
    validation.check_memory(huge, force=True)
    validation.check_memory(cost)


# --- output paths -----------------------------------------------------------------------------

def test_output_file_checks(tmp_path):
    ok = validation.check_output_file(tmp_path / "a.json", "--json", (".json",))
    assert ok == str(tmp_path / "a.json") and not os.path.exists(ok)  # nothing created
    cases = [
        (tmp_path / "missing" / "a.json", r"folder .*missing does not exist; create it"),
        (tmp_path, "is a folder; give a file name inside it"),
        (tmp_path / "a.txt", r"unsupported file type '.txt'; use one of .json"),
    ]
    (tmp_path / "f").write_text("x")
    cases.append((tmp_path / "f" / "a.json", "is a file, not a folder"))
    for path, match in cases:
        with pytest.raises(ValueError, match=match):
            validation.check_output_file(path, "--json", (".json",))


def test_output_dir_checks(tmp_path):
    assert validation.check_output_dir(tmp_path / "new" / "deeper", "--out")
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        validation.check_output_dir(tmp_path / "f", "--vtk")
    with pytest.raises(ValueError, match="so the folder cannot be created"):
        validation.check_output_dir(tmp_path / "f" / "sub", "--vtk")
    with pytest.raises(ValueError, match="--json and --plot both write"):
        validation.check_distinct({"--json": tmp_path / "x", "--plot": tmp_path / "x"})


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc")
def test_unwritable_folder_is_refused():
    with pytest.raises(ValueError, match=r"cannot write in folder /proc .*choose a writable"):
        validation.check_output_file("/proc/run.json", "--json")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="cannot write in folder"):
            validation.check_output_file(ro / "a.json", "--json")
    finally:
        ro.chmod(0o700)


# --- the diagnosis of an unstable run -----------------------------------------------------------

def fake_result(nan, cfl):
    nan = np.asarray(nan, bool)
    cfl = np.asarray(cfl, float)
    n = nan.shape[-1]
    z = jnp.zeros(nan.shape)
    unstable = np.logical_or.accumulate(nan | (np.maximum.accumulate(cfl, axis=-1) > 1), axis=-1)
    return Result(t=jnp.arange(1, n + 1) * 1e-6, force=z, depth=z, velocity=z, rod_force=None,
                  contact_pressure=None, max_cfl=jnp.asarray(cfl), total_mass=z,
                  soil_momentum=z, has_nan=jnp.asarray(np.logical_or.accumulate(nan, axis=-1)),
                  unstable=jnp.asarray(unstable), rho0=jnp.asarray(1760.0),
                  nose=jaxpen.FlatNose(0.01))


def test_cfl_before_nan_blames_the_time_step():
    res = fake_result([0, 0, 0, 1, 1], [0.5, 0.8, 1.7, np.nan, np.nan])
    with pytest.raises(jaxpen.UnstableRunError,
                       match=r"unstable from sample 2 .*CFL number reached 1.7.*lower config.cfl"):
        res.check()


def test_nan_at_low_cfl_blames_the_input_not_the_cfl():
    res = fake_result([0, 0, 1, 1], [0.3, 0.3, np.nan, np.nan])
    msg = validation.diagnose_instability(res)
    assert "not a time-step problem" in msg and "soil constants" in msg
    assert "lower config.cfl" not in msg
    stiff = eqx.tree_at(lambda p: p.M, jaxpen.SandParams(), jnp.asarray(21e9))
    with pytest.raises(jaxpen.UnstableRunError,
                       match=r"soil constants are the cause: .*dp/drho < 0 on 1961–2049"):
        res.check(stiff)
    ok = validation.diagnose_instability(res, jaxpen.SandParams())
    assert "inputs pass their checks" in ok


def test_batched_result_names_the_member():
    res = fake_result([[0, 0, 0], [0, 1, 1]], [[0.4, 0.4, 0.4], [0.4, np.nan, np.nan]])
    assert "(batch member 1)" in validation.diagnose_instability(res)
    assert fake_result([0, 0], [0.2, 0.3]).check() is not None


# --- one-line parser --------------------------------------------------------------------------

def test_parser_refuses_repeats_including_abbreviations(capsys):
    p = validation.OneLineParser(prog="x")
    p.add_argument("--free")
    p.add_argument("--flag", action="store_true")
    assert p.parse_args(["--free", "a", "--flag", "--flag"]).free == "a"
    for argv in (["--free", "n,A", "--free", "alpha"], ["--free=n,A", "--fre", "alpha"]):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "given twice ('n,A', then 'alpha')" in err[0]


def test_number_helper():
    assert validation.number("x", "2.5", 0, 3) == 2.5
    for value in ("abc", math.nan, math.inf, 4):
        with pytest.raises(ValueError, match="^x "):
            validation.number("x", value, 0, 3)
