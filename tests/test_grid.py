"""The radially graded grid (``SimConfig(radial_grading=RadialGrading(...))``): the map, its
stencils, and a run that is the uniform grid's where the cells are alike."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpen
from jaxpen.config import layout
from jaxpen.mpm.shapes import stencil

from helpers import LONG_RUN_OPTIONS

R = 0.005


@pytest.mark.parametrize("cells", [3, 4, 8, 16])
def test_radial_map_puts_the_wall_on_a_node_and_inverts(cells):
    h = R / cells
    grading = jaxpen.RadialGrading(fine_radii=2.0, growth=3.0, transition_cells=4)
    m = grading.radial_map(h, R, 4 * R)
    assert m.radius(float(m.n_r)) == pytest.approx(4 * R, rel=1e-12)
    assert m.radius(-1.0) == pytest.approx(-h, rel=1e-12)  # the axis mirror node, as uniform
    assert m.n_r < 4 * cells  # fewer cells than the uniform grid
    xi = np.linspace(-1.0, m.n_r + 1.0, 2001)
    r = m.radius(xi)
    assert np.all(np.diff(r) > 0)
    np.testing.assert_allclose(np.asarray(m.logical(jnp.asarray(r))), xi, atol=1e-9)
    # C¹: the spacing is the derivative of the map, and continuous (no jump between cells
    # beyond the growth ratio per cell)
    dr = np.gradient(r, xi)
    np.testing.assert_allclose(dr, m.spacing(xi), rtol=2e-3)
    ratio = m.spacing(xi[1:]) / m.spacing(xi[:-1])
    assert ratio.max() < 1.01
    assert m.spacing(0.0) == pytest.approx(h) and m.outer_spacing > 1.5 * h


def test_graded_stencil_is_a_partition_of_unity_with_centred_offsets():
    """The B-splines of the logical coordinate sum to one, their r-derivatives (the ξ one over
    the spacing) to zero and agree with the derivative of the weights themselves; the offsets
    from the nodes' weighted centre have zero weighted sum, and the inertia is their second
    moment (h²/4 where the cells are uniform)."""
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=4, container_radius=4 * R,
                           soil_depth=0.02, headroom=0.004, duration=6e-6,
                           radial_grading=jaxpen.RadialGrading())
    lay = layout(cfg)
    h = lay.h
    rng = np.random.default_rng(0)
    x = jnp.asarray(np.stack([rng.uniform(0.01 * h, 4 * R, 400), rng.uniform(0, 0.02, 400)], -1))
    at = jax.jit(lambda p: stencil(p, lay))
    st = at(x)
    np.testing.assert_allclose(np.sum(st["wr"], 1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(st["dwr"], 1) * h, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(st["wr"] * st["dxr"], 1) / h, 0.0, atol=1e-12)
    np.testing.assert_allclose(st["inertia_r"], np.sum(st["wr"] * st["dxr"] ** 2, 1))
    uniform = np.asarray(x[:, 0]) < lay.radial.r_fine - 1.5 * h
    np.testing.assert_allclose(np.asarray(st["inertia_r"])[uniform], h**2 / 4, rtol=1e-10)
    # d w / d r by central differences through the map, against the stencil's own derivative
    # (particles away from the cell faces, where the stencil's base node changes)
    xi = np.asarray(st["xi"])
    inside = np.abs(xi - np.floor(xi) - 0.5) > 0.05
    dr = jnp.asarray([1e-7 * h, 0.0])
    dw = (np.asarray(at(x + dr)["wr"]) - np.asarray(at(x - dr)["wr"])) / (2e-7 * h)
    np.testing.assert_allclose(dw[inside], np.asarray(st["dwr"])[inside], rtol=1e-6,
                               atol=1e-6 / h)


#: round-off of a compiled stencil's positions and weights, relative (per cell for positions)
STENCIL_TOL = {"float32": 1e-5, "float64": 1e-12}


def _compiled_stencil_on_its_own_nodes(r, z, lay, dtype):
    """The compiled stencil of particles at ``(r, z)`` (m), checked to reproduce each
    particle's position from its node indices and weights on both axes (Σ w x_node = x), with
    the affine offsets of the same nodes; returns the stencil."""
    st = jax.jit(lambda p: stencil(p, lay))(jnp.asarray(np.stack([r, z], -1)))
    h = float(lay.h)
    n_z = lay.n_z + 1  # rows of the base array per r index (transfers' layout)
    br = np.asarray(st["base"]) // n_z - 1  # the r and z indices of the first node
    bz = np.asarray(st["base"]) % n_z - 1
    node_r = (br[:, None] + np.arange(3)) * h
    node_z = float(lay.z_lo) + (bz[:, None] + np.arange(3)) * h
    tol = STENCIL_TOL[dtype]
    np.testing.assert_allclose(np.sum(np.asarray(st["wr"]) * node_r, 1), r, atol=tol * h)
    np.testing.assert_allclose(np.sum(np.asarray(st["wz"]) * node_z, 1), z, atol=tol * h)
    np.testing.assert_allclose(np.asarray(st["dxz"]), node_z - z[:, None], atol=tol * h)
    return st


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_compiled_stencil_at_cell_centres_keeps_its_nodes_and_weights_together(dtype):
    """Particles at and within a few ulps of a cell's centre (where the middle one of 3 × 3 per
    cell starts, and two stencils give the same weights): the compiled stencil reproduces the
    particle's own position from its node indices and weights (Σ w x_node = x), so its mass and
    momentum land on the nodes the weights belong to (XLA had rounded ``x - 1/2`` differently
    for the index and the weights, a cell apart)."""
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=3, container_radius=3 * R,
                           soil_depth=0.02, headroom=0.004, duration=6e-6, dtype=dtype)
    lay = layout(cfg)
    h = np.asarray(lay.h, dtype)
    centres = (np.arange(1, 8) + 0.5).astype(dtype) * h
    steps = [np.nextafter(centres, sign * np.inf, dtype=dtype) for sign in (-1, 1)]
    r = np.concatenate([centres, *steps]).astype(dtype)
    z = np.full_like(r, lay.z_lo + 5.5 * lay.h)
    st = _compiled_stencil_on_its_own_nodes(r, z, lay, dtype)
    np.testing.assert_allclose(np.sum(np.asarray(st["wr"]), 1), 1.0, atol=STENCIL_TOL[dtype])


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_compiled_stencil_where_its_nodes_change_keeps_its_nodes_and_weights_together(dtype):
    """Particles within a few ulps of the point where the stencil's first node changes (a
    cell's centre moved by the tie's ulps), in r and in z, where a run carries particles at
    random: the compiled stencil reproduces each particle's position from its nodes and
    weights on both axes.  (XLA had contracted ``(z - z_lo) / h - c`` into one fused
    multiply-add for the weights and not for the node index, and a float32 particle of the
    flat nose at 400 m/s then took the nodes a cell off: 2000 m/s in one step.)"""
    from jaxpen.mpm.shapes import TIE_ULPS
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=8, container_radius=3 * R,
                           soil_depth=0.02, headroom=0.004, duration=6e-6, dtype=dtype)
    lay = layout(cfg)
    h = float(lay.h)

    def near_the_switch(origin, extent, cells):
        tie = TIE_ULPS * float(np.finfo(dtype).eps) * max(float(extent), 1.0)
        at = (origin + (np.asarray(cells, float) + 0.5 - tie) * h).astype(dtype)
        steps = [at]
        for sign in (-1, 1):
            x = at
            for _ in range(6):
                x = np.nextafter(x, sign * np.inf, dtype=dtype)
                steps.append(x)
        return np.concatenate(steps)

    r = near_the_switch(0.0, lay.n_r + 2, np.arange(1, 20))
    z = near_the_switch(float(lay.z_lo), lay.n_z + 2, np.arange(2, 21))
    _compiled_stencil_on_its_own_nodes(r, z, lay, dtype)


def test_graded_grid_runs_as_the_uniform_one_and_differentiates():
    """Where the body and the early flow meet only uniform cells (2R of them), the graded run
    gives the uniform run's force within 1 %; the mass on the grid is the particles' (the
    weights' partition of unity, the sub-cell areas summing to the container's); one vmapped
    jvp program gives the force, its derivative in G, and the central difference that checks
    it."""
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=4, container_radius=4 * R,
                           soil_depth=0.03, headroom=0.004, duration=8e-6)
    graded = dataclasses.replace(cfg, radial_grading=jaxpen.RadialGrading())
    params = jaxpen.SandParams()
    assert layout(graded).particles.shape[0] < 0.8 * layout(cfg).particles.shape[0]
    soil_mass = float(params.rho0) * np.pi * (4 * R) ** 2 * 0.03
    uniform = jaxpen.simulate(cfg, params, 276.0).check()
    np.testing.assert_allclose(np.asarray(uniform.total_mass), soil_mass, rtol=1e-12)

    def observed(G):  # the mean force, N, and the least mass on the grid over the soil's
        res = jaxpen.simulate(graded, params.replace(G=G), 276.0)
        return jnp.stack([jnp.mean(res.force), jnp.min(res.total_mass) / soil_mass])

    G0 = float(params.G)
    step = 1e-4 * G0
    Gs = jnp.array([G0 - step, G0, G0 + step])
    values, slopes = jax.jit(jax.vmap(lambda G: jax.jvp(observed, (G,), (1.0,))),
                             compiler_options=LONG_RUN_OPTIONS)(Gs)
    values, slopes = np.asarray(values), np.asarray(slopes)
    assert abs(values[1, 1] - 1) < 1e-12
    assert abs(values[1, 0] / float(jnp.mean(uniform.force)) - 1) < 0.01
    fd = (values[2, 0] - values[0, 0]) / (2 * step)
    assert np.all(np.isfinite(slopes)) and abs(slopes[1, 0] / fd - 1) < 1e-3, (slopes, fd)


def test_a_bad_grading_is_refused_before_running():
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=4, container_radius=4 * R,
                           soil_depth=0.02, headroom=0.004, duration=6e-6)
    for grading, match in ((jaxpen.RadialGrading(growth=1.0), "growth"),
                           (jaxpen.RadialGrading(fine_radii=1.1), "fine_radii"),
                           (jaxpen.RadialGrading(fine_radii=3.9), "container"),
                           (jaxpen.RadialGrading(transition_cells=0), "transition_cells"),
                           (jaxpen.RadialGrading(refinement=0), "refinement")):
        with pytest.raises(ValueError, match=match):
            jaxpen.simulate(dataclasses.replace(cfg, radial_grading=grading), velocity=276.0)
    with pytest.raises(ValueError, match="radial_grading"):
        jaxpen.simulate(dataclasses.replace(cfg, radial_grading="yes"), velocity=276.0)


def test_refined_radial_cells_set_the_step():
    """``refinement=2``: uniform radial cells of h/2 (the mirror node at -h/2), the z cells h,
    the step and the CFL check that of the smallest cell, the particles sized to their cells."""
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=4, container_radius=4 * R,
                           soil_depth=0.02, headroom=0.004, duration=6e-6, output_interval=0.5e-6)
    plain = dataclasses.replace(cfg, radial_grading=jaxpen.RadialGrading())
    refined = dataclasses.replace(cfg, radial_grading=jaxpen.RadialGrading(refinement=2))
    a, b = layout(plain), layout(refined)
    h = cfg.h
    assert b.radial.h == pytest.approx(h / 2) and b.radial.radius(-1.0) == pytest.approx(-h / 2)
    assert b.h_min == pytest.approx(h / 2) and b.h == a.h == h
    from jaxpen.config import cfl_time_step
    assert cfl_time_step(refined) == pytest.approx(cfl_time_step(plain) / 2)
    assert b.dt <= cfl_time_step(refined) * (1 + 1e-12) < a.dt
    near = b.particles[:, 0] < b.radial.r_fine
    ppc = cfg.particles_per_cell
    np.testing.assert_allclose(b.particle_area[near], (h / 2 / ppc) * (h / ppc))


def test_a_float32_graded_step_stays_float32():
    """Each particle's own area on the graded grid is a float64 table: nothing built from it
    may promote a float32 run (the scan's carry would change type)."""
    from jaxpen.mpm.state import Dynamic, init_state
    from jaxpen.mpm.step import step
    cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=4, container_radius=4 * R,
                           soil_depth=6 * R, headroom=R, duration=2e-6,
                           radial_grading=jaxpen.RadialGrading(), dtype="float32")
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    soil = jax.tree_util.tree_map(f32, jaxpen.SandParams())
    state = init_state(cfg, soil, f32(200.0))
    dynamic = Dynamic(params=soil, friction=f32(0.0), dt=f32(1e-7))
    after = jax.eval_shape(lambda s: step(cfg, dynamic, s), state)
    for leaf in jax.tree_util.tree_leaves((state, after)):
        assert leaf.dtype != jnp.float64


