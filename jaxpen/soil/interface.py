"""The interface every soil model implements (:class:`AbstractSoil`), and the parts all soil
models share: the Jaumann deviator update with radial return, and the soil-model registry.

A soil model is an equinox Module whose fields are its constants (JAX arrays: a pytree that
``jit``, ``vmap`` and ``grad`` see through, so new values never recompile) and whose methods are
its constitutive law.  Every solver of the project talks to the soil through these methods only:

* the MPM step (:mod:`jaxpen.mpm.step`) and the 1D column (:mod:`jaxpen.reference.column`) call
  :meth:`~AbstractSoil.initial_history` once and then, per step and material point,
  :meth:`~AbstractSoil.compress` (pressure on the current branch and the new history) and
  :meth:`~AbstractSoil.deviator_update`;
* the exact piston shock and the wave-speed bound that sizes every explicit time step
  (:mod:`jaxpen.reference.analytic`) use :meth:`~AbstractSoil.loading_curve`,
  :meth:`~AbstractSoil.relief_slope`, :meth:`~AbstractSoil.yield_shear_stress` and
  :meth:`~AbstractSoil.density_limit`;
* the calibration (:mod:`calibrate.fit`) fits the fields named in
  :attr:`~AbstractSoil.fit_transforms`.

A newcomer adding a soil model writes one module (in ``jaxpen/soil/``) with one final subclass and registers it in
:data:`SOIL_MODELS` (for the commands' ``--soil FILE.json``); nothing else changes.
Implementations: :class:`jaxpen.SandParams` (Grigoryan's sand, the default) and
:class:`jaxpen.TabulatedSoil` (a tabulated loading curve with Drucker–Prager strength).

Conventions: SI units; pressure ``p > 0`` in compression; deviators along a trailing axis of
length 4, ``(s_rr, s_zz, s_thth, s_rz)`` with ``s_thth = -(s_rr + s_zz)``.
"""

import abc
import dataclasses
import json
import os
from typing import Any, ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PyTree

from .._util import is_traced

__all__ = ["AbstractSoil", "SOIL_MODELS", "batch_problems", "constant_names", "register_soil",
           "soil_from_dict",
           "load_soil", "second_invariant", "radial_return", "jaumann_update"]


def second_invariant(s: ArrayLike) -> Array:
    """``J2 = ½ s:s`` of deviators with trailing axis ``(s_rr, s_zz, s_thth, s_rz)``, Pa²."""
    s = jnp.asarray(s)
    return 0.5 * (s[..., 0] ** 2 + s[..., 1] ** 2 + s[..., 2] ** 2 + 2.0 * s[..., 3] ** 2)


def radial_return(s: ArrayLike, limit: ArrayLike) -> Array:
    """Scale the deviator ``s`` (Pa, shape ``(..., 4)``) back onto ``sqrt(J2) = limit`` (Pa,
    shape ``(...)``) where it lies outside; unchanged elsewhere.  Safe ``where`` forms keep the
    gradient finite at ``s = 0`` and at ``limit = 0``."""
    s = jnp.asarray(s)
    j2 = second_invariant(s)
    over = j2 > limit**2
    scale = jnp.where(over, limit / jnp.sqrt(jnp.where(over, j2, 1.0)), 1.0)
    return s * scale[..., None]


