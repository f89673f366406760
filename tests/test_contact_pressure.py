"""Contact-pressure profile along the body surface (docs/design.md, docs/contact.md)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen import problems
from jaxpen.mpm.contact import bin_pressure, pressure_bins

from helpers import simulate_long

PARAMS = jaxpen.SandParams()
TINY = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3,
                        container_radius=0.015, soil_depth=0.02, headroom=0.004,
                        duration=6e-6, output_interval=1e-6)


def test_arc_length_and_bins():
    R = 0.01
    flat, cone, hemi = jaxpen.FlatNose(R), jaxpen.Cone(R, 30.0), jaxpen.Hemisphere(R)
    np.testing.assert_allclose(flat.arc_length(jnp.array([0.004, R, R]), jnp.array([0.0, 0.0, -0.003])),
                               [0.004, R, R + 0.003], atol=1e-15)
    L = cone.length
    np.testing.assert_allclose(cone.arc_length(jnp.array([0.5 * R, R]), jnp.array([-0.5 * L, -L - 0.002])),
                               [0.5 * 2 * R, 2 * R + 0.002], rtol=1e-12)
    np.testing.assert_allclose(hemi.arc_length(jnp.array([R, R]), jnp.array([-R, -2 * R])),
                               [np.pi * R / 2, np.pi * R / 2 + R], rtol=1e-12)
    # bin areas add up to the lateral area of the head plus one radius of cylinder
    for nose, head_area in ((flat, np.pi * R**2), (cone, np.pi * R * 2 * R),
                            (hemi, 2 * np.pi * R**2)):
        centres, width, area = pressure_bins(nose, 10)
        assert centres.shape == area.shape == (10,)
        np.testing.assert_allclose(area.sum(), head_area + 2 * np.pi * R * R, rtol=1e-6)
    # a uniform pressure on a flat face of nodes h apart (half share at the corner) is exact
    h, R = 0.001, 0.004
    r = np.arange(5) * h
    F = 2 * np.pi * r * h
    F[-1] /= 2
    for n_bins in (4, 8, 16):
        p = bin_pressure(jaxpen.FlatNose(R), n_bins, jnp.asarray(F), jnp.asarray(r), jnp.zeros(5), h)
        centres = pressure_bins(jaxpen.FlatNose(R), n_bins)[0]
        np.testing.assert_allclose(np.asarray(p), np.where(centres < R, 1.0, 0.0), atol=1e-12)


def test_flat_piston_pressure_is_face_stress():
    """Wide flat piston (uniaxial strain): the face-averaged contact pressure is the force over
    the face area, and near the exact piston shock stress on the plateau."""
    from jaxpen.analytic import piston_shock
    R = 0.004
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=4,
                           soil_depth=0.05, headroom=0.004, duration=30e-6, output_interval=1e-6,
                           cfl=0.4, outputs=jaxpen.Outputs(pressure_bins=8))
    res = jaxpen.simulate(cfg, PARAMS, 276.0).check()
    cp = res.contact_pressure
    assert isinstance(cp, jaxpen.simulation.ContactPressure)
    n_out = res.t.shape[0]
    assert cp.distance.shape == cp.area.shape == (8,) and cp.pressure.shape == (n_out, 8)
    p, area, dist = np.asarray(cp.pressure), np.asarray(cp.area), np.asarray(cp.distance)
    assert np.all(np.isfinite(p)) and np.all(p >= 0)
    face = dist < R
    face_mean = p[:, face] @ area[face] / (np.pi * R**2)
    stress = np.asarray(res.force) / (np.pi * R**2)
    np.testing.assert_allclose(face_mean, stress, rtol=1e-6)
    t = np.asarray(res.t)
    exact = float(piston_shock(276.0, PARAMS).stress)
    plateau = face_mean[t > 10e-6].mean()
    assert abs(plateau / exact - 1) < 0.15, (plateau, exact)
    # the cylinder (at the container wall) takes no pressure once the run is under way
    assert np.all(p[1:, ~face] < 1e-6 * exact)
    np.testing.assert_allclose(np.asarray(cp.dimensionless()),
                               p / (0.5 * float(PARAMS.rho0) * 276.0**2), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(cp.dimensionless(1000.0, 100.0)), p / 5e6, rtol=1e-12)


def test_cone_profile_on_immersed_part_only():
    # 60 µs: at 4 cells per radius the first ~40 µs are carried by the soil plug at the tip (the
    # cone is then narrower than two cells); the flank takes load after that.
    cfg = problems.constant_rate("cone", cells_per_radius=4, duration=60e-6,
                                 outputs=jaxpen.Outputs(pressure_bins=12))
    res = simulate_long(cfg, velocity=225.0, friction=0.3)
    cp = res.contact_pressure
    p, dist = np.asarray(cp.pressure), np.asarray(cp.distance)
    assert np.all(np.isfinite(p)) and np.all(p >= 0)
    immersed = float(res.depth[-1]) / np.cos(np.radians(30.0))  # wetted arc length, m
    # The particle contact touches through individual particles, which at 4 cells per radius
    # leave a bin for a microsecond now and then: read the profile over the last 5 µs.
    recent = p[-5:].mean(axis=0)
    assert np.all(recent[dist < 0.8 * immersed] > 0), recent
    assert np.all(p[-5:][:, dist > 2 * immersed] == 0), p[-1]
    assert np.all(p[:, dist > cfg.nose.head_arc_length] == 0)  # nothing on the cylinder


def test_pressure_under_vmap_and_off_by_default():
    cfg = dataclasses.replace(TINY, outputs=jaxpen.Outputs(pressure_bins=6))
    vs = jnp.array([150.0, 276.0])
    batch = jax.vmap(lambda v: jaxpen.simulate(cfg, PARAMS, v).contact_pressure)(vs)
    assert batch.pressure.shape == (2, 6, 6) and batch.dynamic_pressure.shape == (2, 6)
    single = jaxpen.simulate(cfg, PARAMS, 276.0)
    np.testing.assert_allclose(batch.pressure[1], single.contact_pressure.pressure,
                               rtol=1e-10, atol=1e-3)
    np.testing.assert_allclose(batch.dimensionless()[0],
                               batch.pressure[0] / (0.5 * float(PARAMS.rho0) * 150.0**2), rtol=1e-12)
    assert float(jnp.max(batch.pressure[:, -1])) > 0
    off = jaxpen.simulate(TINY, PARAMS, 276.0)
    assert off.contact_pressure is None and off.snapshots is None
    np.testing.assert_allclose(single.force, off.force, rtol=1e-13)  # recording changes nothing


def test_invalid_pressure_bins():
    with pytest.raises(ValueError, match="pressure_bins"):
        dataclasses.replace(TINY, outputs=jaxpen.Outputs(pressure_bins=-1)).validate()
