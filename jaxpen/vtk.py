"""Particle snapshots as VTK files that ParaView opens (written with meshio).

Material points of the axisymmetric run live in the (r, z) half-plane; they are written as
3D points ``(x, y, z) = (r, 0, -z)`` — the depth axis flipped so that "up" in ParaView is up in
the experiment — with one VTK vertex cell per point and point data (density, pressure, ...).
"""

from __future__ import annotations

import os

import meshio
import numpy as np

__all__ = ["write_particles", "write_series"]


def write_particles(path: str, r, z, **point_data) -> str:
    """Write one snapshot to ``path`` (``.vtu``).

    Args:
        path: output file name; ``.vtu`` is appended when missing.
        r, z: particle coordinates, m, shape ``(n,)``.
        **point_data: per-particle arrays of shape ``(n,)`` or ``(n, k)`` (e.g. ``density``
            kg/m³, ``pressure`` Pa, ``velocity`` m/s).

    Returns:
        The path written.
    """
    r = np.asarray(r, dtype=float).ravel()
    z = np.asarray(z, dtype=float).ravel()
    if r.shape != z.shape:
        raise ValueError(f"r and z must have one shape, got {r.shape} and {z.shape}")
    if not path.endswith(".vtu"):
        path += ".vtu"
    points = np.stack([r, np.zeros_like(r), -z], axis=1)
    cells = [("vertex", np.arange(r.size, dtype=np.int64).reshape(-1, 1))]
    data = {}
    for name, values in point_data.items():
        values = np.asarray(values, dtype=float)
        if values.shape[0] != r.size:
            raise ValueError(f"point data {name!r} has {values.shape[0]} rows for {r.size} points")
        data[name] = values
    meshio.write(path, meshio.Mesh(points, cells, point_data=data))
    return path


def write_series(directory: str, times, r, z, **point_data) -> list[str]:
    """Write snapshots ``k`` (leading axis) as ``directory/particles_000k.vtu`` plus a ParaView
    ``.pvd`` collection with their times (s); returns the files written."""
    os.makedirs(directory, exist_ok=True)
    times = np.asarray(times, dtype=float).ravel()
    files = []
    for k, t in enumerate(times):
        files.append(write_particles(os.path.join(directory, f"particles_{k:04d}.vtu"), r[k], z[k],
                                     **{n: v[k] for n, v in point_data.items()}))
    entries = "\n".join(
        f'    <DataSet timestep="{t:.9e}" file="{os.path.basename(f)}"/>' for t, f in zip(times, files))
    pvd = os.path.join(directory, "particles.pvd")
    with open(pvd, "w") as fh:
        fh.write('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                 f"  <Collection>\n{entries}\n  </Collection>\n</VTKFile>\n")
    return files + [pvd]
