"""`make demo`: calibration through the MPM solver on synthetic data (a twin experiment), with
both uncertainties of every constant.

The data (SYNTHETIC, NOT measurements): flat, hemisphere and 30° cone noses (R = 1 cm) at 200,
300 and 400 m/s, peak and quasi-steady forces (the cone: peak force and drag coefficient), at
the paper's constants with 4 % noise.  By default (``--data continuum``) they are
``calibrate/data/continuum_twin.csv``: the solver's default transfer on its graded grid at 8, 12
and 16 cells per radius extrapolated to zero cell size, their uncertainty the noise and that
extrapolation's own in quadrature (``scripts/make_continuum_twin.py``): data that the fitted
model (APIC on the uniform grid, 4 and 7 cells/R) did not make, fitted as measurements are, to
the continuum.  ``--data twin`` fits ``twin.csv`` instead, the fitted model's own solver at 16
cells per radius, extrapolated to 16 (the twin-experiment path).  The demo fits n, A and alpha,
the directions these data determine best (``benchmarks/calibration_cost.py --identify``), and
holds M, B and G at the paper's values, here the truth.  From a start 30 % off, two stages
(:mod:`calibrate.stages`):

1. the analytic surrogate (seconds), on the rows it can predict;
2. the solver at 4 and 7 cells per radius Richardson-extrapolated to the data's resolution
   (:class:`calibrate.ExtrapolatedModel`, order ``--order``, default 2), from a Jacobian by
   forward differences at 4 cells per radius, then Broyden-updated (re-measured by its own
   differences where a step is rejected), ten iterations at most, fewer once a step gains
   less than 0.1 in χ² (``calibrate.fit.CONVERGED_CHI2``);
   the standard errors then come from central differences of this model at the answer, each
   a standard error wide, and
   one run at ``--check-resolution`` (default 10) cells per radius there gives the pair 7, 10
   whose extrapolation is the second estimate of the discretisation uncertainty
   (:func:`calibrate.stages.mpm_chain`, which builds ``jaxpen-calibrate --model mpm``'s
   chain too).

Then, unless ``--no-blind``, the working model fits the flat and hemisphere rows alone and
predicts the cone rows it never saw (:func:`calibrate.predict_held_out`): one accepted step
from the answer of the fit of every row, with the Jacobian measured there by central
differences (the one-step estimator, :data:`BLIND_BUDGET`).  ``--profile``
evaluates the loss along the answer's least-determined direction (:mod:`calibrate.profile`),
``--one-more`` runs one more accepted step (up to three iterations) to show how stable the
uncertainties are.

``--no-extrapolate`` fits 4, then 7 cells per radius alone; ``--model analytic`` fits the
surrogate to its own twin (``twin_analytic.csv``, about a minute).  MPM runs in float32
(``--dtype``), the fit in float64.  It prints a line per stage and iteration, the table and where
the report is (``out/demo_calibration``); ``--resume`` continues an interrupted demo.  Results:
docs/calibration.md, benchmarks/README.md.

As a command it keeps its compiled programs in JAX's persistent cache (``.cache/jax``, or
``$JAXPEN_CACHE_DIR``) and the solver's results in the run store (``.cache/runs``, or
``$JAXPEN_RUN_STORE``; :mod:`calibrate.runstore`), both off with ``--no-cache``, and prints its
count of compilations and of runs.  A second demo then reads the runs the first made.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from calibrate import runstore  # noqa: E402
from calibrate.compilation import CompilationCounter, enable_cache  # noqa: E402
from calibrate.console import brief, report_line  # noqa: E402
from calibrate.fit import CONVERGED_CHI2  # noqa: E402
from calibrate.stages import (MPM_CHECK_RESOLUTION, MPM_ORDER, MPM_RESOLUTIONS,  # noqa: E402
                              SURROGATE_BUDGET, mpm_chain)

from jaxpen import SandParams, soil  # noqa: E402

FREE = ("M", "n", "A", "B", "G", "alpha")
OFFSETS = (1.3, 0.7, 1.3, 0.7, 1.3, 0.7)  # start = true × these (30 % off)
#: fitted in the MPM demo: the leading directions of the identifiability analysis (n with
#: alpha: the quasi-steady forces; A: the peaks); M is not determined by these data, B and G are
#: (weaker) but held to keep the demo within 10 minutes (docs/calibration.md)
MPM_FREE = ("n", "A", "alpha")
#: per ``--data``: the file, and the resolution it stands for (cells per radius; None: the
#: continuum) that the working stage extrapolates to
DATA = {"continuum": ("continuum_twin.csv", None), "twin": ("twin.csv", 16)}
#: the nose whose rows the blind fit leaves out and predicts, and the most iterations that
#: fit takes to find its one accepted step (``fit(max_accepted=1)``: the one-step estimator)
BLIND_NOSE, BLIND_BUDGET = "cone", 3
#: the most iterations ``--one-more`` takes to find one accepted step
ONE_MORE_TRIES = 3


def soil_summary(params: SandParams) -> None:
    (r1, r2, r3, r4), (p1, p2, p3, p4) = soil.bezier_control_points(params)
    c = jnp.sqrt(soil.loading_slope(jnp.array([float(r1), float(r4)]), params))
    print("Grigoryan sand, the source paper's constants (SI units)")
    print(f"  f(rho1 = {float(r1):.0f}) = {float(p1) / 1e6:.2f} MPa, "
          f"f(rho4 = {float(r4):.0f}) = {float(p4) / 1e6:.2f} MPa; loading sound speed "
          f"{float(c[0]):.1f} m/s at rho1, {float(c[1]):.1f} m/s at rho4")


def mpm_demo(a, compilations: CompilationCounter) -> int:
    """The MPM calibration (the default ``make demo``)."""
    import calibrate
    from calibrate._parallel import WORKERS_ENV, workers
    from calibrate.report import discretisation_notes, summary_table, write_report

    t0 = time.perf_counter()
    true_params = SandParams()
    soil_summary(true_params)
    name, data_resolution = DATA[a.data]
    path = calibrate.data_path(name)
    tests = calibrate.load_tests(path)
    where = ("the continuum" if data_resolution is None
             else f"{data_resolution} cells/R, the resolution of the data")
    true = {k: float(getattr(true_params, k)) for k in MPM_FREE}
    start = {k: true[k] * OFFSETS[FREE.index(k)] for k in MPM_FREE}
    print(f"\nTwin experiment: {len(tests)} rows of SYNTHETIC data from {os.path.basename(path)}")
    for src in sorted({m.source for m in tests}):
        print(f"  source: {src}")
    held = [k for k in FREE if k not in MPM_FREE]
    print(f"Fitting {', '.join(MPM_FREE)}; {', '.join(held)} held at the paper's values (in this "
          "twin experiment: the truth). These data leave M undetermined; B and G are determined "
          "more weakly and held to keep the demo short")
    side = workers()  # (a bad $JAXPEN_WORKERS refused before anything runs)
    print(f"The solver's runs go {side} side by side (${WORKERS_ENV}; the cores available)")
    if a.extrapolate and len(a.resolutions) >= 2:
        n1, n2 = a.resolutions[-2:]
        coarse = "".join(f"MPM at {c} cells/R; " for c in a.resolutions[:-2])
        check = (f"; one run at {a.check_resolution} cells/R at the answer"
                 if a.check_resolution else "")
        print(f"Stages: analytic surrogate; {coarse}then MPM at {n1} and {n2} cells/R "
              f"extrapolated to {where}, assuming order {a.order:g} ({a.dtype} runs; its "
              "Jacobian by forward differences at its start, then Broyden updates"
              f"{check}); each from the previous answer; start 30 % off the truth\n")
    else:
        print("Stages: analytic surrogate, then MPM at "
              + " and ".join(f"{c} cells/R" for c in a.resolutions)
              + f" ({a.dtype} runs), each from the previous answer; start 30 % off the truth\n")
    # Each test runs on its own, as long and as deep as it needs (the model's default).  Every
    # MPM stage takes one Jacobian (jacfwd) at its start, or inherits the previous stage's, and
    # updates it by Broyden's rule: an iteration is one forward evaluation of the nine tests.
    stages = [calibrate.Stage(calibrate.AnalyticModel(), max_iter=SURROGATE_BUDGET)]
    extrapolated = a.extrapolate and len(a.resolutions) >= 2
    target = (math.inf if data_resolution is None else data_resolution) if extrapolated else None
    stages += mpm_chain(a.resolutions, target=target, order=a.order, dtype=a.dtype,
                        max_iter=a.max_iter,
                        check_resolution=(a.check_resolution or None) if extrapolated else None)
    staged = calibrate.fit_stages(tests, stages, free=MPM_FREE, start=start, base=true_params,
                                  state_dir=a.out, resume=a.resume, progress=not a.no_progress,
                                  ftol=1e-3, xtol=1e-3, gtol=1e-6)
    final = staged.final
    model = stages[-1].model
    used = tests.select(model.supported(tests))
    write_report(final, used, a.out, model=model, start=start, true=true,
                 plots=not a.no_plots, staged=staged)
    print()
    for st in staged.stages:
        print(f"  {st['name']:>9}: {st['iterations']:2d} iterations, {st['elapsed_s']:5.0f} s, "
              "reduced chi^2 " + f"{st['chi2_reduced']:.3g}; "
              + ", ".join(f"{n} = {st['params'][n]:.4g}" for n in MPM_FREE)
              + f"; {brief(st['message'])}")
    print()
    for line in discretisation_notes(staged):
        print(line)
    if final.undetermined:
        print("not determined by these data: " + "; ".join(d["direction"]
                                                           for d in final.undetermined))
    profile = more = None
    t_extras = time.perf_counter()
    if a.profile:
        from calibrate.profile import loss_profile
        print("\nLoss profile along the least-determined direction of the answer", flush=True)
        profile = loss_profile(used, model, final, progress=not a.no_progress, out_dir=a.out)
    if a.one_more:
        more = _one_more_iteration(used, model, final, true_params, a)
    extras = time.perf_counter() - t_extras  # (not part of the demo's own time)
    blind = None
    if a.blind:
        # The working model fitted without the cone rows, which it then predicts: rows a fit
        # never saw, where a twin experiment reproduces its own data.  Leaving rows out moves
        # the optimum by what one Gauss-Newton step from every row's answer, on the Jacobian
        # measured there, gives to first order: one accepted step is the blind answer.  Steps
        # after it chase the float32 model's roughness (at the working stage's answer its
        # Jacobian predicts a gain of 0.01 in chi^2 where its last step gained 0.35), and a
        # rejected one damps the next instead of re-measuring that Jacobian by rougher
        # forward differences.
        print(f"\nBlind prediction: {model.label} fitted without the {BLIND_NOSE} rows, from "
              "the answer above, then predicting them", flush=True)
        blind = calibrate.predict_held_out(
            tests, lambda m: m.nose == BLIND_NOSE, model, free=MPM_FREE, start=final.params,
            base=true_params, initial_jacobian=final.jacobian_u,
            sensitivities_at_start=final.jacobian_kind != "broyden",
            max_iter=BLIND_BUDGET, max_accepted=1,
            state_dir=os.path.join(a.out, "blind"), resume=a.resume,
            progress=not a.no_progress, ftol=1e-3, xtol=1e-3, gtol=1e-6,
            chi2_tol=CONVERGED_CHI2)
        with open(os.path.join(a.out, "blind", "prediction.json"), "w") as fh:
            json.dump(blind.to_json(), fh, indent=1)
    print(f"demo total: {time.perf_counter() - t0 - extras:.0f} s (MPM calibration, "
          "compilation included"
          + (f"; --profile / --one-more took {extras:.0f} s more)" if a.profile or a.one_more
             else ")"))
    print(compilations.counts().line())
    if runstore.active_store() is not None:
        print(runstore.active_store().line())
    # the table a user came for, last, then where the report is
    inside = [n for n in MPM_FREE if staged.combined.get(n)
              and abs(final.params[n] - true[n]) <= staged.combined[n]]
    print()
    print(summary_table(final, start=start, true=true, discretisation=staged.discretisation))
    print("stat. err: the linearised standard error of the last stage (the data's noise)"
          + (", from central differences of its model at the answer" if final.stderr_broyden
             else "") + "; comb.: stat. and discr. err in quadrature")
    if final.stderr_broyden:
        print("  (the Broyden-updated Jacobian the fit ended with gave "
              + ", ".join(f"{n} ±{final.stderr_broyden[n]:.3g}" for n in MPM_FREE
                          if final.stderr_broyden.get(n) is not None) + ")")
    print(f"{len(inside)} of {len(MPM_FREE)} fitted constants lie within their combined "
          "uncertainty of the truth")
    if profile is not None:
        print("\n" + profile.summary())
        print(f"  figure: {os.path.join(a.out, 'loss_profile.png')}")
    if more is not None:
        more, tries = more
    if more is not None and not _accepted(more):
        print(f"\nOne step more: none accepted in {tries} iterations (the loss rose at every "
              "trial point), so the answer and its errors are those above")
    elif more is not None:
        change = {n: more.stderr[n] / final.stderr[n] - 1.0 for n in MPM_FREE
                  if final.stderr.get(n) and more.stderr.get(n)}
        after = f" (after {tries - 1} rejected)" if tries > 1 else ""
        print(f"\nOne step more{after}: " + ", ".join(
            f"{n} = {more.params[n]:.4g} ± {more.stderr[n]:.2g} ({change[n]:+.1%} in its "
            "stat. err)" for n in change) + f"; largest change {max(map(abs, change.values())):.1%}")
    if blind is not None:
        b = blind.fit
        print(f"\nBlind: fitted without the {BLIND_NOSE} rows, "
              + ", ".join(f"{n} = {b.params[n]:.4g} ± {b.stderr[n]:.2g}" for n in MPM_FREE
                          if b.stderr.get(n) is not None) + f"; its {BLIND_NOSE} rows predicted:")
        print(blind.table())
        within = int(np.sum(np.abs(blind.deviation) <= 2.0))
        print(f"{within} of {len(blind.rows)} predictions lie within 2 data uncertainties "
              "(pred. err: the constants' standard errors propagated)")
    print(report_line(a.out, not a.no_plots))
    return 0


def _accepted(result) -> bool:
    """Whether a fit took a step: its history, not its constants, which the round trip through
    the fitting space moves in the last digits even where every step was rejected."""
    return any(h.get("accepted") for h in result.history)


def _one_more_iteration(used, model, final, base, a):
    """The stability check of the uncertainties: one more accepted step of the working model
    from the answer and its Jacobian, with its errors from differences at the new answer.  A
    rejected step raises the damping and the next iteration tries a shorter one, up to
    :data:`ONE_MORE_TRIES` iterations.  Returns the fit and its iterations."""
    import calibrate
    print("\nOne step more, from the answer, its errors from differences there", flush=True)
    folder = os.path.join(a.out, "one_more")
    kw = dict(free=MPM_FREE, start=final.params, base=base, jacobian="broyden",
              initial_jacobian=final.jacobian_u, state_dir=folder, progress=not a.no_progress,
              ftol=1e-3, xtol=1e-3, gtol=1e-6)
    resume = a.resume and os.path.exists(os.path.join(folder, "fit_state.json"))
    more = calibrate.fit(used, model, max_iter=ONE_MORE_TRIES, max_accepted=1, resume=resume,
                         jacobian_at_answer=True, **kw)
    return more, more.iterations


def main(argv=None) -> int:
    """Run the demo; returns the exit status.  As the command (``argv`` ``None``) it turns on
    the persistent compilation cache and the run store unless ``--no-cache``; from Python with
    a list it leaves JAX's configuration and the store as they are."""
    p = argparse.ArgumentParser(description="twin-experiment calibration demo")
    p.add_argument("--model", default=os.environ.get("JAXPEN_DEMO_MODEL", "mpm"),
                   choices=("mpm", "analytic", "piston"))
    p.add_argument("--resolutions", default=",".join(map(str, MPM_RESOLUTIONS)),
                   help="MPM cells per radius of the MPM stages, coarse to fine (default 4,7)")
    p.add_argument("--max-iter", type=int, default=None,
                   help="the MPM stages' iterations in all, split in proportion to their "
                        "default budgets (default: 10 for the extrapolated stage, 4 + 3 "
                        "without --extrapolate; the surrogate's 30 are extra); --model "
                        "analytic: the fit's (default 30)")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"),
                   help="precision of the MPM runs (default float32: 1.5 x faster, forces as "
                        "float64's to 4e-4; the fit itself is float64 either way)")
    p.add_argument("--data", default="continuum", choices=tuple(DATA),
                   help="continuum: continuum_twin.csv, the default transfer's graded runs "
                        "extrapolated to zero cell size, fitted extrapolated to the continuum "
                        "(default); twin: twin.csv, the fitted model's own solver at 16 "
                        "cells/R, fitted extrapolated to 16")
    p.add_argument("--extrapolate", action=argparse.BooleanOptionalAction, default=True,
                   help="the working stage fits the two finest resolutions Richardson-"
                        "extrapolated to the data's resolution (the continuum, or 16 cells/R "
                        "for --data twin), the coarse stage only taking the Jacobian "
                        "(default); --no-extrapolate: the finest alone, after a fitted coarse "
                        "stage")
    p.add_argument("--check-resolution", type=int, default=MPM_CHECK_RESOLUTION,
                   help="cells per radius of one more run of every test at the extrapolated "
                        "answer, whose pair with the finest resolution is the second estimate "
                        f"of the discretisation uncertainty (default {MPM_CHECK_RESOLUTION}; 0: "
                        "none)")
    p.add_argument("--order", type=float, default=MPM_ORDER,
                   help="the extrapolation's assumed order of convergence (default 2: the "
                        "hemisphere's and cone's between 4 and 7 cells/R; the discretisation "
                        "uncertainty is the answer's dependence on it against order 1)")
    p.add_argument("--out", default=os.path.join("out", "demo_calibration"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--blind", action=argparse.BooleanOptionalAction, default=True,
                   help=f"also fit without the {BLIND_NOSE} rows and predict them (default; "
                        "--no-blind: the fit of every row alone)")
    p.add_argument("--profile", action="store_true",
                   help="also evaluate the loss at 1, 2 and 3 standard errors either way along "
                        "the least-determined direction of the answer (six runs of the "
                        "working model; loss_profile.png in --out)")
    p.add_argument("--one-more", action="store_true",
                   help="also take one more accepted step from the answer (up to "
                        f"{ONE_MORE_TRIES} iterations) and report how much the standard errors "
                        "change (the stability of the uncertainties)")
    p.add_argument("--no-cache", action="store_true",
                   help="compile every program and make every run afresh, without JAX's "
                        "persistent compilation cache (default: in $JAXPEN_CACHE_DIR, else "
                        ".cache/jax; JAXPEN_CACHE_DIR= also turns it off) or the run store "
                        "(default: in $JAXPEN_RUN_STORE, else .cache/runs)")
    a = p.parse_args(argv)
    cache = enable_cache() if argv is None and not a.no_cache else None
    if argv is None and not a.no_cache:
        runstore.enable_store()
    with CompilationCounter(cache) as compilations:
        if a.model == "mpm":
            a.resolutions = tuple(int(c) for c in a.resolutions.split(","))
            return mpm_demo(a, compilations)
        a.max_iter = 30 if a.max_iter is None else a.max_iter
        return surrogate_demo(a, compilations)


def surrogate_demo(a, compilations: CompilationCounter) -> int:
    """The analytic (or piston) surrogate fitted to its own twin: ``--model analytic``."""
    import calibrate
    from calibrate.report import summary_table, write_report

    true_params = SandParams()
    soil_summary(true_params)
    path = calibrate.data_path("twin_analytic.csv")
    tests = calibrate.load_tests(path)
    model = calibrate.make_model(a.model)
    true = {k: float(getattr(true_params, k)) for k in FREE}
    start = {k: v * f for (k, v), f in zip(true.items(), OFFSETS)}
    sources = sorted({m.source for m in tests})
    print(f"\nTwin experiment: {len(tests)} rows of SYNTHETIC data from {os.path.basename(path)}")
    for s in sources:
        print(f"  source: {s}")
    print(f"Fitting {','.join(FREE)} with model '{a.model}' from a start 30 % off the true "
          "constants (Levenberg-Marquardt)")
    t0 = time.perf_counter()
    result = calibrate.fit(tests, model, free=FREE, start=start, optimizer="lm",
                           max_iter=a.max_iter, state_dir=a.out, resume=a.resume,
                           progress=not a.no_progress)
    elapsed = time.perf_counter() - t0
    used = tests.select(model.supported(tests))
    write_report(result, used, a.out, model=model, start=start, true=true, plots=not a.no_plots)
    print(f"\n{brief(result.message)}; {result.iterations} iterations; loss {result.loss:.4g} "
          f"over {len(used)} rows (reduced chi^2 {result.chi2_reduced:.3g}); {elapsed:.0f} s")
    if result.skipped:
        print(f"skipped {len(result.skipped)} rows the model cannot predict "
              f"({result.skipped[0]['why']})")
    if result.undetermined:
        print("not determined by these data (stated uncertainties): "
              + "; ".join(d["direction"] for d in result.undetermined))

    # Stage 2: what a user does next — hold the constants the data cannot determine at
    # literature values (here the paper's, which in a twin experiment are the truth: say so)
    # and refit the rest from the same 30 %-off start.
    lost = {c for d in result.undetermined if d["singular_value"] is not None
            for c in d["constants"]}
    keep = tuple(k for k in FREE if k not in lost)
    if lost and keep:
        print(f"\nStage 2: {', '.join(sorted(lost))} held at the paper's values (in this twin "
              f"experiment: the truth); refitting {','.join(keep)} from the same start")
        print(f"  (the first fit's report: {os.path.join(a.out, 'summary.md')})")
        t1 = time.perf_counter()
        r2 = calibrate.fit(tests, model, free=keep, start={k: start[k] for k in keep},
                           base=true_params, optimizer="lm", max_iter=a.max_iter,
                           state_dir=os.path.join(a.out, "stage2"), resume=a.resume,
                           progress=not a.no_progress)
        write_report(r2, used, os.path.join(a.out, "stage2"), model=model,
                     start={k: start[k] for k in keep}, true=true)
        print(f"{brief(r2.message)}; {r2.iterations} iterations; reduced chi^2 "
              f"{r2.chi2_reduced:.3g}; {time.perf_counter() - t1:.0f} s")
        if r2.undetermined:
            print("still not determined: " + "; ".join(d["direction"] for d in r2.undetermined))
        print(f"demo total: {time.perf_counter() - t0:.0f} s (model '{a.model}')")
        print(compilations.counts().line() + "\n")
        print(summary_table(r2, start={k: start[k] for k in keep}, true=true))
        print(report_line(os.path.join(a.out, "stage2")))
    else:
        print(f"demo total: {time.perf_counter() - t0:.0f} s (model '{a.model}')")
        print(compilations.counts().line() + "\n")
        print(summary_table(result, start=start, true=true))
        print(report_line(a.out, not a.no_plots))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
