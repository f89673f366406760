"""Issue 5: the paper's presets, the measuring rod coupled to the MPM solver."""

import math

import numpy as np
import pytest

import jaxpen
from jaxpen import problems, signals

from helpers import simulate_long

COARSE = dict(cells_per_radius=4, duration=40e-6)


def test_presets_build_and_override():
    cfg = problems.inverse_experiment("hemisphere", cells_per_radius=8)
    assert isinstance(cfg.nose, jaxpen.Hemisphere) and cfg.cells_per_radius == 8
    assert cfg.container_radius == pytest.approx(0.04)
    cone = problems.free_flight("cone", 0.044, half_angle_deg=50.0)
    assert cone.nose.half_angle_deg == 50.0 and cone.drive.mass == 0.044
    assert isinstance(problems.constant_rate("flat").drive, jaxpen.ConstantVelocity)
    with pytest.raises(ValueError, match="unknown nose"):
        problems.constant_rate("sphere")
    with pytest.raises(ValueError, match="unknown SimConfig field"):
        problems.constant_rate("flat", cell_per_radius=4)
    with pytest.raises(ValueError, match="unknown rod"):
        problems.inverse_experiment("flat", rod="copper")


@pytest.mark.parametrize("nose", ["flat", "hemisphere", "cone"])
def test_presets_run_stably_with_wall_friction(nose):
    cfg = problems.inverse_experiment(nose, **COARSE)
    r = simulate_long(cfg, velocity=276.0, friction=0.2)
    assert not bool(r.unstable.any())
    assert float(r.max_cfl.max()) < 1.0
    f = np.asarray(r.force)
    assert np.all(np.isfinite(f)) and f[-5:].mean() > 0
    assert float(signals.peak_force(r)) > 0


def test_elastic_rod_peak_close_to_rigid_and_soft_rod_capped():
    # The peak is a resolution-dependent transient; the elastic/rigid ratio was measured at
    # 0.89, 0.92, 0.93 for 4, 6, 8 cells per radius with 2 x 2 particles (bar impedance
    # estimate: ≈ 0.95), whose runs cost less than half of the default 3 x 3's.
    # 8R of soil (not the presets' 12R): a relief wave from the bottom (at ~3300 m/s) is back
    # at the face after ~50 µs, past this 40 µs run, and the run costs a third less
    rod_case = dict(cells_per_radius=6, duration=40e-6, soil_depth=0.08, particles_per_cell=2)
    rigid = simulate_long(problems.inverse_experiment("flat", **rod_case), velocity=276.0)
    steel = simulate_long(problems.inverse_experiment("flat", rod="steel", **rod_case),
                          velocity=276.0)
    soft = simulate_long(problems.inverse_experiment("flat", rod="soft", **rod_case),
                         velocity=276.0)
    p_rigid = float(signals.peak_force(rigid))
    p_steel = float(signals.peak_force(steel))
    assert p_steel < p_rigid
    assert p_steel > 0.9 * p_rigid, (p_steel, p_rigid)
    assert rigid.rod_force is None and steel.rod_force is not None
    # the elastic rod carries the contact force to the gauge, delayed by gauge/c: the impulse
    # through the gauge equals the contact impulse (less what the nose itself still carries)
    rod = problems.inverse_experiment("flat", rod="steel").drive.rod
    delay = rod.gauge_position / rod.wave_speed
    t = np.asarray(steel.t)
    dt_out = float(t[1] - t[0])
    contact_impulse = float(np.sum(np.asarray(steel.force)[t <= 25e-6])) * dt_out
    gauge_impulse = float(np.sum(np.asarray(steel.rod_force)[t <= 25e-6 + delay])) * dt_out
    assert abs(gauge_impulse / contact_impulse - 1) < 0.05, (gauge_impulse, contact_impulse)
    # causality: nothing before the bar wave arrives (but the explicit bar's numerical
    # precursor, far below the signal)
    assert np.max(np.abs(np.asarray(steel.rod_force)[t < 0.8 * delay])) < 1e-4 * p_steel
    cap = 0.3e9 * math.pi * 0.01**2
    assert float(np.max(soft.rod_force)) <= cap * (1 + 1e-9)
    assert float(np.max(soft.rod_force)) > 0.9 * cap
    # and the soft rod's nose slows down: it yields
    assert float(soft.velocity[-1]) < float(steel.velocity[-1]) < 276.0
