"""How the resolved forces depend on the time step, and what limits the step (not a test).

The study of ``benchmarks/README.md`` ("The time step"), in six parts:

* ``parts``: the flat nose at 200 m/s, 4 cells per radius, the calibration model's configuration
  (``calibrate.MPMModel``, with the sharp flat edge) with APIC on the uniform grid, at three
  steps, with one part of the scheme switched at a time: contact (a spring frequency that
  follows the step, node band), artificial viscosity, density rate, transfer (PIC/FLIP, pure
  PIC), soil (almost no strength or shear modulus, no hysteresis).  What grows with the number
  of steps is the particle–grid transfer's smoothing.
* ``transfers``: the same case at cfl 0.5 and 0.1 with each particle-grid transfer
  (``SimConfig(transfer=...)``): which of them removes the dependence on the step.
* ``long``: the same case at steps up to 750 ns (output interval 3 µs so that they divide it).
* ``cfl``: the largest CFL number a flat nose at 400 m/s reaches (the calibration model as it
  is), as a multiple of the step's ``cfl``, at several resolutions: the step's wave-speed bound
  (the relief wave behind a 1D piston shock) does not hold, and by how much.
* ``monitor``: the soft constants of ``cfl`` at steps on both sides of the limit, with the
  default transfer on the graded grid: whether the runs the monitor passes are stable and those
  it flags are not.
* ``early``: the first 16 µs of the flat nose at 200 m/s at 4-16 cells per radius: when the
  filtered peak occurs, and whether the face is relieved from its edge.

float32 runs (the calibration's precision), the paper's sand unless said, no friction; the
stability check of ``jaxpen.simulate`` is bypassed where a step beyond the static bound is the
point of the study (the run's own largest CFL number is reported instead).

    .venv/bin/python benchmarks/time_step.py                 # all parts (about 6 minutes)
    .venv/bin/python benchmarks/time_step.py --parts parts,cfl
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import calibrate
import jaxpen
from jaxpen import analytic, signals, soil
from jaxpen.config import layout
from jaxpen.simulation import _simulate

R = 0.01
PAPER = jaxpen.SandParams()


class LoadingBothWays(jaxpen.SandParams):
    """The paper's sand without hysteresis: the loading curve on unloading too (a study device:
    the pressure is clamped at the initial density in tension)."""

    def compress(self, rho, history):
        p, slope = soil._loading(jnp.maximum(rho, self.rho0 * (1 + 1e-6)), self)
        return p, slope, history


def _run(cfg, params, velocity):
    """The run without ``simulate``'s checks (a step beyond the static bound is allowed)."""
    p32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, cfg.dtype), params)
    return _simulate(cfg, p32, jnp.asarray(velocity, cfg.dtype), jnp.asarray(0.0, cfg.dtype),
                     jnp.zeros((), jnp.int32), False)


#: the configuration the parts' study of the step was made with, on which it found the
#: transfer's dissipation: APIC on the uniform grid (the calibration model's own, stated here
#: so that the study stays what it is whatever the model runs).
APIC_UNIFORM = dict(transfer=jaxpen.APIC(), radial_grading=None)


#: the solver's default transfer on the graded grid, where the particle monitor flagged stable
#: runs (the monitor part)
DEFAULT_GRADED = dict(transfer=jaxpen.SimConfig().transfer,
                      radial_grading=jaxpen.RadialGrading())


def _model_config(resolution, nose, velocity, params=PAPER, **overrides):
    # the sharp flat edge the study was made with (the model's default rounds it)
    model = calibrate.MPMModel(resolution=resolution, dtype="float32", flat_edge_fillet=0.0)
    cfg = model.config(nose, 30.0 if nose == "cone" else 0.0, R, np.array([velocity]),
                       wave_speed=model.wave_speed_level(velocity, params))
    if "dt" in overrides:
        # a fixed step is the layout's: the model's own steps at its soil's limit, whatever
        # dt says, so the step must not follow the soil here
        overrides = {"soil_time_step": False, **overrides}
    return dataclasses.replace(cfg, **overrides), model.filter_width


def _forces(cfg, params, velocity, width):
    return _forces_of(_run(cfg, params, velocity), width)


