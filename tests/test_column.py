"""Verification ladder step 2: the 1D uniaxial-strain column (docs/design.md)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpen import SandParams, analytic, column, soil

P = SandParams()
CONSTANTS = ("A", "B", "M", "n", "G", "alpha")
VELOCITIES = (100.0, 276.0, 400.0)
RESOLUTIONS = (50, 100, 200)  # 200 = the default
PLATEAU_START = 25e-6  # s: the face stress is averaged over the second half of the 50 µs run
SNAPSHOTS_200 = (12.5e-6, 25e-6, 37.5e-6, 50e-6)


@functools.lru_cache(maxsize=None)
def _sweep(cells):
    """The three velocities, stacked (velocity is traced: one compilation per resolution,
    shared with the other tests at 50 and 200 cells)."""
    runs = [column.piston(u, P, cells=cells) for u in VELOCITIES]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *runs)


def _errors(cells):
    """Relative errors of the face-stress plateau and of the shock position at the end of the
    run (half-density crossing against D t), one per velocity."""
    r = _sweep(cells)
    plateau = np.asarray(column.plateau_mean(r, PLATEAU_START))
    out = []
    for i, u in enumerate(VELOCITIES):
        exact = analytic.piston_shock(u, P)
        level = 0.5 * (float(P.rho0) + float(exact.density))
        x_s = float(column.front_position(r.positions[i, -1], r.density[i, -1], level))
        t_end = float(r.snapshot_times[i, -1])
        out.append((plateau[i] / float(exact.stress) - 1.0,
                    x_s / (float(exact.shock_speed) * t_end) - 1.0))
    return np.array(out)  # (velocity, [plateau, position])


def test_shock_converges_to_piston_shock():
    errs = np.stack([_errors(c) for c in RESOLUTIONS])  # (resolution, velocity, kind)
    for c in RESOLUTIONS:
        assert float(jnp.max(_sweep(c).max_courant)) < 1.0
    print("\nrelative errors (plateau, shock position) per resolution and velocity:")
    for c, e in zip(RESOLUTIONS, errs):
        print(c, " ".join(f"{u:g} m/s: {p:+.2e} {x:+.2e}" for u, (p, x) in zip(VELOCITIES, e)))
    # within 2% at the default resolution (in fact < 0.1%)
    assert np.all(np.abs(errs[-1]) < 0.02)
    assert np.all(np.abs(errs) < 0.01)
    # the error falls as the mesh is refined: observed order between the coarsest and the finest
    # mesh (h ratio 4).  The plateau error flattens at ~3e-6 at 400 m/s (the fixed-CFL shock
    # structure is self-similar, so what is left does not depend on h): the order is taken on
    # max(|e|, 1e-5), i.e. an error already below 1e-5 counts as converged.
    floor = 1e-5
    order = np.log(np.maximum(np.abs(errs[0]), floor) / np.maximum(np.abs(errs[-1]), floor)) \
        / np.log(RESOLUTIONS[-1] / RESOLUTIONS[0])
    print("observed orders (plateau, position):", order.round(2).tolist())
    converged = np.abs(errs[-1]) < floor
    assert np.all((order > 0.5) | converged), order


def test_vmap_equals_loop_and_conservation():
    r = column.piston(276.0, P, cells=50)
    batched = jax.vmap(lambda u: column.piston(u, P, cells=50))(jnp.array(VELOCITIES))
    loop = _sweep(50)
    np.testing.assert_allclose(batched.face_stress, loop.face_stress, rtol=1e-12, atol=1e-3)
    np.testing.assert_allclose(batched.density, loop.density, rtol=1e-13)
    np.testing.assert_allclose(r.face_stress, loop.face_stress[1], rtol=0, atol=0)
    # mass: exactly conserved (Lagrangian cells)
    np.testing.assert_allclose(r.mass, r.initial_mass, rtol=1e-13)
    # momentum balance: the soil's momentum equals the piston impulse (no wave has reached
    # the far wall: the shock is at ~59 mm of 100 mm at the end)
    assert float(r.positions[-1][np.argmax(np.asarray(r.density[-1]) < 1761.0)]) < 0.07
    np.testing.assert_allclose(r.momentum, r.snapshot_impulse, rtol=1e-12)
    assert float(r.momentum[-1]) > 0


def test_elastic_wave_speed():
    # small amplitude, elastic branch: a linear loading law (n = 1) and enough cohesion that the
    # deviator stays below the cap; the wave speed in uniaxial strain is sqrt(f' + 4G/(3 rho)).
    # With n = 1 the paper's M = 2.1 GPa would make the Bézier junction non-monotone (refused):
    # M = 1.9 GPa keeps the whole loading curve monotone.
    pe = P.replace(n=1.0, M=1.9e9, cohesion=1e6)
    u = 1.0
    r = column.piston(u, pe, cells=200, snapshot_times=SNAPSHOTS_200)
    v_cell = 0.5 * (r.velocity[:, 1:] + r.velocity[:, :-1])
    x = np.asarray(column.front_position(r.positions, v_cell, 0.5 * u))
    t = np.asarray(r.snapshot_times)
    c_num = (x[3] - x[1]) / (t[3] - t[1])
    rho0 = float(pe.rho0)
    c_exact = np.sqrt(float(soil.loading_slope(rho0 * (1 + 1e-12), pe))
                      + 4.0 * float(pe.G) / (3.0 * rho0))
    rel = c_num / c_exact - 1.0
    print(f"\nelastic wave speed {c_num:.3f} m/s, exact {c_exact:.3f} m/s, rel err {rel:.2e}")
    # the half-amplitude point of a 1 m/s wave (strain 9e-4) moves at the weak-shock speed,
    # within ~1e-4 of the small-amplitude limit
    assert abs(rel) < 2e-4
    np.testing.assert_allclose(c_num, float(analytic.piston_shock(u, pe).shock_speed), rtol=1e-4)


def test_unloading_wave_speed():
    # drop the piston speed by 5 m/s after 20 µs: a relief wave runs into the shocked sand at
    # sqrt(c_u² + 4G/(3 rho)) relative to it, c_u² = c0² + gamma_c² f'(rho*) (segment 1)
    u, du, tc = 276.0, 5.0, 20e-6
    # (the same static configuration as the elastic-wave run: one compilation for both)
    r = column.piston(u, P, cells=200, snapshot_times=(tc + 1.5e-6, tc + 4.5e-6, 30e-6, 50e-6),
                      change_time=tc, velocity_after=u - du)
    shock = analytic.piston_shock(u, P)
    rho_s = float(shock.density)
    c_exact = np.sqrt(float(P.c0) ** 2 + float(P.gamma_c) ** 2 * float(soil.loading_slope(rho_s, P))
                      + 4.0 * float(P.G) / (3.0 * rho_s))
    x = np.asarray(r.positions)
    v_cell = np.asarray(0.5 * (r.velocity[:, 1:] + r.velocity[:, :-1]))
    x_shock = np.asarray(column.front_position(r.positions, r.density, 0.5 * (rho_s + 1760.0)))
    # the relief front has not caught the shock yet at the first two snapshots
    width = np.gradient(x, axis=1)
    behind = x < x_shock[:, None] - 2e-3
    # relief-front distance from the piston by its velocity deficit (robust to the ringing of
    # the unviscous relief front): integral of (u - v) dx / du
    dist = np.sum(np.where(behind, (u - v_cell) * width, 0.0), axis=1)[:2] / du
    t = np.asarray(r.snapshot_times)[:2]
    c_num = (dist[1] - dist[0]) / (t[1] - t[0]) - du  # front at u + c, piston at u - du
    rel = c_num / c_exact - 1.0
    print(f"\nunloading wave speed {c_num:.1f} m/s, exact {c_exact:.1f} m/s, rel err {rel:.2e}")
    assert abs(rel) < 3e-3


def _with_constants(theta):
    return eqx.tree_at(lambda q: tuple(getattr(q, k) for k in CONSTANTS), P,
                       tuple(theta[i] for i in range(len(CONSTANTS))))


def test_plateau_jvp_equals_finite_differences():
    theta0 = jnp.array([float(getattr(P, k)) for k in CONSTANTS])

    def plateau(theta):
        return column.plateau_mean(column.piston(276.0, _with_constants(theta), cells=50),
                                   PLATEAU_START)

    jac = np.asarray(jax.jacfwd(plateau)(theta0))
    f = plateau  # not jitted: reuses the compiled run of test_vmap_equals_loop_and_conservation
    fd = []
    for i in range(len(CONSTANTS)):
        h = 1e-5 * float(theta0[i])
        e = jnp.zeros(len(CONSTANTS)).at[i].set(h)
        fd.append((float(f(theta0 + e)) - float(f(theta0 - e))) / (2 * h))
    fd = np.array(fd)
    rel = jac / fd - 1.0
    print("\nplateau jvp vs central differences, relative:", dict(zip(CONSTANTS, rel.round(9))))
    # measured <= 6e-7; the tolerance leaves room for the kinks of the scheme (rho_max latch,
    # radial return, viscosity switch) that a finite difference may straddle
    np.testing.assert_allclose(jac, fd, rtol=1e-5)
    # and the column's sensitivities approach the exact solution's (50 cells: within 2.5%)
    def exact_stress(theta):
        return float(analytic.piston_shock(276.0, _with_constants(theta)).stress)

    exact = []  # central differences of the exact solution (cheap: no gradient to compile)
    for i in range(len(CONSTANTS)):
        h = 1e-5 * float(theta0[i])
        e = jnp.zeros(len(CONSTANTS)).at[i].set(h)
        exact.append((exact_stress(theta0 + e) - exact_stress(theta0 - e)) / (2 * h))
    exact = np.array(exact)
    print("column / exact sensitivity - 1:", dict(zip(CONSTANTS, (jac / exact - 1).round(4))))
    np.testing.assert_allclose(jac, exact, rtol=0.05)


def test_cylinder_of_large_radius_tends_to_planar():
    planar = column.plateau_mean(_sweep(50), PLATEAU_START)[1]
    r = column.piston(276.0, P, cells=50, geometry="cylindrical", inner_radius=100.0)
    np.testing.assert_allclose(r.mass, r.initial_mass, rtol=1e-13)
    # curvature length / radius = 1e-3: the plateau agrees with planar to that order
    np.testing.assert_allclose(column.plateau_mean(r, PLATEAU_START), planar, rtol=3e-3)


def test_spherical_cavity_expansion():
    # a 1 cm cavity expanded at 276 m/s: the inner cells thin out radially (hoop stretching),
    # so the static CFL estimate needs a smaller factor here; a run that breaks it warns
    r = column.piston(276.0, P, cells=50, geometry="spherical", inner_radius=0.01, cfl=0.25)
    assert float(r.max_courant) < 1.0
    np.testing.assert_allclose(r.mass, r.initial_mass, rtol=1e-13)
    face = np.asarray(r.face_stress)
    assert np.all(np.isfinite(face)) and np.all(face >= 0.0)
    # divergent flow: the cavity pressure stays below the planar plateau
    assert float(column.plateau_mean(r, PLATEAU_START)) < float(
        column.plateau_mean(_sweep(50), PLATEAU_START)[1])
    # (with the default factor 0.5 this case peaks at a Courant number of 0.99; 0.7 breaks it)
    with pytest.warns(RuntimeWarning, match="CFL"):
        column.piston(276.0, P, cells=50, geometry="spherical", inner_radius=0.01, cfl=0.7)


def test_input_validation():
    with pytest.raises(ValueError, match="velocity"):
        column.piston(-1.0, P, cells=10)
    with pytest.raises(ValueError, match="max_velocity"):
        column.piston(600.0, P, cells=10)
    with pytest.raises(ValueError, match="geometry"):
        column.piston(100.0, P, cells=10, geometry="conical")
    with pytest.raises(ValueError, match="cells"):
        column.piston(100.0, P, cells=10.0)


def test_piston_face_stress_figure():
    from jaxpen import plots

    fig = plots.piston_face_stress(velocities=(276.0,), cells=50)  # the compiled 50-cell run
    ax = fig.axes[0]
    assert len(ax.lines) == 2
    exact = float(analytic.piston_shock(276.0, P).stress) * 1e-6
    np.testing.assert_allclose(ax.lines[1].get_ydata()[0], exact)
    import matplotlib.pyplot as plt
    plt.close(fig)
