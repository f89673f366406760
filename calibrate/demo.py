"""`make demo`: a twin-experiment calibration, with a short soil summary first.

The synthetic twin data (``calibrate/data``; synthetic, NOT measurements) were made with the
paper's constants.  The demo fits M, n, A, B, G, alpha from a start 30 % off the true values
(M, A, G × 1.3; n, B, alpha × 0.7) with Levenberg–Marquardt, prints the fitted table beside
the true values and the directions the data cannot determine, then (stage 2) holds those
constants at the paper's values and refits the rest.  Writes ``result.json``, ``summary.md``
and plots to ``out/demo_calibration`` (stage 2 in its ``stage2/``).

Model choice (``--model`` or the environment variable ``JAXPEN_DEMO_MODEL``):

* ``analytic`` (default): the paper's closed forms fitted to ``twin_analytic.csv`` (the
  surrogate's own twin, so the truth is recoverable up to noise) — about a minute on 2 cores;
* ``mpm``: the MPM solver at ``--resolution`` (default 4 cells per radius) fitted to the MPM
  twin ``twin.csv`` (made at 6 cells per radius, see its header) at 100, 250, 400 m/s: the gap between the
  two resolutions shows up as a bias of the fitted constants.  Slow on a CPU: measured on 2
  cores, the forward runs of the 3 flat-nose tests took 17 s and their 6-tangent Jacobian
  240 s (with compilation), so one LM iteration over the 4 noses is ~15 min — use a GPU;
* ``piston``: flat-nose peaks only (A, B, n).

An interrupted demo resumes where it stopped with ``--resume``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from jaxpen import SandParams, soil  # noqa: E402

FREE = ("M", "n", "A", "B", "G", "alpha")
OFFSETS = (1.3, 0.7, 1.3, 0.7, 1.3, 0.7)  # start = true × these (30 % off)
MPM_VELOCITIES = (100.0, 250.0, 400.0)


def soil_summary(params: SandParams) -> None:
    (r1, r2, r3, r4), (p1, p2, p3, p4) = soil.bezier_control_points(params)
    c = jnp.sqrt(soil.loading_slope(jnp.array([float(r1), float(r4)]), params))
    print("Grigoryan sand, the source paper's constants (SI units)")
    print(f"  f(rho1 = {float(r1):.0f}) = {float(p1) / 1e6:.2f} MPa, "
          f"f(rho4 = {float(r4):.0f}) = {float(p4) / 1e6:.2f} MPa; loading sound speed "
          f"{float(c[0]):.1f} m/s at rho1, {float(c[1]):.1f} m/s at rho4")


def main(argv=None) -> int:
    import calibrate
    from calibrate.report import summary_table, write_report

    p = argparse.ArgumentParser(description="twin-experiment calibration demo")
    p.add_argument("--model", default=os.environ.get("JAXPEN_DEMO_MODEL", "analytic"),
                   choices=("analytic", "mpm", "piston"))
    p.add_argument("--resolution", type=int,
                   default=int(os.environ.get("JAXPEN_DEMO_RESOLUTION", "4")))
    p.add_argument("--max-iter", type=int, default=30)
    p.add_argument("--out", default=os.path.join("out", "demo_calibration"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)

    true_params = SandParams()
    soil_summary(true_params)
    if a.model == "mpm" and not calibrate.mpm_available():
        print("  (jaxpen.simulate is not available: falling back to the analytic model)")
        a.model = "analytic"
    data_file = "twin.csv" if a.model == "mpm" else "twin_analytic.csv"
    path = calibrate.data_path(data_file)
    if not os.path.exists(path):
        print(f"  ({data_file} is missing: using twin_analytic.csv)")
        path = calibrate.data_path("twin_analytic.csv")
    tests = calibrate.load_tests(path)
    if a.model == "mpm":
        tests = tests.select([m.velocity in MPM_VELOCITIES for m in tests])
    model = calibrate.make_model(a.model, resolution=a.resolution if a.model == "mpm" else None)
    true = {k: float(getattr(true_params, k)) for k in FREE}
    start = {k: v * f for (k, v), f in zip(true.items(), OFFSETS)}
    sources = sorted({m.source for m in tests})
    print(f"\nTwin experiment: {len(tests)} rows of SYNTHETIC data from {os.path.basename(path)}")
    for s in sources:
        print(f"  source: {s}")
    print(f"Fitting {','.join(FREE)} with model '{a.model}'"
          + (f" at {a.resolution} cells per radius" if a.model == "mpm" else "")
          + " from a start 30 % off the true constants (Levenberg-Marquardt)")
    t0 = time.perf_counter()
    result = calibrate.fit(tests, model, free=FREE, start=start, optimizer="lm",
                           max_iter=a.max_iter, state_dir=a.out, resume=a.resume,
                           progress=not a.no_progress)
    elapsed = time.perf_counter() - t0
    used = tests.select(model.supported(tests))
    write_report(result, used, a.out, model=model, start=start, true=true)
    print()
    print(summary_table(result, start=start, true=true))
    print(f"\n{result.message}; {result.iterations} iterations; loss {result.loss:.4g} over "
          f"{len(used)} rows (reduced chi^2 {result.chi2_reduced:.3g}); {elapsed:.0f} s")
    if result.skipped:
        print(f"skipped {len(result.skipped)} rows the model cannot predict "
              f"({result.skipped[0]['why']})")
    if result.undetermined:
        print("not determined by these data (stated uncertainties): "
              + "; ".join(d["direction"] for d in result.undetermined))
    print(f"results: {os.path.join(a.out, 'result.json')}, summary.md, fit_*.png")

    # Stage 2: what a user does next — hold the constants the data cannot determine at
    # literature values (here the paper's, which in a twin experiment are the truth: say so)
    # and refit the rest from the same 30 %-off start.
    lost = {c for d in result.undetermined if d["singular_value"] is not None
            for c in d["constants"]}
    keep = tuple(k for k in FREE if k not in lost)
    if lost and keep:
        print(f"\nStage 2: {', '.join(sorted(lost))} held at the paper's values (in this twin "
              f"experiment: the truth); refitting {','.join(keep)} from the same start")
        t1 = time.perf_counter()
        r2 = calibrate.fit(tests, model, free=keep, start={k: start[k] for k in keep},
                           base=true_params, optimizer="lm", max_iter=a.max_iter,
                           state_dir=os.path.join(a.out, "stage2"), resume=a.resume,
                           progress=not a.no_progress)
        write_report(r2, used, os.path.join(a.out, "stage2"), model=model,
                     start={k: start[k] for k in keep}, true=true)
        print(summary_table(r2, start={k: start[k] for k in keep}, true=true))
        print(f"{r2.message}; {r2.iterations} iterations; reduced chi^2 "
              f"{r2.chi2_reduced:.3g}; {time.perf_counter() - t1:.0f} s")
        if r2.undetermined:
            print("still not determined: " + "; ".join(d["direction"] for d in r2.undetermined))
    print(f"\ndemo total: {time.perf_counter() - t0:.0f} s (model '{a.model}')")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
