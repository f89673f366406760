"""Float32 against float64, and what the stability monitor can see of the difference (not a test).

The study behind docs/performance.md, "Precision", in two parts:

* ``divergence``: runs of the inverse experiment in both precisions, sample by sample: the
  largest relative difference of the force (against the float64 run's largest force), the
  first sample where it passes 1 %, and each precision's largest particle pressure (from a
  snapshot at the end of every output interval) as a multiple of the piston shock's stress
  at the run's velocity (:func:`jaxpen.reference.analytic.piston_shock`, the face's 1D
  state).  The default cases are the flat nose at 400 m/s with every default at 8 cells per
  radius, where float32 left float64 by 10 % until the stencil's node index and weights were
  made to agree (:func:`jaxpen.mpm.shapes._weights`), and two neighbours where it never did
  (6 cells per radius; APIC at 8).
* ``pressure``: the same largest particle pressure in float64 runs that nothing is wrong
  with: each nose at 4, 6 and 8 cells per radius and 200 and 400 m/s, and at 6 cells per
  radius and 400 m/s with APIC, ``FMPM(1)`` and cfl 0.1.  It says whether a bound on the
  particles' pressure could flag the float32 case without flagging these.

The paper's sand, no friction, ``--duration`` of simulated time (default 10 µs; the float32
case left float64 at 2 µs)::

    .venv/bin/python benchmarks/precision.py                      # both parts (about 5 minutes)
    .venv/bin/python benchmarks/precision.py --parts divergence --cases flat:8:400:default
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxpen  # noqa: E402
from jaxpen import problems  # noqa: E402
from jaxpen.reference.analytic import piston_shock  # noqa: E402

#: the transfers a case may name (``default``: the solver's own)
TRANSFERS = {"default": None, "apic": jaxpen.APIC(), "fmpm1": jaxpen.FMPM(1)}
DIVERGENCE_CASES = "flat:8:400:default,flat:6:400:default,flat:8:400:apic"


def _run(nose, cells, velocity, duration, dtype, transfer=None, cfl=None):
    """A run with a snapshot at the end of every output interval: (force (N), the largest
    particle pressure of each snapshot (Pa), the output interval (s), seconds)."""
    kw = {} if transfer is None else {"transfer": transfer}
    if cfl is not None:
        kw["cfl"] = cfl
    cfg = problems.inverse_experiment(nose, cells_per_radius=cells, duration=duration,
                                      max_velocity=velocity, dtype=dtype, **kw)
    n = int(round(duration / cfg.output_interval))
    times = tuple(np.arange(1, n + 1) * cfg.output_interval)
    cfg = dataclasses.replace(cfg, outputs=jaxpen.Outputs(snapshot_times=times))
    t0 = time.perf_counter()
    res = jaxpen.simulate(cfg, velocity=velocity)
    force = np.asarray(res.force, float)
    p_max = np.asarray(res.snapshots.pressure, float).max(axis=1)
    return force, p_max, cfg.output_interval, time.perf_counter() - t0


def _shock_stress(velocity):
    return float(piston_shock(velocity, jaxpen.SandParams()).stress)


def divergence(cases, duration):
    print(f"float32 against float64, {duration * 1e6:g} µs; load average "
          f"{os.getloadavg()[0]:.2f}")
    print(f"{'case':>24} {'max |dF|/max F':>15} {'first > 1 %':>12} "
          f"{'p_max/σ_H f64':>14} {'f32':>6}")
    for case in cases:
        nose, cells, velocity, transfer = case.split(":")
        cells, velocity = int(cells), float(velocity)
        f64, p64, interval, _ = _run(nose, cells, velocity, duration, "float64",
                                     TRANSFERS[transfer])
        f32, p32, _, _ = _run(nose, cells, velocity, duration, "float32", TRANSFERS[transfer])
        rel = np.abs(f32 - f64) / np.max(np.abs(f64))
        off = np.flatnonzero(rel > 0.01)
        first = f"{(off[0] + 1) * interval * 1e6:g} µs" if off.size else "never"
        sigma = _shock_stress(velocity)
        print(f"{case:>24} {rel.max():15.2e} {first:>12} {p64.max() / sigma:14.2f} "
              f"{p32.max() / sigma:6.2f}", flush=True)


def pressure(duration):
    print(f"largest particle pressure / the piston shock's stress, float64, "
          f"{duration * 1e6:g} µs; load average {os.getloadavg()[0]:.2f}")
    cases = [(nose, cells, v, "default", None) for nose in ("flat", "hemisphere", "cone")
             for cells in (4, 6, 8) for v in (200.0, 400.0)]
    cases += [(nose, 6, 400.0, t, None) for t in ("apic", "fmpm1") for nose in ("flat", "cone")]
    cases += [(nose, 6, 400.0, "default", 0.1) for nose in ("flat", "cone")]
    for nose, cells, v, transfer, cfl in cases:
        _, p, interval, seconds = _run(nose, cells, v, duration, "float64", TRANSFERS[transfer],
                                       cfl)
        k = int(np.argmax(p))
        label = f"{nose} {cells} c/R {v:.0f} m/s {transfer}" + (f" cfl {cfl:g}" if cfl else "")
        print(f"  {label:>36}: {p.max() / 1e9:5.2f} GPa = {p.max() / _shock_stress(v):4.2f} "
              f"σ_H, at {(k + 1) * interval * 1e6:g} µs ({seconds:.0f} s)", flush=True)


PARTS = ("divergence", "pressure")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default=",".join(PARTS),
                    help=f"comma-separated, of {', '.join(PARTS)} (default both)")
    ap.add_argument("--cases", default=DIVERGENCE_CASES,
                    help="divergence: nose:cells/R:velocity:transfer, comma-separated "
                         f"(transfer: {', '.join(TRANSFERS)}; default {DIVERGENCE_CASES})")
    ap.add_argument("--duration", type=float, default=10e-6, help="simulated time, s")
    a = ap.parse_args(argv)
    for name in a.parts.split(","):
        if name not in PARTS:
            ap.error(f"unknown part {name!r}; use {', '.join(PARTS)}")
    for case in a.cases.split(","):
        bits = case.split(":")
        if len(bits) != 4 or bits[3] not in TRANSFERS:
            ap.error(f"case {case!r}: give nose:cells/R:velocity:transfer, the transfer one of "
                     f"{', '.join(TRANSFERS)}")
    if "divergence" in a.parts.split(","):
        divergence(a.cases.split(","), a.duration)
    if "pressure" in a.parts.split(","):
        pressure(a.duration)


if __name__ == "__main__":
    main()