def _short_flat(**kw):
    kw = {"duration": 8e-6, "soil_depth": 0.02, **kw}
    return jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=2 * R, headroom=0.004,
                            max_velocity=300.0, **kw)


def test_a_grid_moving_with_the_body_runs_as_the_fixed_grid():
    """``grid_frame="body"``: the grid rises by the deepest reach, the soil's mass stays on it,
    and the force with the default contact is the fixed grid's within a fifth of what one
    refinement (4 to 6 cells/R) changes: the same equations in another frame of the grid."""
    params = jaxpen.SandParams()
    fixed = {c: jaxpen.simulate(_short_flat(cells_per_radius=c), params, 276.0).check()
             for c in (4, 6)}
    cfg = _short_flat(cells_per_radius=4, grid_frame="body")
    lay, lay_fixed = layout(cfg), layout(_short_flat(cells_per_radius=4))
    reach = jaxpen.config.deepest_reach(cfg)[0]
    head = lambda room: int(np.ceil(room / lay.h - 1e-9))  # noqa: E731  (cells above z = 0)
    assert lay.n_z - lay_fixed.n_z == head(0.004 + reach) - head(0.004)
    moving = jaxpen.simulate(cfg, params, 276.0).check()
    soil_mass = float(params.rho0) * np.pi * (2 * R) ** 2 * 0.02
    np.testing.assert_allclose(np.asarray(moving.total_mass), soil_mass, rtol=1e-12)
    mean = {c: float(jnp.mean(r.force)) for c, r in fixed.items()}
    difference = abs(float(jnp.mean(moving.force)) - mean[4])
    assert difference < 0.2 * abs(mean[6] - mean[4]), (difference, mean)


