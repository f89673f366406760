"""The particle-grid transfers on a problem with a known energy history.

Stress-free material ("dust") set moving by a smooth velocity bump away from every wall and
from the body: with no force anywhere the exact motion is free streaming, so the kinetic energy
is constant.  Whatever a transfer loses is its own dissipation, measured here per unit time
against the step, through the solver's own step function.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen.mpm.state import Dynamic, init_state
from jaxpen.mpm.step import step
from jaxpen.soil import AbstractSoil

from helpers import central_difference


class Dust(AbstractSoil):
    """No pressure and no strength at any density: the stress stays zero."""

    rho0: float = 1000.0
    G: float = 0.0

    def loading_curve(self, rho):
        return jnp.zeros_like(rho), jnp.zeros_like(rho)

    def initial_history(self, rho):
        return ()

    def compress(self, rho, history):
        return jnp.zeros_like(rho), jnp.zeros_like(rho), history

    def relief_slope(self, rho_max):
        return jnp.zeros_like(rho_max)

    def yield_shear_stress(self, p):
        return jnp.zeros_like(p)

    def density_limit(self):
        return jnp.asarray(1e9)


BOX = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.01), cells_per_radius=8, container_radius=0.03,
                       soil_depth=0.03, headroom=0.01, soil_time_step=True,
                       viscosity_linear=0.0, viscosity_quadratic=0.0)
T = 40e-6  # s: the bump moves 40 µm, a hundredth of a cell
STEPS = (10, 40)  # steps over T: the step cut 4x
ROUND_TRIPS = 10


def _bump(s, lo, hi):
    u = jnp.clip((s - lo) / (hi - lo), 0.0, 1.0)
    return jnp.sin(jnp.pi * u) ** 2, 2 * jnp.pi / (hi - lo) * jnp.sin(jnp.pi * u) * jnp.cos(
        jnp.pi * u) * ((s > lo) & (s < hi))


def _energy_history(transfer):
    """Kinetic energy (J/rad) at the start, after the first step, after ``ROUND_TRIPS`` steps
    and at T, for each entry of STEPS."""
    cfg = dataclasses.replace(BOX, transfer=transfer)
    soil = Dust()
    state = init_state(cfg, soil, 0.0)
    x = state.particles.x
    fr, dfr = _bump(x[:, 0], 0.005, 0.025)
    fz, dfz = _bump(x[:, 1], 0.005, 0.025)
    v = jnp.stack([jnp.zeros_like(fr), 1.0 * fr * fz], axis=-1)  # m/s, a shearing bump
    C = jnp.zeros_like(state.particles.C).at[:, 1, 0].set(dfr * fz).at[:, 1, 1].set(fr * dfz)
    particles = eqx.tree_at(lambda p: (p.v, p.C), state.particles, (v, C))
    # the body 8 mm above the free surface, at rest: no contact
    drive = cfg.drive.init(jnp.asarray(0.0), jnp.asarray(-0.008))
    state = eqx.tree_at(lambda s: (s.particles, s.drive), state, (particles, drive))

    @jax.jit
    def run(n):
        dynamic = Dynamic(params=soil, friction=jnp.asarray(0.0), dt=T / n)

        def one(i, carry):
            s, e = carry
            s = step(cfg, dynamic, s)
            k = 0.5 * jnp.sum(s.particles.mass * jnp.sum(s.particles.v**2, -1))
            e = jnp.where(i == 0, e.at[1].set(k), e)
            e = jnp.where(i == ROUND_TRIPS - 1, e.at[2].set(k), e)
            return s, e.at[3].set(k)

        e0 = 0.5 * jnp.sum(state.particles.mass * jnp.sum(state.particles.v**2, -1))
        return jax.lax.fori_loop(0, n, one, (state, jnp.full((4,), e0)))[1]

    return {n: [float(e) for e in run(n)] for n in STEPS}


TRANSFERS = {"APIC": jaxpen.APIC(), "PIC": jaxpen.PICFLIP(0.0), "FLIP": jaxpen.PICFLIP(1.0),
             "FMPM(3)": jaxpen.FMPM(3), "FMPM(8)": jaxpen.FMPM(8),
             "affine FMPM(1)": jaxpen.FMPM(1, affine=True),
             "affine FMPM(4)": jaxpen.FMPM(4, affine=True)}


@pytest.fixture(scope="module")
def histories():
    return {name: _energy_history(t) for name, t in TRANSFERS.items()}


def _loss_rate(h, n):
    """Energy lost per unit time after the first step, as a fraction of the initial energy per
    second."""
    e0, e1, _, en = h[n]
    return (e1 - en) / e0 / (T - T / n)


def test_no_transfer_creates_energy(histories):
    for name, h in histories.items():
        for n in STEPS:
            assert all(b <= a * (1 + 1e-12) for a, b in zip(h[n], h[n][1:])), (name, n, h[n])


def test_flip_without_forces_is_lossless(histories):
    for n in STEPS:
        e0, *_, en = histories["FLIP"][n]
        assert abs(en / e0 - 1) < 1e-12


def test_affine_fmpm_of_order_one_is_apic(histories):
    np.testing.assert_allclose(histories["affine FMPM(1)"][STEPS[0]],
                               histories["APIC"][STEPS[0]], rtol=1e-12)


def test_the_loss_per_round_trip_does_not_depend_on_the_step(histories):
    """Love & Sulsky's identity: without forces a round trip's loss depends on the field, not on
    the step, so ten steps of T/40 lose what ten steps of T/10 lose (the particles moving a
    quarter as far is all that differs) ..."""
    for name in ("APIC", "PIC", "FMPM(3)"):
        e0, _, coarse, _ = histories[name][STEPS[0]]
        _, _, fine, _ = histories[name][STEPS[1]]
        assert abs(fine - coarse) < 0.02 * (e0 - coarse), (name, coarse, fine)


def test_the_loss_per_unit_time_grows_as_the_step_shrinks(histories):
    """... and the loss per unit time grows about as the number of steps (4x here), while the
    loss per step is small (PIC's field is half gone within T, so its rate saturates)."""
    for name in ("APIC", "FMPM(3)"):
        ratio = _loss_rate(histories[name], STEPS[1]) / _loss_rate(histories[name], STEPS[0])
        assert 3.0 < ratio < 4.5, (name, ratio)
    pic = _loss_rate(histories["PIC"], STEPS[1]) / _loss_rate(histories["PIC"], STEPS[0])
    assert pic > 1.5, pic


def test_fmpm_loss_falls_with_its_order(histories):
    n = STEPS[1]
    rates = [_loss_rate(histories[k], n) for k in ("PIC", "FMPM(3)", "FMPM(8)")]
    assert rates[0] > 10 * rates[1] > 0 and rates[1] > 10 * rates[2] > 0, rates
    # APIC keeps the affine part, so it loses less than PIC but more than FMPM(8)
    apic = _loss_rate(histories["APIC"], n)
    assert rates[2] < apic < rates[0], (rates, apic)
    # the affine series improves on APIC as the plain one on PIC
    assert 0 < _loss_rate(histories["affine FMPM(4)"], n) < apic / 10


def test_the_series_corrects_only_the_nodes_of_occupied_cells():
    """The series contracts in the mass-weighted norm, not node by node: for a round trip that
    is an exact projection in that norm (eigenvalues 0 and 1, as S⁺S's lie in [0, 1]), a node a
    millionth as heavy as its neighbour takes 2500 times the velocity every particle gave it
    (what blew up a 4 cells/R run just inside the flat face).  Outside the occupied cells'
    corners a node keeps its lumped velocity; a field the series leaves alone is unchanged."""
    mass = jnp.asarray([1.0, 1e-6])[:, None]
    d = jnp.asarray([1.0, 1e3])[:, None]  # the projection's direction: large at the light node

    def round_trip(v):  # the M-orthogonal projection onto d
        return d * jnp.sum(mass * d * v, axis=0) / jnp.sum(mass * d**2, axis=0)

    norm = lambda v: float(jnp.sqrt(jnp.sum(mass * v**2)))  # noqa: E731
    lumped = jnp.ones((2, 2))
    assert norm(round_trip(lumped)) <= norm(lumped) * (1 + 1e-12)
    series = jaxpen.FMPM(6, affine=True)
    assert series.needs_support and not jaxpen.FMPM(1, affine=True).needs_support
    free = np.asarray(series.grid_velocity(lumped, round_trip))
    assert free[1, 0] < -2000 and abs(free[0, 0] - 3.5) < 0.01, free
    support = jnp.asarray([[True, True], [False, False]])
    # two nodes side by side: the dropped momentum goes to the kept one
    spread = lambda v: jnp.where(support, jnp.sum(mass * v, 0) / mass[0], 0.0)  # noqa: E731
    held = np.asarray(series.grid_velocity(lumped, round_trip, support, spread))
    np.testing.assert_allclose(held[1], 1.0, rtol=1e-12)  # the light node: its lumped velocity
    assert abs(held[0, 0] - 1.0) < abs(free[0, 0] - 1.0)
    # a round trip that conserves momentum (the mass-weighted mean) still does when masked:
    # the kept node takes the momentum the masked terms dropped
    mean = lambda v: jnp.broadcast_to(jnp.sum(mass * v, 0) / jnp.sum(mass), v.shape)  # noqa: E731
    uneven = jnp.asarray([[1.0, 2.0], [5.0, -3.0]])
    momentum = lambda v: np.sum(np.asarray(mass) * np.asarray(v), axis=0)  # noqa: E731
    masked = series.grid_velocity(uneven, mean, support, spread)
    np.testing.assert_allclose(momentum(masked), momentum(uneven), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(masked[1]), [5.0, -3.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(series.grid_velocity(d * lumped, round_trip, support,
                                                               spread)),
                               np.asarray(d * lumped), rtol=1e-12)


def test_the_corners_of_a_particles_cell_are_its_nodes_weighted_over_one_eighth():
    """The support the series reads: per axis, the B-spline weight exceeds 1/8 exactly at the
    two nodes within one cell of the particle (uniform and graded grids)."""
    from jaxpen.config import layout
    from jaxpen.mpm.shapes import stencil
    rng = np.random.default_rng(1)
    for grading in (None, jaxpen.RadialGrading(1.0, 2.0, 2)):
        cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=2,
                               container_radius=0.02, soil_depth=0.01, headroom=0.0025,
                               duration=1e-6, radial_grading=grading)
        lay = layout(cfg)
        x = jnp.asarray(np.stack([rng.uniform(1e-4, 0.019, 200), rng.uniform(0.0, 0.0099, 200)], -1))
        st = stencil(x, lay)
        if grading is None:
            cells = np.asarray(x[:, 0]) / lay.h
            nodes = np.asarray(st["dxr"]) / lay.h + cells[:, None]
        else:
            cells = np.asarray(st["xi"])
            nodes = np.floor(cells - 0.5)[:, None] + np.arange(3)[None, :]
        for w, distance in ((st["wr"], nodes - cells[:, None]),
                            (st["wz"], np.asarray(st["dxz"]) / lay.h)):
            near = np.abs(distance) < 1.0
            np.testing.assert_array_equal(np.asarray(w) > 0.125, near)
            assert np.all(near.sum(axis=1) == 2)


def test_gradient_through_fmpm_and_the_body_cut_matches_central_differences():
    """d(mean force)/dG through a penetration with the affine FMPM transfer, the body cut and
    a radially graded grid together (float64): reverse mode against central differences,
    forward mode against reverse mode."""
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3, container_radius=0.015,
                           soil_depth=0.02, headroom=0.005, duration=3e-6,
                           transfer=jaxpen.FMPM(3, affine=True), body_cut=jaxpen.BodyCut(),
                           radial_grading=jaxpen.RadialGrading(1.7, 2.0, 2))
    params = jaxpen.SandParams()

    def mean_force(G):
        return jnp.mean(jaxpen.simulate(cfg, params.replace(G=G), 200.0).force)

    G0 = float(params.G)
    exact = float(jax.jit(jax.grad(mean_force))(G0))
    with_tangent = jax.jit(lambda G: jax.jvp(mean_force, (G,), (1.0,)))
    # the differences from the forward-mode program's values: one compilation serves both
    fd = float(central_difference(lambda G: with_tangent(G)[0], G0, rel_step=1e-4))
    assert np.isfinite(exact) and abs(exact / fd - 1) < 1e-4, (exact, fd)
    assert abs(float(with_tangent(G0)[1]) / exact - 1) < 1e-8


