"""Particle snapshots at requested times (issue 7: ParaView output)."""

import dataclasses
import os

import jax.numpy as jnp
import meshio
import numpy as np
import pytest

import jaxpen
from jaxpen import vtk

PARAMS = jaxpen.SandParams()
TINY = jaxpen.SimConfig(nose=jaxpen.FlatNose(0.005), cells_per_radius=3,
                        container_radius=0.015, soil_depth=0.02, headroom=0.004,
                        duration=6e-6, output_interval=1e-6)


def test_snapshots_shapes_physics_and_vtk(tmp_path):
    cfg = dataclasses.replace(TINY, outputs=jaxpen.Outputs(snapshot_times=(0.0, 5.2e-6)))
    res = jaxpen.simulate(cfg, PARAMS, 276.0).check()
    snaps = res.snapshots
    assert isinstance(snaps, jaxpen.simulation.Snapshots)
    n = snaps.mass.shape[0]
    np.testing.assert_allclose(np.asarray(snaps.t), [1e-6, 5e-6], rtol=1e-12)
    for a in (snaps.r, snaps.z, snaps.density, snaps.pressure):
        assert a.shape == (2, n)
    assert snaps.velocity.shape == (2, n, 2)
    m = np.asarray(snaps.mass)
    rho0 = float(PARAMS.rho0)
    mean_rho = np.sum(m * np.asarray(snaps.density[0])) / m.sum()
    assert abs(mean_rho / rho0 - 1) < 0.02, mean_rho
    assert np.all(np.asarray(snaps.density) > 0) and np.all(np.isfinite(np.asarray(snaps.pressure)))
    # the body pushed the soil: particles below the face moved down, by at most V t
    dz = np.asarray(snaps.z[1] - snaps.z[0])
    assert dz.max() > 1e-4 and dz.max() < 276.0 * 5e-6
    assert float(jnp.max(snaps.pressure[1])) > 1e8
    files = vtk.write_series(str(tmp_path / "snaps"), snaps.t, snaps.r, snaps.z,
                             density=snaps.density, pressure=snaps.pressure,
                             velocity=snaps.velocity)
    assert len(files) == 3 and os.path.exists(files[-1])
    mesh = meshio.read(files[1])
    assert mesh.points.shape == (n, 3)
    np.testing.assert_allclose(mesh.point_data["density"], np.asarray(snaps.density[1]))
    np.testing.assert_allclose(mesh.points[:, 2], -np.asarray(snaps.z[1]))


def test_snapshot_times_validated():
    with pytest.raises(ValueError, match="snapshot_times"):
        dataclasses.replace(TINY, outputs=jaxpen.Outputs(snapshot_times=(1e-6, 7e-6))).validate()
    with pytest.raises(ValueError, match="snapshot_times"):
        jaxpen.simulate(dataclasses.replace(TINY, outputs=jaxpen.Outputs(snapshot_times=(-1e-6,))),
                        PARAMS, 276.0)
    assert dataclasses.replace(TINY, outputs=jaxpen.Outputs(snapshot_times=[2e-6])).outputs.snapshot_times == (2e-6,)


# Gradients through the contact pressure and the snapshots are checked with the solver's other
# derivatives, in one compilation: tests/test_mpm.py::test_jvp_and_grad_match_finite_differences.
