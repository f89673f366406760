"""``jaxpen-calibrate``: fit soil constants to a CSV of tests from the command line.

Example::

    jaxpen-calibrate calibrate/data/twin.csv --free M,n,A,B,G,alpha --model analytic \\
        --out out/calib --optimizer lm --max-iter 50
    jaxpen-calibrate fig9_cone30_peak.csv --nose cone --half-angle 30 \\
        --quantity peak_force --uncertainty 10% --source "digitised, Fig. 9" --model analytic

With ``--model mpm`` the fit is multi-fidelity (:mod:`calibrate.stages`): the analytic
surrogate first, then the MPM solver at each ``--resolution`` in turn (e.g. ``4,6``), each
stage from the previous answer; with two or more resolutions the table gives every constant's
discretisation uncertainty (its shift between the two finest) beside its statistical error.
With ``--extrapolate N`` (or ``inf``) the last stage fits the two finest resolutions
Richardson-extrapolated to ``N`` cells per radius, and the discretisation uncertainty is how
much the answer depends on the assumed order of convergence (``--order``, default 1).
Every iteration prints its time and the time left; ``--resume`` continues across stages.

Bad input (unreadable file, bad rows, unknown or repeated constants, an option given twice,
an option that does not apply to the model, an output folder that cannot be written, a state
of another fit or a corrupted one) prints one line per problem to stderr and exits with status
2; nothing is fitted.  With ``--model mpm`` the cost of one Jacobian evaluation is printed, and
a fit over the memory budget is refused unless ``--force``.
"""

from __future__ import annotations

import os
import sys

from jaxpen import validation
from jaxpen.observables import OBSERVABLES
from jaxpen.problems import NOSES

__all__ = ["main", "parse_args"]

#: MPM cells per radius of the stages when ``--resolution`` is not given
DEFAULT_RESOLUTIONS = (4, 6)


def _parser():
    num = validation.arg_number
    p = validation.OneLineParser(
        prog="jaxpen-calibrate",
        description="Fit soil constants (Grigoryan's sand by default) to measured peak / "
                    "quasi-steady forces.")
    p.add_argument("data", help="CSV of tests (columns: nose, half_angle_deg, velocity, quantity, "
                                "value, uncertainty, source[, radius]) or a two-column "
                                "'velocity,value' export with the metadata options below")
    p.add_argument("--free", default=None,
                   help="comma-separated constants to fit (default: the soil model's, for "
                        "Grigoryan's sand M,n,A,B,G,alpha)")
    p.add_argument("--soil", metavar="FILE.json",
                   help='the soil model and its fixed constants, a JSON object {"model": '
                        '"grigoryan" | "tabulated", constant: value, ...} (default the paper\'s '
                        "sand); a tabulated soil fits with --model mpm or piston")
    p.add_argument("--model", default="analytic", choices=("mpm", "analytic", "piston"),
                   help="forward model (default analytic: seconds; mpm: the full solver)")
    p.add_argument("--resolution", type=_resolutions,
                   help="MPM cells per nose radius, one value or several coarse to fine, e.g. "
                        "4,6 (model mpm only; default 4,6)")
    p.add_argument("--extrapolate", metavar="N|inf", type=_target,
                   help="fit the two finest --resolution runs Richardson-extrapolated to N "
                        "cells per radius (inf: the continuum, for measurements; the "
                        "resolution synthetic data were made at, for a twin experiment) "
                        "instead of the finest alone (model mpm only)")
    p.add_argument("--order", type=num(0, 10, lo_open=True),
                   help="assumed order of convergence of --extrapolate (default 1)")
    p.add_argument("--jacobian", choices=("exact", "broyden", "difference"),
                   help="MPM stages: jacfwd at every accepted point (exact, default), or one at "
                        "the start / inherited from the coarser stage and Broyden-updated "
                        "(broyden: an iteration costs one forward run; approximate standard "
                        "errors), or Broyden-updated from forward differences at each stage's "
                        "start (difference: one forward run per constant) (model mpm only)")
    p.add_argument("--max-duration", type=num(0, 0.01, lo_open=True, unit="s"),
                   help="MPM: longest simulated time per test, s (model mpm only; default 4e-4)")
    p.add_argument("--dtype", choices=("float64", "float32"),
                   help="MPM: precision of the solver runs (default float64; float32 is 1.5 x "
                        "faster, predictions within 4e-4; the fit stays float64) (model mpm "
                        "only)")
    p.add_argument("--force", action="store_true",
                   help="MPM: fit even above the memory budget "
                        f"({validation.MEMORY_BUDGET / 2**30:g} GiB)")
    p.add_argument("--out", default="out/calibrate", help="output directory (state, results)")
    p.add_argument("--resume", action="store_true",
                   help="continue the fit saved in --out (same data, model and constants)")
    p.add_argument("--optimizer", default="lm", choices=("lm", "adam", "lbfgs"))
    p.add_argument("--max-iter", type=num(0, 100_000, integer=True), default=50,
                   help="iterations in all (default 50)")
    p.add_argument("--start", default="",
                   help="starting values, e.g. 'M=1.5e9,n=2' (default: the paper's constants)")
    p.add_argument("--learning-rate", type=num(0, 10, lo_open=True),
                   help="adam step (optimizer adam only; default 0.05)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    g = p.add_argument_group("metadata for a two-column (velocity, value) file")
    g.add_argument("--nose", choices=tuple(NOSES))
    g.add_argument("--half-angle", type=num(*validation.HALF_ANGLE_RANGE, unit="deg",
                                            hint=validation.HINTS["half_angle"]),
                   help="cone half-angle, degrees")
    g.add_argument("--quantity", choices=tuple(OBSERVABLES))
    g.add_argument("--uncertainty", help="absolute (SI) or a percentage such as 10%%")
    g.add_argument("--source", help="where the numbers come from (e.g. 'digitised, Fig. 9')")
    g.add_argument("--radius", type=num(*validation.RADIUS_RANGE, unit="m",
                                        hint=validation.HINTS["radius"]),
                   help="body radius, m (default 0.01)")
    return p


def _target(text):
    import argparse
    if text.strip().lower() in ("inf", "infinity", "continuum"):
        return float("inf")
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a resolution in cells per radius "
                                         "(a number > 0) or inf for the continuum")
    return value


