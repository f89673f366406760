"""The measuring rod against the exact 1D bar solutions (impedance, wave speed, yield cap)."""

import math

import jax
import numpy as np
import pytest

from jaxpen.rod import RodProperties, rod_advance, rod_gauge_force, rod_init


def _run(rod, force, velocity, dt, steps):
    step = jax.jit(lambda s: rod_advance(rod, s, force, dt, velocity))
    st = rod_init(rod, velocity)
    gauge = []
    for _ in range(steps):
        st = step(st)
        gauge.append(float(rod_gauge_force(rod, st)))
    return st, np.array(gauge)


def test_elastic_impedance_and_wave_arrival():
    rod = RodProperties(gauge_position=0.1)
    dt, force, v = 2e-7, 50e3, 276.0
    st, gauge = _run(rod, force, v, dt, 400)
    t = dt * np.arange(1, 401)
    c = rod.wave_speed
    arrival = rod.gauge_position / c
    area = math.pi * rod.radius**2
    assert np.all(np.abs(gauge[t < 0.8 * arrival]) < 1e-3 * force)  # nothing before the wave
    late = (t > arrival + 10e-6) & (t < 2 * rod.length / c)
    np.testing.assert_allclose(gauge[late].mean(), force, rtol=5e-3)
    # nose velocity drop = F / (rho c S), the bar impedance
    np.testing.assert_allclose(v - float(st.u[0]), force / (rod.density * c * area), rtol=2e-2)
    crossing = t[np.argmax(gauge > 0.5 * force)]
    assert abs(crossing - arrival) < 0.1 * arrival


def test_soft_rod_caps_at_yield():
    rod = RodProperties(yield_stress=0.3e9)
    area = math.pi * rod.radius**2
    st, gauge = _run(rod, 2.0 * 0.3e9 * area, 276.0, 2e-7, 200)
    assert gauge.max() <= 0.3e9 * area * (1 + 1e-12)
    assert gauge[-50:].mean() > 0.95 * 0.3e9 * area


def test_bad_rod():
    with pytest.raises(ValueError, match="gauge_position"):
        RodProperties(gauge_position=1.0)
