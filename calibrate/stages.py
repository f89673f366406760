"""Multi-fidelity calibration: a chain of fits, each started from the previous answer, with the
discretisation uncertainty of the constants measured from the last two resolutions.

A typical chain is the analytic surrogate (seconds; a starting point near the answer), then
the MPM model at a coarse resolution, then at the working resolution::

    stages = [Stage(AnalyticModel()), Stage(MPMModel(resolution=4)),
              Stage(MPMModel(resolution=6))]
    staged = fit_stages(tests, stages, free=("A", "B", "alpha"), state_dir="out/fit")

A constant fitted with a discretised model carries a *statistical* uncertainty (the linearised
standard error of the last stage) and a *discretisation* one that more data do not shrink: the
larger of the shift of the fitted value between the two finest resolutions and its linearised
shift where both ran (:func:`resolution_check`), since a fit stopped by its budget or held on
the edge of the usable soils understates the former.  For an extrapolated last stage it is how
much the answer depends on the assumed order, or what a finer pair of resolutions changes,
whichever is larger (:func:`extrapolation_check`).  The two are combined
in quadrature; the reasoning is in docs/calibration.md.  Every stage saves its state in
``<state_dir>/stage<k>-<model>`` after every iteration and ``<state_dir>/stages.json`` records
the finished ones, so ``resume=True`` continues where the chain stopped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from jaxpen.soil import AbstractSoil, SandParams

from .console import trial_events
from .data import TestSet
from .fit import CONVERGED_CHI2, MAX_STEP, FitResult, fit
from .state import StateMismatch, _write_json_atomic
from .model import Model, richardson_weight

__all__ = ["Stage", "StagedFit", "fit_stages", "mpm_chain", "split_budget", "MPM_RESOLUTIONS",
           "MPM_ORDER", "MPM_CHECK_RESOLUTION"]

STAGES_FILE = "stages.json"

#: MPM cells per radius of the chain's stages, coarse to fine, by default (``make demo`` and
#: ``jaxpen-calibrate --model mpm``)
MPM_RESOLUTIONS = (4, 7)
#: iterations of the analytic surrogate's stage that starts a chain (seconds of work)
SURROGATE_BUDGET = 30
#: iterations of :func:`mpm_chain`'s stages by default: every coarser stage, the finest of a
#: plain chain, the extrapolated working stage
COARSE_BUDGET, FINEST_BUDGET, WORKING_BUDGET = 4, 3, 10
#: the order of convergence the working stage's extrapolation assumes by default: the solver's
#: hemisphere and cone forces converge at about second order between 4 and 7 cells per radius
#: (the order that takes them from 4 and 7 to 16 cells/R is 1.5-2.1 at the paper's constants;
#: docs/calibration.md, "The order"); the answer's dependence on it against order 1 is part of
#: its discretisation uncertainty
MPM_ORDER = 2.0
#: cells per radius of the working stage's check run by default (the second extrapolation pair
#: 7, 10 of :data:`MPM_RESOLUTIONS`), where it is finer than the finest resolution
MPM_CHECK_RESOLUTION = 10


@dataclasses.dataclass(frozen=True)
class Stage:
    """One fit of a chain: its model, its iteration budget and how it gets its Jacobian.

    ``jacobian="broyden"`` starts from the previous stage's Jacobian (same rows and constants)
    and updates it from each step (one forward evaluation per iteration, see
    :func:`calibrate.fit`); ``"difference"`` starts instead from forward differences at the
    stage's start, of ``jacobian_model`` if given (a cheaper model of the same rows, scaled to
    this one's forces: an extrapolated model's coarse resolution); ``"exact"`` evaluates
    ``jacfwd`` at every accepted point.
    """

    model: Model
    max_iter: int = 20
    jacobian: str = "exact"
    jacobian_model: Model | None = None
    #: the standard errors from central differences of the model at the answer, not from the
    #: updated Jacobian (``calibrate.fit(jacobian_at_answer=True)``; the last MPM stage's)
    jacobian_at_answer: bool = False
    #: an extrapolated stage only: a resolution finer than its fine one, run once at the
    #: answer, so that the fine one and it give a second extrapolation, whose answer's distance
    #: from this one's is a second estimate of the discretisation uncertainty
    #: (:func:`extrapolation_check`)
    check_model: Model | None = None
    #: a rejected step re-measures the Jacobian by forward differences of the stage's model
    #: (``calibrate.fit(refresh_jacobian=True)``; :func:`mpm_chain`'s Broyden stages)
    refresh_jacobian: bool = False
    #: ``calibrate.fit(chi2_tol=...)``: stop once a step gains less than this in χ² (``None``:
    #: the tolerances alone; :func:`mpm_chain`'s stages: ``calibrate.fit.CONVERGED_CHI2``)
    chi2_tol: float | None = None

    @property
    def name(self) -> str:
        return self.model.label


@dataclasses.dataclass
class StagedFit:
    """Outcome of :func:`fit_stages` (physical units).

    Attributes:
        stages: per stage ``{"name", "model", "params", "stderr", "iterations", "message",
            "elapsed_s", "chi2_reduced", "jacobian", "jacobian_u", "start", "residuals",
            "residuals_start", "rows"}`` in order (``residuals``: normalised, at the answer;
            ``residuals_start``: at ``start``; ``rows``: the labels of the rows fitted).
        final: the :class:`FitResult` of the last stage.
        discretisation: the discretisation uncertainty ``{name: value}``: the larger of the
            measured shift (:attr:`shift`) and the linearised one
            (``resolution_check["linearised_shift"]``), two estimates of the same quantity that
            agree for converged fits away from the edge of the usable soils, so that the
            larger is the one a stopped or edge-held fit does not hide (``None`` with only
            one resolution).
        shift: ``{name: |x_last - x_previous|}`` between the last two stages that use
            the same model at different resolutions (``None`` with only one such stage).
        combined: ``{name: sqrt(stderr² + discretisation²)}``.
        resolution_check: :func:`resolution_check` of the chain (how far the finer resolution
            moves every prediction, and the linearised shift; ``"kind": "resolutions"``), or
            for an extrapolated last stage :func:`extrapolation_check` (``"kind":
            "extrapolated"``; its ``discretisation`` is then the discretisation
            uncertainty), or ``None``.
        extrapolated: ``{name: x(N2) + (x(N2) - x(N1)) N1 / (N2 - N1)}``, the first-order
            Richardson value of each constant from the same two stages (``None`` without them,
            or when the models carry no ``resolution``).
    """

    stages: list
    final: FitResult
    discretisation: dict | None
    combined: dict
    elapsed_s: float
    extrapolated: dict | None = None
    shift: dict | None = None
    resolution_check: dict | None = None

    @property
    def params(self) -> dict:
        return self.final.params

    def to_json(self, tests: TestSet | None = None, start: dict | None = None,
                true: dict | None = None) -> dict:
        out = self.final.to_json(tests, start=start, true=true)
        out["stages"] = self.stages
        out["discretisation_uncertainty"] = self.discretisation
        out["discretisation_shift"] = self.shift
        out["resolution_check"] = self.resolution_check
        out["combined_uncertainty"] = self.combined
        out["richardson_extrapolated"] = self.extrapolated
        out["elapsed_total_s"] = self.elapsed_s
        return out


def _summary(stage: Stage, result: FitResult, rows) -> dict:
    return {"name": stage.name, "model": result.model, "params": result.params,
            "stderr": result.stderr, "iterations": result.iterations,
            "message": result.message, "elapsed_s": result.elapsed_s,
            "chi2_reduced": result.chi2_reduced, "jacobian": result.jacobian_kind,
            "stderr_broyden": result.stderr_broyden, "jacobian_u": result.jacobian_u,
            "start": result.start,
            "residuals": result.residuals, "residuals_start": result.residuals_start,
            "rows": [m.label() for m in rows], "trial_events": trial_events(result.history)}


def split_budget(total: int, budgets: Sequence[int]) -> list[int]:
    """``total`` iterations split over stages in proportion to their ``budgets``: at least one
    each (with ``total`` 0, none), the remainder to the last (the working stage); the budgets
    themselves where ``total`` is their sum.

    Raises:
        ValueError: ``0 < total < len(budgets)``, or a budget < 1.
    """
    budgets = [int(b) for b in budgets]
    total = int(total)
    if not budgets or min(budgets) < 1:
        raise ValueError(f"budgets {budgets}: give one positive budget per stage")
    if total == 0:
        return [0] * len(budgets)
    if total < len(budgets):
        raise ValueError(f"{total} iterations cannot give each of the {len(budgets)} stages one")
    whole = sum(budgets)
    share = [max(1, total * b // whole) for b in budgets[:-1]]
    while sum(share) > total - 1:  # the last keeps one at least
        share[share.index(max(share))] -= 1
    return share + [total - sum(share)]


def mpm_chain(resolutions: Sequence[int] = MPM_RESOLUTIONS, *, target: float | None = None,
              order: float = MPM_ORDER, dtype: str | None = "float32",
              max_iter: int | None = None,
              max_duration: float | None = None, jacobian: str | None = None,
              check_resolution: int | None = None) -> list:
    """The MPM stages of a chain, coarse to fine (``make demo``'s and ``jaxpen-calibrate
    --model mpm``'s).

    Args:
        resolutions: cells per radius, increasing.
        target: ``None``: the plain chain, one stage per resolution (the coarsest takes one
            ``jacfwd`` at its start, the others inherit it; Broyden updates throughout);
            a number ``N``: the coarser resolutions fitted first, then a working stage fitting
            the two finest Richardson-extrapolated to ``N`` cells per radius
            (:class:`~calibrate.model.ExtrapolatedModel`, assumed ``order``), from a Jacobian
            by forward differences of its coarse resolution at its start (one coarse run per
            constant, scaled to the extrapolated forces), then Broyden-updated;
            ``math.inf``: the same, extrapolated to the continuum (for measurements).
        order: the extrapolation's assumed order of convergence (default
            :data:`MPM_ORDER`).
        dtype: precision of the solver runs (``None``: the solver's default, float64); the fit
            itself is float64 either way.
        max_iter: the MPM iterations in all, split over the stages by :func:`split_budget` in
            proportion to the default budgets (``None``: those, ``COARSE_BUDGET`` at every
            coarser resolution, then ``FINEST_BUDGET`` for the finest of a plain chain or
            ``WORKING_BUDGET`` for an extrapolated working stage).
        max_duration: longest simulated time per test, s (``None``: the model's default).
        jacobian: ``None``: the kinds above; ``"exact"``, ``"broyden"`` or ``"difference"``:
            that kind at every stage (differences of the stage's own model).
        check_resolution: with a ``target``, cells per radius of one more run of every test
            at the working stage's answer, finer than the finest resolution: the second
            extrapolation pair of the discretisation uncertainty (``Stage.check_model``);
            ``None``: none.

    Raises:
        ValueError: no resolution, not increasing, a target without two resolutions or not
            finer than the finest, a check resolution without a target or not finer than the
            finest, an unknown Jacobian kind, or ``max_iter`` below the number of stages
            (but 0).
    """
    from .model import ExtrapolatedModel, MPMModel
    resolutions = tuple(int(c) for c in resolutions)
    if not resolutions or any(b <= a for a, b in zip(resolutions, resolutions[1:])):
        raise ValueError(f"resolutions {resolutions}: give one or more, coarse to fine")
    if jacobian not in (None, "exact", "broyden", "difference"):
        raise ValueError(f"jacobian={jacobian!r}: use None, 'exact', 'broyden' or 'difference'")
    kw = {} if max_duration is None else {"max_duration": max_duration}
    if dtype is not None:
        kw["dtype"] = dtype
    mpm = [MPMModel(resolution=c, **kw) for c in resolutions]
    if check_resolution is not None and (target is None
                                         or not int(check_resolution) > resolutions[-1]):
        raise ValueError(f"check resolution {check_resolution}: it checks an extrapolated "
                         "working stage (give a target) and must be finer than its finest "
                         f"resolution {resolutions[-1]}")
    if target is not None:
        if len(mpm) < 2:
            raise ValueError(f"extrapolation needs two resolutions at least (got {resolutions})")
        if not target > resolutions[-1]:
            raise ValueError(f"target {target:g} is not finer than the finest resolution "
                             f"{resolutions[-1]}")
        # (jacfwd at 4 cells per radius gave as good a first step as the coarse differences,
        # and cost 184 s against about 50 s with compilation: docs/calibration.md)
        working = ExtrapolatedModel(mpm[-2], mpm[-1], order=order,
                                    target_resolution=None if math.isinf(target) else target)
        models = mpm[:-2] + [working]
        budget = [COARSE_BUDGET] * (len(mpm) - 2) + [WORKING_BUDGET]
        kinds = ["broyden"] * (len(mpm) - 2) + ["difference"]
    else:
        models = list(mpm)
        budget = [COARSE_BUDGET] * (len(mpm) - 1) + [FINEST_BUDGET]
        kinds = ["broyden"] * len(mpm)
    if max_iter is not None:
        budget = split_budget(max_iter, budget)
    if jacobian is not None:
        kinds = [jacobian] * len(models)
    last = len(models) - 1
    check = None if check_resolution is None else MPMModel(resolution=int(check_resolution),
                                                           **kw)
    return [Stage(m, max_iter=n_it, jacobian=kind,
                  jacobian_model=(m.coarse if kind == "difference" and jacobian is None
                                  else None),
                  jacobian_at_answer=k == last and kind != "exact",
                  check_model=check if k == last else None,
                  refresh_jacobian=kind != "exact", chi2_tol=CONVERGED_CHI2)
            for k, (m, n_it, kind) in enumerate(zip(models, budget, kinds))]


def _stage_options(stage: Stage, fit_kwargs: dict) -> dict:
    """The :func:`calibrate.fit` options a stage sets (``fit_kwargs`` may override its
    ``chi2_tol``): one place for both the stage's fit and its summary on resume."""
    return dict(max_iter=stage.max_iter, jacobian=stage.jacobian,
                jacobian_at_answer=stage.jacobian_at_answer,
                refresh_jacobian=stage.refresh_jacobian,
                **{"chi2_tol": stage.chi2_tol, **fit_kwargs})


def _fingerprint(tests, stages, free, base):
    return {"data": tests.fingerprint(), "stages": [s.model.describe() for s in stages],
            "max_iter": [s.max_iter for s in stages], "free": list(free),
            "jacobian": [s.jacobian for s in stages],
            "check": [None if s.check_model is None else s.check_model.describe()
                      for s in stages],
            "base": base.to_dict()}


def _load_record(path, fingerprint) -> list:
    try:
        with open(path, encoding="utf-8") as fh:
            record = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StateMismatch(f"cannot read {path} ({type(err).__name__}); run without --resume "
                            "to start over") from None
    if not isinstance(record, dict) or record.get("fingerprint") != json.loads(
            json.dumps(fingerprint)) or not isinstance(record.get("done"), list):
        raise StateMismatch(f"{path} belongs to another chain of fits (different data, stages "
                            "or constants); use another --out, or run without --resume")
    return record["done"]


def _finest_pair_index(stages: list):
    """Indices of the last two stages with the same model name (the two finest resolutions),
    or None."""
    kept = [k for k, s in enumerate(stages) if not s.get("skipped")]
    last = kept[-1]
    kind = stages[last]["model"].get("name")
    same = [k for k in kept[:-1] if stages[k]["model"].get("name") == kind
            and stages[k]["model"] != stages[last]["model"]]
    return (same[-1], last) if same else None


def _finest_pair(stages: list):
    """The last two stages with the same model name (the two finest resolutions), or None."""
    pair = _finest_pair_index(stages)
    return None if pair is None else (stages[pair[0]], stages[pair[1]])


def finest_resolutions(stages: list) -> tuple | None:
    """The resolutions (cells per radius) of the two finest stages of a chain's records, as
    :func:`discretisation_shift` compares them, or ``None`` for a single-resolution chain."""
    pair = _finest_pair(stages)
    return None if pair is None else tuple(st["model"].get("resolution") for st in pair)


def discretisation_shift(stages: list) -> dict | None:
    """``{name: |x_last - x_prev|}`` over the two finest resolutions of the chain, else
    ``None``."""
    pair = _finest_pair(stages)
    if pair is None:
        return None
    prev, last = pair
    return {n: abs(float(last["params"][n]) - float(prev["params"][n])) for n in last["params"]}


def richardson_constants(stages: list) -> dict | None:
    """First-order Richardson value of each constant from the two finest resolutions."""
    pair = _finest_pair(stages)
    if pair is None:
        return None
    (prev, last) = pair
    n1, n2 = prev["model"].get("resolution"), last["model"].get("resolution")
    if not (isinstance(n1, (int, float)) and isinstance(n2, (int, float)) and n2 != n1):
        return None
    return {n: float(last["params"][n]) + (float(last["params"][n]) - float(prev["params"][n]))
            * n1 / (n2 - n1) for n in last["params"]}


def resolution_check(stages: list, base: AbstractSoil, bounds: dict | None = None) -> dict | None:
    """What the finer of the two finest resolutions changes, at the constants where the coarser
    stage ended and the finer one started (both models were run there, so this costs nothing).

    Returns ``None`` without such a pair (or when the finer stage did not start where the
    coarser one ended), else::

        {"resolutions": (N1, N2),
         "rows": [label, ...],
         "prediction_change": [(model_N2 - model_N1) / uncertainty, ...],
         "linearised_shift": {name: |dx|}}

    ``prediction_change`` says by how many data uncertainties the resolution moves each
    prediction; beyond about one, the discretisation error of the model, not the noise of the
    data, limits what the fit can say.  ``linearised_shift`` is the shift of the fitted
    constants from ``N1`` to ``N2`` by one Gauss–Newton step with the coarser stage's Jacobian
    ``J`` (in ``u``): ``du = -J⁺ (r_N2 - r_N1)``, the residuals of both models at the same
    constants, shortened to the reach of one LM step (``calibrate.fit.MAX_STEP`` in the max-norm
    of ``u``) where it is longer.  It estimates the same quantity as the shift of the two fitted values, but
    needs neither fit to converge or to stay clear of the edge of the usable soils: a model
    that cannot reach the data with any usable soil stops on that edge, and the shift of its
    fitted values then understates what the resolution changes.
    """
    from .space import ParameterSpace

    pair = _finest_pair_index(stages)
    if pair is None:
        return None
    prev, last = stages[pair[0]], stages[pair[1]]
    r1, r2 = prev.get("residuals"), last.get("residuals_start")
    J, start = prev.get("jacobian_u"), last.get("start") or {}
    if r1 is None or r2 is None or J is None or len(r1) != len(r2) or (
            prev.get("rows") and last.get("rows") and prev["rows"] != last["rows"]):
        return None  # not the same rows (or a record written before the check existed)
    x_prev = {n: float(v) for n, v in prev["params"].items()}
    if any(not math.isclose(float(start.get(n, math.nan)), v, rel_tol=1e-9, abs_tol=1e-300)
           for n, v in x_prev.items()):
        return None  # the finer stage started elsewhere (a constant moved off its bound)
    r1, r2 = np.asarray(r1, dtype=float), np.asarray(r2, dtype=float)
    if not (np.all(np.isfinite(r1)) and np.all(np.isfinite(r2))):
        return None
    space = ParameterSpace(tuple(x_prev), base, bounds)
    u = space.to_unconstrained(x_prev)
    # r = (value - model) / uncertainty: r_N1 - r_N2 = (model_N2 - model_N1) / uncertainty
    return {"kind": "resolutions",
            "resolutions": (prev["model"].get("resolution"), last["model"].get("resolution")),
            "rows": list(last.get("rows") or []),
            "prediction_change": [float(c) for c in r1 - r2],
            "linearised_shift": _linearised_step(J, r2 - r1, space, u)}


def _linearised_step(J, dr, space, u):
    """Physical ``{name: |dx|}`` of one Gauss–Newton step ``du = -J⁺ dr`` from ``u``, no
    longer than one LM step (``MAX_STEP`` in the max-norm of ``u``)."""
    du = -np.linalg.lstsq(np.asarray(J, dtype=float), dr, rcond=None)[0]
    # where the data barely determine a constant the Gauss-Newton step is huge, and its
    # linearisation says nothing beyond the reach of one LM step
    big = float(np.max(np.abs(du))) if du.size else 0.0
    if big > MAX_STEP:
        du = du * (MAX_STEP / big)
    x0 = space.to_physical(jnp.asarray(u))
    x1 = space.to_physical(jnp.asarray(u + du))
    return {n: abs(float(x1[n]) - float(x0[n])) for n in space.free}


def extrapolation_check(stages: list, base: AbstractSoil,
                        bounds: dict | None = None) -> dict | None:
    """The discretisation uncertainty of a chain whose last stage is an
    :class:`~calibrate.model.ExtrapolatedModel`, from its answer.

    There the stage's residuals ``r_e`` and those of its coarse model alone ``r_c`` (one coarse
    run, recorded as ``coarse_residuals`` by :func:`fit_stages`) give the fine model's,
    ``r_f = (r_e + w r_c) / (1 + w)``, and hence the extrapolation with another assumed order
    ``p'`` (the model's ``alternative_order``, weight ``alternative_weight``):
    ``r_e' = r_f + w' (r_f - r_c)``.  How much the fitted constants depend on that assumption
    is one estimate of the discretisation uncertainty: one Gauss–Newton step with the stage's
    Jacobian (in ``u``), ``du = -J⁺ (r_e' - r_e)``.  With the stage's ``check_model`` run at
    the answer (``check_residuals``, a resolution ``N3`` finer than the fine one ``N2``), the
    pair ``N2, N3`` gives a second extrapolation at the same order, and the same step to it
    is the second estimate: what a finer pair would change, the part of the error that the
    assumed form ``C N^-p`` misses.  The discretisation uncertainty is the larger of the two.

    Returns ``None`` when the last stage is not such a stage, else::

        {"kind": "extrapolated", "resolutions": (N1, N2), "target_resolution": N or None,
         "orders": (p, p'), "rows": [label, ...],
         "prediction_change": [(model_N2 - model_N1) / uncertainty, ...],
         "order_change": [(extrapolation_p' - extrapolation_p) / uncertainty, ...],
         "linearised_shift": {name: |dx|},        # from p to p'
         "fine_alone_shift": {name: |dx|},        # from the extrapolation to the fine model alone
         "pair": (N2, N3) or None,                # the check model's pair
         "pair_change": [(extrapolation_N2,N3 - extrapolation_N1,N2) / uncertainty, ...],
         "pair_shift": {name: |dx|},              # from the pair N1, N2 to N2, N3
         "discretisation": {name: |dx|}}          # the larger shift: the uncertainty

    ``fine_alone_shift`` says how far the extrapolation moved the constants from what the
    finer resolution alone would fit (linearised the same way): what the extrapolation buys.
    """
    from .space import ParameterSpace

    kept = [st for st in stages if not st.get("skipped")]
    if not kept or kept[-1]["model"].get("name") != "extrapolated":
        return None
    last = kept[-1]
    m = last["model"]
    r_e, r_c, J = last.get("residuals"), last.get("coarse_residuals"), last.get("jacobian_u")
    if r_e is None or r_c is None or J is None or len(r_c) != len(r_e):
        return None
    r_c, r_e = np.asarray(r_c, dtype=float), np.asarray(r_e, dtype=float)
    if not (np.all(np.isfinite(r_c)) and np.all(np.isfinite(r_e))):
        return None
    n1, n2 = m["coarse"]["resolution"], m["fine"]["resolution"]
    w, w_alt = float(m["weight"]), float(m["alternative_weight"])
    r_f = (r_e + w * r_c) / (1.0 + w)
    r_alt = r_f + w_alt * (r_f - r_c)
    x = {n: float(v) for n, v in last["params"].items()}
    space = ParameterSpace(tuple(x), base, bounds)
    u = space.to_unconstrained(x)
    order_shift = _linearised_step(J, r_alt - r_e, space, u)
    # r = (value - model) / uncertainty: a model change dF moves r by -dF / uncertainty
    out = {"kind": "extrapolated", "resolutions": (n1, n2),
           "target_resolution": m.get("target_resolution"),
           "orders": (float(m["order"]), float(m["alternative_order"])),
           "rows": list(last.get("rows") or []),
           "prediction_change": [float(c) for c in r_c - r_f],
           "order_change": [float(c) for c in r_e - r_alt],
           "linearised_shift": order_shift,
           "fine_alone_shift": _linearised_step(J, r_f - r_e, space, u),
           "pair": None, "pair_change": None, "pair_shift": None,
           "discretisation": dict(order_shift)}
    r_3 = last.get("check_residuals")
    n3 = (last.get("check_model") or {}).get("resolution")
    if r_3 is not None and len(r_3) == len(r_e) and isinstance(n3, (int, float)) and n3 > n2:
        r_3 = np.asarray(r_3, dtype=float)
        if np.all(np.isfinite(r_3)):
            w_pair = richardson_weight(n2, n3, float(m["order"]), m.get("target_resolution"))
            r_pair = r_3 + w_pair * (r_3 - r_f)
            pair_shift = _linearised_step(J, r_pair - r_e, space, u)
            out.update(pair=(n2, n3), pair_change=[float(c) for c in r_e - r_pair],
                       pair_shift=pair_shift,
                       discretisation={n: max(d, pair_shift[n]) for n, d in order_shift.items()})
    return out


def _residuals_at_answer(tests, stage: Stage, model: Model, summary: dict, free, base,
                         bounds) -> list | None:
    """The residuals of ``model`` (an extrapolated stage's coarse model, or its check model) on
    the stage's rows at the stage's answer: one run of each test."""
    from .fit import _Evaluator
    from .space import ParameterSpace
    if summary.get("skipped"):
        return None
    used = tests.select(stage.model.supported(tests))
    space = ParameterSpace(tuple(free), base, bounds)
    u = space.to_unconstrained({n: float(v) for n, v in summary["params"].items()})
    return [float(v) for v in _Evaluator(used, model, space).residuals(u)]


#: a constant handed to the next stage starts at least this fraction of its range inside its
#: bounds (logit-transformed constants): at a bound the transform's slope vanishes and the next
#: stage could not move it, whatever its own data say
HANDOVER_MARGIN = 0.05


def _inside_bounds(params: dict, free, base, bounds, verbose) -> dict:
    from .space import ParameterSpace
    space = ParameterSpace(free, base, bounds)
    out = dict(params)
    for n in free:
        spec = space.specs[n]
        if spec[0] != "logit" or n not in out:
            continue
        lo, hi = spec[1], spec[2]
        pad = HANDOVER_MARGIN * (hi - lo)
        x = min(max(float(out[n]), lo + pad), hi - pad)
        if x != float(out[n]):
            if verbose:
                print(f"  {n} = {float(out[n]):.4g} ended at its bound ({lo:g}, {hi:g}); the next "
                      f"stage starts it at {x:.4g}", flush=True)
            out[n] = x
    return out


def fit_stages(tests: TestSet, stages: Sequence[Stage], free: Sequence[str] | None = None,
               start: dict | None = None, base: AbstractSoil | None = None,
               state_dir: str | None = None, resume: bool = False, progress: bool = True,
               **fit_kwargs) -> StagedFit:
    """Run ``stages`` in order, each from the previous stage's fitted constants.

    Args:
        tests: the data.
        stages: the chain, coarse to fine (at least one).
        free: fitted constants, the same in every stage (default: the soil model's
            ``default_free``).
        start: starting values of the first stage.
        base: the soil of the constants held fixed, any
            :class:`~jaxpen.soil.AbstractSoil` (default: the paper's sand).
        state_dir: folder of the stage folders and ``stages.json`` (``None``: nothing saved).
        resume: skip the stages recorded as finished and resume the interrupted one.
        progress: per-iteration progress of every stage.
        fit_kwargs: passed to :func:`calibrate.fit` (``optimizer``, tolerances, ...).

    Returns:
        A :class:`StagedFit`.
    """
    if not stages:
        raise ValueError("give at least one stage")
    t0 = time.perf_counter()
    base = SandParams() if base is None else base
    free = tuple(type(base).default_free if free is None else free)
    for stage in stages:  # before anything runs
        stage.model.check_soil(base)
    fingerprint = _fingerprint(tests, stages, free, base)
    record_path = os.path.join(state_dir, STAGES_FILE) if state_dir else None
    done: list = []
    if resume:
        if record_path and os.path.exists(record_path):
            done = _load_record(record_path, fingerprint)
        elif not state_dir:
            raise FileNotFoundError("resume needs a state_dir")
    if state_dir:
        os.makedirs(state_dir, exist_ok=True)
    current = dict(start or {})
    final = None
    summaries = list(done)
    for k, stage in enumerate(stages):
        if k < len(done):
            current = _inside_bounds(done[k]["params"], free, base, fit_kwargs.get("bounds"),
                                     False)
            continue
        if not stage.model.supported(tests).any():
            if progress:
                print(f"stage {k + 1}/{len(stages)}: {stage.name} skipped (it predicts none of "
                      "these rows)", flush=True)
            summaries.append({"name": stage.name, "model": stage.model.describe(),
                              "skipped": True, "params": dict(current), "stderr": {},
                              "iterations": 0, "message": "skipped: no row it can predict",
                              "elapsed_s": 0.0, "chi2_reduced": float("nan")})
            if record_path:
                _write_json_atomic(record_path, {"fingerprint": fingerprint, "done": summaries})
            continue
        sub = os.path.join(state_dir, f"stage{k + 1}-{stage.name}") if state_dir else None
        resume_here = resume and sub is not None and os.path.exists(os.path.join(sub, "fit_state.json"))
        if progress:
            print(f"stage {k + 1}/{len(stages)}: {stage.name} from "
                  + ", ".join(f"{n}={float(current.get(n, getattr(base, n))):.4g}" for n in free),
                  flush=True)
        # only a stage of the same model hands on its Jacobian (a surrogate's sensitivities
        # are not the solver's)
        family = getattr(stage.model, "family", stage.model.name)
        previous = next((st for st in reversed(summaries) if not st.get("skipped")
                         and st["model"].get("family", st["model"].get("name")) == family),
                        None)
        previous_J = previous.get("jacobian_u") if previous else None
        # its residuals at this stage's start scale the Jacobian to this model's forces
        previous_r = (previous.get("residuals") if previous is not None
                      and previous is summaries[-1] and previous.get("params") == current
                      else None)
        result = fit(tests, stage.model, free=free, start=current or None, base=base,
                     state_dir=sub, resume=resume_here, progress=progress,
                     initial_jacobian=previous_J if stage.jacobian == "broyden" else None,
                     initial_jacobian_residuals=previous_r,
                     difference_model=(stage.jacobian_model if stage.jacobian == "difference"
                                       else None),
                     **_stage_options(stage, fit_kwargs))
        summaries.append(_summary(stage, result, tests.select(stage.model.supported(tests))))
        current = _inside_bounds(result.params, free, base, fit_kwargs.get("bounds"), progress)
        final = result
        if record_path:
            _write_json_atomic(record_path, {"fingerprint": fingerprint, "done": summaries})
    if final is None:
        # Every stage had finished before: summarise the last one again from its saved state.
        k = len(stages) - 1
        sub = os.path.join(state_dir, f"stage{k + 1}-{stages[-1].name}")
        prev = summaries[-2]["params"] if len(summaries) > 1 else start
        final = fit(tests, stages[-1].model, free=free, start=prev, base=base,
                    state_dir=sub, resume=True, progress=False,
                    **_stage_options(stages[-1], fit_kwargs))
    for key, model in (("coarse_residuals", getattr(stages[-1].model, "coarse", None)),
                       ("check_residuals", stages[-1].check_model)):
        if key in summaries[-1] or model is None:
            continue
        if progress and key == "check_residuals":
            print(f"check: {model.label} at the answer (a second extrapolation pair)",
                  flush=True)
        r = _residuals_at_answer(tests, stages[-1], model, summaries[-1], free, base,
                                 fit_kwargs.get("bounds"))
        if r is not None:
            summaries[-1][key] = r
            if key == "check_residuals":
                summaries[-1]["check_model"] = model.describe()
            if record_path:
                _write_json_atomic(record_path, {"fingerprint": fingerprint, "done": summaries})
    shift = discretisation_shift(summaries)
    check = resolution_check(summaries, base, fit_kwargs.get("bounds"))
    disc = None
    if shift is not None:
        lin = check["linearised_shift"] if check else {}
        disc = {n: max(d, lin.get(n, 0.0)) for n, d in shift.items()}
    extrapolated = extrapolation_check(summaries, base, fit_kwargs.get("bounds"))
    if extrapolated is not None:
        # the working model is itself an estimate of a finer resolution: its error is what
        # the assumed order of convergence decides, and (with a check model) what a finer
        # pair of resolutions would change
        check, disc = extrapolated, dict(extrapolated["discretisation"])
    combined = {}
    for n in final.params:
        s = final.stderr.get(n)
        d = disc.get(n) if disc else 0.0
        combined[n] = None if s is None else math.hypot(s, d or 0.0)
    return StagedFit(stages=summaries, final=final, discretisation=disc, combined=combined,
                     elapsed_s=time.perf_counter() - t0,
                     extrapolated=richardson_constants(summaries), shift=shift,
                     resolution_check=check)
