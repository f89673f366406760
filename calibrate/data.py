"""Test data for calibration: reading and validating a CSV of measured quantities.

One row per measured quantity (README.md, "Calibrating your own measurements"):

=================  ==========================================================================
column             meaning
=================  ==========================================================================
nose               ``flat``, ``hemisphere`` or ``cone``
half_angle_deg     cone half-angle, degrees (empty or 0 for flat / hemisphere)
velocity           impact velocity, m/s (> 0)
quantity           ``peak_force`` (N), ``quasi_steady_force`` (N) or ``drag_coefficient`` (-):
                   the observables of :data:`jaxpen.observables.OBSERVABLES`
value              the measured value, SI (N for forces)
uncertainty        its standard uncertainty, same unit as ``value``, or a percentage ``"5%"``
source             where the number comes from ("measured, lab X 2024", "synthetic-...")
radius             optional: body radius, m (default 0.01, the paper's 1 cm impactors)
=================  ==========================================================================

Other columns (notes, ...) are ignored.  A two-column export of a digitised figure
(``velocity, value``, with or without a header) is also accepted when the missing columns are
given as keyword arguments to :func:`load_tests`.  Every problem in a file is collected and
reported in one :class:`DataError`, each with its line number; nothing is fitted from a bad file.

The file must be UTF-8 text with comma-separated cells (a Latin-1 byte, a UTF-16 or binary
file, or semicolon / tab separators are named with their line), at most :data:`MAX_ROWS` data
rows and :data:`MAX_FILE_BYTES` bytes.  Velocities, radii and cone half-angles must lie in the
ranges the solver accepts (:mod:`jaxpen.validation`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from typing import Iterable, Sequence

import numpy as np

from jaxpen import validation
from jaxpen.observables import OBSERVABLES
from jaxpen.problems import NOSES as _NOSE_REGISTRY

__all__ = ["Measurement", "TestSet", "DataError", "load_tests", "NOSES", "QUANTITIES",
           "DEFAULT_RADIUS", "MAX_ROWS", "MAX_FILE_BYTES"]

#: The named noses (:data:`jaxpen.problems.NOSES`).
NOSES = tuple(_NOSE_REGISTRY)
#: The measurable quantities (the ``quantity`` column): the registry :data:`jaxpen.observables.OBSERVABLES`.
QUANTITIES = tuple(OBSERVABLES)
REQUIRED = ("nose", "half_angle_deg", "velocity", "quantity", "value", "uncertainty", "source")
#: Body radius (m) assumed when the file has no ``radius`` column: the paper's impactors.
DEFAULT_RADIUS = 0.01
#: Most data rows in one file.  A calibration has tens to hundreds of tests; the fit's
#: statistics hold an (rows × rows) matrix (5000 rows: 0.2 GB).
MAX_ROWS = 5000
#: Largest file read, bytes (refused before reading: a 100 MB file took 50 s to load).
MAX_FILE_BYTES = 16 * 2**20
_DELIMITERS = ((";", "semicolons"), ("\t", "tabs"), ("|", "vertical bars"))


class DataError(ValueError):
    """A test file with problems.  ``problems`` is a list of ``(line, message)``; ``line`` is
    the 1-based line number in the file (0 for the file as a whole)."""

    def __init__(self, path, problems: Sequence[tuple[int, str]]):
        self.path = str(path)
        self.problems = list(problems)
        lines = [f"{self.path}:{ln}: {msg}" if ln else f"{self.path}: {msg}"
                 for ln, msg in self.problems]
        super().__init__(f"{len(self.problems)} problem(s) in {self.path}; nothing was fitted:\n"
                         + "\n".join("  " + s for s in lines))

    def lines(self) -> list[str]:
        """One line per problem, ``path:line: message``."""
        return [f"{self.path}:{ln}: {msg}" if ln else f"{self.path}: {msg}"
                for ln, msg in self.problems]


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One measured quantity of one test (SI units).

    Attributes:
        nose: ``flat`` / ``hemisphere`` / ``cone``.
        half_angle_deg: cone half-angle, degrees (0 for other noses).
        radius: body radius, m.
        velocity: impact velocity, m/s.
        quantity: ``peak_force`` / ``quasi_steady_force`` / ``drag_coefficient``.
        value: measured value (N or dimensionless).
        uncertainty: standard uncertainty, same unit (> 0).
        source: provenance (synthetic data say so here).
        line: line number in the file it came from (0 if built in code).
    """

    nose: str
    half_angle_deg: float
    radius: float
    velocity: float
    quantity: str
    value: float
    uncertainty: float
    source: str
    line: int = 0

    @property
    def configuration(self) -> tuple[str, float, float]:
        """``(nose, half_angle_deg, radius)``: the tests a simulation batch can share."""
        return (self.nose, self.half_angle_deg, self.radius)

    def label(self) -> str:
        nose = f"cone {self.half_angle_deg:g}°" if self.nose == "cone" else self.nose
        return f"{nose} {self.velocity:g} m/s {self.quantity}"


