"""What an MPM calibration of the demo's data costs, and what those data determine (not a test).

For the bundled twin data (``calibrate/data/twin.csv``: flat, hemisphere, 30° cone at 200, 300,
400 m/s) at each ``--resolutions`` value:

* the MPM model's plan: batches (velocities run together), durations, steps, time-step level;
* the cost of one residual evaluation (every test, forward) and of one Levenberg–Marquardt
  iteration (residuals + Jacobian, ``jax.jacfwd`` over the free constants), each first call
  (compilation included) and a repeat;
* ``--identify``: the singular values of the Jacobian of the normalised residuals with respect
  to ln(constants) for all six constants M, n, A, B, G, alpha (below 1: that combination is
  known to worse than ±100 % with the data's stated uncertainties), which is how the demo's
  free constants were chosen.

And, in the same process, the reference forward run of ``solver_benchmark.py`` (flat, 276 m/s,
10 cells/R, 150 µs), so that every time is also given as a multiple of it::

    .venv/bin/python benchmarks/calibration_cost.py --resolutions 4,6
    .venv/bin/python benchmarks/calibration_cost.py --resolutions 4 --identify
    .venv/bin/python benchmarks/calibration_cost.py --truth-chi2 4,7
    .venv/bin/python benchmarks/calibration_cost.py --truth-chi2 4,7 --default-transfer \
        --data calibrate/data/twin_fmpm.csv
    .venv/bin/python benchmarks/calibration_cost.py --truth-chi2 4,7 --target inf \
        --data calibrate/data/continuum_twin.csv
    .venv/bin/python benchmarks/calibration_cost.py --truth-chi2 4,7,10 --target inf \
        --data calibrate/data/continuum_twin.csv
    .venv/bin/python benchmarks/calibration_cost.py --truth-chi2 4,7,10,14,20 --target inf \
        --data calibrate/data/continuum_twin.csv --noses hemisphere
    .venv/bin/python benchmarks/calibration_cost.py --workers 1,2 \
        --data calibrate/data/continuum_twin.csv

``--workers``: one prediction of every row by the demo's working model (4 and 7 cells/R, float32)
with each number of runs side by side (``JAXPEN_WORKERS``), the counts alternated ``--repeats``
times after one compiling call, so that each ratio is measured under the same load.

``--refit-pair C,F``: what a finer working pair does to the demo's answer.  The pair ``C, F``
cells/R (float32, ``--order``, extrapolated to ``--target``) is fitted from the answer of a
demo's working stage (``--from``, its output folder), starting from that stage's saved Broyden
Jacobian scaled row by row to the pair's forces; Broyden updates, re-measured at a rejected
step, at most ``--max-iter`` iterations (the demo's stopping rule otherwise).  It uses the run
store of the working directory, so the demo's runs at ``F`` cells/R (its check) are read back::

    .venv/bin/python benchmarks/calibration_cost.py --data calibrate/data/continuum_twin.csv \
        --target inf --refit-pair 7,10 --order 2 --from out/demo_calibration

``--compile-cost N1,N2``: what the demo's programs (APIC on the uniform grid, float32) cost to
compile against a run of each, one program after the other in one thread, with one program per
velocity and with one per nose (``MPMModel(program_per_nose=True)``, the default).  XLA reads
``XLA_FLAGS`` once, at its start, so compare settings in separate processes, one after the
other on an otherwise idle machine::

    .venv/bin/python benchmarks/calibration_cost.py --compile-cost 4,7 \
        --data calibrate/data/continuum_twin.csv
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false .venv/bin/python \
        benchmarks/calibration_cost.py --compile-cost 4,7 --data calibrate/data/continuum_twin.csv

A program worth compiling with more care is one that runs many times: the demo runs each of
its 4 and 7 cells/R programs about 30 times, each 10 cells/R one once.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import calibrate  # noqa: E402
import jaxpen  # noqa: E402
from calibrate.fit import _compiled  # noqa: E402
from calibrate.space import ParameterSpace  # noqa: E402
from jaxpen.config import layout  # noqa: E402

ALL = ("M", "n", "A", "B", "G", "alpha")


def _time(fn, repeats=1):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t)
    return first, (statistics.median(walls) if walls else first), out


def reference_forward():
    from solver_benchmark import reference_config
    cfg = reference_config()
    run = lambda: jaxpen.simulate(cfg, jaxpen.SandParams(), 276.0).force  # noqa: E731
    first, wall, _ = _time(run, 2)
    return wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", default="4,6")
    ap.add_argument("--free", default="A,B,alpha")
    ap.add_argument("--identify", action="store_true", help="singular values for all six")
    ap.add_argument("--identify-only", action="store_true", help="skip the timings")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--batch-spread", type=float, default=1.0,
                    help="MPMModel batch_spread (default 1, the model's and the demo's: every "
                         "velocity its own run; 2.1: one batch per nose)")
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--data", default=calibrate.data_path("twin.csv"))
    ap.add_argument("--truth-chi2", metavar="N1,N2[,N3...]",
                    help="only the χ² of the data at the true constants (the paper's sand): each "
                         "resolution alone and each consecutive pair extrapolated to --target at "
                         "orders 1 and 2 (the first pair: the demo's working model); with three "
                         "or more, also the three finest at their observed order, row by row, "
                         "and a table of every row")
    ap.add_argument("--noses", metavar="NOSE,...",
                    help="--truth-chi2 on these noses' rows alone (e.g. hemisphere)")
    ap.add_argument("--target", default="16",
                    help="--truth-chi2: cells per radius the pair is extrapolated to, or inf "
                         "(the continuum: continuum_twin.csv); default 16, twin.csv's")
    ap.add_argument("--default-transfer", action="store_true",
                    help="--truth-chi2 with the solver's default transfer on the graded grid "
                         "(with --data calibrate/data/twin_fmpm.csv, the data it made)")
    ap.add_argument("--workers", metavar="N1,N2",
                    help="only the cost of one prediction by the demo's working model with each "
                         "number of runs side by side")
    ap.add_argument("--compile-cost", metavar="N1,N2",
                    help="only the compilation of the demo's programs against a run of each, "
                         "at these cells per radius")
    ap.add_argument("--refit-pair", metavar="C,F",
                    help="only a fit of the pair C,F extrapolated to --target at --order from "
                         "the answer of the demo's working stage in --from")
    ap.add_argument("--from", dest="from_dir", default=os.path.join("out", "demo_calibration"),
                    help="--refit-pair: the demo's output folder (default out/demo_calibration)")
    ap.add_argument("--order", type=float, default=2.0,
                    help="--refit-pair: the extrapolation's assumed order (default 2, the demo's)")
    ap.add_argument("--max-iter", type=int, default=6, help="--refit-pair: iterations at most")
    a = ap.parse_args()
    tests = calibrate.load_tests(a.data)
    if a.refit_pair:
        return refit_pair(tests, tuple(int(c) for c in a.refit_pair.split(",")),
                          None if a.target == "inf" else float(a.target), a.order,
                          a.from_dir, a.max_iter)
    if a.compile_cost:
        return compile_cost(tests, [int(c) for c in a.compile_cost.split(",")])
    if a.workers:
        return workers_timing(tests, [int(c) for c in a.workers.split(",")], max(a.repeats, 3))
    if a.truth_chi2:
        overrides = ({"transfer": jaxpen.SimConfig().transfer,
                      "radial_grading": jaxpen.RadialGrading()} if a.default_transfer else {})
        target = None if a.target == "inf" else float(a.target)
        if a.noses:
            tests = tests.select([m.nose in a.noses.split(",") for m in tests])
        return truth_chi2(tests, tuple(int(c) for c in a.truth_chi2.split(",")), overrides,
                          target)
    params = jaxpen.SandParams()
    free = tuple(a.free.split(","))
    print(f"device {jax.devices()[0]}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, "
          f"load average {os.getloadavg()[0]:.2f}")
    t_ref = None
    if not a.no_reference:
        t_ref = reference_forward()
        print(f"reference forward (flat, 276 m/s, 10 cells/R, 150 µs): {t_ref:.2f} s")
    ratio = (lambda t: f" = {t / t_ref:.1f} × reference") if t_ref else (lambda t: "")
    for res in (int(c) for c in a.resolutions.split(",")):
        model = calibrate.MPMModel(resolution=res, batch_spread=a.batch_spread,
                                   program_per_nose=a.batch_spread == 1.0)
        key = model.static_key(tests, params)
        print(f"\n{res} cells/R: time steps sized for waves at "
              + ", ".join(f"{c:.0f} m/s ({v:.0f} m/s test)" for v, c in key))
        groups = {}
        for m in tests:
            groups.setdefault(m.configuration, set()).add(m.velocity)
        for (nose, half, radius), vs in groups.items():
            for b in model.batches(model.nose(nose, half, radius), vs):
                cfg = model.config(nose, half, radius, b,
                                   wave_speed=model.batch_wave_speed(key, b))
                lay = layout(cfg)
                print(f"  {nose:10s} {', '.join(f'{v:.0f}' for v in b):>13} m/s: "
                      f"{cfg.duration * 1e6:5.0f} µs, {lay.n_out * lay.steps_per_output} steps, "
                      f"{lay.particles.shape[0]} particles, soil {cfg.soil_depth / radius:.1f} R")
        space = ParameterSpace(free)
        _, _, res_jit, jac_jit = _compiled(tests, model, space, key)
        if not a.identify_only:
            _timings(res_jit, jac_jit, space, params, free, a.repeats, ratio)
        if a.identify or a.identify_only:
            _identify(tests, model, key, params)


def truth_chi2(tests, resolutions, overrides=None, target=16.0):
    """χ² = Σ ((data − model) / uncertainty)² at the true constants, for each resolution alone
    and for each consecutive pair extrapolated to ``target`` cells per radius (``None``: the
    continuum) at orders 1 and 2 (the first pair at 2: the demo's working model).

    With three resolutions or more it also extrapolates the three finest row by row at the
    order they show (:func:`jaxpen.convergence.observed_order`; rows whose three values are not
    monotone keep the finest pair at order 2), and prints every row: the data, the
    noise-free limit behind them where the data come with a table of runs
    (``continuum_twin_runs.csv``: what the data would be without their noise), and the model
    at each resolution and extrapolated, each as its distance from that limit."""
    from jaxpen.convergence import observed_order
    truth = jaxpen.SandParams()
    print(f"χ² of {len(tests)} rows of {os.path.basename(tests.path or 'data')} at the truth, "
          f"load average {os.getloadavg()[0]:.2f}")
    preds, runs = {}, {}
    for c in resolutions:
        model = calibrate.MPMModel(resolution=c, dtype="float32", **(overrides or {}))
        t = time.perf_counter()
        runs[c] = np.asarray(model.predictor(tests, model.static_key(tests, truth))(truth))
        preds[f"mpm{c}"] = runs[c]
        print(f"  mpm{c}: {time.perf_counter() - t:.0f} s", flush=True)
    to = "inf" if target is None else f"{target:g}"
    for n1, n2 in zip(resolutions, resolutions[1:]):
        coarse, fine = runs[n1], runs[n2]
        for order in (1.0, 2.0):
            w = calibrate.richardson_weight(n1, n2, order, target)
            preds[f"{n1},{n2} to {to}, order {order:g}"] = fine + w * (fine - coarse)
    orders = observed = None
    if len(resolutions) >= 3 and target is None:
        three = resolutions[-3:]
        fits = [observed_order([runs[c][i] for c in three], three) for i in range(len(tests))]
        orders = np.array([p for p, _ in fits])
        fallback = preds[f"{three[1]},{three[2]} to {to}, order 2"]
        observed = np.where(np.isfinite(orders), [lim for _, lim in fits], fallback)
        preds[f"{','.join(map(str, three))} observed"] = observed
    for name, pred in preds.items():
        r = (tests.values - pred) / tests.uncertainties
        by_nose = {}
        for m, x in zip(tests, r):
            by_nose[m.nose] = by_nose.get(m.nose, 0.0) + float(x) ** 2
        print(f"  {name:>24}: χ² {float(r @ r):7.1f} ({float(r @ r) / len(r):.2f} per row; "
              + ", ".join(f"{k} {v:.1f}" for k, v in by_nose.items())
              + f"; mean (model − data) / unc. {float(-r.mean()):+.2f}; largest |r| "
              f"{np.max(np.abs(r)):.1f}, {tests.rows[int(np.argmax(np.abs(r)))].label()})",
              flush=True)
    if orders is not None:
        working = preds[f"{resolutions[0]},{resolutions[1]} to {to}, order 2"]
        _truth_rows(tests, resolutions, runs, working, orders, observed)


def refit_pair(tests, pair, target, order, from_dir, max_iter):
    """The working pair ``pair`` fitted from the answer of the demo's working stage in
    ``from_dir`` (see the module's docstring); prints the path and the answer."""
    import json
    import math

    from calibrate import runstore
    from calibrate.compilation import CompilationCounter
    from calibrate.fit import CONVERGED_CHI2
    from calibrate.stages import STAGES_FILE, mpm_chain
    from calibrate.state import STATE_FILE
    # the chain's own record of its finished stages names the working stage's folder
    # (``stage<k>-<name>``, as calibrate.stages.fit_stages writes it) and its answer
    try:
        with open(os.path.join(from_dir, STAGES_FILE)) as fh:
            done = json.load(fh)["done"]
    except (OSError, KeyError, ValueError):
        done = []
    if not done or done[-1]["model"]["name"] != "extrapolated":
        raise SystemExit(f"--from {from_dir}: no demo output with an extrapolated working stage "
                         "there; run make demo first")
    stage = f"stage{len(done)}-{done[-1]['name']}"
    with open(os.path.join(from_dir, stage, STATE_FILE)) as fh:
        state = json.load(fh)
    free = ("n", "A", "alpha")
    start = {n: done[-1]["params"][n] for n in free}
    runstore.enable_store()
    model = mpm_chain(pair, target=math.inf if target is None else target, order=order,
                      dtype="float32")[-1].model
    print(f"{model.label} (order {order:g}) from {stage}'s answer "
          + ", ".join(f"{n} {v:.4g}" for n, v in start.items())
          + f", load average {os.getloadavg()[0]:.2f}", flush=True)
    t0 = time.perf_counter()
    with CompilationCounter(None) as counter:
        fit = calibrate.fit(tests, model, free=free, start=start, base=jaxpen.SandParams(),
                            jacobian="broyden", initial_jacobian=np.array(state["J"]),
                            initial_jacobian_residuals=np.array(state["r"]),
                            refresh_jacobian=True, max_iter=max_iter, chi2_tol=CONVERGED_CHI2,
                            ftol=1e-3, xtol=1e-3, gtol=1e-6)
    truth = jaxpen.SandParams()
    print(f"{fit.iterations} iterations, {time.perf_counter() - t0:.0f} s, loss {fit.loss:.4g} "
          f"(reduced chi^2 {fit.chi2_reduced:.3g}); {fit.message}")
    for n in free:
        print(f"  {n}: {fit.params[n]:.4g} ± {fit.stderr[n]:.2g} (Broyden), "
              f"{fit.params[n] / float(getattr(truth, n)) - 1:+.1%} from the truth")
    print(counter.counts().line())
    print(runstore.active_store().line())


def _noise_free_limits(tests):
    """``{(nose, half angle, velocity, quantity): (limit, grid convergence index)}`` from the
    data's table of runs (``<data>_runs.csv`` beside it, as ``scripts/make_continuum_twin.py``
    writes it), or ``{}`` without one."""
    import csv
    path = (tests.path or "").replace(".csv", "_runs.csv")
    if not tests.path or not os.path.exists(path):
        return {}
    with open(path) as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    out = {}
    for r in rows:
        angle = float(r["half_angle_deg"]) if r["half_angle_deg"] else 0.0
        out[(r["nose"], angle, float(r["velocity"]), r["quantity"])] = (float(r["limit"]),
                                                                        float(r["gci"]))
    return out


def _truth_rows(tests, resolutions, runs, working, orders, observed):
    limits = _noise_free_limits(tests)
    print("\n  every row: the data; the noise-free limit behind them and its GCI (where the data "
          "have a table of runs); the model at each resolution, the first pair at order 2 and "
          "the three finest at their observed order p, each as (model / limit − 1) %")
    head = " ".join(f"{c:>6}" for c in resolutions)
    print(f"  {'row':>36} {'data':>9} {'limit':>9} {'GCI':>6} {head} {'pair o2':>7} "
          f"{'p':>5} {'obs.':>6}")
    for i, m in enumerate(tests):
        key = (m.nose, float(m.half_angle_deg or 0.0), float(m.velocity), m.quantity)
        lim, gci = limits.get(key, (float("nan"), float("nan")))
        rel = lambda x: 100.0 * (x / lim - 1.0)  # noqa: E731
        cols = " ".join(f"{rel(runs[c][i]):+6.1f}" for c in resolutions)
        print(f"  {m.label():>36} {m.value:9.4g} {lim:9.4g} {100 * gci / lim:5.1f}% {cols} "
              f"{rel(working[i]):+7.1f} {orders[i]:5.2f} {rel(observed[i]):+6.1f}")


def compile_cost(tests, resolutions):
    """The first evaluation of every row by the demo's model (compilations and runs) against
    a second (the runs alone), one program after the other, at each resolution: with one
    program per velocity, then with one per nose (the model's default), each in turn."""
    params = jaxpen.SandParams()
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, load average "
          f"{os.getloadavg()[0]:.2f}")
    for res in resolutions:
        for shared in (False, True):
            model = calibrate.MPMModel(resolution=res, dtype="float32", program_per_nose=shared)
            key = model.static_key(tests, params)
            programs = model.predictor(tests, key).programs
            firsts, runs = zip(*((first, run) for first, run, _ in
                                 (_time(lambda p=p: p(params)) for p in programs)))
            n = len({cfg for cfg, _, _ in model.runs(tests, key)})  # a program per config
            print(f"{res} cells/R, {'one program per nose    ' if shared else 'one per velocity'}"
                  f": {n} programs; the first evaluation {sum(firsts):.1f} s (compiling "
                  f"{sum(firsts) - sum(runs):.1f} s), a second {sum(runs):.1f} s "
                  f"({min(runs):.2f}-{max(runs):.2f} a run)", flush=True)


def workers_timing(tests, counts, repeats):
    """Wall seconds of one prediction of ``tests`` by the demo's working model (4 and 7
    cells/R extrapolated, float32 runs) with each count of runs side by side, alternated."""
    from calibrate import _parallel
    truth = jaxpen.SandParams()
    model = calibrate.ExtrapolatedModel(calibrate.MPMModel(resolution=4, dtype="float32"),
                                        calibrate.MPMModel(resolution=7, dtype="float32"),
                                        order=2.0)
    predict = model.predictor(tests, model.static_key(tests, truth))
    print(f"{len(predict.programs)} runs of {len(tests)} rows; {_parallel.workers()} cores "
          f"available; load average {os.getloadavg()[0]:.2f}", flush=True)
    t = time.perf_counter()
    first = np.asarray(predict(truth))
    print(f"  first call (compiling every run): {time.perf_counter() - t:.0f} s", flush=True)
    walls = {n: [] for n in counts}
    for _ in range(repeats):
        for n in counts:
            os.environ[_parallel.WORKERS_ENV] = str(n)
            t = time.perf_counter()
            values = np.asarray(predict(truth))
            walls[n].append(time.perf_counter() - t)
            if not np.array_equal(values, first):
                raise SystemExit(f"{n} side by side changed the predictions")
    base = statistics.median(walls[counts[0]])
    for n in counts:
        w = statistics.median(walls[n])
        print(f"  {n} side by side: median {w:.1f} s of {repeats} "
              f"({', '.join(f'{x:.1f}' for x in walls[n])}); {base / w:.2f} x the throughput of "
              f"{counts[0]}", flush=True)
    print(f"  load average after: {os.getloadavg()[0]:.2f}")


def _timings(res_jit, jac_jit, space, params, free, repeats, ratio):
    """Cost of one residual evaluation and of one LM iteration (residuals + Jacobian)."""
    u = jnp.asarray(space.to_unconstrained(params))
    f1, fw, _ = _time(lambda: res_jit(u), repeats)
    print(f"  residuals (every test, forward): first {f1:.1f} s, then {fw:.1f} s{ratio(fw)}")
    j1, jw, _ = _time(lambda: jac_jit(u), repeats)
    print(f"  one LM iteration (residuals + jacfwd over {','.join(free)}): first "
          f"{j1:.1f} s, then {jw:.1f} s{ratio(jw)}; {jw / fw:.2f} × the forward")


def _identify(tests, model, key, params):
    """Singular values and directions of d(residual)/d ln(constant) for all six constants."""
    space6 = ParameterSpace(ALL)
    _, _, _, jac6 = _compiled(tests, model, space6, key)
    u6 = jnp.asarray(space6.to_unconstrained(params))
    t = time.perf_counter()
    _, J = jac6(u6)
    J = np.asarray(J) / space6.dx_du(np.asarray(u6))[None, :] * np.array(
        [float(getattr(params, n)) for n in ALL])[None, :]
    S, V = np.linalg.svd(J, full_matrices=False)[1:]
    print(f"  identifiability ({time.perf_counter() - t:.0f} s, compilation included): singular "
          "values of d(residual)/d ln(constant), all six:")
    for s_k, v in zip(S, V):
        comp = " ".join(f"{v[i]:+.2f} {ALL[i]}" for i in np.argsort(-np.abs(v))
                        if abs(v[i]) >= 0.3)
        print(f"    {s_k:9.3g}  {comp}")
    for i, n in enumerate(ALL):
        print(f"    |dr/dln {n}| = {np.linalg.norm(J[:, i]):.3g}")


if __name__ == "__main__":
    main()
