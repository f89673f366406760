"""``jaxpen-calibrate``: fit soil constants to a CSV of tests from the command line.

Example::

    jaxpen-calibrate calibrate/data/twin_analytic.csv --free n,A,B,alpha --model analytic \\
        --out out/calib --optimizer lm --max-iter 50
    jaxpen-calibrate fig9_cone30_peak.csv --nose cone --half-angle 30 \\
        --quantity peak_force --uncertainty 10% --source "digitised, Fig. 9" --model analytic
    jaxpen-calibrate my_tests.csv --model mpm --free n,A,alpha --out out/fit

With ``--model mpm`` the fit is a chain of stages, each from the previous answer, built by
:func:`calibrate.stages.mpm_chain` as for ``make demo``: the analytic surrogate (30 iterations,
where it can predict with the soil), then the MPM solver, its runs in float32 (``--dtype``; the
fit itself is float64).  By default the solver runs at 4 and 7 cells per radius
(``--resolution``) and the working stage fits the two finest resolutions Richardson-extrapolated
to the continuum (``--extrapolate inf``; ``--extrapolate N``: to N cells per radius, the
resolution synthetic data were made at), assuming order ``--order`` (default 2, the solver's
order for the hemisphere and the cone at these resolutions), from a Jacobian by forward
differences of its coarser resolution at its start, then Broyden-updated; resolutions coarser
than those two are fitted before it.  At its answer one more run of every test at
``--check-resolution`` cells per radius (default 10, where finer than the finest resolution;
0: none) gives the second extrapolation pair.  ``--no-extrapolate`` fits every resolution in
turn, the finest last, from one ``jacfwd`` at the coarsest, then Broyden-updated.
``--jacobian`` gives every MPM stage one kind instead; with ``--optimizer adam`` or ``lbfgs``
every stage takes the gradient.  The table gives every constant's
statistical error and its discretisation uncertainty (extrapolated: how much the answer depends
on the assumed order, or what the pair of the finest resolution and the check resolution
changes, whichever is larger; otherwise the shift between the two finest resolutions).  ``--max-iter``
is the MPM stages' iterations in all, split over them in proportion to their default budgets (10
for the extrapolated stage, 4 for each coarser one, 3 for the finest of a plain chain: by
default 10); the surrogate's are extra.  Every iteration prints its time and the time left;
``--resume`` continues across stages.

Before the first run the command prints the estimated cost of the MPM stages, in solver runs
and minutes on a 2-core CPU (compilation excluded), and refuses a fit estimated over
``--time-budget`` (minutes, default 60) or over the memory budget unless ``--force``.

Run as the command, it keeps the compiled programs in JAX's persistent compilation cache
(:func:`calibrate.compilation.enable_cache`: ``$JAXPEN_CACHE_DIR``, else ``.cache/jax`` in the
working directory; off with ``--no-cache`` or ``JAXPEN_CACHE_DIR=``), so that a repeated fit
loads its MPM programs instead of compiling them, and the solver's results in the run store
(:mod:`calibrate.runstore`: ``$JAXPEN_RUN_STORE``, else ``.cache/runs``; off with ``--no-cache``
or ``JAXPEN_RUN_STORE=``), so that a run it has made at the same constants is read back, not
made again (a resumed or repeated fit).  It prints its count of compilations and of runs before
the table.

Bad input (unreadable file, bad rows, unknown or repeated constants, an option given twice,
an option that does not apply to the model, an output folder that cannot be written, a state
of another fit or a corrupted one, a fit over a budget) prints one line per problem to stderr
and exits with status 2; nothing is fitted.
"""

from __future__ import annotations

import os
import sys

from jaxpen import validation
from jaxpen.observables import OBSERVABLES
from jaxpen.problems import NOSES

from .stages import (COARSE_BUDGET, FINEST_BUDGET, MPM_CHECK_RESOLUTION, MPM_ORDER,
                     MPM_RESOLUTIONS, SURROGATE_BUDGET, WORKING_BUDGET)

__all__ = ["main", "parse_args"]

