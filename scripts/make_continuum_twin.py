"""Make ``calibrate/data/continuum_twin.csv``: stand-in measurements that no fitted model made.

The solver runs the twin's tests (flat, hemisphere and 30° cone, R = 1 cm, at 200, 300 and
400 m/s; peak and quasi-steady force, the cone's drag coefficient) at the paper's constants
(``SandParams()``) on three resolutions with its default transfer (``FMPM(6, affine=True)``) on
the radially graded grid, float32.  Each row is extrapolated to zero cell size as every
resolution study here extrapolates (:func:`jaxpen.convergence.continuum_limit`):

* with the order observed through the three resolutions where that order lies in
  ``jaxpen.convergence.ORDER_RANGE``, [0.5, 3] (the row is in its asymptotic range);
* otherwise at first order from the two finest (the order the body's O(h) widening gives).

Its own discretisation uncertainty is Roache's grid convergence index of the finest run,
``Fs |F_fine - F_mid| / (r^p - 1)``, with safety factor Fs = 1.25 where the order was observed
and 3 where it was assumed.  (The bundled file was made with [0.5, 4]; no row's order lies
between 3 and 4, so it is the same file.)  The file's ``value`` is the extrapolated value with 4 %
multiplicative Gaussian noise (``--seed``); its ``uncertainty`` is the noise and the
discretisation uncertainty in quadrature: what a measurement's stated uncertainty must cover.
The calibration model (APIC on the uniform grid, 4 and 7 cells/R) made none of it.

    python scripts/make_continuum_twin.py                  # 8,12,16 cells/R, then the files
    python scripts/make_continuum_twin.py --resolutions 16 # one resolution's runs only
    python scripts/make_continuum_twin.py --combine        # the files from the stored runs

Each resolution's noise-free forces are kept in ``--runs-dir`` (default
``out/continuum_twin``) as it finishes, so resolutions may run in separate processes and an
interrupted run loses nothing done; ``--combine`` writes ``continuum_twin.csv`` and the
provenance table ``continuum_twin_runs.csv`` (every resolution's value, the order, the limit,
the discretisation uncertainty) from them.  Cost on 2 cores: docs/calibration.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from calibrate.data import Measurement, TestSet  # noqa: E402
from calibrate.model import make_model  # noqa: E402
import jaxpen  # noqa: E402
from jaxpen import SandParams  # noqa: E402
from jaxpen.convergence import continuum_limit  # noqa: E402

from make_twin_data import MPM_TESTS, MPM_VELOCITIES, conditions  # noqa: E402

RESOLUTIONS = (8, 12, 16)
DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "calibrate", "data")


def _key(m: Measurement) -> str:
    return f"{m.nose}|{m.half_angle_deg:g}|{m.velocity:g}|{m.quantity}"


def run_resolution(cells: int, runs_dir: str) -> dict:
    """The noise-free forces of every row at ``cells`` per radius, stored in ``runs_dir``."""
    model = make_model("mpm", resolution=cells, transfer=jaxpen.SimConfig().transfer,
                       radial_grading=jaxpen.RadialGrading(), dtype="float32")
    rows = conditions(MPM_VELOCITIES, MPM_TESTS)
    t0 = time.perf_counter()
    values = np.asarray(model.predictor(TestSet(tuple(rows)))(SandParams()))
    out = {"cells_per_radius": cells, "seconds": time.perf_counter() - t0,
           "model": model.describe(), "values": {_key(m): float(y) for m, y in zip(rows, values)}}
    os.makedirs(runs_dir, exist_ok=True)
    with open(os.path.join(runs_dir, f"runs_{cells}.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"{cells} cells/R: {len(rows)} rows in {out['seconds']:.0f} s", flush=True)
    return out


def combine(runs_dir: str, noise: float, seed: int, out_dir: str) -> None:
    runs = {}
    for name in sorted(os.listdir(runs_dir)):
        if name.startswith("runs_") and name.endswith(".json"):
            with open(os.path.join(runs_dir, name)) as fh:
                r = json.load(fh)
            runs[int(r["cells_per_radius"])] = r
    cells = sorted(runs)
    if len(cells) < 3:
        raise SystemExit(f"--combine needs the runs of three resolutions in {runs_dir} (found "
                         f"{cells}); run the missing ones with --resolutions")
    rows = conditions(MPM_VELOCITIES, MPM_TESTS)
    rng = np.random.default_rng(seed)
    draws = rng.standard_normal(len(rows))
    label = (f"synthetic-continuum-twin: SandParams() defaults; FMPM(6) graded "
             f"{'/'.join(map(str, cells))} cells/radius extrapolated; {noise:.0%} noise; "
             f"seed {seed}")
    measured, table = [], []
    for m, z in zip(rows, draws):
        vals = [runs[c]["values"][_key(m)] for c in cells]
        limit, p, observed, gci = continuum_limit(vals, cells)
        value = limit * (1.0 + noise * z)
        unc = float(np.hypot(noise * abs(value), gci))
        measured.append(Measurement(m.nose, m.half_angle_deg, m.radius, m.velocity, m.quantity,
                                    value, unc, label))
        table.append([m.nose, f"{m.half_angle_deg:g}" if m.nose == "cone" else "",
                      f"{m.velocity:g}", m.quantity] + [f"{v:.9g}" for v in vals]
                     + [f"{p:.3g}", "observed" if observed else "assumed", f"{limit:.9g}",
                        f"{gci:.6g}", f"{gci / abs(limit):.3f}"])
    seconds = " + ".join(f"{runs[c]['seconds']:.0f}" for c in cells)
    comment = (f"SYNTHETIC stand-in for measurements, not measurements: made by "
               f"scripts/make_continuum_twin.py (noise {noise}, seed {seed}) from the solver's "
               f"default transfer at {', '.join(map(str, cells))} cells/R ({seconds} s on 2 "
               "cores), extrapolated to zero cell size (continuum_twin_runs.csv)\n"
               "uncertainty = the 4 % noise and the extrapolation's grid convergence index in "
               "quadrature\n"
               "true constants: the paper's sand, jaxpen.SandParams() defaults "
               "(M=2.1e9 Pa, n=1.8, A=500 m/s, B=2.4, G=150e6 Pa, alpha=0.6)")
    TestSet(tuple(measured)).to_csv(os.path.join(out_dir, "continuum_twin.csv"),
                                    header_comment=comment)
    with open(os.path.join(out_dir, "continuum_twin_runs.csv"), "w", newline="") as fh:
        fh.write("# noise-free forces (N; the cone's Cx: 1) of scripts/make_continuum_twin.py at "
                 "each resolution, the order of the extrapolation (observed through the three, "
                 "or assumed 1), the extrapolated limit and its grid convergence index\n")
        w = csv.writer(fh)
        w.writerow(["nose", "half_angle_deg", "velocity", "quantity"]
                   + [f"cells_{c}" for c in cells]
                   + ["order", "order_kind", "limit", "gci", "gci_relative"])
        w.writerows(table)
    print(f"wrote {len(measured)} rows to {os.path.join(out_dir, 'continuum_twin.csv')}")
    for row in table:
        print("  " + " ".join(f"{c:>10}" for c in row))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolutions", default=",".join(map(str, RESOLUTIONS)),
                   help="cells per radius to run, e.g. 8,12,16 (default); with three or more "
                        "stored, the files are written")
    p.add_argument("--combine", action="store_true", help="only write the files from the runs")
    p.add_argument("--runs-dir", default=os.path.join("out", "continuum_twin"))
    p.add_argument("--noise", type=float, default=0.04)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--out-dir", default=DATA_DIR)
    a = p.parse_args(argv)
    if not a.combine:
        for c in (int(s) for s in a.resolutions.split(",")):
            run_resolution(c, a.runs_dir)
    stored = os.listdir(a.runs_dir) if os.path.isdir(a.runs_dir) else []
    if a.combine or sum(n.startswith("runs_") for n in stored) >= 3:
        combine(a.runs_dir, a.noise, a.seed, a.out_dir)


if __name__ == "__main__":
    main()
