"""jaxpen.signals on synthetic force records (a small fake Result): values, edges, vmap and
gradients against central differences (float64)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import assert_close, central_difference
from jaxpen import signals


class FakeCone(eqx.Module):
    radius: float = eqx.field(static=True)
    half_angle_deg: float = eqx.field(static=True)

    @property
    def length(self):
        return self.radius / np.tan(np.radians(self.half_angle_deg))

    def radius_at(self, x):
        return jnp.clip(x * np.tan(np.radians(self.half_angle_deg)), 0.0, self.radius)


class FakeFlat(eqx.Module):
    radius: float = eqx.field(static=True)
    length: float = eqx.field(static=True, default=0.0)

    def radius_at(self, x):
        return jnp.where(x >= 0, self.radius, 0.0) * jnp.ones_like(x)


class FakeResult(eqx.Module):
    t: jax.Array
    force: jax.Array
    depth: jax.Array
    velocity: jax.Array
    rho0: jax.Array
    nose: eqx.Module = eqx.field(static=True)


T = jnp.linspace(0.0, 100e-6, 401)  # 0.25 µs sampling


def pulse_record(amp, v=300.0, nose=FakeFlat(0.01), t_peak=20e-6, plateau=0.3):
    """A peak of height ``amp`` at ``t_peak`` (Gaussian, σ = 3 µs) on a plateau of
    ``plateau * amp`` reached smoothly; constant velocity ``v``."""
    amp = jnp.asarray(amp)
    rise = jax.nn.sigmoid((T - 10e-6) / 1e-6)
    force = amp * (jnp.exp(-0.5 * ((T - t_peak) / 3e-6) ** 2) + plateau * rise)
    v = jnp.asarray(v) * jnp.ones_like(T)
    return FakeResult(t=T, force=force, depth=v * T, velocity=v, rho0=jnp.asarray(1760.0), nose=nose)


def test_filter_keeps_constants_zero_pads_the_start_and_is_one_sided_at_the_end():
    r = FakeResult(t=T, force=5.0 * jnp.ones_like(T), depth=T, velocity=jnp.ones_like(T),
                   rho0=jnp.asarray(1760.0), nose=FakeFlat(0.01))
    ff = np.asarray(signals.filtered(r))
    w = signals.DEFAULT_FILTER_WIDTH
    t = np.asarray(T)
    # away from the start, and up to the end of the record (one-sided there): the constant
    assert_close(ff[t > t[0] + 8 * w], 5.0, rtol=1e-13)
    # at the start the force was zero before impact: a step filtered by the Gaussian, whose
    # continuous form is 5 Φ((t - t0 + Δ/2) / w) (each sample the mean of its interval)
    from math import erf, sqrt
    dt = t[1] - t[0]
    expect = [5 * 0.5 * (1 + erf((tt - t[0] + 0.5 * dt) / (w * sqrt(2)))) for tt in t[:8]]
    assert_close(ff[:8], expect, rtol=2e-3)


def test_a_single_first_sample_cannot_become_the_peak():
    # an engagement spike in the first sample, 3 x the plateau that follows
    force = jnp.ones_like(T).at[0].set(3.0)
    r = FakeResult(t=T, force=force, depth=T, velocity=jnp.ones_like(T),
                   rho0=jnp.asarray(1760.0), nose=FakeFlat(0.01))
    ff = np.asarray(signals.filtered(r))
    assert ff.max() < 1.05
    assert int(np.argmax(ff)) > 16  # the peak is on the plateau, not at the record's start


def test_filter_matches_analytic_gaussian_convolution():
    # A Gaussian pulse of σ=3 µs filtered by σ=2 µs is a Gaussian of σ=√13 µs with area kept.
    s0, w = 3e-6, 2e-6
    force = jnp.exp(-0.5 * ((T - 50e-6) / s0) ** 2)
    r = FakeResult(t=T, force=force, depth=T, velocity=jnp.ones_like(T), rho0=jnp.asarray(1.0),
                   nose=FakeFlat(0.01))
    s = np.sqrt(s0**2 + w**2)
    expect = s0 / s * np.exp(-0.5 * ((np.asarray(T) - 50e-6) / s) ** 2)
    assert_close(signals.filtered(r, w), expect, rtol=0, atol=1e-6)


def test_peak_smooth_is_close_below_hard_and_wider_filter_lowers_it():
    r = pulse_record(1e5)
    hard = signals.peak_force(r, hard=True)
    smooth = signals.peak_force(r)
    assert smooth <= hard
    assert (hard - smooth) / hard < 0.01
    assert signals.peak_force(r, width=5e-6, hard=True) < hard  # bandwidth matters


def test_quasi_steady_window_reads_the_plateau():
    # Flat nose R = 1 cm at 300 m/s: default window = depth 2–4 cm = t 67–133 µs, clipped to
    # the 3 cm reached (t = 100 µs): window 1–3 cm, after the pulse has decayed.
    r = pulse_record(1e5)
    d0, d1 = signals.default_window(r)
    assert_close([d0, d1], [0.01, 0.03], rtol=1e-12)
    assert_close(signals.quasi_steady_force(r), 0.3e5, rtol=2e-3)
    # An explicit window, used as given.
    assert_close(signals.quasi_steady_force(r, window=(0.015, 0.025)), 0.3e5, rtol=1e-6)


def test_default_window_for_a_long_enough_run():
    v = 1000.0 * jnp.ones_like(T)  # reaches 10 cm
    r = FakeResult(t=T, force=jnp.ones_like(T), depth=v * T, velocity=v, rho0=jnp.asarray(1760.0),
                   nose=FakeCone(0.01, 30.0))
    L = 0.01 / np.tan(np.radians(30.0))
    assert_close(signals.default_window(r), [L + 0.02, L + 0.04], rtol=1e-12)


def test_drag_coefficient_uses_the_immersed_radius_and_is_safe_at_the_tip():
    nose = FakeCone(0.01, 30.0)
    v = 200.0 * jnp.ones_like(T)
    depth = v * T - 1e-3  # starts above the surface
    cx = 0.4
    r_im = np.clip(np.asarray(depth) * np.tan(np.radians(30.0)), 0, 0.01)
    force = cx * 0.5 * 1760.0 * 200.0**2 * np.pi * r_im**2
    r = FakeResult(t=T, force=jnp.asarray(force), depth=depth, velocity=v, rho0=jnp.asarray(1760.0),
                   nose=nose)
    out = np.asarray(signals.drag_coefficient(r))
    assert np.all(np.isfinite(out))
    assert np.all(out[r_im == 0] == 0)
    assert_close(out[r_im > 0], cx, rtol=1e-12)
    g = jax.grad(lambda a: jnp.sum(signals.drag_coefficient(eqx.tree_at(
        lambda q: q.force, r, a * r.force))))(1.0)
    assert np.isfinite(g)


def test_vmap_over_a_batch_of_results_equals_a_loop():
    amps = jnp.array([1e5, 2e5, 3.5e5])
    vs = jnp.array([150.0, 300.0, 450.0])
    batch = jax.vmap(pulse_record)(amps, vs)
    for fn in (signals.peak_force, signals.quasi_steady_force,
               lambda r: signals.peak_force(r, hard=True), signals.drag_coefficient):
        got = jax.vmap(fn)(batch)
        want = jnp.stack([fn(pulse_record(a, v)) for a, v in zip(amps, vs)])
        assert_close(got, want, rtol=1e-12)


@pytest.mark.parametrize("name", ["peak", "quasi_steady", "cx_mean"])
def test_gradients_match_central_differences(name):
    def value(theta):
        # theta moves both the height and the time of the peak (a non-trivial dependence)
        r = pulse_record(1e5 * theta, t_peak=15e-6 + 5e-6 * theta)
        if name == "peak":
            return signals.peak_force(r, width=1.5e-6 * theta)
        if name == "quasi_steady":
            return signals.quasi_steady_force(r, width=2e-6)
        return jnp.mean(signals.drag_coefficient(r, width=2e-6))

    x = 1.1
    fd = central_difference(value, x, rel_step=1e-5)
    _, jvp = jax.jvp(value, (jnp.asarray(x),), (jnp.asarray(1.0),))
    grad = jax.grad(value)(jnp.asarray(x))
    assert_close(jvp, fd, rtol=1e-6)
    assert_close(grad, fd, rtol=1e-6)


def test_grad_of_vmap_equals_vmap_of_grad():
    def peak(a):
        return signals.peak_force(pulse_record(a))
    amps = jnp.array([1.0, 2.0, 3.0])
    g1 = jax.grad(lambda a: jnp.sum(jax.vmap(peak)(a)))(amps)
    g2 = jax.vmap(jax.grad(peak))(amps)
    assert_close(g1, g2, rtol=1e-12)


class EndedResult(FakeResult):
    test_end: float = eqx.field(static=True, default=None)


def test_peak_is_sought_before_the_test_end_and_moves_continuously_with_the_samples():
    """A run that steps at its soil's own step records past its test's end (``test_end``): a
    force still rising there must not become the peak, and as the samples' spacing changes
    (the step following the constants) the peak changes continuously."""
    def record(stretch, end=60e-6):
        t = T * stretch  # the same samples, spaced by the trial's step
        force = 1e5 * (jnp.exp(-0.5 * ((t - 20e-6) / 3e-6) ** 2) + 0.05 * t / 1e-6)
        v = 300.0 * jnp.ones_like(t)
        return EndedResult(t=t, force=force, depth=v * t, velocity=v, rho0=jnp.asarray(1760.0),
                           nose=FakeFlat(0.01), test_end=end)

    r = record(1.0)
    t = np.asarray(r.t)
    ff = np.asarray(signals.filtered(r))
    inside = ff[t <= 60e-6].max()
    assert ff.max() > 1.5 * inside  # without the end, the rise past it would be the peak
    # (the edge spans a quarter sample, over which the ramp rises 0.4 %; the smooth maximum sits
    # a little further below on that edge)
    hard = float(signals.peak_force(r, hard=True))
    assert 0.99 * inside < hard <= inside
    assert 0.98 * inside < float(signals.peak_force(r)) < hard
    # moving the samples by a fraction of their spacing moves the peak by as little
    stretches = np.linspace(1.0, 1.004, 9)  # the last sample inside crosses the end
    peaks = np.array([float(signals.peak_force(record(s))) for s in stretches])
    assert np.max(np.abs(np.diff(peaks))) < 2e-3 * peaks[0]
    g = jax.grad(lambda s: signals.peak_force(record(s)))(1.002)
    assert np.isfinite(float(g))