#: minutes the MPM stages of a fit may be estimated to take without ``--force``
DEFAULT_TIME_BUDGET = 60.0
#: iterations of a fit with another model when ``--max-iter`` is not given
DEFAULT_MAX_ITER = 50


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
    res = ",".join(map(str, MPM_RESOLUTIONS))
    p.add_argument("--resolution", type=_resolutions,
                   help="MPM cells per nose radius, one value or several coarse to fine "
                        f"(model mpm only; default {res})")
    p.add_argument("--extrapolate", metavar="N|inf", type=_target,
                   help="the working stage fits the two finest --resolution runs "
                        "Richardson-extrapolated to N cells per radius, after any coarser "
                        "resolutions: inf, the continuum, for measurements (default inf); N, "
                        "the resolution synthetic data were made at, for a twin experiment "
                        "(model mpm only)")
    p.add_argument("--no-extrapolate", action="store_true",
                   help="fit every --resolution in turn and the finest alone last, instead of "
                        "extrapolating (model mpm only)")
    p.add_argument("--order", type=num(0, 10, lo_open=True),
                   help="assumed order of convergence of the extrapolation (model mpm "
                        f"only; default {MPM_ORDER:g}, the solver's for the hemisphere and the "
                        "cone between 4 and 7 cells per radius)")
    p.add_argument("--check-resolution", metavar="N", type=num(0, 64, integer=True),
                   help="one more run of every test at N cells per radius (finer than the "
                        "finest --resolution) at the extrapolated answer: the second "
                        "extrapolation pair of the discretisation uncertainty, which is then "
                        "the larger of its shift and the assumed order's (model mpm, "
                        f"extrapolated only; default {MPM_CHECK_RESOLUTION} where finer than "
                        "the finest resolution, as make demo; 0: none)")
    p.add_argument("--jacobian", choices=("exact", "broyden", "difference"),
                   help="every MPM stage: jacfwd at every accepted point (exact: an iteration "
                        "costs 1 + (number of free constants) forward runs), or one at the "
                        "start / inherited from the coarser stage and Broyden-updated "
                        "(broyden: an iteration costs one forward run; approximate standard "
                        "errors), or Broyden-updated from forward differences of the stage's "
                        "model at its start (difference: one forward run per constant); "
                        "default: differences of the coarser resolution at the extrapolated "
                        "stage's start, one jacfwd at the first other stage, and Broyden "
                        "updates (model mpm only)")
    p.add_argument("--max-duration", type=num(0, 0.01, lo_open=True, unit="s"),
                   help="MPM: longest simulated time per test, s (model mpm only; default 4e-4)")
    p.add_argument("--dtype", choices=("float64", "float32"),
                   help="MPM: precision of the solver runs (default float32: 1.5 x faster than "
                        "float64, predictions within 4e-4; the fit stays float64) (model mpm "
                        "only)")
    p.add_argument("--time-budget", metavar="MINUTES", type=num(0, None, lo_open=True,
                                                                unit="min"),
                   help="MPM: the longest the MPM stages may be estimated to take, minutes "
                        "on a 2-core CPU, compilation excluded; a longer fit is refused "
                        f"unless --force (model mpm only; default {DEFAULT_TIME_BUDGET:g})")
    p.add_argument("--force", action="store_true",
                   help="MPM: fit even above the memory budget "
                        f"({validation.MEMORY_BUDGET / 2**30:g} GiB) or the --time-budget")
    p.add_argument("--out", default="out/calibrate", help="output directory (state, results)")
    p.add_argument("--resume", action="store_true",
                   help="continue the fit saved in --out (same data, model and constants)")
    p.add_argument("--optimizer", default="lm", choices=("lm", "adam", "lbfgs"))
    p.add_argument("--max-iter", type=num(0, 100_000, integer=True),
                   help="iterations in all: with --model mpm the MPM stages', split over them "
                        "in proportion to their default budgets (at least one each, the rest "
                        f"to the last); default the chain's own: {COARSE_BUDGET} per "
                        "resolution below the working stage, and "
                        f"{WORKING_BUDGET} for the extrapolated stage or {FINEST_BUDGET} for "
                        f"the finest alone ({WORKING_BUDGET} for the default {res}); the "
                        f"analytic surrogate's {SURROGATE_BUDGET} at the start are extra. "
                        f"Other models: the fit's (default {DEFAULT_MAX_ITER})")
    p.add_argument("--start", default="",
                   help="starting values, e.g. 'M=1.5e9,n=2' (default: the paper's constants)")
    p.add_argument("--learning-rate", type=num(0, 10, lo_open=True),
                   help="adam step (optimizer adam only; default 0.05)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--no-cache", action="store_true",
                   help="compile every program and make every run afresh, without JAX's "
                        "persistent compilation cache (default: in $JAXPEN_CACHE_DIR, else "
                        ".cache/jax; JAXPEN_CACHE_DIR= also turns it off) or the run store "
                        "(default: in $JAXPEN_RUN_STORE, else .cache/runs)")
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
                                         "(a number > 0) or inf for the continuum (or "
                                         "--no-extrapolate)")
    return value


