"""The ``jaxpen`` command: one run (``simulate``) or a vmapped velocity sweep (``sweep``).

    jaxpen simulate --nose cone --half-angle 30 --velocity 225 --drive free --mass 0.044
    jaxpen sweep --nose flat --velocities 100,200,300,400 --csv sweep.csv --plot sweep.png

Each prints the peak force (smooth maximum of the Gaussian-filtered force, with the filter
width), the quasi-steady force and the drag coefficient beside the paper's analytic estimates.
Bad input: one line on stderr and exit code 2.  A run that went unstable is reported and exits
with code 3 (its numbers are still written, flagged ``"unstable": true``).

JAX and the solver are imported inside each command, not at the top, so that ``--help`` and
bad-input errors answer at once.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

__all__ = ["main"]

EXIT_BAD_INPUT = 2
EXIT_UNSTABLE = 3


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_BAD_INPUT)


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _nonnegative_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _velocity_list(text):
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated velocities in m/s such as 100,200,300, got {text!r}") from None
    if not values or any(not v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"velocities must be positive m/s, got {text!r}")
    return values


def _common(p):
    p.add_argument("--nose", choices=("flat", "hemisphere", "cone"), default="flat")
    p.add_argument("--half-angle", type=_positive_float, default=30.0,
                   help="cone half-angle, degrees (aperture 2β = 60° is 30)")
    p.add_argument("--radius", type=_positive_float, default=0.01, help="nose radius, m")
    p.add_argument("--drive", choices=("constant", "free", "rod", "soft-rod"), default="constant",
                   help="constant velocity, free flight (--mass), the paper's steel measuring "
                        "rod, or its 0.3 GPa variant")
    p.add_argument("--mass", type=_positive_float, default=0.044, help="free-flight mass, kg")
    p.add_argument("--friction", type=_nonnegative_float, default=0.0,
                   help="Coulomb friction coefficient")
    p.add_argument("--cells-per-radius", type=int, default=8)
    p.add_argument("--duration", type=_positive_float, default=150e-6, help="s")
    p.add_argument("--filter-width", type=_positive_float, default=None,
                   help="Gaussian filter width (s) of the force record; the peak depends on it")
    p.add_argument("--float32", action="store_true", help="single precision (faster)")


def _build_parser():
    parser = _Parser(prog="jaxpen", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="one penetration run")
    _common(s)
    s.add_argument("--velocity", type=_positive_float, default=276.0, help="impact velocity, m/s")
    s.add_argument("--json", help="write the numbers to this JSON file")
    s.add_argument("--plot", help="write the force history to this PNG")
    s.add_argument("--vtk", metavar="DIR",
                   help="write particle snapshots (ParaView .vtu files and a .pvd series) here")
    s.add_argument("--snapshots", type=int, default=6,
                   help="number of evenly spaced particle snapshots for --vtk")
    w = sub.add_parser("sweep", help="a vmapped sweep over impact velocities")
    _common(w)
    w.add_argument("--velocities", type=_velocity_list, required=True,
                   help="comma-separated, m/s")
    w.add_argument("--csv", help="write the table to this CSV file")
    w.add_argument("--plot", help="write peak/quasi-steady force against velocity to this PNG")
    return parser


def _config(args, max_velocity, snapshot_times=()):
    from . import problems
    from .drives import ConstantVelocity, FreeFlight
    from .rod import MeasuringRod

    drive = {"constant": lambda: ConstantVelocity(), "free": lambda: FreeFlight(args.mass),
             "rod": lambda: MeasuringRod(radius=args.radius),
             "soft-rod": lambda: MeasuringRod(radius=args.radius, yield_stress=0.3e9)}[args.drive]()
    nose = problems.make_nose(args.nose, args.radius, args.half_angle)
    # the presets' geometry, with the drive chosen here (any SimConfig field overrides)
    return problems.constant_rate(nose, drive=drive, cells_per_radius=args.cells_per_radius,
                                  duration=args.duration, max_velocity=max_velocity,
                                  snapshot_times=tuple(snapshot_times),
                                  dtype="float32" if args.float32 else "float64")


def _measure(result, width):
    """Peak (smooth and hard), quasi-steady force and quasi-steady Cx of one Result."""
    from . import signals

    kw = {} if width is None else {"width": width}
    peak = signals.peak_force(result, **kw)
    peak_hard = signals.peak_force(result, hard=True, **kw)
    qs = signals.quasi_steady_force(result, **kw)
    cx = signals.quasi_steady_drag_coefficient(result, **kw)
    return peak, peak_hard, qs, cx


def _analytic(args, velocity, params):
    """The paper's estimates for this nose at ``velocity`` (m/s); plain floats."""
    from . import analytic

    out = {}
    if args.nose in ("flat", "hemisphere"):
        out["quasi_steady_force_3_1"] = float(
            analytic.quasi_steady_force(velocity, args.nose, params, radius=args.radius))
    if args.nose == "flat":
        out["peak_force_piston_shock"] = float(
            analytic.piston_shock(velocity, params).stress * math.pi * args.radius**2)
    if args.nose == "cone":
        for method in ("seed", "refined"):
            out[f"drag_coefficient_{method}"] = float(
                analytic.cone_drag_coefficient(velocity, args.half_angle, params, method=method))
    return out


