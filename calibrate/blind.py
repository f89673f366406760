"""A blind prediction: fit without some rows, then predict them.

Rows the fit never saw test the fitted model where a twin experiment cannot: a model that only
reproduces the data it was tuned on predicts nothing.  :func:`predict_held_out` fits a model to
the other rows (:func:`calibrate.fit`), runs it at the answer for the held-out ones, and
propagates the constants' covariance (the fit's reported standard errors and correlations) to
each prediction through central differences of the model at the answer, a standard error of
each constant wide (two more runs of the held-out tests per constant), or through the held-out
rows of a Jacobian already measured at the start, the answer of a fit of every row
(``sensitivities_at_start``, the demo's: one run of them).  SI units throughout.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from jaxpen.soil import AbstractSoil

from .console import plain_table
from .data import Measurement, TestSet
from .model import Model
from .statistics import FitResult

__all__ = ["BlindPrediction", "predict_held_out"]


@dataclasses.dataclass
class BlindPrediction:
    """Outcome of :func:`predict_held_out`.

    Attributes:
        fit: the fit without the held-out rows.
        rows: the held-out rows, in file order.
        predicted: the last stage's model at the answer, per row (SI).
        predicted_stderr: each prediction's standard error from the constants' covariance
            (statistical only: the fit's ``s² (JᵀJ)⁻¹`` in the unconstrained coordinates).
        deviation: ``(measured - predicted) / uncertainty``, in data uncertainties.
    """

    fit: FitResult
    rows: tuple[Measurement, ...]
    predicted: np.ndarray
    predicted_stderr: np.ndarray
    deviation: np.ndarray

    def table(self) -> str:
        """A plain-text table of the held-out rows: measured, predicted and the deviation."""
        head = ("row", "measured", "predicted", "pred. err", "(meas.-pred.)/unc.")
        lines = [(m.label(), f"{m.value:.4g}", f"{p:.4g}", f"{s:.2g}", f"{d:+.2f}")
                 for m, p, s, d in zip(self.rows, self.predicted, self.predicted_stderr,
                                       self.deviation)]
        return plain_table(head, lines)

    def to_json(self) -> dict:
        return {"rows": [{"row": m.label(), "line": m.line, "measured": m.value,
                          "uncertainty": m.uncertainty, "predicted": float(p),
                          "predicted_stderr": float(s), "deviation": float(d)}
                         for m, p, s, d in zip(self.rows, self.predicted, self.predicted_stderr,
                                               self.deviation)],
                "params": self.fit.params, "stderr": self.fit.stderr}


def predict_held_out(tests: TestSet, held_out: Callable[[Measurement], bool], model: Model,
                     free: Sequence[str] | None = None, start: dict | None = None,
                     base: AbstractSoil | None = None, initial_jacobian=None,
                     sensitivities_at_start: bool = False,
                     state_dir: str | None = None, resume: bool = False,
                     progress: bool = True, **fit_kwargs) -> BlindPrediction:
    """Fit ``model`` to the rows ``held_out`` rejects, then predict the rows it accepts.

    The fit's optimum does not depend on where it starts, so it may start from a fit of every
    row (its answer and, as ``initial_jacobian``, the rows of its Jacobian the blind fit keeps):
    the held-out rows then shape its path only, and it needs few iterations.  With a Jacobian
    measured at that answer, one accepted step (``max_accepted=1``, the demo's) is the
    one-step estimator: the optimum without the held-out rows to first order in how far
    they move it.

    Args:
        tests: the data.
        held_out: ``held_out(row)`` true for each row the fit must not see (e.g. ``lambda m:
            m.nose == "cone"``).
        model: the forward model (an MPM one, or any :class:`calibrate.Model`).
        free, start, base, state_dir, resume, progress, fit_kwargs: as for
            :func:`calibrate.fit` (the fit is resumable like any other).
        initial_jacobian: a ``(len(tests), free)`` Jacobian in ``u`` of every row at ``start``
            (e.g. ``FitResult.jacobian_u`` of the fit of every row): Broyden's update starts
            from its kept rows; ``None``: as ``fit_kwargs`` say (``jacobian`` ...).
        sensitivities_at_start: with ``initial_jacobian`` measured at ``start`` (``jacfwd``, or
            the central differences of a stage with ``jacobian_at_answer``), the
            predictions' sensitivities are its held-out rows, and the held-out tests run once,
            at the answer; otherwise by central differences there, a standard error of each
            constant wide (two more runs of them per constant).  The two differ by the
            sensitivities' change between the two answers, for an error that is itself a
            linearisation.

    Returns:
        A :class:`BlindPrediction`.

    Raises:
        ValueError: no row held out, none left to fit, ``model`` cannot predict a
            held-out row, or ``sensitivities_at_start`` without a start and its Jacobian.
    """
    from .fit import _Evaluator, error_steps, fit
    from .space import ParameterSpace
    from jaxpen import SandParams

    mask = np.array([bool(held_out(m)) for m in tests])
    if not mask.any() or mask.all():
        raise ValueError(f"hold out some rows and keep some to fit (held out {int(mask.sum())} "
                         f"of {len(tests)})")
    held, kept = tests.select(mask), tests.select(~mask)
    cannot = [m.label() for m, ok in zip(held, model.supported(held)) if not ok]
    if cannot:
        raise ValueError(f"model '{model.name}' cannot predict the held-out rows {cannot}")
    if sensitivities_at_start and (initial_jacobian is None or start is None):
        raise ValueError("sensitivities_at_start needs the start and its initial_jacobian "
                         "(the fit of every row's answer and Jacobian there)")
    if initial_jacobian is not None:
        J0 = np.asarray(initial_jacobian, dtype=float)
        if J0.shape[0] != len(tests):
            raise ValueError(f"initial_jacobian has {J0.shape[0]} rows for {len(tests)} tests")
        fit_kwargs = {"jacobian": "broyden", **fit_kwargs,
                      "initial_jacobian": J0[~mask][model.supported(kept)]}
    result = fit(kept, model, free=free, start=start, base=base, state_dir=state_dir,
                 resume=resume, progress=progress, **fit_kwargs)
    base = SandParams() if base is None else base
    space = ParameterSpace(result.free, base, fit_kwargs.get("bounds"))
    u = np.asarray(result.u, dtype=float)
    evaluator = _Evaluator(held, model, space)
    if sensitivities_at_start:
        if progress:
            print(f"predicting {len(held)} held-out rows at the answer (their sensitivities "
                  "from the fit of every row, at its answer)", flush=True)
        r = evaluator.residuals(u)
        J = J0[mask]
        u_sensitivities = space.to_unconstrained(start)
    else:
        if progress:
            print(f"predicting {len(held)} held-out rows at the answer ({2 * len(u)} more runs "
                  "of them for their sensitivities)", flush=True)
        # (central differences a standard error of each constant wide, from the fit's Jacobian)
        r, J = evaluator.residuals_and_difference_jacobian(
            u, error_steps(result.jacobian_u), central=True)
        u_sensitivities = u
    unc = held.uncertainties
    predicted = held.values - r * unc
    # the covariance the fit reports (its standard errors and correlations, physical units;
    # NaN where a constant is undetermined), through the predictions' physical sensitivities
    nan = lambda x: np.nan if x is None else x  # noqa: E731
    s = np.array([nan(result.stderr[n]) for n in result.free])
    cov = np.array([[nan(c) for c in row] for row in result.correlation]) * np.outer(s, s)
    dpred_dx = -J * unc[:, None] / space.dx_du(u_sensitivities)[None, :]
    stderr = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", dpred_dx, cov, dpred_dx), 0.0))
    return BlindPrediction(fit=result, rows=held.rows, predicted=predicted,
                           predicted_stderr=stderr, deviation=r)
