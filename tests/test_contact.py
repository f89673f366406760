"""The contact treatments on a handful of nodes and particles: impermeability, the friction
cone, detachment, compressive-only forces, smooth activation, finite gradients at rest and at
zero slip; and the momentum balance of a whole run for each treatment."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen.mpm.contact import Body

R = 0.01
H = 0.001  # grid spacing, m
FLAT = Body(jaxpen.FlatNose(R), jnp.asarray(0.0), jnp.asarray(100.0))  # tip at z = 0, 100 m/s


def _node_contact(contact, v_r, v_z, node_r, node_z, friction=0.0, touching=None, body=FLAT):
    n = len(node_r)
    active = jnp.ones((n,), bool)
    out = contact.grid_velocity(body, jnp.asarray(v_r, float), jnp.asarray(v_z, float), active,
                                jnp.asarray(node_r, float), jnp.asarray(node_z, float),
                                None if touching is None else jnp.asarray(touching, float),
                                friction, H)
    return np.asarray(out.v_r), np.asarray(out.v_z), np.asarray(out.dv_n)


def test_node_band_impermeable_ahead_of_the_face_free_when_separating_or_beside():
    band = jaxpen.NodeBandContact()
    # ahead of the face within the band (approaching / separating), far ahead, beside the cylinder
    node_r = [0.004, 0.004, 0.004, R + 0.5 * H]
    node_z = [0.5 * H, 0.5 * H, 3 * H, -0.005]
    v_z = [0.0, 150.0, 0.0, 0.0]  # the body moves at +100 m/s
    v_r = [0.0, 0.0, 0.0, -20.0]  # the last one moves towards the cylinder
    vr, vz, dvn = _node_contact(band, v_r, v_z, node_r, node_z)
    np.testing.assert_allclose(vz[0], 100.0, rtol=1e-14)  # normal relative velocity removed
    np.testing.assert_allclose(dvn, [100.0, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(vz[1:], v_z[1:])  # separating, outside the band: untouched
    np.testing.assert_allclose(vr[3], -20.0)  # no band beside the cylinder


def test_node_friction_cone_and_stick():
    band = jaxpen.NodeBandContact()
    node_r, node_z = [0.004], [0.5 * H]
    # soil at rest slides radially (relative to the face) at 30 m/s while the body pushes at 100
    for k in (0.1, 0.2):
        vr, vz, dvn = _node_contact(band, [30.0], [0.0], node_r, node_z, friction=k)
        # tangential change |dv_t| = k dv_n when sliding (30 > k 100)
        np.testing.assert_allclose(30.0 - vr[0], k * dvn[0], rtol=1e-12)
    vr, vz, dvn = _node_contact(band, [30.0], [0.0], node_r, node_z, friction=0.5)
    np.testing.assert_allclose(vr[0], 0.0, atol=1e-12)  # inside the cone: sticks


def test_particle_detected_nodes_engage_by_touching_fraction():
    detected = jaxpen.ParticleDetectedNodeContact()
    node_r, node_z = [0.004, 0.004], [0.5 * H, 0.5 * H]
    vr, vz, dvn = _node_contact(detected, [0.0, 0.0], [0.0, 0.0], node_r, node_z,
                                touching=[0.6, 0.4])
    np.testing.assert_allclose(vz, [100.0, 0.0], atol=1e-12)
    # touching particles: the particle edge (half of the spacing) within reach of the body
    # at the end of the step
    x = jnp.asarray([[0.004, 0.2e-3], [0.004, 0.6e-3], [0.004, -0.3e-3]])
    rho = jnp.full((3,), 1760.0)
    w = detected.particle_touching(FLAT, x, rho, 1760.0, dt=1e-6, spacing=0.5e-3)
    np.testing.assert_array_equal(np.asarray(w), [1.0, 0.0, 1.0])


def _penalty(x, v, friction=0.0, contact=jaxpen.ParticlePenalty(), body=FLAT, rho=1760.0,
             dt=1e-7, limit_step=2e-7):
    x = jnp.atleast_2d(jnp.asarray(x, float))
    v = jnp.atleast_2d(jnp.asarray(v, float))
    n = x.shape[0]
    mass = jnp.full((n,), 1e-6)
    return contact.particle_force(body, x, v, mass, jnp.full((n,), rho), 1760.0, friction,
                                  dt=dt, spacing=0.5e-3, limit_step=limit_step)


def test_penalty_pushes_overlapping_particles_out_along_the_normal_only():
    spacing = 0.5e-3
    # z: clear of the face, touching exactly, overlapping by 0.1 of the spacing
    x = [[0.004, 0.6 * spacing], [0.004, 0.5 * spacing], [0.004, 0.4 * spacing],
         [R + 0.4 * spacing, -0.003]]  # last: overlapping the cylinder's side
    v = [[0.0, 100.0]] * 3 + [[0.0, 0.0]]  # moving with the body: no dashpot, no slip
    loads = _penalty(x, v)
    f = np.asarray(loads.force)
    np.testing.assert_array_equal(f[:2], 0.0)
    assert f[2, 1] > 0 and f[2, 0] == 0.0  # +z, out of the flat face
    assert f[3, 0] > 0 and abs(f[3, 1]) < 1e-12 * f[3, 0]  # radially out of the cylinder
    np.testing.assert_allclose(np.asarray(loads.normal), np.hypot(f[:, 0], f[:, 1]), rtol=1e-12)
    # spring: m (stiffness / limit_step)² (delta - eps/2) on the linear part of the ramp
    c = jaxpen.ParticlePenalty()
    k = 1e-6 * (c.stiffness / 2e-7) ** 2
    delta, eps = 0.1 * spacing, 0.025 * spacing
    np.testing.assert_allclose(f[2, 1], k * (delta - 0.5 * eps), rtol=1e-12)


def test_penalty_spring_and_dashpot_do_not_follow_the_step():
    # The contact's frequency is the grid's (stiffness / limit_step): the same overlap and
    # approach give the same normal force at any step, while the friction's stick limit
    # (stop the slip within one step) does follow the step.
    x = [[0.004, 0.4 * 0.5e-3]] * 2
    v = [[0.0, 0.0], [1e-3, 100.0]]  # approaching at 100 m/s; resting on the face, tiny slip
    long, short = (_penalty(x, v, friction=0.3, dt=dt) for dt in (2e-7, 2e-8))
    np.testing.assert_allclose(np.asarray(short.normal), np.asarray(long.normal), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(short.force)[1, 0], 10 * np.asarray(long.force)[1, 0],
                               rtol=1e-12)
    # and a shorter CFL-limit step (finer cells) makes it stiffer
    fine = _penalty(x, v, limit_step=1e-7)
    assert np.all(np.asarray(fine.normal) > np.asarray(long.normal))


def test_penalty_is_never_adhesive_and_detaches():
    spacing = 0.5e-3
    x = [[0.004, 0.45 * spacing]] * 2
    v = [[0.0, 0.0], [0.0, 400.0]]  # approaching the face at 100 m/s; leaving it at 300 m/s
    f = np.asarray(_penalty(x, v).force)
    spring = np.asarray(_penalty(x, [[0.0, 100.0]] * 2).force)
    assert f[0, 1] > spring[0, 1] > 0  # the dashpot resists approach
    np.testing.assert_allclose(f[1, 1], spring[1, 1])  # and does not pull when separating
    # a particle clear of the body feels nothing, whatever its velocity
    f = np.asarray(_penalty([[0.004, spacing]], [[0.0, -500.0]]).force)
    np.testing.assert_array_equal(f, 0.0)


def test_penalty_friction_within_the_cone_and_sticks_small_slip():
    spacing = 0.5e-3
    x = [[0.004, 0.4 * spacing]] * 2
    v = [[50.0, 100.0], [1e-3, 100.0]]  # fast radial slip; tiny slip
    loads = _penalty(x, v, friction=0.3)
    f, fn = np.asarray(loads.force), np.asarray(loads.normal)
    # on the flat face the tangent t = (n_z, -n_r) = (1, 0): f_t = f_r
    np.testing.assert_allclose(f[0, 0], -0.3 * fn[0], rtol=1e-12)  # sliding: on the cone
    np.testing.assert_allclose(f[1, 0], -1e-6 * 1e-3 / 1e-7, rtol=1e-12)  # stops the slip


def test_penalty_activation_is_c1_and_gradients_are_finite_at_rest_and_zero_slip():
    spacing = 0.5e-3

    def fz(z, vr=0.0, k=0.3):
        return _penalty([[0.004, z]], [[vr, 100.0]], friction=k).force[0, 1]

    def fr(vr, k):
        return _penalty([[0.004, 0.4 * spacing]], [[vr, 100.0]], friction=k).force[0, 0]

    dfz = jax.grad(fz)
    # continuous slope through the onset of contact and the end of the quadratic ramp: the
    # jump across each is a tiny fraction of the spring's slope k
    edge, eps = 0.5 * spacing, 0.025 * spacing
    k = abs(float(dfz(edge - 2 * eps)))
    for z0 in (edge, edge - eps):
        lo, hi = float(dfz(z0 - 1e-12)), float(dfz(z0 + 1e-12))
        assert abs(lo - hi) <= 1e-6 * k, (z0, lo, hi, k)
    np.testing.assert_equal(float(dfz(edge + 1e-6)), 0.0)
    # at rest relative to the body and at zero slip: finite gradients in every input
    g = jax.grad(fr, argnums=(0, 1))(0.0, 0.3)
    assert all(np.isfinite(float(x)) for x in g)
    g = jax.grad(lambda z: fz(z, 0.0, 0.0))(edge)  # exactly at the onset
    assert np.isfinite(float(g))


TINY = dict(nose=jaxpen.FlatNose(0.005), cells_per_radius=3, container_radius=0.015,
            soil_depth=0.02, headroom=0.004, duration=6e-6, output_interval=1e-6)


@pytest.mark.parametrize("contact", [jaxpen.ParticlePenalty(), jaxpen.NodeBandContact(),
                                     jaxpen.ParticleDetectedNodeContact()],
                         ids=["penalty", "band", "detected"])
def test_force_on_the_body_is_the_momentum_given_to_the_soil(contact):
    cfg = jaxpen.SimConfig(contact=contact, **TINY)
    res = jaxpen.simulate(cfg, jaxpen.SandParams(), 276.0, friction=0.2).check()
    impulse = np.cumsum(np.asarray(res.force)) * cfg.output_interval
    momentum = np.asarray(res.soil_momentum)
    assert impulse[-1] > 0
    np.testing.assert_allclose(momentum, impulse, rtol=1e-2)
    assert abs(momentum[-1] / impulse[-1] - 1) < 1e-4


@pytest.mark.parametrize("field, value, message", [
    ("contact", "band", "contact must be a jaxpen contact"),
    ("contact", jaxpen.ParticlePenalty(stiffness=3.0), "stiffness"),
    ("contact", jaxpen.ParticlePenalty(damping=-1.0), "damping"),
    ("volumetric", "node", "volumetric must be 'cell' or 'particle'"),
    ("mass_floor", float("nan"), "mass_floor"),
])
def test_invalid_contact_and_scheme_settings_are_refused(field, value, message):
    cfg = jaxpen.SimConfig(**{**TINY, field: value})
    with pytest.raises(ValueError, match=message):
        cfg.validate()


def test_the_first_microseconds_impulse_does_not_follow_the_step():
    # The flat nose's first 3 µs at 4 cells/R, cfl 0.5 and 0.2: with the penalty's frequency
    # the grid's, the impulse changes by 1.6 %; a frequency 0.5 / dt (follows_step) engages the
    # face's soil in a fixed number of steps, so faster at the short step, and gives +9.2 %.
    def impulse(cfl, contact):
        cfg = jaxpen.problems.inverse_experiment(jaxpen.FlatNose(R), cells_per_radius=4, cfl=cfl,
                                                 contact=contact)
        cfg = dataclasses.replace(cfg, duration=3e-6, container_radius=2 * R, soil_depth=3 * R)
        res = jaxpen.simulate(cfg, jaxpen.SandParams(), 276.0).check()
        return float(np.sum(np.asarray(res.force))) * cfg.output_interval

    grid = jaxpen.ParticlePenalty()
    assert abs(impulse(0.2, grid) / impulse(0.5, grid) - 1) < 0.04


def test_a_fixed_step_with_the_soil_step_is_refused_by_its_own_message():
    # the penalty's stiffness check must not fail first on the soil step's missing dt
    cfg = jaxpen.SimConfig(**{**TINY, "soil_time_step": True, "dt": 1e-7, "wave_speed": 3000.0})
    with pytest.raises(ValueError, match="give one of them"):
        cfg.validate()