def _run_simulate(args):
    import numpy as np

    from . import signals
    from .simulation import simulate
    from .soil import SandParams

    if args.vtk and args.snapshots < 1:
        raise ValueError(f"--snapshots must be >= 1 (got {args.snapshots})")
    times = (np.linspace(0.0, args.duration, args.snapshots + 1)[1:] if args.vtk else ())
    cfg = _config(args, max_velocity=args.velocity, snapshot_times=times)
    params = SandParams()
    started = time.perf_counter()
    result = simulate(cfg, params, args.velocity, args.friction, progress=True)
    peak, peak_hard, qs, cx = (float(x) for x in _measure(result, args.filter_width))
    elapsed = time.perf_counter() - started
    unstable = bool(np.asarray(result.unstable).any())
    width = args.filter_width or signals.DEFAULT_FILTER_WIDTH
    record = {
        "nose": args.nose, "half_angle_deg": args.half_angle if args.nose == "cone" else None,
        "radius": args.radius, "velocity": args.velocity, "drive": args.drive,
        "friction": args.friction, "cells_per_radius": args.cells_per_radius,
        "duration": args.duration, "filter_width": width,
        "peak_force": peak, "peak_force_hard": peak_hard, "quasi_steady_force": qs,
        "drag_coefficient": cx, "peak_to_quasi_steady": peak / qs if qs else None,
        "max_cfl": float(np.max(np.asarray(result.max_cfl))), "unstable": unstable,
        "wall_time_s": elapsed, "analytic": _analytic(args, args.velocity, params),
    }
    if result.rod_force is not None:
        record["rod_force_peak"] = float(np.max(np.asarray(result.rod_force)))
    print(f"{args.nose} nose at {args.velocity:g} m/s ({args.drive}, friction {args.friction:g}, "
          f"{args.cells_per_radius} cells per radius, {elapsed:.1f} s)")
    print(f"  peak force          {peak / 1e3:10.2f} kN   (Gaussian filter {width * 1e6:g} µs; "
          f"hard max {peak_hard / 1e3:.2f} kN)")
    print(f"  quasi-steady force  {qs / 1e3:10.2f} kN")
    print(f"  drag coefficient Cx {cx:10.3f}")
    for key, value in record["analytic"].items():
        unit = "" if key.startswith("drag") else " kN"
        print(f"  analytic {key:28s} {value / (1e3 if unit else 1):10.3f}{unit}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(record, fh, indent=2)
    if args.plot:
        _plot_history(result, width, args.plot)
    if args.vtk:
        from .vtk import write_series
        snap = result.snapshots
        files = write_series(args.vtk, snap.t, snap.r, snap.z, density=snap.density,
                             pressure=snap.pressure, velocity=snap.velocity)
        print(f"  wrote {len(files) - 1} particle snapshots to {args.vtk} "
              f"(open {files[-1]} in ParaView)")
    if unstable:
        sys.stderr.write("jaxpen: warning: the run went unstable (NaN or CFL > 1); its numbers "
                         "are not trustworthy — lower the CFL factor or raise the resolution\n")
        return EXIT_UNSTABLE
    return 0


def _plot_history(result, width, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from . import signals

    t = np.asarray(result.t) * 1e6
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(t, np.asarray(result.force) / 1e3, color="0.7", lw=0.8, label="contact force (raw)")
    ax.plot(t, np.asarray(signals.filtered(result, width)) / 1e3, "k",
            label=f"filtered (Gaussian {width * 1e6:g} µs)")
    if result.rod_force is not None:
        ax.plot(t, np.asarray(result.rod_force) / 1e3, "C3--", label="rod gauge force")
    ax.set_xlabel("time (µs)")
    ax.set_ylabel("resistance force (kN)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _run_sweep(args):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .simulation import simulate
    from .soil import SandParams

    velocities = args.velocities
    cfg = _config(args, max_velocity=max(velocities))
    params = SandParams()
    width = args.filter_width

    started = time.perf_counter()
    results = jax.vmap(lambda v: simulate(cfg, params, v, args.friction))(jnp.asarray(velocities))
    peak, peak_hard, qs, cx = (np.asarray(x) for x in jax.vmap(lambda r: _measure(r, width))(results))
    unstable = np.asarray(results.unstable).any(axis=-1)
    elapsed = time.perf_counter() - started
    rows = []
    for i, v in enumerate(velocities):
        row = {"velocity": v, "peak_force": float(peak[i]), "peak_force_hard": float(peak_hard[i]),
               "quasi_steady_force": float(qs[i]), "drag_coefficient": float(cx[i]),
               "unstable": bool(unstable[i])}
        row.update(_analytic(args, v, params))
        rows.append(row)
    print(f"{args.nose} nose, {len(velocities)} velocities in one vmapped run ({elapsed:.1f} s)")
    print(f"  {'V (m/s)':>8} {'peak (kN)':>10} {'q-s (kN)':>10} {'Cx':>7}   analytic")
    for row in rows:
        extra = ", ".join(f"{k}={v / 1e3:.1f} kN" if "force" in k else f"{k}={v:.3f}"
                          for k, v in row.items() if k.endswith(("3_1", "shock", "seed", "refined")))
        flag = "  UNSTABLE" if row["unstable"] else ""
        print(f"  {row['velocity']:8.1f} {row['peak_force'] / 1e3:10.2f} "
              f"{row['quasi_steady_force'] / 1e3:10.2f} {row['drag_coefficient']:7.3f}   {extra}{flag}")
    if args.csv:
        import csv
        keys = list(rows[0])
        with open(args.csv, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
    if args.plot:
        _plot_sweep(args, rows, params)
    if unstable.any():
        sys.stderr.write("jaxpen: warning: some runs went unstable (flagged in the table)\n")
        return EXIT_UNSTABLE
    return 0


def _plot_sweep(args, rows, params):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    v = np.array([r["velocity"] for r in rows])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if args.nose == "cone":
        ax.plot(v, [r["drag_coefficient"] for r in rows], "ko-", label="MPM  Cx")
        vv = np.linspace(v.min(), v.max(), 60)
        for method, style in (("seed", "C0-."), ("refined", "C3--")):
            ax.plot(vv, [_analytic(args, x, params)[f"drag_coefficient_{method}"] for x in vv],
                    style, label=f"analytic ({method})")
        ax.set_ylabel("drag coefficient Cx")
    else:
        ax.plot(v, [r["peak_force"] / 1e3 for r in rows], "ko-", label="MPM peak")
        ax.plot(v, [r["quasi_steady_force"] / 1e3 for r in rows], "ks--", label="MPM quasi-steady")
        vv = np.linspace(v.min(), v.max(), 60)
        an = [_analytic(args, x, params) for x in vv]
        ax.plot(vv, [a["quasi_steady_force_3_1"] / 1e3 for a in an], "C0-", label="(3.1), Cx = 1")
        if args.nose == "flat":
            ax.plot(vv, [a["peak_force_piston_shock"] / 1e3 for a in an], "C3-.",
                    label="piston shock σ·S")
        ax.set_ylabel("force (kN)")
    ax.set_xlabel("impact velocity (m/s)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)


def main(argv=None) -> int:
    args = _build_parser().parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", not args.float32)
    try:
        if args.command == "simulate":
            return _run_simulate(args)
        return _run_sweep(args)
    except ValueError as err:
        sys.stderr.write(f"jaxpen: error: {str(err).splitlines()[0]}\n")
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    raise SystemExit(main())