def test_fmpm_runs_vmap_over_velocity_like_a_loop():
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3, container_radius=0.01,
                           soil_depth=0.02, headroom=0.005, duration=3e-6,
                           transfer=jaxpen.FMPM(3, affine=True))
    params = jaxpen.SandParams()
    velocities = np.array([180.0, 240.0])
    batched = jax.vmap(lambda v: jaxpen.simulate(cfg, params, v).force)(jnp.asarray(velocities))
    np.testing.assert_array_equal(jaxpen.simulate_sweep(cfg, params, velocities).force, batched)
    for k, v in enumerate(velocities):
        np.testing.assert_allclose(batched[k], jaxpen.simulate(cfg, params, float(v)).force,
                                   rtol=1e-10, atol=1e-6)



def test_body_cut_weights_sum_to_one_and_keep_momentum():
    """``BodyCut``'s renormalised weights sum to one and their gradients to zero (the internal
    forces still balance), and the offsets from the kept nodes' centre have zero weighted sum
    (APIC's scatter adds no momentum), for random stencils and kept fractions."""
    from jaxpen.mpm.shapes import _weights
    from jaxpen.mpm.step import _cut_at_body
    rng = np.random.default_rng(0)
    f = rng.uniform(0.5, 1.5, size=(50, 2))  # position within the base cell, in cells
    # (the base cell at index 0 of a grid 2 cells across)
    (_, wr, dwr), (_, wz, dwz) = (_weights(jnp.asarray(f[:, k]), 2) for k in (0, 1))
    w, dNr, dNz = (a[:, :, None] * b[:, None, :] for a, b in ((wr, wz), (dwr, wz), (wr, dwz)))
    keep = jnp.asarray(rng.uniform(0.0, 1.0, size=(50, 3, 3)) * (rng.uniform(size=(50, 3, 3)) > 0.3))
    w2, dr2, dz2 = _cut_at_body(w, dNr, dNz, keep)
    total = np.asarray(jnp.sum(w * keep, axis=(1, 2)))
    cut = total > 1e-3
    np.testing.assert_allclose(np.asarray(jnp.sum(w2, axis=(1, 2))), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(jnp.sum(dr2, axis=(1, 2))), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jnp.sum(dz2, axis=(1, 2))), 0.0, atol=1e-12)
    assert np.all(np.asarray(w2)[cut] <= np.asarray(keep)[cut] * 1e12)  # cut nodes stay cut
    assert np.any(np.abs(np.asarray(w2 - w)) > 1e-3)  # it did renormalise
    dx = jnp.asarray(np.arange(3.0)[None, :, None] - f[:, :1, None])  # node - particle, cells
    centred = dx - jnp.sum(w2 * dx, axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(np.asarray(jnp.sum(w2 * centred, axis=(1, 2))), 0.0, atol=1e-12)


def test_body_cut_keeps_the_wide_piston_and_differentiates():
    """With ``BodyCut`` and APIC the wide piston's face stress stays within 2 % of the exact
    shock's at 4 cells/R with 2 × 2 particles per cell (APIC's affine offsets taken from the
    particle instead of the kept nodes' centre lost three quarters of it), and forward mode
    agrees with central differences."""
    R = 0.005
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=4,
                           soil_depth=0.02, headroom=0.004, duration=12e-6,
                           body_cut=jaxpen.BodyCut(), transfer=jaxpen.APIC(),
                           particles_per_cell=2, volumetric="cell", viscosity_linear=0.5)
    params = jaxpen.SandParams()
    sigma = float(jaxpen.analytic.piston_shock(276.0, params).stress)

    def face_stress(G):  # mean over t > 4 µs, Pa
        res = jaxpen.simulate(cfg, params.replace(G=G), 276.0)
        return jnp.mean(res.force[4:]) / (np.pi * R**2)

    G0 = float(params.G)
    with_tangent = jax.jit(lambda G: jax.jvp(face_stress, (G,), (1.0,)))
    value, tangent = with_tangent(G0)
    assert abs(float(value) / sigma - 1) < 0.02, float(value) / sigma
    # the differences from the same program's values: one compilation serves both
    fd = float(central_difference(lambda G: with_tangent(G)[0], G0, rel_step=1e-4))
    assert np.isfinite(float(tangent)) and abs(float(tangent) / fd - 1) < 1e-3, (tangent, fd)
    with pytest.raises(ValueError, match="ramp"):
        jaxpen.simulate(dataclasses.replace(cfg, body_cut=jaxpen.BodyCut(0.0)), params, 276.0)


