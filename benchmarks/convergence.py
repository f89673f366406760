"""Convergence study and error budget of the resolved forces (not a test).

Series (float64, constant velocity, ``jaxpen.signals`` defaults, R = 10 mm):

* ``flat_qs``  flat nose, 276 m/s: quasi-steady force (kN);
* ``flat_peak`` the same run: peak of the 2 µs-filtered (zero-padded) force (kN);
* ``hemi_qs``  hemisphere, 300 m/s: quasi-steady force (kN);
* ``cone_cx``  cone 2β = 60°, 225 m/s, friction 0.3: quasi-steady drag coefficient;
* ``piston``   flat piston as wide as the container (uniaxial strain), 276 m/s, 30 µs: mean
  face stress over t > 10 µs relative to ``analytic.piston_shock`` (error, %).

For each series and resolution (cells per radius): the value, its error against the Richardson
value of the series (from the three finest resolutions, observed order solved exactly for the
non-uniform ratios) with Roache's grid convergence index of the finest run as its uncertainty,
the observed order, and the cost (compile and run wall/CPU seconds).  The
flat run also reports the largest 1 µs output sample over the exact uniaxial force σ·S and the
early history (first 10 µs).

``--budget`` switches one candidate error source at a time at the budget resolutions and
prints the change of each force.  ``--cfls`` measures each force against the time step at each
of ``--resolutions`` (step independence).  ``--transfer`` picks the particle-grid transfer
(``apic``, ``pic``, ``flip:0.95``, ``fmpm:K``, ``afmpm:K`` for ``FMPM(K, affine=True)``); ``--dtype float32`` runs at the calibration's
precision.  ``--piston-history`` prints the wide piston's face stress against time.
``--fillets`` sets the flat edge's rounding from this verification case: the calibration
model's pair of resolutions extrapolated to a finer one, against the sharp edge there.

    .venv/bin/python benchmarks/convergence.py                           # default contact
    .venv/bin/python benchmarks/convergence.py --contact band            # the node-band contact
    .venv/bin/python benchmarks/convergence.py --grid-frame body --contact band0  # face on the grid
    .venv/bin/python benchmarks/convergence.py --budget --resolutions 6,12
    .venv/bin/python benchmarks/convergence.py --json out.json           # machine-readable
    .venv/bin/python benchmarks/convergence.py --transfer fmpm:16 --cfls 0.5,0.25,0.1 --resolutions 6
    .venv/bin/python benchmarks/convergence.py --fillets 0,0.25,0.5,0.75,1 --resolutions 4,7,16
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxpen  # noqa: E402
from jaxpen import analytic, problems, signals  # noqa: E402
from jaxpen.convergence import continuum_limit, observed_order, richardson  # noqa: E402
from jaxpen.bodies import rounded_flat_nose  # noqa: E402
from jaxpen.simulation import _simulate  # noqa: E402
from calibrate import richardson_weight  # noqa: E402

PARAMS = jaxpen.SandParams()
R = 0.01
CONTACTS = {
    "penalty": jaxpen.ParticlePenalty(),
    # the penalty whose frequency follows the step, 0.5 / dt (the tables that name it)
    "penalty-step": jaxpen.ParticlePenalty(follows_step=True),
    "band": jaxpen.NodeBandContact(),
    # the node contact at and inside the surface only: with --grid-frame body a flat face
    # and the cylinder lie on grid lines, and it holds their nodes as walls
    "band0": jaxpen.NodeBandContact(band=0.0),
    "penalty-walls": jaxpen.ParticlePenalty(node_walls=True),
    "detected": jaxpen.ParticleDetectedNodeContact(),
}

# Candidate error sources, each one switch away from the configuration under study (a function
# of its options where the switch depends on them).
BUDGET = {
    "contact: node band (1 cell)": dict(contact=jaxpen.NodeBandContact()),
    "contact: particle-detected nodes": dict(contact=jaxpen.ParticleDetectedNodeContact()),
    "contact: penalty, half-size 0 (centres)": dict(contact=jaxpen.ParticlePenalty(half_size=0.0)),
    "viscosity halved": lambda o: dict(viscosity_linear=o["viscosity_linear"] / 2,
                                       viscosity_quadratic=o["viscosity_quadratic"] / 2),
    "viscosity off": dict(viscosity_linear=0.0, viscosity_quadratic=0.0),
    "transfer: PIC/FLIP 0.95": dict(transfer=jaxpen.PICFLIP(0.95)),
    "transfer: FMPM(3)": dict(transfer=jaxpen.FMPM(3)),
    "particles per cell: 2 x 2 for 3 x 3 and 3 x 3 for any other":
        lambda o: dict(particles_per_cell=2 if o["particles_per_cell"] == 3 else 3),
    "volumetric: the other density rate (cell mean or particle)":
        lambda o: dict(volumetric="cell" if o["volumetric"] == "particle" else "particle"),
    "corner: flat edge rounded, radius h (flat only)": dict(corner_fillet=1.0),
    "empty-node mass floor 1e-6 (x1000)": dict(mass_floor=1e-6),
    "container 8R (wall reflection)": dict(container_radius=8 * R),
}


def parse_transfer(text):
    """``apic``, ``pic``, ``flip:F`` or ``fmpm:K`` -> a jaxpen transfer."""
    name, _, arg = text.partition(":")
    if name == "apic":
        return jaxpen.APIC()
    if name == "pic":
        return jaxpen.PICFLIP(0.0)
    if name == "flip":
        return jaxpen.PICFLIP(float(arg or 0.95))
    if name == "fmpm":
        return jaxpen.FMPM(int(arg or 3))
    if name == "afmpm":
        return jaxpen.FMPM(int(arg or 3), affine=True)
    raise argparse.ArgumentTypeError(
        f"unknown transfer {text!r}: apic, pic, flip:F, fmpm:K or afmpm:K (affine FMPM)")


def _grading(text):
    fine, growth, cells, *refinement = text.split(",")
    return jaxpen.RadialGrading(float(fine), float(growth), int(cells),
                                int(refinement[0]) if refinement else 1)


def _options(args):
    """The configuration fields every series of a run shares: contact, transfer, precision."""
    linear, quadratic = args.viscosity
    return {"contact": CONTACTS[args.contact], "transfer": args.transfer, "dtype": args.dtype,
            "body_cut": None if args.body_cut is None else jaxpen.BodyCut(args.body_cut),
            "radial_grading": args.radial_grading, "particles_per_cell": args.particles_per_cell,
            "viscosity_linear": linear, "viscosity_quadratic": quadratic,
            "volumetric": args.volumetric, "grid_frame": args.grid_frame,
            **({} if args.container is None else {"container_radius": args.container * R})}


def _run(cfg, velocity, friction=0.0):
    """Compile, then run once; returns (Result, compile s, run wall s, run CPU s)."""
    dtype = np.dtype(cfg.dtype)
    args = (cfg, jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, dtype), PARAMS),
            jax.numpy.asarray(velocity, dtype), jax.numpy.asarray(friction, dtype),
            jax.numpy.zeros((), jax.numpy.int32))  # the progress meter's ticket (none)
    cfg.validate(velocity)
    t0 = time.perf_counter()
    compiled = _simulate.lower(*args, False).compile()
    t1, c1 = time.perf_counter(), time.process_time()
    res = jax.block_until_ready(compiled(*args[1:]))
    return res, t1 - t0, time.perf_counter() - t1, time.process_time() - c1


def _cases(cells, overrides):
    ov = dict(overrides)
    fillet = ov.pop("corner_fillet", 0.0) * R / cells
    flat_nose = rounded_flat_nose(R, fillet)  # the sharp FlatNose at zero
    flat = problems.inverse_experiment(flat_nose, cells_per_radius=cells, **ov)
    hemi = problems.inverse_experiment("hemisphere", cells_per_radius=cells, **ov)
    cone = problems.constant_rate("cone", half_angle_deg=30.0, cells_per_radius=cells, **ov)
    ov.pop("container_radius", None)
    ov.pop("radial_grading", None)  # the wide piston fills the container: nothing to grade
    piston = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=cells,
                              soil_depth=0.06, headroom=0.01, duration=30e-6,
                              output_interval=1e-6, **ov)
    return flat, hemi, cone, piston


#: the cases of a resolution (``--cases``)
CASES = ("flat", "hemi", "cone", "piston")


def _cases_arg(text):
    cases = tuple(x.strip() for x in text.split(",") if x.strip())
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        raise argparse.ArgumentTypeError(f"cases {text!r}: give some of {','.join(CASES)}")
    return cases


def measure(cells, overrides, which=CASES):
    """All series at one resolution; returns {series: value} and {case: cost}."""
    flat, hemi, cone, piston = _cases(cells, overrides)
    out, cost = {}, {}
    sigma = float(analytic.piston_shock(276.0, PARAMS).stress)
    S = np.pi * R**2
    if "flat" in which:
        res, tc, tw, tcpu = _run(flat, 276.0)
        _check(res, "flat", cells)
        f = np.asarray(res.force)
        out["flat_qs"] = float(signals.quasi_steady_force(res)) / 1e3
        out["flat_peak"] = float(signals.peak_force(res, hard=True)) / 1e3
        out["flat_max_sample"] = float(f.max() / (sigma * S))
        out["flat_early"] = (f[:10] / 1e3).tolist()
        cost["flat"] = (tc, tw, tcpu)
    if "hemi" in which:
        res, tc, tw, tcpu = _run(hemi, 300.0)
        _check(res, "hemisphere", cells)
        out["hemi_qs"] = float(signals.quasi_steady_force(res)) / 1e3
        cost["hemi"] = (tc, tw, tcpu)
    if "cone" in which:
        res, tc, tw, tcpu = _run(cone, 225.0, 0.3)
        _check(res, "cone", cells)
        out["cone_cx"] = float(signals.quasi_steady_drag_coefficient(res))
        cost["cone"] = (tc, tw, tcpu)
    if "piston" in which:
        res, tc, tw, tcpu = _run(piston, 276.0)
        _check(res, "piston", cells)
        stress = np.asarray(res.force) / S
        out["piston"] = 100.0 * (stress[np.asarray(res.t) > 10e-6].mean() / sigma - 1.0)
        cost["piston"] = (tc, tw, tcpu)
    return out, cost


def _check(res, name, cells):
    if bool(np.asarray(res.unstable).any()):
        print(f"  WARNING: {name} at {cells} cells/R went unstable (max CFL "
              f"{float(np.nanmax(np.asarray(res.max_cfl))):.2f})", flush=True)


SERIES = [("flat_qs", "flat 276 m/s, quasi-steady (kN)"),
          ("flat_peak", "flat 276 m/s, peak, 2 µs zero-padded (kN)"),
          ("hemi_qs", "hemisphere 300 m/s, quasi-steady (kN)"),
          ("cone_cx", "cone 2β = 60°, 225 m/s, k = 0.3, quasi-steady Cx")]


def piston_history(args):
    """The wide piston's face stress against time (5-sample running means), 40 µs."""
    exact = analytic.piston_shock(276.0, PARAMS)
    sigma, u = float(exact.stress), float(exact.particle_velocity)
    shock_speed = float(exact.shock_speed)
    S = np.pi * R**2
    times = (10, 15, 20, 25, 30, 35)
    print(f"\nwide piston, 276 m/s, {args.transfer!r}: face stress against exact σ (%), "
          "5 µs running means")
    print("| cells/R | " + " | ".join(f"{t} µs" for t in times) + " |\n" + "|---" * (len(times) + 1) + "|")
    out, volume, profile, state, depth_profile = {}, {}, {}, {}, {}
    rho_exact = float(exact.density)
    p_exact = float(PARAMS.loading_curve(exact.density)[0])
    runs = [(c, cfl) for c in args.resolutions for cfl in (args.cfls or [None])]
    for cells, cfl in runs:
        *_, piston = _cases(cells, {**_options(args), **({} if cfl is None else {"cfl": cfl})})
        c = cells if cfl is None else f"{cells}, cfl {cfl:g}"
        piston = dataclasses.replace(piston, duration=40e-6, outputs=jaxpen.Outputs(
            snapshot_times=tuple(1e-6 * x for x in times)))
        res, *_ = _run(piston, 276.0)
        _check(res, "piston", c)
        err = 100 * (np.asarray(res.force) / S / sigma - 1)
        mean = np.convolve(err, np.ones(5) / 5, mode="same")
        t = np.asarray(res.t) * 1e6
        sample = lambda x: int(np.argmin(np.abs(t - x)))  # noqa: E731  (the output at x µs)
        row = [float(mean[sample(x)]) for x in times]
        out[str(c)] = row
        print(f"| {c} | " + " | ".join(f"{v:+.2f}" for v in row) + " |", flush=True)
        # the particles' volume (sum of m / rho, per radian) against the container below the face
        snap, depth = res.snapshots, np.asarray(res.depth)
        volume[str(c)] = [
            float(np.sum(np.asarray(snap.mass) / np.asarray(snap.density[k]))
                  / (0.5 * R**2 * (piston.soil_depth - depth[sample(1e6 * ts)]))
                  - 1.0) * 100 for k, ts in enumerate(np.asarray(snap.t))]
        # the shocked soil at the last snapshot, from 4 cells below the face to 6 behind the
        # exact front: its axial velocity by quarter of the radius against the piston's
        # (exact: uniform, u)
        h = piston.h
        z, r_p = np.asarray(snap.z[-1]), np.asarray(snap.r[-1])
        v_z = np.asarray(snap.velocity[-1])[:, 1]
        face = depth[sample(1e6 * float(snap.t[-1]))]
        front = shock_speed * float(snap.t[-1])  # the exact front, m
        bulk = (z > face + 4 * h) & (z < front - 6 * h)
        profile[str(c)] = [100 * (float(v_z[bulk & (r_p >= a) & (r_p < a + R / 4)].mean())
                                  / u - 1) for a in (0.0, 0.25 * R, 0.5 * R, 0.75 * R)]
        # the same soil's state against the loading curve: a particle pushed past its final
        # density and relieved sits below the curve, by the relief modulus (ρc² ≈ 27 GPa, about
        # 50 times the shock's stress) times its overshoot
        rho_b = np.asarray(snap.density[-1])[bulk]
        p_b = np.asarray(snap.pressure[-1])[bulk]  # (with the artificial viscosity)
        p_curve = np.asarray(PARAMS.loading_curve(jax.numpy.asarray(rho_b))[0])
        # and its axial velocity by quarter of that length, face to front
        zb = np.linspace(face + 4 * h, front - 6 * h, 5)
        depth_profile[str(c)] = [100 * (float(v_z[(z >= a) & (z < b)].mean()) / u - 1)
                                 for a, b in zip(zb[:-1], zb[1:])]
        state[str(c)] = [100 * float(np.mean(p_b - p_curve)) / p_exact,
                         100 * (float(rho_b.mean()) / rho_exact - 1),
                         100 * float(rho_b.std()) / rho_exact]
    print("\nthe particles' volume against the soil's geometric volume (%)")
    print("| cells/R | " + " | ".join(f"{t} µs" for t in times) + " |\n" + "|---" * (len(times) + 1) + "|")
    for c, row in volume.items():
        print(f"| {c} | " + " | ".join(f"{v:+.3f}" for v in row) + " |")
    print(f"\nthe shocked soil's axial velocity at {times[-1]} µs (4 cells below the face to 6 "
          "behind the exact front) against the piston's (%), by radius")
    print("| cells/R | r < R/4 | R/4-R/2 | R/2-3R/4 | 3R/4-R (wall) |\n|---|---|---|---|---|")
    for c, row in profile.items():
        print(f"| {c} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
    print("\nits axial velocity against the piston's (%), by quarter of its length, face to front")
    print("| cells/R | next to the face | second | third | next to the front |\n"
          "|---|---|---|---|---|")
    for c, row in depth_profile.items():
        print(f"| {c} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
    print(f"\nthe same soil at {times[-1]} µs: its mean pressure against the loading curve at "
          "each particle's own density (% of the exact shock's pressure), its mean density "
          "against the exact ρ₁ and the particles' spread (%)")
    print("| cells/R | p − p_load(ρ) | mean ρ | spread of ρ |\n|---|---|---|---|")
    for c, row in state.items():
        print(f"| {c} | {row[0]:+.2f} | {row[1]:+.3f} | {row[2]:.2f} |")
    return {"face_stress": out, "volume": volume, "velocity_by_radius": profile,
            "velocity_by_depth": depth_profile,
            "loading_curve": state}


def step_study(args):
    """Each force against the time step (cfl) at each resolution."""
    out = {}
    for c in args.resolutions:
        rows = {}
        for cfl in args.cfls:
            rows[cfl], cost = measure(c, {**_options(args), "cfl": cfl}, args.cases)
            keys = [k for k in ("flat_qs", "flat_peak", "hemi_qs", "cone_cx", "piston")
                    if k in rows[cfl]]  # (the --cases run)
            cpu = sum(v[2] for v in cost.values())
            print(f"{c} cells/R cfl {cfl:g}: " + ", ".join(f"{k} {rows[cfl][k]:.4g}" for k in keys)
                  + f"  (run CPU {cpu:.1f} s)", flush=True)
        ref = rows[args.cfls[0]]
        print(f"\n{c} cells/R, {args.transfer!r}: change against cfl {args.cfls[0]:g}")
        print("| cfl | " + " | ".join(keys) + " |\n" + "|---" * (len(keys) + 1) + "|")
        for cfl in args.cfls:
            print(f"| {cfl:g} | " + " | ".join(
                (f"{rows[cfl][k] - ref[k]:+.2f} pt" if k == "piston"
                 else f"{(rows[cfl][k] / ref[k] - 1) * 100:+.1f}%") for k in keys) + " |")
        out[str(c)] = {str(cfl): v for cfl, v in rows.items()}
    return out


def fillet_study(args):
    """The flat edge rounded by ``f`` cells (``calibrate.MPMModel(flat_edge_fillet=f)``): the
    flat nose at 276 m/s at the first two of ``--resolutions``, extrapolated at ``--order`` to
    the last, against the sharp edge run at the last (the resolution the calibration's
    extrapolation targets)."""
    *pair, target = args.resolutions
    if len(pair) != 2:
        raise SystemExit("--fillets needs three --resolutions: the pair and the target")
    c0, c1 = pair
    p = args.order
    weight = richardson_weight(c0, c1, p, target)  # as calibrate.ExtrapolatedModel
    keys = ("flat_peak", "flat_qs")
    ref, _ = measure(target, {**_options(args), "corner_fillet": 0.0}, which=("flat",))
    print(f"sharp edge at {target} cells/R: peak {ref['flat_peak']:.1f} kN, "
          f"quasi-steady {ref['flat_qs']:.1f} kN", flush=True)
    out = {"reference": ref, "rows": {}}
    for f in args.fillets:
        vals = [measure(c, {**_options(args), "corner_fillet": f}, which=("flat",))[0]
                for c in pair]
        ext = {k: vals[1][k] + weight * (vals[1][k] - vals[0][k]) for k in keys}
        err = {k: 100.0 * (ext[k] / ref[k] - 1.0) for k in keys}
        out["rows"][str(f)] = dict(values=vals, extrapolated=ext, error=err)
        print(f"fillet {f:g} cells: " + ", ".join(
            f"{k} {vals[0][k]:.1f} / {vals[1][k]:.1f} -> {ext[k]:.1f} ({err[k]:+.1f}%)"
            for k in keys), flush=True)
    print(f"\nflat 276 m/s, edge rounded by f cells: {c0} and {c1} cells/R extrapolated at order "
          f"{p:g} to {target}, error against the sharp edge at {target} (kN)")
    print(f"| f (cells) | peak {c0} / {c1} | extrapolated | quasi-steady {c0} / {c1} | "
          "extrapolated | largest error |\n|---|---|---|---|---|---|")
    for f, row in out["rows"].items():
        v, e, x = row["values"], row["error"], row["extrapolated"]
        print(f"| {f} | {v[0]['flat_peak']:.1f} / {v[1]['flat_peak']:.1f} | {x['flat_peak']:.1f} "
              f"({e['flat_peak']:+.1f}%) | {v[0]['flat_qs']:.1f} / {v[1]['flat_qs']:.1f} | "
              f"{x['flat_qs']:.1f} ({e['flat_qs']:+.1f}%) | {max(map(abs, e.values())):.1f}% |")
    best = min(out["rows"], key=lambda f: max(map(abs, out["rows"][f]["error"].values())))
    print(f"smallest largest error: f = {best} cells")
    out["best"] = float(best)
    return out


def convergence(args):
    overrides = _options(args)
    rows = {}
    costs = {}
    for c in args.resolutions:
        t0 = time.perf_counter()
        rows[c], costs[c] = measure(c, overrides, args.cases)
        print(f"{c} cells/R done in {time.perf_counter() - t0:.0f} s: "
              + ", ".join(f"{k} {v:.4g}" for k, v in rows[c].items() if not isinstance(v, list)),
              flush=True)
    summary = render(rows, costs, args.contact)
    summary["label"] = ", ".join(
        [repr(args.transfer), args.dtype]
        + [repr(v) for v in (_options(args)["body_cut"], args.radial_grading) if v is not None])
    return summary


def render(rows, costs, contact):
    """Print the convergence table from the measured rows; return the summary."""
    cells = sorted(rows)
    print(f"\ncontact: {contact} ({CONTACTS[contact]!r})")
    pair = (6, 8) if 6 in rows and 8 in rows else None
    head = " | ".join(f"{c} cells/R" for c in cells)
    extra = " | 6 & 8 extrapolated (p = 1)" if pair else ""
    print(f"| case | {head} | observed order | Richardson ± GCI{extra} |")
    print("|---" * (len(cells) + 3 + bool(pair)) + "|")
    summary = {}
    for key, label in SERIES:
        if not all(key in rows[c] for c in cells):
            continue  # (a case --cases left out)
        vals = [rows[c][key] for c in cells]
        # the limit and its stated uncertainty, Roache's GCI of the finest run (two series
        # converge to one limit where theirs lie within their GCIs combined); one resolution:
        # no extrapolation
        fstar, p, observed, gci = (continuum_limit(vals, cells) if len(cells) >= 2
                                   else (float("nan"), float("nan"), False, float("nan")))
        note = ""
        if len(cells) >= 2 and not observed:
            # No asymptotic range in the three finest (or noise dominates their differences):
            # the two finest at first order, the solver's order elsewhere.
            note = (f" (3-point order {observed_order(vals, cells)[0]:.2f}: p = 1 assumed)"
                    if len(cells) >= 3 else " (p = 1 assumed)")
            p = float("nan")
        txt = []
        for v in vals:
            err = (v / fstar - 1) * 100 if np.isfinite(fstar) else float("nan")
            txt.append(f"{v:.3g} ({err:+.0f}%)")
        line = f"| {label} | " + " | ".join(txt) + f" | {p:.2f} | {fstar:.4g} ± {gci:.2g}{note}"
        summary[key] = dict(values=vals, order=p, richardson=fstar, gci=gci)
        if pair:
            ext = richardson(rows[6][key], rows[8][key], pair)
            line += f" | {ext:.3g} ({(ext / fstar - 1) * 100:+.1f}%)"
            summary[key]["extrapolated_6_8"] = ext
        print(line + " |")
    if all("piston" in rows[c] for c in cells):
        vals = [rows[c]["piston"] for c in cells]
        print("| wide piston plateau vs exact σ (%) | " + " | ".join(f"{v:+.2f}" for v in vals)
              + " | – | 0 (exact) |" + (" |" if pair else ""))
        summary["piston"] = dict(values=vals)
    has_flat = all("flat_qs" in rows[c] for c in cells)
    if has_flat:
        vals = [rows[c]["flat_max_sample"] for c in cells]
        print("| flat: largest 1 µs sample / σS | " + " | ".join(f"{v:.2f}" for v in vals)
              + " | – | ≤ 1.1 (target) |" + (" |" if pair else ""))
        summary["flat_max_sample"] = dict(values=vals)
    if has_flat and 8 in rows and 16 in rows:
        e8, e16 = np.asarray(rows[8]["flat_early"]), np.asarray(rows[16]["flat_early"])
        change = np.abs(e16 - e8).max() / np.abs(e16).max()
        print(f"\nflat early history (1 µs samples of the first 10 µs, kN):\n"
              f"   8 cells/R {np.round(e8, 1).tolist()}\n  16 cells/R {np.round(e16, 1).tolist()}\n"
              f"largest change 8 → 16 cells/R: {100 * change:.1f}% of the 16 cells/R maximum")
        summary["early_change_8_16"] = float(change)
    print("\ncost per run (compile / run wall / run CPU, s):")
    for c in cells:
        print(f"  {c:2d} cells/R: " + "; ".join(
            f"{k} {v[0]:.1f}/{v[1]:.1f}/{v[2]:.1f}" for k, v in costs[c].items()))
    summary["cost"] = {str(c): costs[c] for c in cells}
    summary["rows"] = {str(c): rows[c] for c in cells}
    return summary


def merge_saved(paths):
    """The rows and costs of several ``--json`` files merged by resolution, the later file's
    value where two hold the same series; refuses files of different configurations."""
    rows, costs, labels = {}, {}, set()
    for path in paths:
        with open(path) as fh:
            saved = json.load(fh)
        labels.add(saved.get("label"))
        for c, v in saved["rows"].items():
            rows.setdefault(int(c), {}).update(v)
        for c, v in saved["cost"].items():
            costs.setdefault(int(c), {}).update(v)
    if len(labels) > 1:
        raise SystemExit("--table: these runs are of different configurations "
                         f"{sorted(map(str, labels))}; merge only one configuration's runs")
    print(f"{', '.join(paths)}: {labels.pop()}")
    return rows, costs


def budget(args):
    base_contact = CONTACTS[args.contact]
    result = {}
    keys = ["flat_qs", "flat_peak", "hemi_qs", "cone_cx", "piston"]
    for c in args.resolutions:
        base, _ = measure(c, _options(args))
        result[(c, "baseline")] = base
        print(f"{c} cells/R baseline: " + ", ".join(f"{k} {base[k]:.4g}" for k in keys), flush=True)
        for name, ov in BUDGET.items():
            ov = ov(_options(args)) if callable(ov) else ov
            if ov.get("contact") == base_contact:
                continue
            vals, _ = measure(c, {**_options(args), **ov})
            result[(c, name)] = vals
            print(f"{c} cells/R {name}: " + ", ".join(
                f"{k} {(vals[k] / base[k] - 1) * 100 if k != 'piston' else vals[k] - base[k]:+.1f}"
                + ("%" if k != "piston" else " pt") for k in keys), flush=True)
    print("\n| switched | " + " | ".join(f"{k} @ {c}" for c in args.resolutions for k in keys) + " |")
    print("|---" * (1 + len(keys) * len(args.resolutions)) + "|")
    for name in BUDGET:
        cells_txt = []
        for c in args.resolutions:
            if (c, name) not in result:
                cells_txt += ["–"] * len(keys)
                continue
            base, vals = result[(c, "baseline")], result[(c, name)]
            for k in keys:
                if k == "piston":
                    cells_txt.append(f"{vals[k] - base[k]:+.2f} pt")
                else:
                    cells_txt.append(f"{(vals[k] / base[k] - 1) * 100:+.1f}%")
        print(f"| {name} | " + " | ".join(cells_txt) + " |")
    return {f"{c}|{n}": v for (c, n), v in result.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolutions", default="4,6,8,12,16",
                    type=lambda s: [int(x) for x in s.split(",")])
    ap.add_argument("--contact", default="penalty", choices=sorted(CONTACTS))
    ap.add_argument("--budget", action="store_true", help="switch one error source at a time")
    ap.add_argument("--transfer", default=jaxpen.SimConfig().transfer, type=parse_transfer,
                    help="particle-grid transfer: apic, pic, flip:F, fmpm:K, afmpm:K (default "
                         "SimConfig's, afmpm:6)")
    ap.add_argument("--cfls", type=lambda s: [float(x) for x in s.split(",")],
                    help="step study: these cfl values at each resolution")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--body-cut", type=float, metavar="RAMP",
                    help="jaxpen.BodyCut(RAMP): no exchange with the nodes inside the body")
    default = jaxpen.SimConfig()
    ap.add_argument("--particles-per-cell", type=int, default=default.particles_per_cell,
                    help="material points per cell along each axis (default SimConfig's, "
                         f"{default.particles_per_cell})")
    ap.add_argument("--radial-grading", type=_grading, metavar="FINE,GROWTH,CELLS[,REFINE]",
                    help="jaxpen.RadialGrading(FINE nose radii of uniform cells of h / REFINE, "
                         "outer cells GROWTH x h, grown over CELLS cells); the piston stays "
                         "uniform")
    ap.add_argument("--fillets", type=lambda s: [float(x) for x in s.split(",")],
                    help="flat-edge study: these fillets (cells) at a pair of --resolutions, "
                         "extrapolated to the third")
    ap.add_argument("--order", type=float, default=2.0,
                    help="the order the --fillets study extrapolates at (default 2, the demo's)")
    ap.add_argument("--viscosity", metavar="LINEAR,QUADRATIC",
                    type=lambda s: tuple(float(x) for x in s.split(",")),
                    default=(default.viscosity_linear, default.viscosity_quadratic),
                    help="the artificial bulk viscosity's coefficients (default SimConfig's, "
                         f"{default.viscosity_linear:g},{default.viscosity_quadratic:g})")
    ap.add_argument("--volumetric", default=default.volumetric,
                    choices=jaxpen.config.DENSITY_RATES,
                    help="the density rate: the cell's mean dilatation or the particle's own")
    ap.add_argument("--container", type=float, metavar="RADII",
                    help="the container's radius in nose radii for the flat, hemisphere and "
                         "cone runs (default SimConfig's, 4); the piston fills its own")
    ap.add_argument("--cases", default=CASES, type=_cases_arg,
                    help=f"the cases to run, some of {','.join(CASES)} (default all)")
    ap.add_argument("--grid-frame", default=default.grid_frame, choices=jaxpen.config.GRID_FRAMES,
                    help="the grid fixed to the container (default) or moving with the body "
                         "(the face and the cylinder on grid lines; with --contact band0)")
    ap.add_argument("--piston-history", action="store_true",
                    help="the wide piston's face stress against time at each resolution")
    ap.add_argument("--json", help="write the numbers to this file")
    ap.add_argument("--table", metavar="JSON[,JSON...]",
                    help="re-print the table of earlier --json runs, their rows merged by "
                         "resolution (one configuration's series run in parts)")
    args = ap.parse_args()
    if args.table:
        render(*merge_saved(args.table.split(",")), args.contact)
        return
    print(f"jaxpen convergence study, {time.strftime('%Y-%m-%d %H:%M')}, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    print(f"transfer {args.transfer!r}, {args.dtype}, body cut {_options(args)['body_cut']!r}, "
          f"radial grading {args.radial_grading!r}, {args.particles_per_cell} particles per "
          f"cell and axis, viscosity {args.viscosity[0]:g} (linear), {args.viscosity[1]:g} "
          f"(quadratic), {args.volumetric} density rate, the grid in the {args.grid_frame}'s "
          "frame", flush=True)
    if args.piston_history:  # (with --cfls: at each step too)
        out = piston_history(args)
    elif args.budget:
        out = budget(args)
    elif args.cfls:
        out = step_study(args)
    elif args.fillets:
        out = fillet_study(args)
    else:
        out = convergence(args)
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
