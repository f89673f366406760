"""``jaxpen-calibrate``: fit soil constants to a CSV of tests from the command line.

Example::

    jaxpen-calibrate calibrate/data/twin.csv --free M,n,A,B,G,alpha --model analytic \\
        --out out/calib --optimizer lm --max-iter 50
    jaxpen-calibrate fig9_cone30_peak.csv --nose cone --half-angle 30 \\
        --quantity peak_force --uncertainty 10% --source "digitised, Fig. 9" --model analytic

Bad input (unreadable file, bad rows, unknown constants, a state of another fit) prints one
line per problem to stderr and exits with status 2; nothing is fitted.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main", "parse_args"]


def _parser():
    p = argparse.ArgumentParser(
        prog="jaxpen-calibrate",
        description="Fit Grigoryan's sand constants to measured peak / quasi-steady forces.")
    p.add_argument("data", help="CSV of tests (columns: nose, half_angle_deg, velocity, quantity, "
                                "value, uncertainty, source[, radius]) or a two-column "
                                "'velocity,value' export with the metadata options below")
    p.add_argument("--free", default="M,n,A,B,G,alpha",
                   help="comma-separated constants to fit (default M,n,A,B,G,alpha)")
    p.add_argument("--model", default="analytic", choices=("mpm", "analytic", "piston"),
                   help="forward model (default analytic: seconds; mpm: the full solver)")
    p.add_argument("--resolution", type=int, default=6,
                   help="MPM cells per nose radius (model mpm only; default 6)")
    p.add_argument("--max-duration", type=float, default=400e-6,
                   help="MPM: longest simulated time per test, s (default 4e-4)")
    p.add_argument("--out", default="out/calibrate", help="output directory (state, results)")
    p.add_argument("--resume", action="store_true",
                   help="continue the fit saved in --out (same data, model and constants)")
    p.add_argument("--optimizer", default="lm", choices=("lm", "adam", "lbfgs"))
    p.add_argument("--max-iter", type=int, default=50, help="iterations in all (default 50)")
    p.add_argument("--start", default="",
                   help="starting values, e.g. 'M=1.5e9,n=2' (default: the paper's constants)")
    p.add_argument("--learning-rate", type=float, default=0.05, help="adam step (default 0.05)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    g = p.add_argument_group("metadata for a two-column (velocity, value) file")
    g.add_argument("--nose", choices=("flat", "hemisphere", "cone"))
    g.add_argument("--half-angle", type=float, help="cone half-angle, degrees")
    g.add_argument("--quantity", choices=("peak_force", "quasi_steady_force", "drag_coefficient"))
    g.add_argument("--uncertainty", help="absolute (SI) or a percentage such as 10%%")
    g.add_argument("--source", help="where the numbers come from (e.g. 'digitised, Fig. 9')")
    g.add_argument("--radius", type=float, help="body radius, m (default 0.01)")
    return p


def parse_args(argv=None):
    return _parser().parse_args(argv)


def _fail(lines) -> int:
    for line in lines:
        print(f"jaxpen-calibrate: error: {line}", file=sys.stderr)
    return 2


def _parse_start(text, problems):
    start = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, _, val = item.partition("=")
        try:
            start[name.strip()] = float(val)
        except ValueError:
            problems.append(f"--start item {item!r} is not NAME=NUMBER")
    return start


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    args = parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)  # calibration runs in float64 (DESIGN.md §2)

    from . import data as data_mod
    from .fit import TRANSFORMS, StateMismatch, fit
    from .model import make_model
    from .report import summary_table, write_report

    problems = []
    free = tuple(s.strip() for s in args.free.split(",") if s.strip())
    for name in free:
        if name not in TRANSFORMS:
            problems.append(f"--free: unknown constant {name!r}; choose from "
                            f"{', '.join(TRANSFORMS)}")
    start = _parse_start(args.start, problems)
    for name in start:
        if name not in free:
            problems.append(f"--start: {name!r} is not among the free constants {','.join(free)}")
    if args.max_iter < 0:
        problems.append("--max-iter must be >= 0")
    if args.resolution < 1:
        problems.append("--resolution must be >= 1 cells per radius")
    tests = None
    try:
        tests = data_mod.load_tests(args.data, nose=args.nose, half_angle_deg=args.half_angle,
                                    quantity=args.quantity, uncertainty=args.uncertainty,
                                    source=args.source, radius=args.radius)
    except data_mod.DataError as e:
        problems.extend(e.lines())
    except OSError as e:
        problems.append(f"cannot read {args.data}: {e.strerror or e}")
    if problems:
        return _fail(problems)
    try:
        model = (make_model("mpm", resolution=args.resolution, max_duration=args.max_duration)
                 if args.model == "mpm" else make_model(args.model))
        result = fit(tests, model, free=free, start=start or None, optimizer=args.optimizer,
                     max_iter=args.max_iter, state_dir=args.out, resume=args.resume,
                     progress=not args.no_progress, learning_rate=args.learning_rate)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the state after the last finished iteration is in {args.out}; "
              "continue with the same command plus --resume", file=sys.stderr)
        return 130
    except (StateMismatch, FileNotFoundError) as e:
        return _fail([str(e)])
    except ValueError as e:
        return _fail(str(e).splitlines())
    if result.skipped:
        print(f"note: model '{model.name}' cannot predict {len(result.skipped)} row(s); "
              f"skipped (listed in result.json): {result.skipped[0]['why']}", file=sys.stderr)
    used = tests.select(model.supported(tests))
    write_report(result, used, args.out, model=model, plots=not args.no_plots)
    print(summary_table(result, start=result.start))
    print(f"{result.message}; loss {result.loss:.4g} after {result.iterations} iterations; "
          f"results in {os.path.join(args.out, 'result.json')}")
    for d in result.undetermined:
        print(f"not determined by these data: {d['direction']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