def test_the_stability_monitor_counts_only_particles_that_carry_stress():
    """The CFL number is the grid's: compressed sand at rest reads its own sound speed; a
    stress-free splash grain far below its initial density (no pressure, no strength) carries
    no wave (sqrt(4G/3rho) would read km/s); one overshot particle raises its nodes' speed by
    its share of their mass, not to its own."""
    sand = jaxpen.SandParams()
    cfg = dataclasses.replace(BOX, soil_time_step=False, dt=1e-7)
    state = init_state(cfg, sand, 0.0)
    drive = cfg.drive.init(jnp.asarray(0.0), jnp.asarray(-0.008))  # body clear of the soil
    run = jax.jit(lambda s: step(cfg, Dynamic(params=sand, friction=jnp.asarray(0.0),
                                             dt=jnp.asarray(1e-7)), s).cfl)

    def at_density(rho):
        particles = eqx.tree_at(lambda p: p.rho, state.particles,
                                jnp.broadcast_to(rho, state.particles.rho.shape))
        return float(run(eqx.tree_at(lambda s: (s.particles, s.drive), state,
                                     (particles, drive))))

    h = 0.01 / 8
    elastic_shear = np.sqrt(4 * float(sand.G) / (3 * 5.0))  # 6.3 km/s at 5 kg/m³
    assert elastic_shear * 1e-7 / h > 0.5  # what the elastic formula would have flagged
    assert at_density(5.0) < 1e-3
    # loaded sand (2000 kg/m³, on its loading curve): its bulk and shear waves, within the
    # step's own change of density
    p, slope, _ = sand.compress(jnp.asarray(2000.0), sand.initial_history(jnp.asarray(1760.0)))
    assert float(p) > 0
    c = np.sqrt(float(slope) + 4 * float(sand.G) / (3 * 2000.0))
    np.testing.assert_allclose(at_density(2000.0), c * 1e-7 / h, rtol=0.02)
    # one particle overshot to 2600 kg/m³ among them (as an impact leaves a few): its own
    # sound speed is several times theirs, the grid's (that of its nodes' mass) a little more
    x = state.particles.x
    one = jnp.argmin(jnp.sum((x - jnp.asarray([0.015, 0.015])) ** 2, axis=-1))  # inside
    _, slope_1, _ = sand.compress(jnp.asarray(2600.0), sand.initial_history(jnp.asarray(1760.0)))
    c_1 = np.sqrt(float(slope_1) + 4 * float(sand.G) / (3 * 2600.0))
    assert c_1 > 2 * c
    grid = at_density(jnp.full_like(state.particles.rho, 2000.0).at[one].set(2600.0))
    assert c * 1e-7 / h < grid < 0.5 * c_1 * 1e-7 / h
