"""Writing a fit's results: ``result.json``, ``summary.md`` and plots of data vs model."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from jaxpen.observables import OBSERVABLES

from .console import event_lines, plain_table, trial_events
from .data import Measurement, TestSet
from .statistics import FitResult

__all__ = ["write_report", "summary_table"]

_QUANTITY_UNITS = {name: (o.display_unit, o.display_scale) for name, o in OBSERVABLES.items()}


def _fmt(x, digits=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}g}"


def summary_table(result: FitResult, start: dict | None = None, true: dict | None = None,
                  discretisation: dict | None = None) -> str:
    """A plain-text table: constant, (true,) start, fitted, statistical standard error, (the
    discretisation uncertainty of a multi-fidelity fit, see :mod:`calibrate.stages`,) and the
    error against the truth when known (relative, and in units of the combined
    uncertainty when there is a discretisation one)."""
    head = ["constant", "unit"] + (["true"] if true else []) + (["start"] if start else []) + [
        "fitted", "stat. err"] + (["discr. err"] if discretisation else []) + (
        ["fit/true-1"] if true else []) + (["|fit-true|/comb."] if true and discretisation else [])
    rows = []
    for n in result.free:
        row = [n, type(result.params_soil).units.get(n, "–")]
        if true:
            row.append(_fmt(true.get(n)))
        if start:
            row.append(_fmt(start.get(n)))
        stat = result.stderr[n]
        row += [_fmt(result.params[n]), _fmt(stat, 2)]
        if discretisation:
            row.append(_fmt(discretisation.get(n), 2))
        if true:
            row.append(f"{result.params[n] / true[n] - 1:+.2%}" if true.get(n) else "—")
        if true and discretisation:
            comb = math.hypot(stat or 0.0, discretisation.get(n) or 0.0)
            row.append(f"{abs(result.params[n] - true[n]) / comb:.2f}" if comb > 0 else "—")
        rows.append(row)
    return plain_table(head, rows)


def discretisation_notes(staged) -> list[str]:
    """Plain-text lines on the discretisation uncertainty of a :class:`calibrate.StagedFit`:
    the two shifts it is the larger of, how far the finer resolution moves the predictions,
    and a warning where the resolution, not the data, limits the constants or where the last
    fit stopped on the edge of the usable soils (empty for a single-resolution chain)."""
    if staged is None or staged.discretisation is None:
        return []
    from .stages import finest_resolutions
    free = list(staged.final.free)
    check = staged.resolution_check
    if check and check.get("kind") == "extrapolated":
        return _extrapolation_notes(staged, check, free)
    lines = []
    lin = check["linearised_shift"] if check else {}
    n1, n2 = finest_resolutions(staged.stages)
    lines.append(f"discr. err: the model's own error, from {n1} and {n2} cells/R: the larger of "
                 "the shift of the fitted values ("
                 + ", ".join(f"{n} {_fmt(staged.shift.get(n), 2)}" for n in free)
                 + ") and the linearised shift where both resolutions ran ("
                 + (", ".join(f"{n} {_fmt(lin.get(n), 2)}" for n in free) if lin else "n/a")
                 + ")")
    if check:
        change, text, worst = _moves(check, "prediction_change")
        lines.append(f"from {n1} to {n2} cells/R the predictions at the same constants move by "
                     f"{text} data uncertainties")
        if change.max() > 1.0:
            lines.append(f"warning: the resolution moves the predictions by more than the data's "
                         f"uncertainty (most: {worst}); the discretisation error of the model, "
                         "not the data, limits these constants, and a shift measured between "
                         "two such resolutions is itself uncertain: use finer ones")
    return lines + _edge_warning(staged)


def _moves(check, key):
    """``(|values|, "a to b (median c)", label of the largest)`` of one per-row list of a
    resolution check."""
    values = np.abs(np.asarray(check[key], dtype=float))
    worst = check["rows"][int(np.argmax(values))] if check.get("rows") else "one row"
    return (values, f"{values.min():.1f} to {values.max():.1f} (median "
                    f"{np.median(values):.1f})", worst)


def _edge_warning(staged) -> list[str]:
    if not staged.final.ended_on_edge:
        return []
    return ["warning: the last fit stopped on the edge of the usable soils: no usable soil "
            "brings this model's forces to the data at this resolution, so the fitted "
            "constants are held there, not determined by the data"]


def _extrapolation_notes(staged, check, free) -> list[str]:
    (n1, n2), (p, p_alt) = check["resolutions"], check["orders"]
    target = check["target_resolution"]
    where = "the continuum" if target is None else f"{target:g} cells/R"
    lines = [f"model: the MPM solver at {n1} and {n2} cells/R, Richardson-extrapolated to {where} "
             f"assuming order {p:g}",
             f"discr. err: how much the fitted values depend on that order: the linearised shift "
             f"from order {p:g} to {p_alt:g} ("
             + ", ".join(f"{n} {_fmt(check['linearised_shift'].get(n), 2)}" for n in free) + ")",
             f"the extrapolation moved the constants from what {n2} cells/R alone would fit by "
             "about (linearised) "
             + ", ".join(f"{n} {_fmt(check['fine_alone_shift'].get(n), 2)}" for n in free)]
    if check.get("pair_shift"):
        n3 = check["pair"][1]
        _, pair_text, pair_worst = _moves(check, "pair_change")
        lines.append(f"second estimate: the pair {n2}, {n3} cells/R extrapolated at the same "
                     f"order moves the predictions by {pair_text} data uncertainties (most: "
                     f"{pair_worst}) and the constants by (linearised) "
                     + ", ".join(f"{n} {_fmt(check['pair_shift'].get(n), 2)}" for n in free)
                     + "; discr. err is the larger of the two estimates")
    _, change, _ = _moves(check, "prediction_change")
    order, order_text, worst = _moves(check, "order_change")
    lines.append(f"from {n1} to {n2} cells/R the predictions move by {change} data "
                 f"uncertainties; order {p_alt:g} instead of {p:g} moves the extrapolated ones "
                 f"by {order_text}")
    if order.max() > 1.0:
        lines.append(f"warning: the assumed order moves some extrapolated predictions by more "
                     f"than the data's uncertainty (most: {worst}): the resolutions are not "
                     "fine enough for the extrapolation to be sure; use finer ones")
    return lines + _edge_warning(staged)

def _markdown(result: FitResult, tests: TestSet, start, true, plots, staged=None) -> str:
    md = ["# Calibration summary", ""]
    sources = sorted({m.source for m in tests})
    md.append(f"Data: `{tests.path or '<in memory>'}`, {len(tests)} rows used; sources: "
              + ", ".join(f"`{s}`" for s in sources))
    if any("synthetic" in s.lower() for s in sources):
        md += ["", "**These data are synthetic (a twin experiment), not measurements.**"]
    md += ["", f"Model: `{json.dumps(result.model)}`; optimizer `{result.optimizer}`; "
               f"{result.iterations} iterations; {result.message}; loss {result.loss:.4g}; "
               f"reduced χ² {result.chi2_reduced:.3g}; {result.elapsed_s:.1f} s.", ""]
    if result.skipped:
        md.append(f"Skipped {len(result.skipped)} row(s) the model cannot predict: "
                  + "; ".join(f"line {s['line']} ({s['row']})" for s in result.skipped[:10])
                  + (" ..." if len(result.skipped) > 10 else ""))
        md.append("")
    jacobian = {"exact": "`jacfwd` at the answer",
                "difference": "central differences of the model at the answer, a standard error "
                              "of each constant wide (the "
                              "Broyden-updated Jacobian's errors: `stderr_broyden` in "
                              "result.json)",
                "broyden": "the Broyden-updated Jacobian the fit ended with (approximate: "
                           "they depend on the path)"}.get(result.jacobian_kind,
                                                          result.jacobian_kind)
    md += ["## Fitted constants", "", "Standard errors from the linearised covariance "
           "s²(JᵀJ)⁻¹ at the optimum, s² the residual variance (reduced χ²), J from "
           f"{jacobian}; `stderr_stated` in result.json trusts the stated uncertainties "
           "instead (s² = 1).", "", "```",
           summary_table(result, start, true,
                         staged.discretisation if staged is not None else None), "```", ""]
    if staged is not None:
        check = staged.resolution_check or {}
        if check.get("kind") == "extrapolated":
            how = ("The last stage fits the two finest resolutions Richardson-extrapolated; its "
                   "discretisation uncertainty is how much the fitted values depend on the "
                   "assumed order of convergence (linearised, where both resolutions ran).")
        else:
            how = ("The discretisation uncertainty is the shift of each constant between the "
                   "two finest resolutions (last two MPM stages), measured from the two fitted "
                   "values and linearised where both resolutions ran; the larger of the two.")
        md += ["## Stages (multi-fidelity)", "", "Each stage starts from the previous answer. "
               + how, ""]
        md += [f"- {line}" for line in discretisation_notes(staged)] + ["",
               "| stage | iterations | time (s) | reduced χ² | " + " | ".join(result.free) + " |",
               "|---" * (4 + len(result.free)) + "|"]
        for st in staged.stages:
            md.append(f"| {st['name']} | {st['iterations']} | {st['elapsed_s']:.0f} | "
                      f"{_fmt(st['chi2_reduced'], 3)} | "
                      + " | ".join(_fmt(st["params"][n]) for n in result.free) + " |")
        md.append("")
    md += _trial_markdown(result, staged)
    md += ["## Correlation", "",
           "| | " + " | ".join(result.free) + " |", "|---" * (len(result.free) + 1) + "|"]
    for n, row in zip(result.free, result.correlation):
        md.append(f"| {n} | " + " | ".join(_fmt(c, 2) for c in row) + " |")
    md += ["", "## Identifiability", "",
           "Singular values of the scaled Jacobian ∂r/∂ln x (relative sensitivities): "
           + ", ".join(_fmt(s, 3) for s in result.singular_values) + ".", ""]
    if result.undetermined:
        md.append("The data cannot determine these directions (combinations of constants):")
        md += [f"- `{d['direction']}`" + (f" (σ/σ_max = {d['relative']:.1e})"
                                           if d.get("relative") is not None else "")
               for d in result.undetermined]
    else:
        md.append("All free constants are determined by the data (no near-zero singular value).")
    md += ["", "## Residuals per test", "", "| line | test | value | model | (value−model)/unc |",
           "|---|---|---|---|---|"]
    for m, p, r in zip(tests.rows, result.predictions, result.residuals):
        md.append(f"| {m.line} | {m.label()} | {m.value:.4g} | {p:.4g} | {r:+.2f} |")
    if plots:
        md += ["", "## Plots", ""] + [f"![{os.path.basename(p)}]({os.path.basename(p)})"
                                      for p in plots]
    return "\n".join(md) + "\n"


def _trial_markdown(result: FitResult, staged=None) -> list[str]:
    """The refused and rejected trial steps of every stage, with their full reasons (the
    console prints one short line per iteration)."""
    if staged is not None:
        per_stage = [(st["name"], st.get("trial_events") or []) for st in staged.stages
                     if not st.get("skipped")]
    else:
        per_stage = [(None, trial_events(result.history))]
    lines = []
    for name, events in per_stage:
        lines += [f"- {line}" for line in event_lines(events, f"{name}, " if name else "")]
    if not lines:
        return []
    return ["## Refused and rejected trial steps", "",
            "A refused trial (constants that are not a usable soil) costs no run and is retried "
            "with more damping within its iteration; a rejected one ends the iteration.", ""] \
        + lines + [""]


def _plots(result: FitResult, tests: TestSet, out_dir: str, model) -> list[str]:
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    groups: dict = {}
    for i, m in enumerate(tests):
        groups.setdefault(m.configuration, []).append(i)
    curves = _model_curves(result, tests, model, groups)
    paths = []
    for (nose, half, radius), idx in groups.items():
        quantities = sorted({tests.rows[i].quantity for i in idx})
        fig, axes = plt.subplots(1, len(quantities), figsize=(4.2 * len(quantities), 3.6),
                                 squeeze=False)
        title = f"cone {half:g}°" if nose == "cone" else nose
        for ax, q in zip(axes[0], quantities):
            unit, k = _QUANTITY_UNITS[q]
            sel = [i for i in idx if tests.rows[i].quantity == q]
            v = np.array([tests.rows[i].velocity for i in sel])
            y = np.array([tests.rows[i].value for i in sel]) * k
            e = np.array([tests.rows[i].uncertainty for i in sel]) * k
            ax.errorbar(v, y, yerr=e, fmt="o", ms=4, capsize=2, label="data")
            pred = np.array([result.predictions[i] for i in sel]) * k
            order = np.argsort(v)
            curve = curves.get(((nose, half, radius), q))
            if curve is not None:
                ax.plot(curve[0], curve[1] * k, "-", label=f"fitted {result.model['name']}")
            else:
                ax.plot(v[order], pred[order], "s--", ms=4, label=f"fitted {result.model['name']}")
            ax.set_xlabel("impact velocity, m/s")
            ax.set_ylabel(f"{q.replace('_', ' ')}, {unit}")
            ax.set_title(f"{title}, R = {radius * 1e3:g} mm")
            ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"fit_{nose}{'_' + format(half, 'g') if nose == 'cone' else ''}.png"
        path = os.path.join(out_dir, name)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _model_curves(result, tests, model, groups, n_grid=30):
    """``{(configuration, quantity): (velocity grid, model values)}`` from one jitted call of
    a cheap model over all curves; ``{}`` for an expensive model (drawn at the data only)."""
    import jax
    if model is None or not getattr(model, "cheap", False):
        return {}
    rows, keys = [], []
    for config, idx in groups.items():
        for q in sorted({tests.rows[i].quantity for i in idx}):
            v = np.array([tests.rows[i].velocity for i in idx if tests.rows[i].quantity == q])
            grid = np.linspace(v.min(), v.max(), n_grid) if v.max() > v.min() else v
            keys.append((config, q, len(grid), grid))
            rows += [Measurement(*config, float(g), q, 1.0, 1.0, "grid") for g in grid]
    try:
        values = np.asarray(jax.jit(model.predictor(TestSet(tuple(rows))))(result.params_soil))
    except Exception:  # a plot must never lose a finished fit
        return {}
    out, start = {}, 0
    for config, q, n, grid in keys:
        out[(config, q)] = (grid, values[start:start + n])
        start += n
    return out


def write_report(result: FitResult, tests: TestSet, out_dir: str, model=None,
                 start: dict | None = None, true: dict | None = None,
                 plots: bool = True, staged=None) -> dict:
    """Write ``result.json``, ``summary.md`` and ``fit_<nose>.png`` into ``out_dir``.

    ``tests`` are the rows the fit used (``result.skipped`` lists the others).  ``model``
    (optional) draws smooth model curves across velocity when it is cheap; otherwise the model
    is drawn at the data velocities.  ``staged``, the :class:`calibrate.StagedFit` whose last
    stage ``result`` is, adds the stages and the discretisation uncertainty.  Returns the JSON
    dictionary.
    """
    os.makedirs(out_dir, exist_ok=True)
    used = tests.select([m.line not in {s["line"] for s in result.skipped} for m in tests]) \
        if result.skipped and len(tests) != len(result.residuals) else tests
    paths = _plots(result, used, out_dir, model) if plots else []
    start = result.start if start is None else start
    out = (staged.to_json(used, start=start, true=true) if staged is not None
           else result.to_json(used, start=start, true=true))
    out["plots"] = [os.path.basename(p) for p in paths]
    if staged is None:  # (a chain keeps them per stage, in "stages")
        out["trial_events"] = trial_events(result.history)
    # Units of everything above: constants (dimensionless where not listed), SI measured values.
    units = type(result.params_soil).units
    out["units"] = {"params": {n: units.get(n, "1") for n in out.get("params", {})},
                    **{name: o.unit for name, o in OBSERVABLES.items()},
                    "velocity": "m/s", "residuals": "1 (in units of the stated uncertainty)"}
    tmp = os.path.join(out_dir, "result.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(out, fh, indent=1, default=_default)
    os.replace(tmp, os.path.join(out_dir, "result.json"))
    with open(os.path.join(out_dir, "summary.md"), "w") as fh:
        fh.write(_markdown(result, used, start, true, paths, staged))
    return out


def _default(o):
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))
