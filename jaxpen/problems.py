"""Presets for the source paper's experiments; each returns a :class:`~jaxpen.SimConfig`.

Any ``SimConfig`` field can be overridden by keyword (``cells_per_radius=8``,
``duration=100e-6``, ...).  Geometry scales with the nose radius R (the paper's rod: R = 10 mm):

* container radius 4R, slip side wall; soil depth 12R, slip bottom; headroom 2R;
* 150 µs of penetration, outputs every 1 µs.

At 276 m/s the compression wave (≈ 1.2 km/s) returns from the bottom after ≈ 200 µs, after the
150 µs window; the side wall's reflection reaches the nose earlier (≈ 60 µs).  The side wall
carries about 9 % of the quasi-steady force at 6 cells per radius (``benchmarks/README.md``,
error budget): widen ``container_radius`` for a study of that effect (cost grows with its
square).
"""

from __future__ import annotations

from .bodies import AbstractNose, Cone, FlatNose, Hemisphere
from .config import SimConfig
from .drives import ConstantVelocity, FreeFlight
from .rod import MeasuringRod

__all__ = ["make_nose", "make_rod", "inverse_experiment", "constant_rate", "free_flight",
           "PAPER_RADIUS", "NOSES", "RODS"]

#: The paper's impactors are 20 mm in diameter.
PAPER_RADIUS = 0.01

#: The named noses of the commands and the calibration's data files: ``name -> (make, takes a
#: half-angle)``, ``make(radius m, half_angle_deg) -> nose``.  One registry: the command-line
#: choices, the CSV reader and the calibration models all read it.
NOSES = {
    "flat": (lambda radius, half_angle_deg: FlatNose(radius), False),
    "hemisphere": (lambda radius, half_angle_deg: Hemisphere(radius), False),
    "cone": (lambda radius, half_angle_deg: Cone(radius, half_angle_deg), True),
}

#: The paper's measuring rods by name: ``name -> {MeasuringRod field: value}`` (``radius`` is
#: the nose's).  Steel (E = 200 GPa, yield 1.8 GPa) and its 0.3 GPa yield variant.
RODS = {
    "steel": {},
    "soft": {"yield_stress": 0.3e9},
}


def make_nose(nose: str | AbstractNose = "flat", radius: float = PAPER_RADIUS,
              half_angle_deg: float = 30.0) -> AbstractNose:
    """A nose from its name in :data:`NOSES` (``"flat"``, ``"hemisphere"``, ``"cone"``) or
    pass one through.

    ``half_angle_deg`` is the cone's half-angle (the paper's apertures 2β = 60°, 100° are 30°,
    50°).
    """
    if isinstance(nose, AbstractNose):
        return nose
    entry = NOSES.get(str(nose).lower())
    if entry is None:
        raise ValueError(f"unknown nose {nose!r}; use one of {', '.join(NOSES)} or a jaxpen nose "
                         "object such as jaxpen.Ogive(...)")
    return entry[0](radius, half_angle_deg)


def make_rod(rod: str, radius: float = PAPER_RADIUS) -> MeasuringRod:
    """The measuring rod ``rod`` of :data:`RODS` (``"steel"``, ``"soft"``) for a nose of
    ``radius`` (m)."""
    if rod not in RODS:
        raise ValueError(f"unknown rod {rod!r}; use one of {', '.join(RODS)} or a "
                         "jaxpen.MeasuringRod")
    return MeasuringRod(radius=radius, **RODS[rod])


def _config(nose: AbstractNose, drive, overrides) -> SimConfig:
    R = nose.radius
    fields = dict(nose=nose, drive=drive, container_radius=4 * R, soil_depth=12 * R,
                  headroom=2 * R, duration=150e-6, output_interval=1e-6)
    unknown = set(overrides) - set(SimConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown SimConfig field(s) {sorted(unknown)}; valid fields: "
                         f"{sorted(SimConfig.__dataclass_fields__)}")
    fields.update(overrides)
    return SimConfig(**fields)


def inverse_experiment(nose: str | AbstractNose = "flat", rod: str | MeasuringRod | None = None,
                       *, half_angle_deg: float = 30.0, **overrides) -> SimConfig:
    """The inverse experiment: a container of sand fired onto the 20 mm rod.

    Args:
        nose: ``"flat"``, ``"hemisphere"``, ``"cone"`` or a nose object.
        rod: ``None`` — a rigid nose at constant velocity (the container's velocity barely
            changes); ``"steel"`` — the paper's elastic rod (E = 200 GPa, yield 1.8 GPa);
            ``"soft"`` — the 0.3 GPa yield variant; or a :class:`~jaxpen.MeasuringRod`.
        half_angle_deg: cone half-angle, degrees.
        **overrides: any SimConfig field.
    """
    nose = make_nose(nose, overrides.pop("radius", PAPER_RADIUS), half_angle_deg)
    if rod is None or rod == "rigid":
        drive = ConstantVelocity()
    elif isinstance(rod, MeasuringRod):
        drive = rod
    elif isinstance(rod, str) and rod in RODS:
        drive = make_rod(rod, nose.radius)
    else:
        raise ValueError(f"unknown rod {rod!r}; use None/'rigid', {', '.join(map(repr, RODS))} "
                         "or a jaxpen.MeasuringRod")
    return _config(nose, drive, overrides)


def constant_rate(nose: str | AbstractNose = "cone", *, half_angle_deg: float = 30.0,
                  **overrides) -> SimConfig:
    """Penetration at a constant rate (the paper's cone at V = 225 m/s)."""
    nose = make_nose(nose, overrides.pop("radius", PAPER_RADIUS), half_angle_deg)
    return _config(nose, ConstantVelocity(), overrides)


def free_flight(nose: str | AbstractNose = "cone", mass: float = 0.044, *,
                half_angle_deg: float = 30.0, **overrides) -> SimConfig:
    """Free flight of a rigid penetrator of ``mass`` kg (the paper's 44 g cone, 2β = 60°)."""
    nose = make_nose(nose, overrides.pop("radius", PAPER_RADIUS), half_angle_deg)
    return _config(nose, FreeFlight(mass), overrides)