def _forces_of(res, width):
    """Peak and quasi-steady force (kN) and the largest CFL number of a run."""
    return (float(signals.peak_force(res, width=width)) / 1e3,
            float(signals.quasi_steady_force(res, width=width)) / 1e3,
            float(np.max(res.max_cfl)))


def part_parts():
    print("\nflat nose, 200 m/s, 4 cells/R: peak / quasi-steady force (kN) at each step "
          "(1 µs / k, output interval 1 µs)")
    variants = [
        ("default", {}, PAPER, (4, 6, 13)),
        ("penalty following the step (0.5 / dt)",
         dict(contact=jaxpen.ParticlePenalty(follows_step=True)), PAPER, (4, 6, 13)),
        ("node-band contact", dict(contact=jaxpen.NodeBandContact()), PAPER,
         (4, 6, 13)),
        ("no artificial viscosity", dict(viscosity_linear=0.0, viscosity_quadratic=0.0), PAPER,
         (4, 6, 13)),
        ("per-particle density rate", dict(volumetric="particle"), PAPER,
         (4, 6, 13)),
        ("PIC/FLIP 0.95", dict(transfer=jaxpen.PICFLIP(0.95)), PAPER, (4, 6, 13)),
        ("alpha = 0.05", {}, PAPER.replace(alpha=0.05), (4, 13)),
        ("G = 1 MPa", {}, PAPER.replace(G=1e6), (4, 13)),
        ("no hysteresis", {}, LoadingBothWays(), (2, 8)),
        ("pure PIC", dict(transfer=jaxpen.PICFLIP(0.0)), PAPER, (2, 8)),
    ]
    for label, overrides, params, steps in variants:
        cells = []
        for k in steps:
            dt = 1e-6 / k
            kw = dict(dt=dt, output_interval=1e-6, cfl=1.0)
            kw.update(overrides)
            cfg, width = _model_config(4, "flat", 200.0, **{**APIC_UNIFORM, **kw})
            peak, qs, _ = _forces(cfg, params, 200.0, width)
            cells.append(f"{layout(cfg).dt * 1e9:5.0f} ns: {peak:6.1f} / {qs:6.1f}")
        print(f"  {label:38s} " + "   ".join(cells), flush=True)


def part_long():
    print("\nthe same at longer steps (output interval 3 µs): step, peak, quasi-steady, max CFL")
    for k in (9, 6, 5, 4):
        cfg, width = _model_config(4, "flat", 200.0, dt=3e-6 / k, output_interval=3e-6, cfl=1.0,
                                   **APIC_UNIFORM)
        peak, qs, cfl = _forces(cfg, PAPER, 200.0, width)
        print(f"  {3e-6 / k * 1e9:5.0f} ns   {peak:6.1f} kN   {qs:6.1f} kN   {cfl:.2f}", flush=True)


def part_cfl():
    print("\nlargest CFL number / the step's cfl, flat nose at 400 m/s (calibration model, cfl 0.5)")
    soft = PAPER.replace(n=1.668, A=221.1, alpha=0.3823)  # the demo's 4 cells/R answer, once
    for name, params, resolutions in (("paper's sand", PAPER, (4, 7, 16)),
                                      ("n 1.668, A 221.1, alpha 0.382", soft, (4, 7, 16))):
        for n in resolutions:
            cfg, _ = _model_config(n, "flat", 400.0, params=params)
            t0 = time.perf_counter()
            res = _run(cfg, params, 400.0)
            mc = np.asarray(res.max_cfl)
            print(f"  {name:30s} {n:2d} cells/R: {mc.max() / cfg.cfl:.2f} "
                  f"(bound {analytic.max_wave_speed(400.0, params):.0f} m/s; "
                  f"{time.perf_counter() - t0:.0f} s)", flush=True)