def test_node_walls_on_the_moving_grid_differentiate():
    """The face on a grid line held by node walls with the penalty
    (``ParticlePenalty(node_walls=True)``): the gradient of the mean force in n (reverse mode)
    against a central difference of one vmapped program."""
    cfg = _short_flat(cells_per_radius=4, grid_frame="body",
                      contact=jaxpen.ParticlePenalty(node_walls=True), duration=4e-6)
    params = jaxpen.SandParams()

    def mean_force(n):
        return jnp.mean(jaxpen.simulate(cfg, params.replace(n=n), 276.0).force)

    n0 = float(params.n)
    step = 1e-4 * n0
    values = np.asarray(jax.jit(jax.vmap(mean_force))(jnp.array([n0 - step, n0 + step])))
    fd = (values[1] - values[0]) / (2 * step)
    grad = float(jax.jit(jax.grad(mean_force))(n0))
    assert np.isfinite(grad) and abs(grad / fd - 1) < 1e-3, (grad, fd)


def test_an_unknown_grid_frame_is_refused_before_running():
    with pytest.raises(ValueError, match="grid_frame must be one of"):
        jaxpen.simulate(_short_flat(cells_per_radius=4, grid_frame="rod"), velocity=276.0)


def test_a_moving_grid_refuses_a_soil_whose_own_step_would_outrun_it():
    """With ``soil_time_step`` a soil slower than the bound steps longer and the body goes
    deeper than the reach the moving grid's headroom was sized for, past its 4 cells of margin:
    refused before running, naming the fix; the bound's own soil is not."""
    params = jaxpen.SandParams()
    c = jaxpen.analytic.max_wave_speed(300.0, params)
    cfg = _short_flat(cells_per_radius=3, grid_frame="body", soil_time_step=True,
                      wave_speed=3.0 * c, duration=20e-6, soil_depth=0.04)
    with pytest.raises(ValueError, match="grid_frame='body'.*wave_speed closer"):
        jaxpen.simulate(cfg, params, 276.0)
    # (traced only: the checks run on the concrete constants before any compute, as above)
    with pytest.raises(ValueError, match="grid_frame='body'"):
        jax.eval_shape(lambda: jaxpen.simulate(cfg, params, 276.0))
    jax.eval_shape(lambda: jaxpen.simulate(dataclasses.replace(cfg, wave_speed=1.0001 * c),
                                           params, 276.0))
