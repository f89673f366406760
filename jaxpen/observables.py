"""The measurable quantities of a penetration test, as objects: one registry
(:data:`OBSERVABLES`) read by the commands, the calibration's CSV reader, every calibration
model and the report.

An :class:`Observable` knows its name (the CSV ``quantity`` and the JSON key), its SI unit and
the unit it is shown in, how it is read from a :class:`jaxpen.Result` (a traceable function:
``jit``, ``vmap`` and ``jvp`` see through it) and how to tell an implausible measured value
(a wrong unit, a typo) before a fit starts.  A newcomer adding an observable writes one entry
here; the CSV reader, the MPM calibration model, ``jaxpen simulate`` / ``sweep`` and the report
pick it up.  (A surrogate model that has no closed form for it says so per row.)

The module imports no JAX (the commands read the names and units before they start JAX); the
reads import :mod:`jaxpen.signals` when first called.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

__all__ = ["Observable", "OBSERVABLES", "read_all", "dynamic_force_scale"]

#: ``½ ρ0 V² π R²`` with the paper's sand density: the scale of a plausible force, N.
_CHECK_RHO0 = 1760.0
#: a measured value outside ``[lo, hi]`` of its scale is almost certainly a unit slip or a typo
PLAUSIBLE_RATIO = (0.02, 200.0)


def dynamic_force_scale(velocity: float, radius: float) -> float:
    """``½ ρ0 V² π R²`` (N) with ``ρ0`` of the paper's sand: the scale of a penetration
    force at ``velocity`` (m/s) on a nose of ``radius`` (m)."""
    return 0.5 * _CHECK_RHO0 * velocity**2 * math.pi * radius**2


def _signal(name):
    """``read(result, width)`` of the :mod:`jaxpen.signals` function ``name``."""
    def read(result, width):
        from . import signals
        return getattr(signals, name)(result, width=width)
    return read


def _force_plausibility(name):
    def check(value: float, velocity: float, radius: float) -> str | None:
        lo, hi = PLAUSIBLE_RATIO
        q = dynamic_force_scale(velocity, radius)
        ratio = value / q
        if lo <= ratio <= hi:
            return None
        for unit, factor in (("kN", 1e3), ("MN", 1e6)):
            if lo <= ratio * factor <= hi:
                return (f"{name} {value:g} N at {velocity:g} m/s looks like it is in {unit} "
                        f"(expected ~{q:.3g} N scale for R = {radius:g} m); give forces in N")
        return (f"{name} {value:g} N is implausible at {velocity:g} m/s for R = {radius:g} m "
                f"(expected {lo * q:.3g}..{hi * q:.3g} N); check the unit and the radius")
    return check


def _coefficient_plausibility(name):
    def check(value: float, velocity: float, radius: float) -> str | None:
        lo, hi = PLAUSIBLE_RATIO
        if lo <= value <= hi:
            return None
        return (f"{name} {value:g} is implausible (expected {lo:g}..{hi:g}); is it a percentage "
                "or a force?")
    return check


@dataclasses.dataclass(frozen=True)
class Observable:
    """One measurable quantity.

    Attributes:
        name: the key in CSV files (``quantity`` column) and JSON records.
        unit: its SI unit (``"N"``, ``"1"`` for dimensionless).
        display_unit, display_scale: how tables and plots show it (value × scale).
        description: one line for help texts and reports.
        read: ``read(result, width) -> scalar``: the value from a :class:`jaxpen.Result`,
            ``width`` the Gaussian filter width in s (traceable).
        plausibility: ``check(value, velocity, radius) -> None | str``: why a measured
            value (SI) is implausible for a test at ``velocity`` (m/s) on a nose of ``radius``
            (m), or ``None``.
    """

    name: str
    unit: str
    display_unit: str
    display_scale: float
    description: str
    read: Callable
    plausibility: Callable

    def problem(self, value: float, velocity: float, radius: float) -> str | None:
        """:attr:`plausibility` of a measured value, after the sign every quantity shares."""
        if not value > 0:
            return f"{self.name} {value:g} must be > 0 (resistance is positive)"
        return self.plausibility(value, velocity, radius)


OBSERVABLES: dict[str, Observable] = {o.name: o for o in (
    Observable("peak_force", "N", "kN", 1e-3,
               "the first-impact peak of the Gaussian-filtered force",
               _signal("peak_force"),
               _force_plausibility("peak_force")),
    Observable("quasi_steady_force", "N", "kN", 1e-3,
               "the filtered force averaged over tip depths L + D to L + 2D",
               _signal("quasi_steady_force"),
               _force_plausibility("quasi_steady_force")),
    Observable("drag_coefficient", "1", "–", 1.0,
               "the quasi-steady drag coefficient F / (½ ρ0 V² π r²)",
               _signal("quasi_steady_drag_coefficient"),
               _coefficient_plausibility("drag_coefficient")),
)}


def read_all(result, width: float | None = None) -> dict:
    """Every registered observable of ``result`` (a ``Result``, batched or not: the reads
    broadcast like :mod:`jaxpen.signals`), ``{name: value}`` in SI units; ``width`` in s
    (default :data:`jaxpen.signals.DEFAULT_FILTER_WIDTH`)."""
    from . import signals
    width = signals.DEFAULT_FILTER_WIDTH if width is None else width
    return {name: o.read(result, width) for name, o in OBSERVABLES.items()}