def _resolutions(text):
    """``"4,7"`` -> ``(4, 7)``: integers >= the minimum, increasing."""
    import argparse
    one = validation.arg_number(validation.MIN_CELLS_PER_RADIUS, None, integer=True,
                                hint=validation.HINTS["cells_per_radius"])
    values = tuple(one(t.strip()) for t in text.split(","))
    if any(b <= a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"{text!r}: give the resolutions coarse to fine, each "
                                         "once (e.g. 4,7)")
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


def _mpm_target(args):
    """What the MPM chain extrapolates to: ``None`` (not extrapolated: ``--no-extrapolate``, or
    one resolution without ``--extrapolate``), a number of cells per radius, or ``inf``."""
    if args.no_extrapolate or (args.extrapolate is None
                               and len(args.resolution or MPM_RESOLUTIONS) < 2):
        return None
    return float("inf") if args.extrapolate is None else args.extrapolate


def _check_resolution(args):
    """The check run's cells per radius: ``--check-resolution`` (0: none), else
    :data:`~calibrate.stages.MPM_CHECK_RESOLUTION` for an extrapolated fit whose finest
    resolution is coarser; ``None``: no check run."""
    if args.check_resolution is not None:
        return args.check_resolution or None
    finest = (args.resolution or MPM_RESOLUTIONS)[-1]
    extrapolated = _mpm_target(args) is not None
    return MPM_CHECK_RESOLUTION if extrapolated and MPM_CHECK_RESOLUTION > finest else None


def _option_problems(args):
    """Options that do not apply to the chosen model / optimiser (silently ignored before)."""
    problems = []
    if args.model != "mpm":
        for flag, value in (("--resolution", args.resolution),
                            ("--max-duration", args.max_duration),
                            ("--jacobian", args.jacobian), ("--dtype", args.dtype),
                            ("--extrapolate", args.extrapolate),
                            ("--no-extrapolate", args.no_extrapolate or None),
                            ("--order", args.order), ("--time-budget", args.time_budget),
                            ("--check-resolution", args.check_resolution)):
            if value is not None:
                problems.append(f"{flag} applies to --model mpm only (got --model {args.model}); "
                                "drop it")
    else:
        res = args.resolution or MPM_RESOLUTIONS
        if args.no_extrapolate and args.extrapolate is not None:
            problems.append("--extrapolate and --no-extrapolate contradict each other; give "
                            "one")
        elif args.extrapolate is not None and len(res) < 2:
            problems.append(f"--extrapolate needs two resolutions at least (got --resolution "
                            f"{res[0]}); give e.g. --resolution 4,7")
        elif args.extrapolate is not None and not args.extrapolate > res[-1]:
            problems.append(f"--extrapolate {args.extrapolate:g} is not finer than the finest "
                            f"resolution {res[-1]}; give a larger N, or inf")
        elif args.order is not None and _mpm_target(args) is None:
            problems.append("--order applies to an extrapolated fit only (two resolutions or "
                            "more, without --no-extrapolate); drop it")
        elif args.check_resolution is not None and _mpm_target(args) is None:
            problems.append("--check-resolution applies to an extrapolated fit only (two "
                            "resolutions or more, without --no-extrapolate); drop it")
        elif args.check_resolution and not args.check_resolution > res[-1]:
            problems.append(f"--check-resolution {args.check_resolution} is not finer than the "
                            f"finest resolution {res[-1]}; give a larger N")
        n_stages = len(res) - 1 if _mpm_target(args) is not None else len(res)
        if args.max_iter is not None and 0 < args.max_iter < n_stages:
            problems.append(f"--max-iter {args.max_iter} is fewer than the {n_stages} MPM "
                            f"stages (one iteration each at least); give {n_stages} or more, "
                            "or 0 to evaluate the start only")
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


