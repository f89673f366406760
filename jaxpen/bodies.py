"""Noses of bodies of revolution, as signed distance functions in the body frame.

Body frame (docs/design.md, "Conventions"): ``r >= 0`` the distance from the axis, ``zeta = z - z_tip`` with ``z``
pointing into the soil.  The tip is the body's largest ``z``, so body material lies at
``zeta <= 0``; ``x = -zeta`` is the axial distance behind the tip.  Every nose continues as a
semi-infinite cylinder of radius ``radius`` behind its head.

All lengths are in metres.  A nose is static configuration (its numbers are Python floats, so
it is hashable and a new nose recompiles); the functions of ``(r, zeta)`` broadcast over arrays
and are differentiable in ``r`` and ``zeta`` (the body position is traced in free flight).
"""

from __future__ import annotations

import abc
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import safe_sqrt as _safe_sqrt

__all__ = ["AbstractNose", "FlatNose", "Hemisphere", "Cone", "Ogive", "Profile", "rounded_flat_nose"]

# The cylinder behind the head is a segment this many radii long (a stand-in for infinity).
_TAIL_RADII = 1.0e3


def _floating(x):
    """``x`` as a JAX array of its own floating dtype (float32 stays float32; a Python number
    or an integer array takes the default float)."""
    return jnp.asarray(x, dtype=jnp.result_type(x, float))


def _polyline_sdf_normal(r, zeta, pts_r, pts_z, inside):
    """Signed distance to a polyline generatrix and the outward unit normal.

    Args:
        r, zeta: query points (broadcast together), m.
        pts_r, pts_z: vertices of the generatrix from the tip backwards (numpy, shape (K+1,)).
        inside: boolean array, True where the point is body material.

    Returns:
        ``(phi, n_r, n_z)``: negative inside; the normal is ``±(p - c)/|p - c|`` (c the closest
        point), or the closest segment's own normal when the point lies on the surface.
    """
    ar, az = pts_r[:-1], pts_z[:-1]
    er, ez = pts_r[1:] - ar, pts_z[1:] - az
    len2 = er**2 + ez**2
    seg_len = np.sqrt(len2)
    # Outward normal of a segment walked from the tip backwards: rotate its direction by -90°.
    snr, snz = -ez / seg_len, er / seg_len
    # The geometry is NumPy float64: bring it to the queries' dtype (float32 stays float32).
    dtype = jnp.result_type(r, zeta)
    ar, az, er, ez, len2, snr, snz = (jnp.asarray(a, dtype) for a in (ar, az, er, ez, len2,
                                                                     snr, snz))
    pr, pz = r[..., None], zeta[..., None]
    t = jnp.clip(((pr - ar) * er + (pz - az) * ez) / len2, 0.0, 1.0)
    dr, dz = pr - (ar + t * er), pz - (az + t * ez)
    d2 = dr**2 + dz**2
    k = jnp.argmin(d2, axis=-1)[..., None]
    pick = lambda a: jnp.take_along_axis(a, k, axis=-1)[..., 0]  # noqa: E731
    d2k, drk, dzk = pick(d2), pick(dr), pick(dz)
    nr_seg = jnp.take(jnp.asarray(snr), k[..., 0])
    nz_seg = jnp.take(jnp.asarray(snz), k[..., 0])
    dist = _safe_sqrt(d2k)
    sign = jnp.where(inside, -1.0, 1.0)
    tiny = 1e-9 * float(np.max(seg_len[:-1])) if len(seg_len) > 1 else 1e-12
    off = dist > tiny
    inv = jnp.where(off, 1.0 / jnp.where(off, dist, 1.0), 0.0)
    n_r = jnp.where(off, sign * drk * inv, nr_seg)
    n_z = jnp.where(off, sign * dzk * inv, nz_seg)
    return sign * dist, n_r, n_z


# One compiled program per nose and shape: called eagerly (or under an unjitted grad or vmap)
# op by op, the distance would dispatch and compile each of its operations.
@functools.partial(jax.jit, static_argnums=0)
def _sdf_and_normal(nose, r, zeta):
    return nose._sdf_and_normal(r, zeta)