def jaumann_update(s: ArrayLike, velocity_gradient: ArrayLike, hoop_rate: ArrayLike,
                   dt: ArrayLike, shear_modulus: ArrayLike) -> Array:
    """One explicit step of the Jaumann deviator equation, elastic trial only.

    ``s <- R s R^T + 2 G dt (D - tr(D)/3 I)`` with ``R = exp(W dt)`` the exact rotation of the
    in-plane spin ``W_rz = ½(dv_r/dz - dv_z/dr)`` (the paper's first-order ``s + dt (W s - s W)``
    integrated exactly, so a rigid spin leaves ``J2`` and the trace unchanged to round-off).

    Args:
        s: deviator ``(..., 4)``, Pa.
        velocity_gradient: ``(..., 2, 2)``, ``L[i, j] = dv_i/dx_j`` with (r, z) ordering, 1/s.
        hoop_rate: ``D_thth = v_r / r``, shape ``(...)``, 1/s.
        dt: time step, s.
        shear_modulus: ``G``, Pa.
    """
    s = jnp.asarray(s)
    L = jnp.asarray(velocity_gradient)
    d_rr, d_zz = L[..., 0, 0], L[..., 1, 1]
    d_tt = jnp.asarray(hoop_rate)
    d_rz = 0.5 * (L[..., 0, 1] + L[..., 1, 0])
    spin = 0.5 * (L[..., 0, 1] - L[..., 1, 0])
    mean = (d_rr + d_zz + d_tt) / 3.0

    theta = spin * dt
    c, sn = jnp.cos(theta), jnp.sin(theta)
    s_rr, s_zz, s_tt, s_rz = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    # R s R^T with R = [[c, sn], [-sn, c]]
    r_rr = c * c * s_rr + 2 * c * sn * s_rz + sn * sn * s_zz
    r_zz = sn * sn * s_rr - 2 * c * sn * s_rz + c * c * s_zz
    r_rz = c * sn * (s_zz - s_rr) + (c * c - sn * sn) * s_rz

    two_g_dt = 2.0 * shear_modulus * dt
    return jnp.stack([
        r_rr + two_g_dt * (d_rr - mean),
        r_zz + two_g_dt * (d_zz - mean),
        s_tt + two_g_dt * (d_tt - mean),
        r_rz + two_g_dt * d_rz,
    ], axis=-1)