def _groups(model, tests, soil):
    """The ``(config, velocities)`` of every (nose, batch of velocities) group an evaluation of
    the MPM model ``model`` on ``tests`` runs once (:meth:`MPMModel.runs`, its step sized for
    ``soil``), each checked (``ValueError``)."""
    out = []
    for cfg, v, _ in model.runs(tests, model.static_key(tests, soil)):
        validation.check_run(cfg, soil, v, 0.0)
        out.append((cfg, v))
    return out


def _mpm_cost(stages, tests, free, force, soil, time_budget):
    """Print the estimated cost of the MPM ``stages`` (solver runs and minutes) and refuse it
    (``ValueError``) above the memory budget or ``time_budget`` (minutes) unless ``force``.

    An evaluation runs every group of the stage's rows once (an extrapolated stage's at both
    resolutions); a stage costs one at its start and one per iteration of its budget.  A
    ``jacfwd`` counts as 1 + k evaluations for k free constants, in place of the start's (and
    with ``jacobian="exact"`` of every iteration's); forward differences add k + 1 evaluations
    of their model (the working stage's coarser resolution), an extrapolated stage one coarse
    evaluation at its answer (:func:`calibrate.stages.extrapolation_check`) and one of its
    check model if it has one, and a stage with ``jacobian_at_answer`` k more of its own
    there."""
    from ._parallel import WORKERS_ENV, workers
    k = len(free)
    groups, tangents = {}, {}  # per MPMModel: its groups; the most tangents a stage runs it with

    def parts(model):
        return [model.coarse, model.fine] if hasattr(model, "coarse") else [model]

    def evaluation(model, rows):
        runs = seconds = 0.0
        for m in parts(model):
            if id(m) not in groups:
                groups[id(m)] = (m, _groups(m, rows, soil))
            runs += len(groups[id(m)][1])
            seconds += sum(validation.estimate_cost(cfg, batch=len(v)).seconds
                           for cfg, v in groups[id(m)][1])
        return runs, seconds

    lines, total_runs, total_s = [], 0.0, 0.0
    for j, stage in enumerate(stages):
        rows = tests.select(stage.model.supported(tests))
        one = evaluation(stage.model, rows)
        n = stage.max_iter
        if stage.jacobian == "exact":
            counts, how = [(one, (n + 1) * (1 + k))], "jacfwd at every accepted point"
            jacfwd = True
        elif stage.jacobian == "broyden":
            jacfwd = j == 0  # the later stages inherit the Jacobian of the one before
            counts = [(one, n + (1 + k if jacfwd else 1))]
            how = "one jacfwd, then Broyden" if jacfwd else "inherited Jacobian, Broyden"
        else:
            source = stage.jacobian_model or stage.model
            jacfwd = False
            counts = [(evaluation(source, rows), k + 1),
                      (one, n + (1 if source is not stage.model else 0))]
            how = f"differences of {source.label}, then Broyden"
        if hasattr(stage.model, "coarse"):  # the coarse run at the answer (the order check)
            counts.append((evaluation(stage.model.coarse, rows), 1))
        if stage.check_model is not None:  # the second pair's finer run at the answer
            counts.append((evaluation(stage.check_model, rows), 1))
            how += f", {stage.check_model.resolution} cells/R at the answer"
        if stage.jacobian_at_answer and stage.jacobian != "exact":  # the errors' differences
            counts.append((one, 2 * k))
            how += ", central differences at the answer"
        for m in parts(stage.model):
            tangents[id(m)] = max(tangents.get(id(m), 0), k if jacfwd else 0)
        runs = sum(r * c for (r, _), c in counts)
        seconds = sum(sec * c for (_, sec), c in counts)
        lines.append(f"  {stage.name}: {n} iterations, {how}: ~{runs:.0f} solver runs, "
                     f"~{seconds / 60:.2g} min")
        total_runs, total_s = total_runs + runs, total_s + seconds
    side = workers()
    for key, (m, todo) in groups.items():
        worst = max((validation.estimate_cost(cfg, batch=len(v), tangents=tangents.get(key, 0))
                     for cfg, v in todo), key=lambda c: c.memory)
        print(f"memory (largest batch, {tangents.get(key, 0)} tangents, {m.resolution} "
              f"cells/R): {worst.summary()}")
        # up to `side` runs are in memory at once
        together = min(side, len(todo))
        validation.check_memory(worst._replace(memory=validation.BASE_MEMORY + together * (
            worst.memory - validation.BASE_MEMORY)), force=force)
    print(f"estimated cost of the MPM stages (2-core CPU, one run at a time, compilation "
          f"excluded): ~{total_runs:.0f} solver runs, ~{total_s / 60:.2g} min; they run {side} "
          f"side by side (${WORKERS_ENV}), which takes less")
    for line in lines:
        print(line)
    if total_s > 60.0 * time_budget and not force:
        raise ValueError(f"the MPM stages are estimated at ~{total_runs:.0f} solver runs, "
                         f"~{total_s / 60:.3g} min, over the --time-budget of {time_budget:g} "
                         "min; lower --resolution, give fewer --max-iter, raise --time-budget, "
                         "or pass --force")


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input).  As the command (``argv``
    ``None``) it turns on the persistent compilation cache and the run store unless
    ``--no-cache``; from Python with a list, as the tests call it, it leaves JAX's
    configuration and the store as they are."""
    args = parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)  # calibration runs in float64: the gradient checks and LM steps need it

    from .compilation import CompilationCounter, enable_cache

    from .runstore import enable_store

    cache = enable_cache() if argv is None and not args.no_cache else None
    if argv is None and not args.no_cache:
        enable_store()
    with CompilationCounter(cache) as compilations:
        return _fit(args, compilations)


def _fit(args, compilations) -> int:
    """:func:`main` after the options are parsed, its compilations counted by
    ``compilations`` (a :class:`calibrate.compilation.CompilationCounter`)."""
    from jaxpen.soil import SandParams, load_soil

    from . import data as data_mod

    from .fit import fit
    from .state import StateMismatch
    from .model import MODELS, make_model
    from .console import brief, report_line
    from .runstore import active_store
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
            from .stages import Stage, fit_stages, mpm_chain
            # the chain's own Jacobians need Levenberg-Marquardt; Adam and L-BFGS take the
            # gradient of every stage
            mpm = mpm_chain(args.resolution or MPM_RESOLUTIONS, target=_mpm_target(args),
                            order=args.order or MPM_ORDER, dtype=args.dtype or "float32",
                            max_iter=args.max_iter, max_duration=args.max_duration,
                            check_resolution=_check_resolution(args),
                            jacobian=args.jacobian or (None if args.optimizer == "lm"
                                                       else "exact"))
            _mpm_cost(mpm, tests, free, args.force, base,
                      DEFAULT_TIME_BUDGET if args.time_budget is None else args.time_budget)
            model = mpm[-1].model
            # the analytic surrogate starts the chain where it can predict with the soil
            surrogate = make_model("analytic")
            stages = ([Stage(surrogate, max_iter=SURROGATE_BUDGET)]
                      if surrogate.predicts_with(base) else [])
            stages += mpm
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
                         max_iter=DEFAULT_MAX_ITER if args.max_iter is None else args.max_iter,
                         state_dir=args.out, resume=args.resume,
                         progress=not args.no_progress,
                         learning_rate=0.05 if args.learning_rate is None else args.learning_rate)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the state after the last finished iteration is in {args.out}; "
              "continue with the same command plus --resume", file=sys.stderr)
        return 130
    except (StateMismatch, FileNotFoundError) as e:
        return _fail([str(e)])
    except (ValueError, FloatingPointError) as e:  # (the latter: a non-finite jacfwd)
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
        print("(one MPM resolution: give two, e.g. --resolution 4,7, for the discretisation "
              "uncertainty)")
    for line in discretisation_notes(staged):
        print(line)
    print(f"{brief(result.message)}; loss {result.loss:.4g} after {result.iterations} "
          "iterations")
    for d in result.undetermined:
        print(f"not determined by these data: {d['direction']}")
    print(compilations.counts().line())
    if active_store() is not None:
        print(active_store().line())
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