class AbstractNose(eqx.Module):
    """A nose shape: the head of a semi-infinite cylinder of radius ``radius``.

    Subclasses are final and provide ``radius``, ``length``, ``radius_at`` and
    ``_sdf_and_normal`` (what :meth:`sdf_and_normal` returns, traced; it runs as one compiled
    program per nose and shape, not an eager dispatch per operation).
    """

    radius: eqx.AbstractVar[float]

    @property
    @abc.abstractmethod
    def length(self) -> float:
        """Axial length from the tip to where the cross-section reaches ``radius``, m."""

    @abc.abstractmethod
    def radius_at(self, x):
        """Cross-section radius (m) at axial distance ``x >= 0`` (m) behind the tip."""

    def sdf_and_normal(self, r, zeta):
        """``(phi, n_r, n_z)``: signed distance (m, negative inside) and outward unit normal."""
        r, zeta = jnp.broadcast_arrays(_floating(r), _floating(zeta))
        return _sdf_and_normal(self, r, zeta)

    @abc.abstractmethod
    def _sdf_and_normal(self, r, zeta):
        """:meth:`sdf_and_normal` for broadcast floating arrays ``r``, ``zeta``, m."""

    def sdf(self, r, zeta):
        """Signed distance (m) from ``(r, zeta)`` to the body surface, negative inside."""
        return self.sdf_and_normal(jnp.asarray(r), jnp.asarray(zeta))[0]

    def normal(self, r, zeta):
        """Outward unit normal ``(n_r, n_z)`` of the nearest surface point (stacked last axis)."""
        _, nr, nz = self.sdf_and_normal(jnp.asarray(r), jnp.asarray(zeta))
        return jnp.stack([nr, nz], axis=-1)

    def _inside(self, r, zeta):
        return (zeta <= 0) & (r <= self.radius_at(jnp.maximum(-zeta, 0.0)))

    # -- arc length along the generatrix (contact-pressure profiles) ---------------------------

    @property
    def head_arc_length(self) -> float:
        """Arc length of the generatrix from the tip to the end of the head (where the
        cylinder begins), m (static)."""
        raise NotImplementedError(f"{type(self).__name__} has no arc length along its surface")

    def arc_length(self, r_surface, zeta_surface):
        """Arc length (m) along the generatrix from the tip (on the axis) to the surface point
        ``(r_surface, zeta_surface)`` (body frame), continued along the cylinder behind the
        head.  Traced; points off the surface are taken at their nearest generatrix point."""
        raise NotImplementedError(f"{type(self).__name__} has no arc length along its surface")

    def generatrix_radius(self, s):
        """Radius (m) of the surface point at arc length ``s`` (m) from the tip (numpy,
        static; the cylinder, radius ``radius``, beyond ``head_arc_length``)."""
        raise NotImplementedError(f"{type(self).__name__} has no arc length along its surface")