def _resolutions(text):
    """``"4,6"`` -> ``(4, 6)``: integers >= the minimum, increasing."""
    import argparse
    one = validation.arg_number(validation.MIN_CELLS_PER_RADIUS, None, integer=True,
                                hint=validation.HINTS["cells_per_radius"])
    values = tuple(one(t.strip()) for t in text.split(","))
    if any(b <= a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"{text!r}: give the resolutions coarse to fine, each "
                                         "once (e.g. 4,6)")
    return values


def parse_args(argv=None):
    return _parser().parse_args(argv)


def _fail(lines) -> int:
    for line in lines:
        print(f"jaxpen-calibrate: error: {line}", file=sys.stderr)
    return 2


def _parse_free(text, known, problems):
    free = tuple(s.strip() for s in text.split(",") if s.strip())
    if not free:
        problems.append("--free is empty; give constants such as --free A,B")
    for name in free:
        if name not in known:
            problems.append(f"--free: unknown constant {name!r}; choose from {', '.join(known)}")
    repeated = sorted({n for n in free if free.count(n) > 1})
    if repeated:
        problems.append(f"--free: {', '.join(repeated)} given more than once; give each once")
    return free


def _parse_start(text, free, problems):
    start = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, _, val = item.partition("=")
        name = name.strip()
        try:
            value = validation.number(f"--start {name}", val)
        except ValueError:
            problems.append(f"--start item {item!r} is not NAME=NUMBER (a finite number)")
            continue
        if name in start:
            problems.append(f"--start: {name} given twice; give it once")
        elif name not in free:
            problems.append(f"--start: {name!r} is not among the free constants {','.join(free)}")
        start[name] = value
    return start


def _option_problems(args):
    """Options that do not apply to the chosen model / optimiser (silently ignored before)."""
    problems = []
    if args.model != "mpm":
        for flag, value in (("--resolution", args.resolution),
                            ("--max-duration", args.max_duration),
                            ("--jacobian", args.jacobian), ("--dtype", args.dtype),
                            ("--extrapolate", args.extrapolate), ("--order", args.order)):
            if value is not None:
                problems.append(f"{flag} applies to --model mpm only (got --model {args.model}); "
                                "drop it")
    if args.model == "mpm" and args.extrapolate is not None:
        res = args.resolution or DEFAULT_RESOLUTIONS
        if len(res) < 2:
            problems.append(f"--extrapolate needs two resolutions at least (got --resolution "
                            f"{res[0]}); give e.g. --resolution 4,7")
        elif not args.extrapolate > res[-1]:
            problems.append(f"--extrapolate {args.extrapolate:g} is not finer than the finest "
                            f"resolution {res[-1]}; give a larger N, or inf")
    if args.order is not None and args.extrapolate is None:
        problems.append("--order applies to --extrapolate only; drop it or give --extrapolate")
    if args.jacobian in ("broyden", "difference") and args.optimizer != "lm":
        problems.append(f"--jacobian {args.jacobian} needs --optimizer lm (got "
                        f"{args.optimizer})")
    if args.learning_rate is not None and args.optimizer != "adam":
        problems.append(f"--learning-rate applies to --optimizer adam only (got "
                        f"{args.optimizer}); drop it")
    if args.half_angle is not None and args.nose not in (None, "cone"):
        problems.append(f"--half-angle applies to --nose cone only (got --nose {args.nose})")
    try:
        validation.check_output_dir(args.out, "--out")
        if os.path.realpath(args.out) == os.path.realpath(args.data):
            problems.append(f"--out {args.out} is the data file; give a folder")
    except ValueError as err:
        problems.append(str(err))
    return problems


