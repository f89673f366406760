"""The axisymmetric MPM solver: verification (docs/design.md, verification ladder) on small, fast cases."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import LONG_RUN_OPTIONS, central_difference, with_field

import jaxpen

PARAMS = jaxpen.SandParams()

# A tiny case: a 5 mm flat rod, 3 cells per radius, 6 µs (about 30 steps, 432 particles).
TINY = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3,
                        container_radius=0.015, soil_depth=0.02, headroom=0.004,
                        duration=6e-6, output_interval=1e-6)


def _exact_piston_stress(velocity):
    from jaxpen.analytic import piston_shock
    return float(piston_shock(velocity, PARAMS).stress)


def test_piston_plateau_matches_exact_shock():
    """A flat piston as wide as the container (uniaxial strain), h = 1 mm as at 10 cells per
    radius of the 20 mm rod: the mean face stress over the plateau is the exact shock stress."""
    R = 0.004
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=4,
                           soil_depth=0.05, headroom=0.004, duration=30e-6, output_interval=1e-6,
                           cfl=0.4)  # the soil densifying against the face stiffens it
    res = jaxpen.simulate(cfg, PARAMS, 276.0).check()
    stress = np.asarray(res.force) / (np.pi * R**2)
    t = np.asarray(res.t)
    plateau = stress[(t > 10e-6)].mean()
    exact = _exact_piston_stress(276.0)
    np.testing.assert_allclose(exact, 575.9e6, rtol=1e-3)
    assert abs(plateau / exact - 1) < 0.05, (plateau, exact)


def test_mass_and_momentum_balance():
    res = jaxpen.simulate(TINY, PARAMS, 276.0).check()
    mass = np.asarray(res.total_mass)
    m0 = float(2 * np.pi * PARAMS.rho0 * 0.015**2 / 2 * 0.02)  # rho0 × container volume
    np.testing.assert_allclose(mass, m0, rtol=1e-12)
    # Soil axial momentum = impulse of the body on the soil (no wall reached yet: the side walls
    # take radial impulse only and the shock is still far from the bottom).
    impulse = np.cumsum(np.asarray(res.force)) * TINY.output_interval
    momentum = np.asarray(res.soil_momentum)
    np.testing.assert_allclose(momentum, impulse, rtol=1e-2)
    assert abs(momentum[-1] / impulse[-1] - 1) < 1e-4


def test_vmap_over_velocity_equals_loop():
    vs = jnp.array([150.0, 220.0, 276.0])
    batched = jax.vmap(lambda v: jaxpen.simulate(TINY, PARAMS, v).force)(vs)
    for k, v in enumerate(vs):
        single = jaxpen.simulate(TINY, PARAMS, float(v)).force
        np.testing.assert_allclose(batched[k], single, rtol=1e-10, atol=1e-6)


def test_vmap_over_params():
    Ms = jnp.array([1.5e9, 2.1e9])
    batch = jax.vmap(lambda m: jaxpen.simulate(TINY, with_field(PARAMS, "M", m), 276.0).force)(Ms)
    single = jaxpen.simulate(TINY, PARAMS.replace(M=1.5e9), 276.0).force
    np.testing.assert_allclose(batch[0], single, rtol=1e-10, atol=1e-6)


def test_jvp_and_grad_match_finite_differences():
    """Forward mode (a jvp per input) of the mean force, the mean contact pressure and the
    mean snapshot density of a cone with wall friction against central differences (the force
    for each calibrated constant and the friction coefficient, the two recorded outputs for M),
    and reverse mode (checkpointed scan) against forward mode to round-off, through all three
    outputs at once; reverse mode also at zero friction, where it must be finite.  One
    forward-mode and one reverse-mode compilation serve every input and every difference:
    they dominate the cost."""
    names = ["M", "n", "A", "B", "G", "alpha"]
    cfg = dataclasses.replace(TINY, nose=jaxpen.Cone(0.005, 30.0),
                              outputs=jaxpen.Outputs(pressure_bins=4, snapshot_times=(3e-6,)))

    def observed(params, friction):
        res = jaxpen.simulate(cfg, params, 276.0, friction)
        return jnp.stack([jnp.mean(res.force[2:]),
                          jnp.mean(res.contact_pressure.pressure[2:]) * 1e-8,
                          jnp.mean(res.snapshots.density) * 1e-3])

    def of_x(x):  # tangents of the six calibrated constants and friction (not all 16 fields)
        return observed(PARAMS.replace(**dict(zip(names, x[:-1]))), x[-1])

    x0 = jnp.array([float(getattr(PARAMS, name)) for name in names] + [0.3])
    # forward mode one tangent at a time through one jitted jvp, whose primal outputs also give
    # the central differences below: one forward-mode compilation serves both
    with_tangent = jax.jit(lambda x, t: jax.jvp(of_x, (x,), (t,)),
                           compiler_options=LONG_RUN_OPTIONS)  # (21 runs of it below)
    unit = np.eye(len(x0))
    fwd = np.stack([np.asarray(with_tangent(x0, jnp.asarray(e))[1]) for e in unit], axis=1)
    # reverse mode of one weighted sum in which each output weighs alike: an error in any
    # output's adjoint shows against forward mode
    weights = 1.0 / np.abs(fwd).max(axis=1)
    # jitted: one program for the forward and the adjoint sweep (unjitted, JAX compiles the
    # two halves apart, which costs more)
    grad = jax.jit(jax.grad(lambda x: jnp.dot(jnp.asarray(weights), of_x(x))))
    rev = np.asarray(grad(x0))
    assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(rev))
    np.testing.assert_allclose(rev, weights @ fwd, rtol=1e-6, atol=1e-9)
    # zero friction: no sliding resistance at all, the safe forms keep the gradient finite
    assert np.all(np.isfinite(np.asarray(grad(x0.at[-1].set(0.0)))))
    zero = jnp.zeros_like(x0)
    for i, name in enumerate(names + ["friction"]):
        step = dict(abs_step=1e-4) if name == "friction" else dict(
            rel_step=1e-5 if name != "M" else 1e-4)
        fd = central_difference(lambda v: with_tangent(x0.at[i].set(v), zero)[0],
                                float(x0[i]), **step)
        assert abs(fd[0]) > 0, name
        np.testing.assert_allclose(fwd[0, i], fd[0], rtol=1e-3, err_msg=name)
        if name == "M":  # the contact pressure (binned) and the snapshot density
            pressure_and_density = fwd[1, i] + fwd[2, i]
            assert pressure_and_density != 0
            np.testing.assert_allclose(pressure_and_density, fd[1] + fd[2], rtol=2e-2)


def test_free_flight_work_equals_kinetic_energy_loss():
    mass = 0.01
    cfg = dataclasses.replace(TINY, drive=jaxpen.FreeFlight(mass))
    v0 = 276.0
    res = jaxpen.simulate(cfg, PARAMS, v0).check()
    v = np.concatenate([[v0], np.asarray(res.velocity)])
    assert v[-1] < v0 - 5.0  # it decelerates noticeably
    work = np.sum(np.asarray(res.force) * 0.5 * (v[1:] + v[:-1])) * cfg.output_interval
    loss = 0.5 * mass * (v0**2 - v[-1] ** 2)
    np.testing.assert_allclose(work, loss, rtol=1e-9)  # exact for symplectic Euler
    # depth is the integral of the velocity
    assert np.all(np.diff(np.asarray(res.depth)) > 0)


def test_bad_inputs_raise_before_running():
    with pytest.raises(ValueError, match="velocity must be > 0"):
        jaxpen.simulate(TINY, PARAMS, -10.0)
    with pytest.raises(ValueError, match="max_velocity"):
        jaxpen.simulate(TINY, PARAMS, 500.0)
    with pytest.raises(ValueError, match="wider than container"):
        jaxpen.simulate(dataclasses.replace(TINY, container_radius=0.003), PARAMS, 200.0)
    with pytest.raises(ValueError, match="soil_depth"):
        jaxpen.simulate(dataclasses.replace(TINY, duration=1e-3), PARAMS, 200.0)
    with pytest.raises(ValueError, match="CFL limit"):
        jaxpen.simulate(dataclasses.replace(TINY, dt=1e-5), PARAMS, 200.0)
    with pytest.raises(ValueError, match="cells_per_radius"):
        jaxpen.simulate(dataclasses.replace(TINY, cells_per_radius=0), PARAMS, 200.0)


def test_unstable_flag_raises_in_check():
    res = jaxpen.simulate(TINY, PARAMS, 200.0)
    assert not bool(res.unstable.any()) and float(res.max_cfl.max()) < 1.0
    bad = eqx.tree_at(lambda r: r.unstable, res, res.unstable.at[-1].set(True))
    with pytest.raises(jaxpen.UnstableRunError, match="unstable"):
        bad.check()


def test_config_is_static_and_recompiles_only_on_change():
    a = jaxpen.SimConfig()
    b = jaxpen.SimConfig()
    assert a == b and hash(a) == hash(b)
    assert dataclasses.replace(a, cells_per_radius=8) != a


def test_float32_runs_stay_float32_and_agree_with_float64():
    # with jax_enable_x64 on (the suite's setting) nothing may promote the time loop to float64
    r64 = jaxpen.simulate(TINY, PARAMS, 200.0, friction=0.2)
    r32 = jaxpen.simulate(dataclasses.replace(TINY, dtype="float32"), PARAMS, 200.0, friction=0.2)
    assert r32.force.dtype == np.float32 and r32.depth.dtype == np.float32
    assert not bool(r32.unstable.any())
    f64, f32 = np.asarray(r64.force), np.asarray(r32.force)
    np.testing.assert_allclose(f32, f64, rtol=2e-3, atol=2e-3 * np.max(np.abs(f64)))


def test_wave_speed_bound_is_the_same_without_x64():
    # float32 JAX used to round the bound's 1 - 1e-9 to 1 and halve it (1836 against 3653 m/s)
    from jaxpen import analytic
    with jax.enable_x64(False):
        single = analytic.max_wave_speed(300.0, jaxpen.SandParams())
        assert jnp.asarray(1.0).dtype == jnp.float32  # really without x64
    assert single == pytest.approx(analytic.max_wave_speed(300.0), rel=1e-5)


def test_soil_time_step_follows_the_constants_and_differentiates_through_them():
    """``SimConfig(soil_time_step=True)``: the run steps at ``cfl`` of its own soil's CFL limit
    (sampled every ``steps_per_output`` of those steps), the static bound only counting the
    steps; forward mode through the step as well as the soil agrees with central differences
    (the step moves with A and G); a soil faster than the bound, or a fixed ``dt`` beside it,
    is refused before running."""
    from jaxpen import analytic
    from jaxpen.config import layout
    c = analytic.max_wave_speed(300.0, PARAMS)
    cfg = dataclasses.replace(TINY, soil_time_step=True, wave_speed=1.1 * c)
    lay = layout(cfg)
    for soil in (PARAMS, PARAMS.replace(A=450.0)):
        res = jaxpen.simulate(cfg, soil, 276.0).check()
        dt = cfg.cfl * lay.h / (analytic.max_wave_speed(300.0, soil) + 300.0)
        assert dt >= lay.dt
        np.testing.assert_allclose(np.diff(np.asarray(res.t)), lay.steps_per_output * dt,
                                   rtol=1e-12)
        assert float(res.max_cfl.max()) < 1.0

    def mean_force(x):
        soil = PARAMS.replace(A=x[0], G=x[1])
        return jnp.mean(jaxpen.simulate(cfg, soil, 276.0).force[2:])

    x0 = jnp.array([float(PARAMS.A), float(PARAMS.G)])
    fwd = np.asarray(jax.jacfwd(mean_force)(x0))
    for i in range(2):
        fd = central_difference(lambda v: mean_force(x0.at[i].set(v)), float(x0[i]), rel_step=1e-5)
        np.testing.assert_allclose(fwd[i], fd, rtol=1e-3)
    # the step's share: with the same step held fixed, the same force and another derivative
    dt0 = cfg.cfl * lay.h / (c + 300.0)
    interval = lay.steps_per_output * dt0
    fixed = dataclasses.replace(TINY, dt=dt0, output_interval=interval,
                                duration=lay.n_out * interval)
    held = lambda x: jnp.mean(jaxpen.simulate(fixed, PARAMS.replace(A=x[0], G=x[1]),  # noqa: E731
                                              276.0).force[2:])
    # the value and the derivative in A of the held step from one program
    held_force, held_slope = jax.jit(lambda x: jax.jvp(held, (x,), (jnp.array([1.0, 0.0]),)))(x0)
    np.testing.assert_allclose(held_force, mean_force(x0), rtol=1e-12)
    assert abs(float(held_slope) / fwd[0] - 1) > 1e-2
    with pytest.raises(ValueError, match="wave_speed"):
        jaxpen.simulate(dataclasses.replace(cfg, wave_speed=0.9 * c), PARAMS, 276.0)
    with pytest.raises(ValueError, match="soil_time_step"):
        jaxpen.simulate(dataclasses.replace(cfg, dt=1e-7), PARAMS, 276.0)
    with pytest.raises(ValueError, match="rigid body"):  # the rod's sub-steps are static
        jaxpen.simulate(dataclasses.replace(cfg, drive=jaxpen.MeasuringRod(radius=0.005)),
                        PARAMS, 276.0)


def test_a_travel_run_is_the_one_velocity_run_cut_at_its_end_by_one_program():
    """``SimConfig(travel=...)``: one compiled program runs every velocity in ``[travel /
    duration, max_velocity]``; each run is the run a configuration of its own velocity makes
    (its own step, its samples of the same whole number of steps) up to its end ``travel /
    V``, after which the samples repeat the last; forward and reverse mode through it agree
    with central differences; a velocity too slow for the duration is refused."""
    from jaxpen import analytic
    from jaxpen.config import cfl_time_step, layout, sample_steps
    c = analytic.max_wave_speed(400.0, PARAMS)
    travel = 1.5e-3
    cfg = dataclasses.replace(TINY, soil_time_step=True, wave_speed=1.05 * c, travel=travel,
                              max_velocity=400.0, duration=travel / 250.0)
    run = jax.jit(lambda soil, v: jaxpen.simulate(cfg, soil, v, run_time_checks=False))
    for v in (400.0, 250.0):  # (the one-velocity run at the fastest only: the most skipped)
        res = run(PARAMS, jnp.asarray(v))
        assert float(res.test_end) == pytest.approx(travel / v, rel=1e-12)
        steps = int(sample_steps(cfg, jnp.asarray(v)))
        own = dataclasses.replace(cfg, travel=None, max_velocity=v, duration=travel / v)
        own = dataclasses.replace(own, output_interval=steps * cfl_time_step(own))
        last = int(np.ceil(travel / v / float(res.t[0]) - 1e-9))  # samples to the end
        assert float(res.t[last - 1]) >= travel / v > float(res.t[last - 2])
        if v == 400.0:
            alone = jaxpen.simulate(own, PARAMS, v).check()
            assert layout(own).n_out >= last  # (it overruns the end: its own step count)
            np.testing.assert_allclose(np.asarray(res.t[:last]), np.asarray(alone.t[:last]),
                                       rtol=1e-12)
            np.testing.assert_allclose(np.asarray(res.force[:last]),
                                       np.asarray(alone.force[:last]), rtol=1e-9,
                                       atol=1e-9 * float(jnp.max(alone.force)))
        assert np.all(np.asarray(res.force[last:]) == float(res.force[last - 1]))
        assert np.all(np.asarray(res.depth[last:]) == float(res.depth[last - 1]))
    assert run._cache_size() == 1  # one compilation for both velocities

    def mean_force(a):
        return jnp.mean(run(PARAMS.replace(A=a), jnp.asarray(300.0)).force[:6])

    a0 = float(PARAMS.A)
    fd = central_difference(mean_force, a0, rel_step=1e-5)
    np.testing.assert_allclose(jax.jvp(mean_force, (a0,), (1.0,))[1], fd, rtol=1e-3)
    # (jitted: one program for the forward and the adjoint sweep)
    np.testing.assert_allclose(jax.jit(jax.grad(mean_force))(a0), fd, rtol=1e-3)
    with pytest.raises(ValueError, match="travel"):
        jaxpen.simulate(cfg, PARAMS, 200.0)
    with pytest.raises(ValueError, match="travel"):
        jaxpen.simulate(dataclasses.replace(cfg, travel=2.0), PARAMS, 300.0)
