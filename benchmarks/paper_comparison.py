"""The source paper's comparisons, measured side by side (never tuned): benchmarks/README.md.

    python benchmarks/paper_comparison.py [--cells-per-radius 10] [--json out.json]

* flat rod at 276 m/s: peak, quasi-steady, their ratio (paper: ≈ 2), the (3.1) estimate, and the
  exact piston-shock force σ·S; rigid nose vs steel rod vs 0.3 GPa rod (paper: rigid and elastic
  peaks within 5%);
* hemisphere at 276 m/s: quasi-steady against (3.1); shear-free sand (G = 0, α = 0) ratio
  (paper: ≈ 0.5–0.6);
* 30° half-angle cone at 225 m/s, friction 0.3: Cx against both analytic methods.
"""

import argparse
import json
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import jaxpen  # noqa: E402
from jaxpen import SandParams, analytic, problems, signals  # noqa: E402


def measure(cfg, params, velocity, friction=0.0):
    t0 = time.perf_counter()
    r = jaxpen.simulate(cfg, params, velocity, friction)
    out = {
        "peak_force": float(signals.peak_force(r)),
        "quasi_steady_force": float(signals.quasi_steady_force(r)),
        "drag_coefficient": float(signals.quasi_steady_drag_coefficient(r)),
        "unstable": bool(r.unstable.any()),
        "max_cfl": float(r.max_cfl.max()),
        "seconds": time.perf_counter() - t0,
    }
    if r.rod_force is not None:
        out["rod_force_peak"] = float(r.rod_force.max())
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells-per-radius", type=int, default=10)
    ap.add_argument("--json")
    args = ap.parse_args()
    cpr = args.cells_per_radius
    params = SandParams()
    R = 0.01
    table = {"cells_per_radius": cpr, "filter_width_s": signals.DEFAULT_FILTER_WIDTH}

    V = 276.0
    for rod in (None, "steel", "soft"):
        cfg = problems.inverse_experiment("flat", rod=rod, cells_per_radius=cpr)
        table[f"flat_{rod or 'rigid'}"] = measure(cfg, params, V)
    flat = table["flat_rigid"]
    flat["ratio_peak_to_quasi_steady"] = flat["peak_force"] / flat["quasi_steady_force"]
    flat["analytic_3_1"] = float(analytic.quasi_steady_force(V, "flat", params, radius=R))
    flat["piston_shock_force"] = float(analytic.piston_shock(V, params).stress) * math.pi * R**2

    cfg = problems.inverse_experiment("hemisphere", cells_per_radius=cpr)
    hemi = measure(cfg, params, V)
    hemi["analytic_3_1"] = float(analytic.quasi_steady_force(V, "hemisphere", params, radius=R))
    shear_free = measure(cfg, params.replace(G=0.0, alpha=0.0), V)
    hemi["shear_free_quasi_steady_force"] = shear_free["quasi_steady_force"]
    hemi["shear_free_ratio"] = shear_free["quasi_steady_force"] / hemi["quasi_steady_force"]
    table["hemisphere"] = hemi

    Vc = 225.0
    cfg = problems.constant_rate("cone", half_angle_deg=30.0, cells_per_radius=cpr)
    cone = measure(cfg, params, Vc, friction=0.3)
    cone_nf = measure(cfg, params, Vc, friction=0.0)
    cone["frictionless_drag_coefficient"] = cone_nf["drag_coefficient"]
    for method in ("seed", "refined"):
        cone[f"analytic_cx_{method}"] = float(
            analytic.cone_drag_coefficient(Vc, 30.0, params, method=method))
    table["cone30"] = cone

    print(json.dumps(table, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(table, fh, indent=2)


if __name__ == "__main__":
    main()