class AbstractSoil(eqx.Module):
    """A soil model: its constants (fields, SI units) and its constitutive law (methods).

    Every implementation has an initial density ``rho0`` (kg/m³) and a shear modulus ``G``
    (Pa); the rest is its own.  Subclasses are final (equinox's abstract/final pattern) and
    implement the abstract methods below and :meth:`problems`; validation at construction
    (:meth:`check`), :meth:`deviator_update`, :meth:`check_density` and :meth:`replace` come
    with the interface.

    Class attributes:
        fit_transforms: ``{field: ("log", x_ref) | ("logit", lo, hi)}``: the constants a
            calibration may fit and the space it fits them in (log for positive constants,
            logit between bounds).
        default_free: the constants a calibration fits when none are named.
        model_name: the key of the model in :data:`SOIL_MODELS` and in ``--soil`` files.
        units: ``{field: SI unit}`` of the dimensional constants (the others are
            dimensionless), for tables and JSON.
    """

    rho0: eqx.AbstractVar[Float[Array, ""]]
    G: eqx.AbstractVar[Float[Array, ""]]

    fit_transforms: ClassVar[dict[str, tuple]] = {}
    default_free: ClassVar[tuple[str, ...]] = ()
    model_name: ClassVar[str] = ""
    units: ClassVar[dict[str, str]] = {}

    # --- the constitutive law ------------------------------------------------------------
    @abc.abstractmethod
    def loading_curve(self, rho: ArrayLike) -> tuple[Array, Array]:
        """Pressure on the virgin loading curve and its slope: ``(p, dp/drho)`` in (Pa,
        m²/s²), the shape of ``rho`` (kg/m³); ``p = 0`` for ``rho <= rho0``."""

    @abc.abstractmethod
    def initial_history(self, rho: Array) -> PyTree[Array]:
        """The per-point history variables of the stress-free soil at density ``rho`` (kg/m³,
        shape ``(N,)``): a pytree of arrays with leading axis N."""

    @abc.abstractmethod
    def compress(self, rho: Array, history: PyTree[Array]) -> tuple[Array, Array, PyTree]:
        """Pressure at the new density ``rho`` (kg/m³) given the old ``history``:
        ``(p, dp/drho, new_history)`` in (Pa, m²/s², pytree).  The slope is that of the
        current branch (loading or relief) and sizes the artificial viscosity and the CFL."""

    @abc.abstractmethod
    def relief_slope(self, rho_max: ArrayLike) -> Array:
        """``dp/drho`` (m²/s²) of the relief branch just after unloading starts at
        ``rho_max`` (kg/m³): the stiffest bulk response behind a shock, which sizes the time
        step (:func:`jaxpen.analytic.max_wave_speed`)."""

    @abc.abstractmethod
    def yield_shear_stress(self, p: ArrayLike) -> Array:
        """The strength: the largest ``sqrt(J2)`` (Pa) at pressure ``p`` (Pa); 0 in tension.
        Written so that its gradient is finite at ``p = 0``."""

    @abc.abstractmethod
    def density_limit(self) -> Array:
        """The largest density (kg/m³) the loading curve is meant for: the top of the bracket
        of every shock solve; a concrete state past it is refused (:meth:`check_density`)."""

    # --- shared by every model -----------------------------------------------------------
    def __check_init__(self):
        # Runs for every implementation (equinox calls each class's __check_init__): concrete
        # constants are validated at construction; traced ones (inside jit/vmap) are not.
        self.check()

    def check(self) -> None:
        """Raise ``ValueError`` naming every :meth:`problems` of the constants (with the fix)."""
        problems = self.problems()
        if problems:
            raise ValueError(f"invalid {type(self).__name__}: " + "; ".join(problems))

    def deviator_update(self, s: ArrayLike, velocity_gradient: ArrayLike,
                        hoop_rate: ArrayLike, dt: ArrayLike,
                        p: ArrayLike | None = None) -> Array:
        """Jaumann step with shear modulus ``G`` (:func:`jaumann_update`), then the radial
        return onto :meth:`yield_shear_stress` at ``p`` (Pa; ``None``: elastic trial only).
        Shapes: ``s (..., 4)`` Pa, ``velocity_gradient (..., 2, 2)`` 1/s, ``hoop_rate (...)``
        1/s, ``dt`` s."""
        trial = jaumann_update(s, velocity_gradient, hoop_rate, dt, self.G)
        if p is None:
            return trial
        return radial_return(trial, self.yield_shear_stress(p))

    def fit_transform(self, name: str) -> tuple:
        """The fitting space of constant ``name`` (:attr:`fit_transforms`; a model may narrow
        it from its other constants)."""
        return self.fit_transforms[name]

    def problems(self) -> list[str]:
        """Every constraint the concrete constants violate, one line each with the fix
        (empty: usable).  Traced constants are not checked."""
        return []

    def density_limit_hint(self) -> str:
        """What a user can change when a state passes :meth:`density_limit`."""
        return "lower the impact velocity"

    def check_density(self, rho) -> None:
        """Raise ``ValueError`` if a concrete density (kg/m³) lies past :meth:`density_limit`;
        nothing under ``jit``."""
        if is_traced(rho, self):
            return
        rho_np = np.asarray(rho)
        lim = float(self.density_limit())
        if rho_np.size and np.nanmax(rho_np) > lim:
            raise ValueError(f"density {np.nanmax(rho_np):.1f} kg/m^3 is past the limit of "
                             f"{type(self).__name__} ({lim:.1f} kg/m^3): "
                             f"{self.density_limit_hint()}")

    def replace(self, **changes) -> "AbstractSoil":
        """A copy with some constants changed, e.g. ``soil.replace(G=0.0)`` (validated)."""
        unknown = sorted(set(changes) - set(constant_names(self)))
        if unknown:
            raise ValueError(f"{type(self).__name__} has no constant {', '.join(unknown)}; "
                             f"its constants are {', '.join(constant_names(self))}")
        values = {f: getattr(self, f) for f in constant_names(self)}
        values.update(changes)
        return type(self)(**values)

    def to_dict(self) -> dict:
        """The constants as plain numbers (lists for tables), with ``"model"``: the form
        :func:`soil_from_dict` and the ``--soil FILE.json`` option read."""
        out: dict[str, Any] = {"model": self.model_name}
        for name in constant_names(self):
            value = np.asarray(getattr(self, name), dtype=float)
            out[name] = value.tolist() if value.ndim else float(value)
        return out


