import meshio
import numpy as np
import pytest

from jaxpen.vtk import write_particles, write_series


def test_round_trip(tmp_path):
    r = np.linspace(0.001, 0.02, 30)
    z = np.linspace(0.0, 0.03, 30)
    rho = 1760 + np.arange(30.0)
    path = write_particles(str(tmp_path / "snap"), r, z, density=rho, velocity=np.ones((30, 2)))
    mesh = meshio.read(path)
    np.testing.assert_allclose(mesh.points[:, 0], r)
    np.testing.assert_allclose(mesh.points[:, 2], -z)
    np.testing.assert_allclose(mesh.point_data["density"], rho)
    assert mesh.cells[0].type == "vertex" and len(mesh.cells[0].data) == 30


def test_series_and_errors(tmp_path):
    r = np.random.default_rng(0).random((3, 10))
    files = write_series(str(tmp_path / "out"), [0.0, 1e-5, 2e-5], r, r, pressure=r)
    assert len(files) == 4 and files[-1].endswith(".pvd")
    assert 'timestep="1.000000000e-05"' in open(files[-1]).read()
    with pytest.raises(ValueError, match="rows"):
        write_particles(str(tmp_path / "bad"), r[0], r[0], density=np.ones(3))
