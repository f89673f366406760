"""Nose shapes: signed distances, normals, radii, hashability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen

R = 0.01
NOSES = [jaxpen.FlatNose(R), jaxpen.Hemisphere(R), jaxpen.Cone(R, 30.0), jaxpen.Ogive(R, 2.0),
         jaxpen.Profile([0.0, 0.005, 0.01], [0.004, 0.008, R])]


@pytest.mark.parametrize("nose", NOSES, ids=lambda n: type(n).__name__)
def test_sign_radius_and_normals(nose):
    L = nose.length
    # far ahead of the tip on the axis: distance to the tip
    np.testing.assert_allclose(nose.sdf(0.0, 0.02), 0.02, rtol=1e-9)
    # deep inside the cylinder, on the axis: inside
    assert nose.sdf(0.0, -L - 0.5 * R) < 0
    # beside the cylinder: distance to the side
    np.testing.assert_allclose(nose.sdf(1.5 * R, -L - 2 * R), 0.5 * R, rtol=1e-9)
    np.testing.assert_allclose(nose.radius_at(L + R), R, rtol=1e-12)
    r_tip = {jaxpen.FlatNose: R, jaxpen.Profile: 0.004}.get(type(nose), 0.0)
    np.testing.assert_allclose(nose.radius_at(0.0), r_tip, atol=1e-12)
    # points on the surface: sdf zero; normals unit length everywhere
    x = np.linspace(0.0, L + R, 23)
    rs = np.asarray(nose.radius_at(x))
    phi = np.asarray(nose.sdf(rs, -x))
    assert np.all(np.abs(phi) < 2e-3 * R), phi
    rr, zz = np.meshgrid(np.linspace(0, 2 * R, 17), np.linspace(-L - R, R, 19))
    n = np.asarray(nose.normal(rr, zz))
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=1e-9)
    # the normal is the gradient of the sdf where that is smooth (away from the surface)
    g = jax.vmap(jax.grad(lambda a, b: nose.sdf(a, b), argnums=(0, 1)))(
        jnp.asarray(rr.ravel()), jnp.asarray(zz.ravel()))
    g = np.stack(g, -1)
    assert np.all(np.isfinite(g))
    ok = np.abs(np.asarray(nose.sdf(rr, zz)).ravel()) > 0.1 * R
    cos = np.sum(g[ok] * n.reshape(-1, 2)[ok], -1)
    assert np.mean(cos > 0.999) > 0.9


def test_exact_values():
    np.testing.assert_allclose(jaxpen.Hemisphere(R).sdf(0.0, 0.0), 0.0, atol=1e-15)
    np.testing.assert_allclose(jaxpen.Hemisphere(R).sdf(R, R), np.sqrt(R**2 + 4 * R**2) - R)
    cone = jaxpen.Cone(R, 30.0)
    np.testing.assert_allclose(cone.length, R / np.tan(np.radians(30)))
    # a point on the cone's outward normal through the middle of the generatrix
    b = np.radians(30)
    mid = np.array([0.5 * R, -0.5 * cone.length])
    n = np.array([np.cos(b), np.sin(b)])
    p = mid + 0.002 * n
    np.testing.assert_allclose(cone.sdf(p[0], p[1]), 0.002, rtol=1e-9)
    np.testing.assert_allclose(cone.normal(p[0], p[1]), n, rtol=1e-9)
    np.testing.assert_allclose(jaxpen.FlatNose(R).normal(0.3 * R, 0.0), [0.0, 1.0])


def test_hashable_and_validated():
    assert hash(jaxpen.Cone(R, 30.0)) == hash(jaxpen.Cone(R, 30.0))
    assert jaxpen.SimConfig(nose=jaxpen.Cone(R, 30.0)) == jaxpen.SimConfig(nose=jaxpen.Cone(R, 30.0))
    with pytest.raises(ValueError, match="half_angle_deg"):
        jaxpen.Cone(R, 95.0)
    with pytest.raises(ValueError, match="radius"):
        jaxpen.FlatNose(-1.0)
    with pytest.raises(ValueError, match="mass"):
        jaxpen.FreeFlight(0.0)


def test_rounded_flat_nose():
    """A quarter-circle fillet of the flat edge: the SDF is the distance to the rounded
    profile (exact on the face, at the fillet's centre line, and beside the cylinder), and a
    zero fillet is the sharp FlatNose."""
    from jaxpen.bodies import rounded_flat_nose
    R, a = 0.01, 0.002
    nose = rounded_flat_nose(R, a)
    assert nose.radius == R and nose.length == pytest.approx(a)
    assert isinstance(rounded_flat_nose(R, 0.0), jaxpen.FlatNose)
    phi = lambda r, z: float(nose.sdf_and_normal(jnp.asarray(r), jnp.asarray(z))[0])  # noqa: E731
    # (zeta = z - tip: the soil ahead of the face at zeta > 0, the body behind it at zeta < 0)
    assert phi(0.003, 0.001) == pytest.approx(0.001, abs=1e-9)  # ahead of the flat part
    assert phi(0.012, -0.005) == pytest.approx(0.002, abs=1e-9)  # beside the cylinder
    # on the 45° line through the fillet's centre (R - a, -a): the arc is a away from the centre
    # (8 chords: within a (1 - cos(pi/16)) of it)
    c = np.array([R - a, -a])
    p = c + 2 * a * np.array([np.sqrt(0.5), np.sqrt(0.5)])
    assert phi(*p) == pytest.approx(a, abs=a * (1 - np.cos(np.pi / 16)) + 1e-12)
    for bad in (-1e-4, R):
        with pytest.raises(ValueError, match="fillet"):
            rounded_flat_nose(R, bad)


def test_the_calibration_model_rounds_the_flat_edge_by_half_a_cell():
    import calibrate
    from jaxpen.bodies import Profile
    model = calibrate.MPMModel(resolution=4)
    nose = model.nose("flat", 0.0, 0.01)
    assert isinstance(nose, Profile) and nose.length == pytest.approx(0.5 * 0.01 / 4)
    assert model.describe()["flat_edge_fillet_cells"] == 0.5
    assert isinstance(calibrate.MPMModel(resolution=4, flat_edge_fillet=0).nose("flat", 0.0, 0.01),
                      jaxpen.FlatNose)
    assert isinstance(model.nose("hemisphere", 0.0, 0.01), jaxpen.Hemisphere)
    with pytest.raises(ValueError, match="flat_edge_fillet"):
        calibrate.MPMModel(resolution=4, flat_edge_fillet=-1)