def batch_problems(soil, member_problems, tables: tuple[str, ...] = ()) -> list[str]:
    """The problems of ``soil``'s concrete constants, batch member by batch member.

    A batch is constants with leading axes (for ``vmap``): each member is checked on its own by
    ``member_problems({name: value}) -> list[str]``, where a scalar constant is a Python float
    and a field named in ``tables`` a 1-D array.  Returns the first failing member's lines,
    prefixed with its index in a batch; ``[]`` for usable or traced constants.
    """
    leaves = {f: getattr(soil, f) for f in constant_names(soil)}
    if is_traced(leaves):
        return []
    core = {f: 1 if f in tables else 0 for f in leaves}
    try:
        v = {f: np.asarray(x, dtype=float) for f, x in leaves.items()}
        batch = np.broadcast_shapes(*(x.shape[:x.ndim - core[f]] for f, x in v.items()))
    except (TypeError, ValueError) as err:
        return [f"the constants must be numbers (or arrays of one batch shape): {err}"]
    for idx in np.ndindex(*batch):
        member = {}
        for f, x in v.items():
            value = np.broadcast_to(x, batch + x.shape[x.ndim - core[f]:])[idx]
            member[f] = value if core[f] else float(value)
        out = member_problems(member)
        if out:
            return [f"batch member {idx}: {m}" for m in out] if batch else out
    return []


def constant_names(soil) -> tuple[str, ...]:
    """The names of a soil model's constants (its dataclass fields, class attributes
    excluded), for an instance or a class."""
    return tuple(f.name for f in dataclasses.fields(soil))


#: ``model name -> soil class``, filled by the implementations' modules (see
#: :func:`register_soil`); read by :func:`soil_from_dict` and the commands' ``--soil``.
SOIL_MODELS: dict[str, type] = {}


def register_soil(cls):
    """Class decorator: add a final :class:`AbstractSoil` subclass to :data:`SOIL_MODELS`."""
    if not cls.model_name:
        raise TypeError(f"{cls.__name__} needs a model_name to be registered")
    SOIL_MODELS[cls.model_name] = cls
    return cls


def soil_from_dict(spec: dict) -> AbstractSoil:
    """A soil model from ``{"model": name, constant: value, ...}`` (unnamed constants take the
    model's defaults); ``ValueError`` naming the model or constant that is wrong."""
    if not isinstance(spec, dict):
        raise ValueError(f"a soil description must be a JSON object, got {type(spec).__name__}")
    spec = dict(spec)
    name = spec.pop("model", "grigoryan")
    cls = SOIL_MODELS.get(name)
    if cls is None:
        raise ValueError(f'unknown soil model "{name}": choose from {", ".join(SOIL_MODELS)}')
    unknown = sorted(set(spec) - set(constant_names(cls)))
    if unknown:
        raise ValueError(f'soil model "{name}" has no constant {", ".join(unknown)}; its '
                         f'constants are {", ".join(constant_names(cls))}')
    try:
        return cls(**spec)
    except (TypeError, ValueError) as err:
        raise ValueError(f'soil model "{name}": {err}') from None


def load_soil(path: str | os.PathLike) -> AbstractSoil:
    """:func:`soil_from_dict` of a JSON file; ``ValueError`` for a missing or unreadable one."""
    try:
        with open(path) as f:
            spec = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"soil file {path} does not exist") from None
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"soil file {path} is not readable JSON: {err}") from None
    return soil_from_dict(spec)

