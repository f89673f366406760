"""Benchmark of the MPM solver on the reference case (not a test).

Reference: flat 20 mm rod (R = 10 mm), 276 m/s, constant velocity, 10 cells per radius, 150 µs,
default sand, APIC on the uniform grid with 2 × 2 particles per cell (:func:`reference_config`):
a fixed workload, the one the suite's and the demo's times are stated against
(``--transfer default`` times SimConfig's default transfer on it instead).
Prints compile time, forward time (median), vmap over 8 velocities, jacfwd over the 6
calibrated constants, checkpointed grad and the process's peak memory, a resolution study (peak
and quasi-steady force, cost exponent) and the throughput in particle-steps per second.

    .venv/bin/python benchmarks/solver_benchmark.py            # everything (~10 min, 2 cores)
    .venv/bin/python benchmarks/solver_benchmark.py --quick    # coarser, fewer repeats
    .venv/bin/python benchmarks/solver_benchmark.py --parts forward,resolution --resolutions 8,12

Timings on a shared machine vary: the CPU time of this process is printed beside the wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import resource
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxpen  # noqa: E402
from jaxpen.config import layout  # noqa: E402

CONSTANTS = ("M", "n", "A", "B", "G", "alpha")
V_REF = 276.0
F_ESTIMATE_31 = 46e3  # the paper's (3.1) quasi-steady estimate for the flat rod, N


def _signals():
    try:
        from jaxpen import signals

        return signals.peak_force, signals.quasi_steady_force
    except ImportError:  # pragma: no cover - a simple stand-in
        def filtered(res, width=2e-6):
            t, f = np.asarray(res.t), np.asarray(res.force)
            w = np.exp(-0.5 * ((t[:, None] - t[None]) / width) ** 2)
            return w @ f / w.sum(1)

        def peak(res, hard=True):
            return float(np.max(filtered(res)))

        def qs(res):
            d = np.asarray(res.depth)
            sel = (d >= 0.02) & (d <= 0.04)
            return float(filtered(res)[sel].mean())

        return peak, qs


def timed(fn, repeats, with_output=False):
    """(first-call wall time, median wall time of the next ``repeats``, median CPU time)
    [, the last output]."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    walls, cpus = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    times = first, statistics.median(walls), statistics.median(cpus)
    return (*times, out) if with_output else times


def _params_from(theta):
    p = jaxpen.SandParams()
    for k, name in enumerate(CONSTANTS):
        p = _with(p, name, theta[k])
    return p


def _with(params, name, value):
    import equinox as eqx

    return eqx.tree_at(lambda q: getattr(q, name), params, value)