@dataclasses.dataclass(frozen=True)
class TestSet:
    """A validated set of measurements (immutable).  ``rows`` keep the file order."""

    rows: tuple[Measurement, ...]
    path: str = ""

    __test__ = False  # not a pytest class

    def __len__(self):
        return len(self.rows)

    def __iter__(self):
        return iter(self.rows)

    @property
    def values(self) -> np.ndarray:
        return np.array([m.value for m in self.rows], dtype=float)

    @property
    def uncertainties(self) -> np.ndarray:
        return np.array([m.uncertainty for m in self.rows], dtype=float)

    @property
    def velocities(self) -> np.ndarray:
        return np.array([m.velocity for m in self.rows], dtype=float)

    def select(self, mask: Iterable[bool]) -> "TestSet":
        """The rows where ``mask`` is true."""
        return TestSet(tuple(m for m, keep in zip(self.rows, mask) if keep), self.path)

    def fingerprint(self) -> str:
        """A hash of the data, stored with a fit state so that ``--resume`` refuses other data."""
        import hashlib
        text = "\n".join(repr(dataclasses.astuple(m)[:-1]) for m in self.rows)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @staticmethod
    def from_rows(rows: Iterable[dict], path: str = "<rows>") -> "TestSet":
        """Validate a list of dicts with the CSV's columns (values may be strings or numbers)."""
        rows = list(rows)
        header = list(rows[0].keys()) if rows else list(REQUIRED)
        table = [(i + 2, {k: "" if r.get(k) is None else str(r.get(k)) for k in header})
                 for i, r in enumerate(rows)]
        return _validate(path, header, table)

    def to_csv(self, path: str, header_comment: str | None = None) -> None:
        """Write in the standard column format (``radius`` included)."""
        with open(path, "w", newline="") as fh:
            if header_comment:
                for line in header_comment.splitlines():
                    fh.write(f"# {line}\n")
            w = csv.writer(fh)
            w.writerow(list(REQUIRED) + ["radius"])
            for m in self.rows:
                w.writerow([m.nose, f"{m.half_angle_deg:g}" if m.nose == "cone" else "",
                            f"{m.velocity:.6g}", m.quantity, f"{m.value:.6g}",
                            f"{m.uncertainty:.4g}", m.source, f"{m.radius:g}"])