def part_monitor():
    print("\nthe stability monitor against the runs: flat nose at 400 m/s, the soft constants of "
          "cfl, calibration model with the default transfer on the graded grid; largest CFL "
          "number, NaN, peak / quasi-steady force (kN), range of the 1 µs samples after 20 µs "
          "(kN)")
    soft = PAPER.replace(n=1.668, A=221.1, alpha=0.3823)
    for n, cfls in ((7, (0.19, 0.5, 0.9, 1.2)), (16, (0.19, 0.5))):
        for cfl in cfls:
            cfg, width = _model_config(n, "flat", 400.0, params=soft, cfl=cfl, **DEFAULT_GRADED)
            res = _run(cfg, soft, 400.0)
            peak, qs, mc = _forces_of(res, width)
            f, t = np.asarray(res.force) / 1e3, np.asarray(res.t)
            print(f"  {n:2d} cells/R, cfl {cfl:4.2f}: CFL {mc:.2f}, NaN "
                  f"{bool(np.asarray(res.has_nan).any())}, {peak:6.1f} / {qs:5.1f} kN, samples "
                  f"{f[t > 20e-6].min():.0f}-{f[t > 20e-6].max():.0f} kN", flush=True)


def part_early():
    force_1d = float(analytic.piston_shock(200.0, PAPER).stress) * np.pi * R**2
    print(f"\nfirst 16 µs, flat nose at 200 m/s, as multiples of the 1D piston force "
          f"{force_1d / 1e3:.1f} kN")
    for n in (4, 7, 10, 16):
        cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), cells_per_radius=n, duration=16e-6,
                               output_interval=0.25e-6, soil_depth=0.03, container_radius=0.03,
                               max_velocity=200.0, dtype="float32", transfer=jaxpen.APIC())
        res = _run(cfg, PAPER, 200.0)
        t, f = np.asarray(res.t), np.asarray(res.force) / force_1d
        ff = np.asarray(signals.filtered(res, signals.DEFAULT_FILTER_WIDTH)) / force_1d
        mean = lambda a, b: f[(t > a) & (t <= b)].mean()  # noqa: E731
        print(f"  {n:2d} cells/R: filtered peak {ff.max():.3f} at {t[np.argmax(ff)] * 1e6:5.2f} µs;"
              f" mean 1-3 µs {mean(1e-6, 3e-6):.3f}, 3-5 {mean(3e-6, 5e-6):.3f}, "
              f"5-8 {mean(5e-6, 8e-6):.3f}, 8-12 {mean(8e-6, 12e-6):.3f}; "
              f"first 1 µs {f[t <= 1e-6].mean():.2f}", flush=True)


def part_transfers():
    print("\nflat nose, 200 m/s, 4 cells/R: peak / quasi-steady force (kN) at cfl 0.5 and 0.1, "
          "for each particle-grid transfer (the static step, the run's largest CFL number)")
    transfers = [("APIC", jaxpen.APIC()), ("pure PIC", jaxpen.PICFLIP(0.0)),
                 ("PIC/FLIP 0.95", jaxpen.PICFLIP(0.95))]
    transfers += [(f"FMPM({k})", jaxpen.FMPM(k)) for k in (3, 8, 16, 32)]
    transfers += [(f"FMPM({k}, affine)", jaxpen.FMPM(k, affine=True)) for k in (4, 8)]
    print("| transfer | cfl 0.5 | cfl 0.1 | change |\n|---|---|---|---|")
    for label, transfer in transfers:
        rows = []
        for cfl in (0.5, 0.1):
            cfg, width = _model_config(4, "flat", 200.0, transfer=transfer, cfl=cfl,
                                       soil_time_step=False, radial_grading=None)
            rows.append(_forces(cfg, PAPER, 200.0, width))
        (p1, q1, _), (p2, q2, _) = rows
        print(f"| {label} | {p1:.1f} / {q1:.1f} | {p2:.1f} / {q2:.1f} | "
              f"{(p2 / p1 - 1) * 100:+.1f} / {(q2 / q1 - 1) * 100:+.1f} % |", flush=True)


PARTS = {"transfers": part_transfers, "parts": part_parts, "long": part_long, "cfl": part_cfl,
         "monitor": part_monitor, "early": part_early}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default=",".join(PARTS),
                    help=f"comma-separated, of {', '.join(PARTS)} (default all)")
    args = ap.parse_args(argv)
    for name in args.parts.split(","):
        if name not in PARTS:
            ap.error(f"unknown part {name!r}; use {', '.join(PARTS)}")
        PARTS[name]()


if __name__ == "__main__":
    main()