class _PolylineNose(AbstractNose):
    """A nose whose generatrix is a polyline (exact for flat and conical noses)."""

    def _vertices(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _sdf_and_normal(self, r, zeta):
        pr, pz = self._vertices()
        pr = np.append(pr, self.radius)
        pz = np.append(pz, -(self.length + _TAIL_RADII * self.radius))
        return _polyline_sdf_normal(r, zeta, pr, pz, self._inside(r, zeta))

    def _generatrix(self):
        pr, pz = self._vertices()
        pr = np.append(np.asarray(pr, dtype=float), self.radius)
        pz = np.append(np.asarray(pz, dtype=float), -(self.length + _TAIL_RADII * self.radius))
        seg = np.hypot(np.diff(pr), np.diff(pz))
        return pr, pz, np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def head_arc_length(self) -> float:
        return float(self._generatrix()[2][-2])

    def arc_length(self, r_surface, zeta_surface):
        r, zeta = jnp.broadcast_arrays(_floating(r_surface),
                                       _floating(zeta_surface))
        pts_r, pts_z, cum = self._generatrix()
        ar, az = pts_r[:-1], pts_z[:-1]
        er, ez = pts_r[1:] - ar, pts_z[1:] - az
        len2 = er**2 + ez**2
        pr, pz = r[..., None], zeta[..., None]
        t = jnp.clip(((pr - ar) * er + (pz - az) * ez) / len2, 0.0, 1.0)
        d2 = (pr - (ar + t * er)) ** 2 + (pz - (az + t * ez)) ** 2
        k = jnp.argmin(d2, axis=-1)
        tk = jnp.take_along_axis(t, k[..., None], axis=-1)[..., 0]
        return jnp.take(jnp.asarray(cum[:-1]), k) + tk * jnp.take(jnp.asarray(np.sqrt(len2)), k)

    def generatrix_radius(self, s):
        pts_r, _, cum = self._generatrix()
        return np.interp(np.asarray(s, dtype=float), cum, pts_r)


def _positive(name, value):
    value = float(value)
    if not value > 0:
        raise ValueError(f"{name} must be > 0 (got {value:g})")
    return value


class FlatNose(_PolylineNose):
    """Flat-ended cylinder (the source paper's 20 mm rod is ``FlatNose(0.01)``)."""

    radius: float

    def __init__(self, radius: float):
        self.radius = _positive("radius", radius)

    @property
    def length(self) -> float:
        return 0.0

    def radius_at(self, x):
        return jnp.full_like(_floating(x), self.radius)

    def _vertices(self):
        return np.array([0.0, self.radius]), np.array([0.0, 0.0])


class Hemisphere(AbstractNose):
    """Hemispherical nose of radius ``radius`` on a cylinder of the same radius (exact SDF)."""

    radius: float

    def __init__(self, radius: float):
        self.radius = _positive("radius", radius)

    @property
    def length(self) -> float:
        return self.radius

    def radius_at(self, x):
        x = jnp.clip(_floating(x), 0.0, self.radius)
        return _safe_sqrt(x * (2 * self.radius - x))

    def _sdf_and_normal(self, r, zeta):
        R = self.radius
        head = zeta > -R
        dzc = zeta + R
        d = _safe_sqrt(r**2 + dzc**2)
        off = d > 1e-12 * R
        inv = jnp.where(off, 1.0 / jnp.where(off, d, 1.0), 0.0)
        phi = jnp.where(head, d - R, r - R)
        n_r = jnp.where(head, jnp.where(off, r * inv, 0.0), 1.0)
        n_z = jnp.where(head, jnp.where(off, dzc * inv, 1.0), 0.0)
        return phi, n_r, n_z

    @property
    def head_arc_length(self) -> float:
        return 0.5 * math.pi * self.radius

    def arc_length(self, r_surface, zeta_surface):
        R = self.radius
        r, zeta = jnp.broadcast_arrays(_floating(r_surface),
                                       _floating(zeta_surface))
        head = zeta > -R
        return jnp.where(head, R * jnp.arctan2(jnp.maximum(r, 0.0), zeta + R),
                         0.5 * math.pi * R - (zeta + R))

    def generatrix_radius(self, s):
        R = self.radius
        s = np.asarray(s, dtype=float)
        return np.where(s < 0.5 * math.pi * R, R * np.sin(np.clip(s, 0.0, None) / R), R)


class Cone(_PolylineNose):
    """Conical nose of half-angle ``half_angle_deg`` (the paper's aperture 2β = 60° is 30°)."""

    radius: float
    half_angle_deg: float

    def __init__(self, radius: float, half_angle_deg: float):
        self.radius = _positive("radius", radius)
        half_angle_deg = float(half_angle_deg)
        if not 0 < half_angle_deg < 90:
            raise ValueError(f"half_angle_deg must lie in (0, 90) (got {half_angle_deg:g}); "
                             "a 60° aperture is half_angle_deg=30")
        self.half_angle_deg = half_angle_deg

    @property
    def length(self) -> float:
        return self.radius / math.tan(math.radians(self.half_angle_deg))

    def radius_at(self, x):
        x = _floating(x)
        return jnp.clip(x * math.tan(math.radians(self.half_angle_deg)), 0.0, self.radius)

    def _vertices(self):
        return np.array([0.0, self.radius]), np.array([0.0, -self.length])


class Ogive(_PolylineNose):
    """Tangent ogive with caliber-radius-head ``caliber_radius_head`` (arc radius
    ``s = CRH · 2R``); the SDF uses a 64-segment polyline of the arc."""

    radius: float
    caliber_radius_head: float

    def __init__(self, radius: float, caliber_radius_head: float):
        self.radius = _positive("radius", radius)
        crh = float(caliber_radius_head)
        if not crh >= 0.5:
            raise ValueError(f"caliber_radius_head must be >= 0.5 (got {crh:g}); "
                             "0.5 is a hemisphere")
        self.caliber_radius_head = crh

    @property
    def _arc(self):
        return 2.0 * self.caliber_radius_head * self.radius

    @property
    def length(self) -> float:
        s, R = self._arc, self.radius
        return math.sqrt(s**2 - (s - R) ** 2)

    def radius_at(self, x):
        s, R, L = self._arc, self.radius, self.length
        x = jnp.clip(_floating(x), 0.0, L)
        return jnp.clip(_safe_sqrt(s**2 - (L - x) ** 2) - (s - R), 0.0, R)

    def _vertices(self):
        s, R, L = self._arc, self.radius, self.length
        x = L * (1.0 - np.cos(np.linspace(0.0, np.pi / 2, 65)))  # denser near the tip
        r = np.clip(np.sqrt(np.maximum(s**2 - (L - x) ** 2, 0.0)) - (s - R), 0.0, R)
        r[0], r[-1] = 0.0, R
        return r, -x


class Profile(_PolylineNose):
    """Any nose from a tabulated generatrix.

    Args:
        z: axial distances behind the tip, m, increasing from 0 (shape (K,)).
        r: cross-section radii there, m, non-decreasing; ``r[-1]`` is the body radius.  A first
            radius above 0 means a flat face of that radius at the tip.
    """

    z: tuple[float, ...]
    r: tuple[float, ...]

    def __init__(self, z, r):
        z = tuple(float(v) for v in np.ravel(z))
        r = tuple(float(v) for v in np.ravel(r))
        if len(z) != len(r) or len(z) < 2:
            raise ValueError("Profile needs z and r of the same length >= 2")
        if z[0] != 0.0 or np.any(np.diff(z) <= 0):
            raise ValueError("Profile z must start at 0 (the tip) and increase strictly")
        if r[0] < 0 or np.any(np.diff(r) < 0) or not r[-1] > 0:
            raise ValueError("Profile r must be >= 0, non-decreasing, and end above 0")
        self.z, self.r = z, r

    @property
    def radius(self) -> float:
        return self.r[-1]

    @property
    def length(self) -> float:
        return self.z[-1]

    def radius_at(self, x):
        return jnp.interp(_floating(x), np.asarray(self.z), np.asarray(self.r))

    def _vertices(self):
        zs, rs = np.asarray(self.z), np.asarray(self.r)
        if rs[0] > 0:
            zs, rs = np.insert(zs, 0, 0.0), np.insert(rs, 0, 0.0)
        return rs, -zs


def rounded_flat_nose(radius: float, fillet: float, segments: int = 8) -> "AbstractNose":
    """A flat-ended cylinder whose edge is rounded by a quarter circle of radius ``fillet`` (m),
    as a :class:`Profile` of ``segments`` chords; ``fillet = 0`` gives the sharp
    :class:`FlatNose`.

    A resolution-tied fillet (a fraction of a cell) regularises the corner at the grid scale and
    vanishes with it, so the limit is the sharp nose (``calibrate.MPMModel`` uses half a cell).
    """
    radius = _positive("radius", radius)
    if not 0.0 <= fillet < radius:
        raise ValueError(f"fillet = {fillet!r} m must lie in [0, radius = {radius!r} m)")
    if fillet == 0.0:
        return FlatNose(radius)
    th = np.linspace(0.0, np.pi / 2, int(segments) + 1)[1:]
    z = np.concatenate([[0.0], fillet * (1 - np.cos(th))])
    r = np.concatenate([[radius - fillet], radius - fillet + fillet * np.sin(th)])
    return Profile(z, r)