def reference_config(cells: int = 10, transfer=None) -> jaxpen.SimConfig:
    """The reference workload: the flat 20 mm rod at ``cells`` per radius, 150 µs, APIC (or
    ``transfer``) with 2 × 2 particles per cell, the cell's mean dilatation and the linear
    viscosity at 0.5 (the calibration model's particles; the solver's defaults are 3 × 3 with
    each particle's own density rate and the viscosity at 1)."""
    from calibrate.model import COARSE_PARTICLES
    return jaxpen.SimConfig(cells_per_radius=cells,
                            transfer=jaxpen.APIC() if transfer is None else transfer,
                            **COARSE_PARTICLES)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 cells per radius, 1 repeat, "
                    "resolutions 6,8,12")
    ap.add_argument("--cells", type=int, default=None, help="cells per radius of the reference")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--parts", default="forward,vmap,jacfwd,grad,resolution")
    ap.add_argument("--resolutions", default=None, help="comma-separated cells per radius")
    ap.add_argument("--transfer", choices=("apic", "default"), default="apic",
                    help="the reference's APIC (default) or SimConfig's default transfer")
    args = ap.parse_args()
    cells = args.cells or (8 if args.quick else 10)
    repeats = args.repeats or (1 if args.quick else 3)
    resolutions = [int(c) for c in (args.resolutions or ("6,8,12" if args.quick else "8,12,16"))
                   .split(",")]
    parts = set(args.parts.split(","))
    peak_force, quasi_steady_force = _signals()

    cfg = reference_config(cells, None if args.transfer == "apic" else jaxpen.SimConfig().transfer)
    transfer = cfg.transfer
    params = jaxpen.SandParams()
    lay = layout(cfg)
    n_p = lay.particles.shape[0]
    n_steps = lay.n_out * lay.steps_per_output
    print(f"device: {jax.devices()[0]}  (x64)  reference: flat R = 10 mm, {V_REF} m/s, "
          f"{cells} cells/R, {cfg.duration * 1e6:.0f} µs, {transfer}")
    print(f"  particles {n_p}, nodes {lay.rows * lay.cols}, steps {n_steps} "
          f"(dt = {lay.dt * 1e9:.1f} ns, {lay.steps_per_output} per output)")

    t_fwd = None
    if "forward" in parts:
        run = lambda: jaxpen.simulate(cfg, params, V_REF)  # noqa: E731
        first, wall, cpu, res = timed(run, repeats, with_output=True)
        t_fwd = wall
        res.check()
        print(f"compile ≈ {first - wall:.1f} s;  forward {wall:.2f} s wall (cpu {cpu:.2f} s)  "
              f"[target ≤ 6 s]")
        print(f"throughput {n_p * n_steps / wall / 1e6:.2f} M particle-steps/s wall, "
              f"{n_p * n_steps / cpu / 1e6:.2f} per CPU-second  [target ≥ 3 M]")
        qs = float(quasi_steady_force(res))
        print(f"  peak (2 µs Gaussian) {float(peak_force(res, hard=True)) / 1e3:.1f} kN, raw max "
              f"{float(res.force.max()) / 1e3:.1f} kN, quasi-steady (depth 2R..4R) "
              f"{qs / 1e3:.1f} kN = {qs / F_ESTIMATE_31:.2f} × (3.1) estimate; max CFL "
              f"{float(res.max_cfl.max()):.2f}")

    if "vmap" in parts:
        vs = jnp.linspace(150.0, 290.0, 8)
        batched = jax.jit(jax.vmap(lambda v: jaxpen.simulate(cfg, params, v).force))
        first, wall, cpu = timed(lambda: batched(vs), max(1, repeats - 2))
        ratio = f" = {wall / t_fwd:.2f} × forward" if t_fwd else ""
        print(f"vmap over 8 velocities: {wall:.2f} s wall (cpu {cpu:.2f} s){ratio}  "
              f"[target ≤ 8 ×]")

    theta0 = jnp.asarray([float(getattr(params, k)) for k in CONSTANTS])

    def outputs(theta):
        res = jaxpen.simulate(cfg, _params_from(theta), V_REF)
        return jnp.stack([peak_force(res), quasi_steady_force(res)])

    if "jacfwd" in parts:
        jac_fn = jax.jit(jax.jacfwd(outputs))
        first, wall, cpu = timed(lambda: jac_fn(theta0), max(1, repeats - 2))
        ratio = f" = {wall / t_fwd:.2f} × forward" if t_fwd else ""
        print(f"jacfwd (peak, quasi-steady) over {CONSTANTS}: {wall:.2f} s wall (cpu {cpu:.2f} s)"
              f"{ratio}  [target ≤ 4 ×]")
        J = np.asarray(jac_fn(theta0)) * np.asarray(theta0)[None]
        print("  elasticities θ ∂F/∂θ (kN):", {k: (round(J[0, i] / 1e3, 1), round(J[1, i] / 1e3, 1))
                                               for i, k in enumerate(CONSTANTS)})

    if "grad" in parts:
        grad_fn = jax.jit(jax.grad(lambda th: outputs(th)[1]))
        first, wall, cpu = timed(lambda: grad_fn(theta0), max(1, repeats - 2))
        ratio = f" = {wall / t_fwd:.2f} × forward" if t_fwd else ""
        peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"grad (quasi-steady, checkpointed per output interval): {wall:.2f} s wall "
              f"(cpu {cpu:.2f} s){ratio}  [target ≤ 6 ×];  peak RSS of the process "
              f"{peak_rss:.2f} GB  [target ≤ 4 GB]")

    if "resolution" in parts:
        print("resolution study (flat, 276 m/s, 150 µs):")
        rows = []
        for c in resolutions:
            cfg_c = dataclasses.replace(cfg, cells_per_radius=c)
            lay_c = layout(cfg_c)
            first, wall, cpu, res = timed(lambda: jaxpen.simulate(cfg_c, params, V_REF), 1,
                                          with_output=True)
            t = np.asarray(res.t)
            qs_box = float(np.asarray(res.force)[(t >= 60e-6) & (t <= 140e-6)].mean())
            pk, qs = float(peak_force(res, hard=True)), float(quasi_steady_force(res))
            work = lay_c.particles.shape[0] * lay_c.n_out * lay_c.steps_per_output
            rows.append((c, wall, pk, qs, qs_box))
            print(f"  {c:3d} cells/R: {wall:7.2f} s, {work / wall / 1e6:.2f} M p-steps/s, "
                  f"peak(2 µs) {pk / 1e3:6.1f} kN, quasi-steady {qs / 1e3:5.1f} kN "
                  f"(mean 60–140 µs {qs_box / 1e3:5.1f} kN, {qs / F_ESTIMATE_31:.2f} × 46 kN), "
                  f"unstable {bool(res.unstable.any())}, max CFL {float(res.max_cfl.max()):.2f}")
        if len(rows) >= 2:
            (c0, w0, *_), (c1, w1, *_) = rows[0], rows[-1]
            print(f"  cost exponent (time ∝ cells^k): k = {math.log(w1 / w0) / math.log(c1 / c0):.2f}"
                  " (3 expected: particles × steps)")
            # First-order (O(h)) Richardson extrapolation from the two finest resolutions.
            (ca, _, _, qa, _), (cb, _, _, qb, _) = rows[-2], rows[-1]
            q_inf = (cb * qb - ca * qa) / (cb - ca)
            print(f"  quasi-steady, O(h) Richardson from {ca} and {cb}: {q_inf / 1e3:.1f} kN "
                  f"= {q_inf / F_ESTIMATE_31:.2f} × 46 kN")


if __name__ == "__main__":
    main()
