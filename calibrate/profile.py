"""The loss along the least-determined direction of a fit: is the answer's neighbourhood the
quadratic bowl its standard errors assume?

A fit's standard errors come from the Jacobian ``J`` at the answer (in the fitting space
``u``): the loss ``χ²(u* + δ) ≈ |r + J δ|²``.  Along the eigenvector ``v`` of ``JᵀJ`` with the
smallest eigenvalue the data say least; one standard error along it is ``σ = λ_min^-1/2``, and
the linearised loss grows by ``t²`` at ``δ = t σ v``.  :func:`loss_profile` evaluates the
model there and compares: a profile flatter than the parabola, or one that turns down, is a
valley (n with α for these data) that the linearisation hides, and the standard errors then
understate how far the data let the constants move.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Sequence

import numpy as np

from .data import TestSet
from .model import Model
from .statistics import FitResult

__all__ = ["LossProfile", "loss_profile"]

#: the points of a profile, in standard errors along the direction (the answer, 0, is free)
STEPS = (-3.0, -2.0, -1.0, 1.0, 2.0, 3.0)


@dataclasses.dataclass(frozen=True)
class LossProfile:
    """The loss of a fit along one direction of the fitting space.

    Attributes:
        steps: ``t``, standard errors along the direction (0: the answer), shape ``(m,)``.
        chi2: the model's χ² there, shape ``(m,)`` (NaN where the run failed).
        chi2_linear: ``|r + J t σ v|²``, the linearisation's, shape ``(m,)``.
        direction: ``{name: component of v}`` (unit vector in ``u``).
        sigma: one standard error along ``v`` in ``u``.
        params: the constants at each step, ``[{name: value (SI)}, ...]``.
        eigenvalues: of ``JᵀJ``, ascending (the direction's first).
    """

    steps: np.ndarray
    chi2: np.ndarray
    chi2_linear: np.ndarray
    direction: dict
    sigma: float
    params: list
    eigenvalues: list

    @property
    def answer_chi2(self) -> float:
        return float(self.chi2[np.argmin(np.abs(self.steps))])

    def excess(self) -> np.ndarray:
        """``(χ² - χ²(answer)) / (χ²_linear - χ²(answer))`` at every step but the answer: 1
        where the loss is the bowl the errors assume, below 1 in a valley."""
        away = self.steps != 0
        c0 = self.answer_chi2
        return (self.chi2[away] - c0) / (self.chi2_linear[away] - c0)

    def to_json(self) -> dict:
        return {"steps": self.steps.tolist(), "chi2": self.chi2.tolist(),
                "chi2_linear": self.chi2_linear.tolist(), "direction": self.direction,
                "sigma_u": self.sigma, "params": self.params, "eigenvalues": self.eigenvalues}

    def summary(self) -> str:
        direction = ", ".join(f"{n} {c:+.2f}" for n, c in self.direction.items())
        points = ", ".join(f"{t:+g}: {c:.3g} ({lin:.3g})" for t, c, lin
                           in zip(self.steps, self.chi2, self.chi2_linear) if t != 0)
        return (f"loss profile along the least-determined direction (u: {direction}; one "
                f"standard error {self.sigma:.3g}): chi^2 {self.answer_chi2:.3g} at the answer; "
                f"at t standard errors, t: chi^2 (linearised) {points}")

    def plot(self, path: str, title: str | None = None) -> str:
        """Save the profile as a figure at ``path`` (PNG); returns the path."""
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        order = np.argsort(self.steps)
        t, c0 = self.steps[order], self.answer_chi2
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        fine = np.linspace(t.min(), t.max(), 200)
        ax.plot(fine, fine ** 2, color="0.6", lw=1, label="t² (a quadratic bowl)")
        ax.plot(t, self.chi2_linear[order] - c0, "s--", ms=4, color="C0",
                label="linearised at the answer")
        ax.plot(t, self.chi2[order] - c0, "o-", color="C3", label="the model")
        ax.set_xlabel("t: standard errors along the least-determined direction")
        ax.set_ylabel("χ² − χ²(answer)")
        names = list(self.direction)
        ends = [self.params[int(order[0])], self.params[int(order[-1])]]
        ax.set_title(title or ("from " + ", ".join(f"{n} {ends[0][n]:.3g}" for n in names)
                               + "\nto " + ", ".join(f"{n} {ends[1][n]:.3g}" for n in names)),
                     fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path


def loss_profile(tests: TestSet, model: Model, result: FitResult,
                 steps: Sequence[float] = STEPS, bounds: dict | None = None,
                 progress: bool = True, out_dir: str | None = None) -> LossProfile:
    """The model's χ² along the least-determined direction of ``result`` (one model
    evaluation of ``tests`` per step; the answer's own residuals are reused).

    Args:
        tests: the rows ``result`` fitted (the model's supported rows are used).
        model: the model fitted (the last stage's).
        result: the fit, with its Jacobian at the answer (``result.jacobian_u``).
        steps: ``t`` in standard errors along the direction.
        bounds: the fit's bounds overrides, if any.
        progress: a line per step.
        out_dir: where ``loss_profile.json`` and ``loss_profile.png`` go (``None``: nowhere).

    Raises:
        ValueError: ``result`` has no Jacobian.
    """
    from .fit import _Evaluator
    from .space import ParameterSpace
    if result.jacobian_u is None:
        raise ValueError("the fit has no Jacobian at its answer; fit with jacobian_at_answer="
                         "True or an exact Jacobian")
    J = np.asarray(result.jacobian_u, dtype=float)
    r0 = np.asarray(result.residuals, dtype=float)
    lam, vecs = np.linalg.eigh(J.T @ J)
    v = vecs[:, 0] * np.sign(vecs[np.argmax(np.abs(vecs[:, 0])), 0])
    sigma = float(1.0 / np.sqrt(max(lam[0], 1e-300)))
    space = ParameterSpace(tuple(result.free), result.params_soil, bounds)
    used = tests.select(model.supported(tests))
    evaluator = _Evaluator(used, model, space)
    u0 = np.asarray(result.u, dtype=float)
    ts = np.array(sorted(set(float(t) for t in steps) | {0.0}))
    chi2, linear, params = [], [], []
    for t in ts:
        u = u0 + t * sigma * v
        x = space.to_physical(u)
        params.append({n: float(x[n]) for n in result.free})
        r_lin = r0 + J @ (u - u0)
        linear.append(float(r_lin @ r_lin))
        if t == 0.0:
            chi2.append(float(r0 @ r0))
            continue
        r = evaluator.residuals(u)  # NaN rows: a run unstable at these constants
        value = float(r @ r) if np.all(np.isfinite(r)) else float("nan")
        chi2.append(value)
        if progress:
            print(f"  profile t = {t:+g}: " + ", ".join(f"{n} {params[-1][n]:.4g}"
                                                      for n in result.free)
                  + f"; chi^2 {value:.4g} (linearised {linear[-1]:.4g})", flush=True)
    profile = LossProfile(ts, np.array(chi2), np.array(linear),
                          {n: float(c) for n, c in zip(result.free, v)}, sigma, params,
                          [float(e) for e in lam])
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "loss_profile.json"), "w") as fh:
            json.dump(profile.to_json(), fh, indent=1)
        profile.plot(os.path.join(out_dir, "loss_profile.png"))
    return profile