def _number(text: str) -> float | None:
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _decode(path, raw: bytes) -> str:
    """The text of a UTF-8 file (BOM allowed); ``DataError`` naming the line of the first byte
    that is not UTF-8, or a UTF-16 / binary file."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise DataError(path, [(1, "the file is UTF-16 text; save it as UTF-8 (Excel: 'CSV "
                                   "UTF-8 (comma delimited)')")])
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise DataError(path, [(raw[:nul].count(b"\n") + 1,
                                "a NUL byte: this is not a text CSV (a spreadsheet? export it as "
                                "'CSV UTF-8 (comma delimited)')")])
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise DataError(path, [(line, f"byte 0x{raw[err.start]:02x} is not UTF-8 (a Latin-1 / "
                                      "Windows-1252 export?); save the file as UTF-8")]) from None


def _read_table(path):
    """``(header, [(line_number, {column: text})])``; ``#`` comment lines and blank lines are
    skipped but counted.  A header-less two-column file gets the header ``velocity, value``.
    Raises ``DataError`` for a file that is too large, not UTF-8, not comma-separated, has a
    repeated header column or more than :data:`MAX_ROWS` rows."""
    size = os.path.getsize(path)
    if size > MAX_FILE_BYTES:
        raise DataError(path, [(0, f"the file has {size / 2**20:.0f} MiB, over the limit of "
                                   f"{MAX_FILE_BYTES / 2**20:g} MiB ({MAX_ROWS} rows); select "
                                   "the tests to fit, or split the file")])
    with open(path, "rb") as fh:
        raw = list(enumerate(_decode(path, fh.read()).splitlines(), start=1))
    content = [(ln, s) for ln, s in raw if s.strip() and not s.lstrip().startswith("#")]
    if not content:
        return None, []
    first_ln, first = content[0]
    if "," not in first:
        for d, name in _DELIMITERS:
            if d in first:
                raise DataError(path, [(first_ln, f"cells are separated by {name} ({d!r}), not "
                                                  f"commas; save the file as comma-separated "
                                                  f"CSV (or replace {d!r} by ',')")])
    cells = next(csv.reader([first]))
    numeric_first = len(cells) == 2 and all(_number(c) is not None for c in cells)
    if numeric_first:
        header, body = ["velocity", "value"], content
    else:
        header, body = [c.strip().lower() for c in cells], content[1:]
        named = [h for h in header if h]
        repeated = sorted({h for h in named if named.count(h) > 1})
        if repeated:
            raise DataError(path, [(first_ln, f"column(s) {', '.join(map(repr, repeated))} "
                                              "appear more than once in the header; keep one")])
    if len(body) > MAX_ROWS:
        raise DataError(path, [(body[MAX_ROWS][0], f"more than {MAX_ROWS} data rows; a "
                                                   "calibration needs tens to hundreds: select "
                                                   "the tests to fit, or split the file")])
    table = []
    for ln, s in body:
        values = next(csv.reader([s]))
        row = {h: (values[i].strip() if i < len(values) else "") for i, h in enumerate(header)}
        if len(values) > len(header):
            row["__extra__"] = ",".join(values[len(header):])
        if len(values) == 1 and len(header) > 1:
            row["__delimiter__"] = next((name for d, name in _DELIMITERS if d in s), "")
        table.append((ln, row))
    return header, table


def load_tests(path: str | os.PathLike, *, nose: str | None = None,
               half_angle_deg: float | None = None, quantity: str | None = None,
               uncertainty: float | str | None = None, source: str | None = None,
               radius: float | None = None) -> TestSet:
    """Read and validate a CSV of tests (format in the module docstring).

    The keyword arguments fill columns the file lacks (all of them but ``velocity`` and
    ``value`` for a two-column export of a digitised figure); where the file has the column,
    giving the keyword as well is an error (ambiguous).  ``uncertainty`` may be absolute (SI) or
    a percentage string such as ``"10%"``.

    Raises:
        DataError: listing every problem with its line number (unknown nose, missing column,
            non-numeric or non-finite number, negative velocity, a force that looks like kN or
            MN, duplicate rows, ...).
        FileNotFoundError: the file does not exist.
    """
    path = os.fspath(path)
    header, table = _read_table(path)
    if header is None:
        raise DataError(path, [(0, "the file has no rows; expected a header line with columns "
                                   + ", ".join(REQUIRED))])
    meta = {"nose": nose, "half_angle_deg": half_angle_deg, "quantity": quantity,
            "uncertainty": uncertainty, "source": source, "radius": radius}
    problems = []
    for key, val in meta.items():
        if val is None:
            continue
        if key in header:
            problems.append((1, f"column '{key}' is in the file and was also given as an "
                                f"option ({val!r}); give it in one place only"))
            continue
        header = header + [key]
        for _, row in table:
            row[key] = str(val)
    return _validate(path, header, table, problems)


def _validate(path, header, table, problems=None) -> TestSet:
    problems = list(problems or [])
    missing = [c for c in REQUIRED if c not in header]
    if "half_angle_deg" in missing and all(row.get("nose", "").strip().lower() != "cone"
                                           for _, row in table):
        missing.remove("half_angle_deg")  # not needed without cones
        for _, row in table:
            row["half_angle_deg"] = ""
    if missing:
        hint = (" (a two-column export 'velocity, value' needs --nose, --quantity, "
                "--uncertainty and --source, plus --half-angle for a cone)"
                if set(header) <= {"velocity", "value"} else "")
        problems.append((1, f"missing column(s): {', '.join(missing)}; expected "
                            f"{', '.join(REQUIRED)}{hint}"))
        raise DataError(path, problems)
    if not table:
        problems.append((0, "the file has a header but no data rows"))
        raise DataError(path, problems)

    rows, seen = [], {}
    for ln, row in table:
        bad = []
        if row.get("__delimiter__"):
            bad.append(f"cells separated by {row['__delimiter__']}, the header by commas; use "
                       "commas throughout")
            problems.append((ln, bad[0]))
            continue
        if "__extra__" in row:
            bad.append(f"more cells than the {len(header)} header columns "
                       f"(extra: {row['__extra__']!r}); quote values that contain commas")
        nose = row["nose"].strip().lower()
        if nose not in NOSES:
            bad.append(f"unknown nose {row['nose']!r}; use one of {', '.join(NOSES)}")
        quantity = row["quantity"].strip().lower()
        if quantity not in QUANTITIES:
            bad.append(f"unknown quantity {row['quantity']!r}; use one of {', '.join(QUANTITIES)}")

        def num(col, required=True):
            text = row.get(col, "").strip()
            if not text:
                if required:
                    bad.append(f"{col} is empty")
                return None
            x = _number(text)
            if x is None:
                bad.append(f"{col} {text!r} is not a finite number")
            return x

        velocity = num("velocity")
        value = num("value")
        v_lo, v_hi = validation.VELOCITY_RANGE
        if velocity is not None and velocity <= 0:
            bad.append(f"velocity {velocity:g} m/s must be > 0 (impact speed, m/s)")
        elif velocity is not None and not v_lo <= velocity <= v_hi:
            bad.append(f"velocity {velocity:g} m/s is outside [{v_lo:g}, {v_hi:g}] m/s, "
                       f"{validation.HINTS['velocity']}; give it in m/s")
        # uncertainty: absolute, or a percentage of the value
        utext = row["uncertainty"].strip()
        unc = None
        if utext.endswith("%"):
            pct = _number(utext[:-1])
            if pct is None or pct <= 0:
                bad.append(f"uncertainty {utext!r} is not a positive percentage")
            elif pct > 100:
                bad.append(f"uncertainty {utext!r} is over 100 % of the value: the row would "
                           "carry no weight; check it")
            elif value is not None:
                unc = abs(value) * pct / 100.0
        else:
            unc = num("uncertainty")
            if unc is not None and unc <= 0:
                bad.append(f"uncertainty {unc:g} must be > 0 (same unit as value, or '5%')")
                unc = None
            elif unc is not None and value is not None and unc > abs(value):
                bad.append(f"uncertainty {unc:g} is larger than the value {value:g} (over 100 "
                           "%): the row would carry no weight; check its unit (or give '10%')")
                unc = None
        angled = nose in NOSES and _NOSE_REGISTRY[nose][1]
        half = num("half_angle_deg", required=angled)
        a_lo, a_hi = validation.HALF_ANGLE_RANGE
        if angled and half is not None and not a_lo <= half <= a_hi:
            bad.append(f"{nose} half_angle_deg {half:g} must lie in [{a_lo:g}, {a_hi:g}] "
                       "degrees; " + validation.HINTS["half_angle"])
        if nose in NOSES and not angled and half not in (None, 0.0):
            bad.append(f"half_angle_deg {half:g} given for a {nose} nose; leave it empty")
        radius = num("radius", required=False) if "radius" in header else None
        radius = DEFAULT_RADIUS if radius is None else radius
        r_lo, r_hi = validation.RADIUS_RANGE
        if radius <= 0:
            bad.append(f"radius {radius:g} m must be > 0")
        elif not r_lo <= radius <= r_hi:
            bad.append(f"radius {radius:g} m is outside [{r_lo:g}, {r_hi:g}] m: give it in "
                       "metres (1 cm = 0.01)")
        src = row["source"].strip()
        if not src:
            bad.append("source is empty: say where the number comes from "
                       "(e.g. 'measured, Fig. 3 of ...' or 'synthetic')")
        if (not bad and quantity in QUANTITIES and value is not None):
            bad.extend(_magnitude_check(quantity, value, velocity, radius))
        if not bad:
            m = Measurement(nose, float(half or 0.0), float(radius), float(velocity), quantity,
                            float(value), float(unc), src, ln)
            key = dataclasses.astuple(m)[:-1]
            if key in seen:
                bad.append(f"duplicate of line {seen[key]}; remove one (repeated tests with "
                           "different values are fine)")
            else:
                seen[key] = ln
                rows.append(m)
        problems.extend((ln, msg) for msg in bad)
    if problems:
        raise DataError(path, problems)
    return TestSet(tuple(rows), str(path))


def _magnitude_check(quantity, value, velocity, radius):
    """Order-of-magnitude check of one measured value (the observable's own
    :meth:`~jaxpen.observables.Observable.problem`): a force far outside
    ``[0.02, 200] × ½ ρ0 V² π R²`` is almost certainly in the wrong unit (kN, MN) or a typo."""
    problem = OBSERVABLES[quantity].problem(value, velocity, radius)
    return [] if problem is None else [problem]