def _mpm_cost(model, tests, n_free, force, soil):
    """Print the cost of one Jacobian evaluation of the MPM model (its largest nose group) and
    refuse it above the memory budget unless ``force`` (``ValueError``)."""
    import numpy as np

    groups = {}
    for m in tests:
        groups.setdefault(m.configuration, set()).add(m.velocity)
    worst = None
    for (nose, half, radius), velocities in groups.items():
        for v in model.batches(model.nose(nose, half, radius), velocities):
            cfg = model.config(nose, half, radius, v,
                               model.wave_speed_level(float(np.max(v)), soil))
            validation.check_run(cfg, soil, v, 0.0)
            cost = validation.estimate_cost(cfg, batch=len(v), tangents=n_free)
            worst = cost if worst is None or cost.memory > worst.memory else worst
    print(f"estimate (one Jacobian, largest batch, {n_free} tangents, "
          f"{model.resolution} cells/R): {worst.summary()}")
    validation.check_memory(worst, force=force)


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    args = parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)  # calibration runs in float64: the gradient checks and LM steps need it

    from jaxpen.soil import SandParams, load_soil

    from . import data as data_mod

    from .fit import fit
    from .state import StateMismatch
    from .model import MODELS, make_model
    from .console import brief, report_line
    from .report import discretisation_notes, summary_table, write_report

    problems = _option_problems(args)
    base = SandParams()
    if args.soil:
        try:
            base = load_soil(args.soil)
        except ValueError as err:
            problems.append(f"--soil: {err}")
    free = (_parse_free(args.free, type(base).fit_transforms, problems) if args.free is not None
            else type(base).default_free)
    start = _parse_start(args.start, free, problems)
    if start and not problems:
        try:
            base.replace(**start)  # a usable soil to start from (finite, monotone)
        except ValueError as err:
            problems.append(f"--start: {err}")
    try:
        MODELS[args.model].check_soil(base)
    except ValueError as err:
        problems.append(f"--model {args.model}: {err}")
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
    staged = None
    try:
        if args.model == "mpm":
            from .stages import Stage, fit_stages
            resolutions = args.resolution or DEFAULT_RESOLUTIONS
            precision = {"dtype": args.dtype} if args.dtype else {}
            models = [make_model("mpm", resolution=c, max_duration=args.max_duration or 400e-6,
                                 **precision) for c in resolutions]
            for m in models:
                _mpm_cost(m, tests.select(m.supported(tests)), len(free), args.force, base)
            if args.extrapolate is not None:
                from .model import ExtrapolatedModel
                target = None if args.extrapolate == float("inf") else args.extrapolate
                models[-1] = ExtrapolatedModel(models[-2], models[-1], order=args.order or 1.0,
                                               target_resolution=target)
            model = models[-1]
            # the analytic surrogate starts the chain where it can predict with the soil
            surrogate = make_model("analytic")
            stages = ([Stage(surrogate, max_iter=args.max_iter)]
                      if surrogate.predicts_with(base) else [])
            stages += [Stage(m, max_iter=args.max_iter, jacobian=args.jacobian or "exact")
                       for m in models]
            staged = fit_stages(tests, stages, free=free, start=start or None, base=base,
                                optimizer=args.optimizer, state_dir=args.out, resume=args.resume,
                                progress=not args.no_progress, ftol=1e-3, xtol=1e-3,
                                learning_rate=0.05 if args.learning_rate is None
                                else args.learning_rate)
            result = staged.final
        else:
            model = make_model(args.model)
            result = fit(tests, model, free=free, start=start or None, base=base,
                         optimizer=args.optimizer,
                         max_iter=args.max_iter, state_dir=args.out, resume=args.resume,
                         progress=not args.no_progress,
                         learning_rate=0.05 if args.learning_rate is None else args.learning_rate)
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
    write_report(result, used, args.out, model=model, plots=not args.no_plots, staged=staged)
    if staged is not None:
        for st in staged.stages:
            print(f"stage {st['name']}: {st['iterations']} iterations, {st['elapsed_s']:.0f} s; "
                  f"{brief(st['message'])}")
    chain_start = ({n: start.get(n, float(getattr(base, n))) for n in free}
                   if staged is not None else result.start)
    if staged is not None and staged.discretisation is None:
        print("(one MPM resolution: give two, e.g. --resolution 4,6, for the discretisation "
              "uncertainty)")
    for line in discretisation_notes(staged):
        print(line)
    print(f"{brief(result.message)}; loss {result.loss:.4g} after {result.iterations} "
          "iterations")
    for d in result.undetermined:
        print(f"not determined by these data: {d['direction']}")
    for problem in result.params_soil.problems():
        print(f"jaxpen-calibrate: warning: the fitted constants are not a usable soil: {problem}",
              file=sys.stderr)
    # the table last, then where the report is
    print()
    print(summary_table(result, start=chain_start,
                        discretisation=staged.discretisation if staged else None))
    print(report_line(args.out, not args.no_plots))
    return 0


if __name__ == "__main__":
    sys.exit(main())
