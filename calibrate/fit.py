"""Fitting the soil constants: weighted residuals and the LM / optax loops that save their
state after every iteration.  The parts live beside it: the parameter space in
:mod:`calibrate.space`, the saved state in :mod:`calibrate.state`, the statistics of the answer
in :mod:`calibrate.statistics`.

Residuals: ``r_i = (value_i - model_i) / uncertainty_i`` — the relative misfit divided by the
relative uncertainty, so a force of 200 kN and a drag coefficient of 0.4 weigh alike when
measured alike.  Loss ``= ½ Σ r_i²``.

Parameters are fitted in a transformed space ``u`` (:class:`ParameterSpace`): ``log(x/x_ref)``
for positive constants, ``logit((x - lo)/(hi - lo))`` for bounded ones (``n``, ``B``,
``alpha``, ...), so that every ``u`` maps to a physical soil.

Optimisers: ``"lm"`` — Levenberg–Marquardt on the forward-mode Jacobian (``jax.jacfwd``; six
constants need six tangents and no tape) with Nielsen's damping update; ``"adam"`` and
``"lbfgs"`` from optax on the loss, with the gradient ``Jᵀ r`` from the same forward-mode
Jacobian.  After every iteration the state is written to ``<state_dir>/fit_state.json`` (and
``optax_state.npz`` for optax), atomically; ``resume=True`` continues from it and reaches the
same answer as an uninterrupted run (the loops are deterministic functions of the saved state).
"""

from __future__ import annotations

import json
import math
import os
import time
import zipfile
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxpen.soil import AbstractSoil, SandParams

from ._parallel import ParallelPrediction
from .console import refusal_line, short_reason
from .data import TestSet
from .model import NO_COVER, Model, make_model

from .space import DEFAULT_FREE, TRANSFORMS, ParameterSpace
from .state import (_RESTART, OPTAX_FILE, STATE_FILE, StateFileError, StateMismatch,
                    _fingerprint, _load_state, _new_state, _save)
from .statistics import FitResult, _summarise

__all__ = ["ParameterSpace", "FitResult", "fit", "residual_function", "DEFAULT_FREE",
           "TRANSFORMS", "StateMismatch", "StateFileError"]


def residual_function(tests: TestSet, model: Model, space: ParameterSpace, key=None):
    """``r(u) = (value - model(u)) / uncertainty``, shape ``(len(tests),)``, a jittable function
    (compiled for the model's static ``key``, see :meth:`Model.static_key`)."""
    predict = model.predictor(tests, key)
    values = jnp.asarray(tests.values)
    unc = jnp.asarray(tests.uncertainties)

    def residuals(u):
        return (values - predict(space.to_params(u))) / unc

    return residuals, predict


_COMPILED: dict = {}
_KEYS: dict = {}  # per (model, free constants): the static keys compiled, latest first


def _model_identity(model, space) -> list:
    return [type(model).__qualname__, model.describe(), space.describe(), repr(space.base)]


def _identity(tests, model, space) -> str:
    return json.dumps(_model_identity(model, space) + [tests.fingerprint()], default=str)


def _compiled(tests, model, space, key=None):
    """Jitted residual and (residual, Jacobian) functions, cached per (data, model, free
    constants, static key) so that a resumed or repeated fit in the same process does not
    recompile."""
    cache_key = json.dumps([_identity(tests, model, space), repr(key)])
    if cache_key not in _COMPILED:
        if len(_COMPILED) > 8:
            _COMPILED.clear()
            _KEYS.clear()
        residuals, predict = residual_function(tests, model, space, key)

        def with_jacobian(u):
            return residuals(u), jax.jacfwd(residuals)(u)

        if isinstance(predict, ParallelPrediction):
            # its runs are compiled one by one and run side by side: one program around them
            # would run them in order, and compile again for every other set of rows
            _COMPILED[cache_key] = (residuals, predict, residuals, with_jacobian)
        else:
            _COMPILED[cache_key] = (residuals, predict, jax.jit(residuals),
                                    jax.jit(with_jacobian))
    return _COMPILED[cache_key]


class _Evaluator:
    """Residuals and Jacobian at a concrete ``u`` (NumPy in, NumPy out), each through the
    compilation for the model's static key at ``u`` (for the MPM model: the time step of the
    trial constants)."""

    def __init__(self, tests, model, space):
        self.tests, self.model, self.space = tests, model, space
        self._last = None  # (u, r, J) of the latest Jacobian evaluation
        # the static keys compiled so far for this model and space, latest first: shared by
        # every evaluator in the process, whatever its rows (a chain's later check, the blind
        # fit's subset: the MPM model's runs are compiled one by one, per key)
        self._keys: list = _KEYS.setdefault(json.dumps(_model_identity(model, space),
                                                       default=str), [])

    def _key(self, u):
        return self.model.static_key(self.tests, self.space.to_params(jnp.asarray(u)))

    def _functions(self, u, key=None):
        u = jnp.asarray(u)
        key = self._key(u) if key is None else key
        # a compilation that covers this key predicts the same (MPM: a higher time-step level
        # only runs the record longer): reuse it rather than compile again; a new one is made
        # with headroom and covers every earlier one, so that the next trials reuse it
        # (keys of other rows' velocities cover nothing here)
        both = [(k, self.model.covering_key([k, key])) for k in self._keys]
        known = [k for k, cover in both if cover is not NO_COVER]
        for k, cover in both:
            if cover == k:
                key = k
                break
        else:
            wider = self.model.covering_key([self.model.headroom_key(key)] + known)
            key = key if wider is NO_COVER else wider
            self._keys.insert(0, key)
        return _compiled(self.tests, self.model, self.space, key), u

    def traceable_residuals(self, u):
        """The residual function ``r(u)`` (traceable, not jitted) compiled for the static key
        at ``u``: for optimisers that trace their own update (optax' line search)."""
        (residuals, _, _, _), _ = self._functions(u)
        return residuals

    def residuals(self, u):
        (_, _, res_jit, _), u = self._functions(u)
        return np.asarray(res_jit(u))

    def residuals_and_jacobian(self, u):
        u_np = np.asarray(u, dtype=float)
        if self._last is not None and np.array_equal(self._last[0], u_np):
            return self._last[1], self._last[2]
        (_, _, _, jac_jit), u = self._functions(u_np)
        r, J = (np.asarray(a) for a in jac_jit(u))
        bad = np.isfinite(r) & ~np.all(np.isfinite(J), axis=1)
        if bad.any():
            # a step along a NaN row is NaN: say so here, not as a failed step later
            names = [n for n, ok in zip(self.space.free, np.all(np.isfinite(J[bad]), axis=0))
                     if not ok]
            raise FloatingPointError(
                "the Jacobian by jacfwd is not finite where the forces are (tests "
                + "; ".join(self.tests.rows[i].label() for i in np.flatnonzero(bad))
                + f"; constants {', '.join(names)}): the forward-mode tangents overflowed or "
                "met an undefined derivative, as float32 runs can (docs/performance.md, "
                "'Precision'); run the model in float64 (dtype='float64', --dtype float64), "
                "or take the Levenberg-Marquardt Jacobian by differences "
                "(jacobian='difference', --jacobian difference)")
        self._last = (u_np.copy(), r, J)
        return r, J

    def difference_jacobian(self, u, r, step, central: bool = False):
        """The difference Jacobian at ``u`` from its known residuals ``r`` (see
        :meth:`residuals_and_difference_jacobian`)."""
        return self.residuals_and_difference_jacobian(u, step, r=np.asarray(r, dtype=float),
                                                      central=central)[1]

    def residuals_and_difference_jacobian(self, u, step, r=None, central: bool = False):
        """Residuals at ``u`` and their difference Jacobian, ``step`` in ``u`` (log / logit
        units; one for all, or one per constant).

        Forward (``central=False``): ``J_ij = (r_i(u + h_j e_j) - r_i(u)) / h_j``, one
        evaluation per constant.  Central: ``(r_i(u + h_j e_j / 2) - r_i(u - h_j e_j / 2)) /
        h_j``, two per constant, free of the first-order error a long step has.  A difference
        that would leave the usable soils is taken one-sided, away from their edge.  Every
        point runs through one compilation that covers them all, where ``jacfwd`` costs a
        compilation of its own and 2-4 forward runs per constant."""
        u = np.asarray(u, dtype=float)
        pairs = []  # (point, point it is differenced against (None: u), its length)
        for e, h in zip(np.eye(len(u)), np.broadcast_to(np.asarray(step, float), u.shape)):
            ahead, behind = u + 0.5 * h * e, u - 0.5 * h * e
            if central and not (self.soil_problems(ahead) or self.soil_problems(behind)):
                pairs.append((ahead, behind, h))
            elif not self.soil_problems(u + h * e):
                pairs.append((u + h * e, None, h))
            else:
                pairs.append((u - h * e, None, -h))
        points = [p for a, b, _ in pairs for p in (a, b) if p is not None]
        key = self.model.covering_key([self._key(p) for p in [u] + points])
        (_, _, res_jit, _), _ = self._functions(u, None if key is NO_COVER else key)

        def at(p):
            fn = res_jit if key is not NO_COVER else self._functions(p)[0][2]
            return np.asarray(fn(jnp.asarray(p)))

        if r is None:
            r = at(u)
        J = np.empty((len(r), len(u)))
        for j, (a, b, h) in enumerate(pairs):
            J[:, j] = (at(a) - (r if b is None else at(b))) / h
        return r, J

    def soil_problems(self, u) -> list[str]:
        """Why the constants at ``u`` are not a usable soil (non-monotone loading curve, ...),
        checked before anything runs; empty when they are."""
        return self.space.to_params(jnp.asarray(u)).problems()

    def unstable_rows(self, r) -> list[str]:
        """Labels of the tests whose residual is not finite (an unstable or NaN run)."""
        return [self.tests.rows[i].label() for i in np.flatnonzero(~np.isfinite(r))]


# ----------------------------------------------------------------------------------------------
# The fit
# ----------------------------------------------------------------------------------------------

def fit(tests: TestSet, model: Model | str = "analytic", free: Sequence[str] | None = None,
        start: dict | AbstractSoil | None = None, base: AbstractSoil | None = None,
        optimizer: str = "lm", max_iter: int = 50, state_dir: str | None = None,
        resume: bool = False, progress: bool = True, learning_rate: float = 0.05,
        ftol: float = 1e-10, xtol: float = 1e-10, gtol: float = 1e-10, rcond: float = 1e-8,
        chi2_tol: float | None = None, skip_unsupported: bool = True,
        bounds: dict | None = None,
        callback: Callable | None = None, jacobian: str = "exact",
        initial_jacobian=None, initial_jacobian_residuals=None,
        difference_model: Model | None = None, jacobian_at_answer: bool = False,
        refresh_jacobian: bool = False, max_accepted: int | None = None) -> FitResult:
    """Fit the free soil constants to a test set; returns a :class:`FitResult` (SI units).

    Args:
        tests: validated data (:func:`calibrate.load_tests`).
        model: a :class:`Model` or its name (``"analytic"``, ``"piston"``, ``"mpm"``).
        free: the fitted constants (default: ``base``'s ``default_free``).
        start: starting values of (some of) the free constants; ``base`` (default: the paper's
            sand, any :class:`~jaxpen.soil.AbstractSoil`) gives the rest.
        optimizer, learning_rate: ``"lm"`` (Levenberg–Marquardt), ``"adam"`` (its step in
            ``u``, log / logit units) or ``"lbfgs"`` (optax).
        max_iter, state_dir, resume, progress: iterations in all (a resumed fit's included);
            where the state is saved after each one; continue from it; a bar or line each.
        ftol, xtol, gtol: LM stops when the loss decrease (relative), the step or the gradient
            in ``u`` (max-norms) falls below these.
        chi2_tol: LM also stops once an accepted step lowered χ² (twice the loss) by less than
            this and a Gauss–Newton step from there would lower it by less too: what is left to
            gain is a fraction of a standard error (:data:`CONVERGED_CHI2`, a tenth of the
            Δχ² = 1 that one standard error spans, for a model too costly or too rough to
            converge to round-off).  ``None``: off.
        rcond: singular values below ``max(rcond × max, 1)`` mark undetermined directions.
        skip_unsupported, bounds: drop the rows the model cannot predict (else raise);
            overrides of the transform bounds (:class:`ParameterSpace`).
        callback: ``callback(iteration, u, loss)`` after each saved iteration.
        jacobian: LM only: ``"exact"`` (``jacfwd`` at every accepted point), ``"broyden"``
            (``initial_jacobian`` or one ``jacfwd``, then Broyden's update: one forward run per
            iteration, approximate errors), ``"difference"`` (Broyden from forward differences,
            step :data:`DIFFERENCE_STEP`, of ``difference_model`` if given).
        initial_jacobian, initial_jacobian_residuals: an inherited ``(rows, free)`` Jacobian in
            ``u``; its model's residuals at ``start`` scale it row by row to this model's forces.
        jacobian_at_answer: with ``"broyden"`` / ``"difference"``, the errors from central
            differences of ``model`` at the answer (two runs per constant), not the path's,
            each one standard error of its constant wide (:func:`error_steps`).
        refresh_jacobian: with ``"broyden"`` / ``"difference"``, a rejected step replaces the
            updated Jacobian by forward differences of ``model`` at the current point (a run
            per constant, once per accepted point, not in the last iteration): a secant
            Jacobian that no longer predicts the loss otherwise only shortens the steps,
            iteration after iteration.
        max_accepted: LM only: stop once this many steps have been accepted (a resumed fit's
            included), within ``max_iter`` iterations: one step from a nearby answer with the
            Jacobian measured there (the one-step estimator of a blind fit, or ``--one-more``'s
            stability check); ``None``: no such limit.

    Raises:
        ValueError: bad options, no row the model can predict, an unusable or unstable start.
        StateMismatch, StateFileError, FileNotFoundError: ``resume`` without a matching state.
        FloatingPointError: a ``jacfwd`` Jacobian that is not finite where the forces are
            (float32 tangents can overflow), naming the tests, the constants and the fix.
    """
    t_start = time.perf_counter()
    model = make_model(model) if isinstance(model, str) else model
    if optimizer not in ("lm", "adam", "lbfgs"):
        raise ValueError(f"unknown optimizer {optimizer!r}; use lm, adam or lbfgs")
    if max_accepted is not None and (optimizer != "lm" or isinstance(max_accepted, bool)
                                     or not isinstance(max_accepted, (int, np.integer))
                                     or max_accepted < 1):
        raise ValueError(f"max_accepted={max_accepted!r}: give a whole number of accepted "
                         "steps, at least 1, with optimizer lm (None: no limit)")
    if jacobian not in ("exact", "broyden", "difference") or (jacobian != "exact"
                                                             and optimizer != "lm"):
        raise ValueError(f"jacobian={jacobian!r}: use 'exact', or 'broyden' or 'difference' "
                         "with optimizer lm")
    mask = model.supported(tests)
    skipped = [{"line": m.line, "row": m.label(), "why": model.unsupported(m)}
               for m, ok in zip(tests, mask) if not ok]
    if skipped and not skip_unsupported:
        raise ValueError(f"model '{model.name}' cannot predict {len(skipped)} row(s), e.g. "
                         f"line {skipped[0]['line']}: {skipped[0]['why']}")
    used = tests.select(mask)
    if len(used) == 0:
        raise ValueError(f"model '{model.name}' can predict none of the {len(tests)} rows "
                         f"({skipped[0]['why'] if skipped else ''})")
    base = SandParams() if base is None else base
    model.check_soil(base)
    space = ParameterSpace(type(base).default_free if free is None else free, base, bounds)
    u0 = space.to_unconstrained(start if start is not None else space.base)
    ev = _Evaluator(used, model, space)

    options = {"learning_rate": learning_rate} if optimizer == "adam" else {}
    if jacobian != "exact":
        options["jacobian"] = jacobian
        if refresh_jacobian:
            options["refresh_jacobian"] = True
    fingerprint = _fingerprint(used, model, space, optimizer, options)
    state_path = os.path.join(state_dir, STATE_FILE) if state_dir else None
    if state_dir:
        os.makedirs(state_dir, exist_ok=True)
    saved = None
    if resume:
        if not state_path or not os.path.exists(state_path):
            raise FileNotFoundError(f"--resume: no saved state {state_path}; run without "
                                    "--resume first")
        saved = _load_state(state_path, fingerprint, optimizer, len(space.free))

    reporter = _Progress(model, optimizer, max_iter, space, enabled=progress)
    # Trial points are evaluated with the Jacobian function too (its value is reused when the
    # step is accepted): one compilation per configuration instead of two, which dominates a
    # surrogate fit and is a large share of an MPM one, and one evaluation per accepted
    # iteration; a rejected step costs a Jacobian instead of a forward run.
    trial = lambda u: ev.residuals_and_jacobian(u)[0]  # noqa: E731
    runner = _run_lm if optimizer == "lm" else _run_optax
    try:
        J0 = None
        if jacobian == "broyden":
            J0 = np.asarray(initial_jacobian, dtype=float) if initial_jacobian is not None else None
            if J0 is not None and J0.shape != (len(used), len(space.free)):
                J0 = None
        r_old = None
        if J0 is not None and initial_jacobian_residuals is not None:
            r_old = np.asarray(initial_jacobian_residuals, dtype=float)
            r_old = r_old if r_old.shape == (len(used),) else None
        state = runner(optimizer, u0, trial, ev, max_iter, state_path, saved, fingerprint,
                       reporter, callback, learning_rate=learning_rate, ftol=ftol, xtol=xtol,
                       gtol=gtol, chi2_tol=chi2_tol, start_values={n: float(v) for n, v in
                                                space.to_physical(jnp.asarray(u0)).items()},
                       broyden=jacobian != "exact", J0=J0, J0_residuals=r_old,
                       difference_step=DIFFERENCE_STEP if jacobian == "difference" else None,
                       difference_ev=(_Evaluator(used, difference_model, space)
                                      if difference_model is not None else None),
                       refresh=refresh_jacobian and jacobian != "exact",
                       max_accepted=max_accepted)
    finally:
        reporter.close()
    u = np.asarray(state["u"], dtype=float)
    result = _summarise(u, state, used, model, space, ev, rcond, skipped,
                        optimizer, time.perf_counter() - t_start)
    if jacobian_at_answer and "J" in state:
        if progress:
            print(f"  the Jacobian at the answer: {len(u)} central differences of "
                  f"{model.label}, each a standard error wide ({2 * len(u)} runs)", flush=True)
        steps = error_steps(np.asarray(state["J"], dtype=float))
        J = ev.difference_jacobian(u, state["r"], steps, central=True)  # (r at u: the fit's)
        at_answer = dict(state, J=J, J_kind="difference")
        broyden = result.stderr
        result = _summarise(u, at_answer, used, model, space, ev, rcond, skipped,
                            optimizer, time.perf_counter() - t_start)
        result.stderr_broyden = broyden
    return result


class _Progress:
    """Per-iteration progress: a tqdm bar for a cheap model (shown on a terminal only); for an
    expensive one a line per iteration with its time and an estimate of the time left (printed,
    so that a log of a long MPM fit shows it too).  Messages go through :meth:`warn`, above the
    bar (``tqdm.write``), never into it."""

    def __init__(self, model, optimizer, max_iter, space, enabled=True, label=None):
        self.space, self.max_iter, self.enabled = space, max_iter, enabled
        self.label = label or f"fit {model.name}/{optimizer}"
        self.lines = not model.cheap
        self.bar = None
        self.t_last = time.perf_counter()
        self.times: list[float] = []
        self.started = False
        if enabled and not self.lines:
            from tqdm.auto import tqdm
            # disable=None: no bar where stderr is not a terminal (a log file, a pipe)
            self.bar = tqdm(total=max_iter, desc=self.label, unit="it", dynamic_ncols=True,
                            disable=None)

    def __call__(self, it, u, loss, extra=None):
        if not self.enabled:
            return
        x = self.space.to_physical(jnp.asarray(u))
        post = {"loss": f"{loss:.4g}"}
        post.update({n: f"{float(v):.4g}" for n, v in x.items()})
        if extra:
            post.update(extra)
        if self.bar is not None:
            self.bar.n = it
            self.bar.set_postfix(post, refresh=True)
            return
        now = time.perf_counter()
        dt, self.t_last = now - self.t_last, now
        text = " ".join(f"{k} {v}" for k, v in post.items())
        if not self.started:
            self.started = True
            print(f"  {self.label}: iteration {it} ({dt:.0f} s with compilation) {text}",
                  flush=True)
            return
        self.times.append(dt)
        per_it = float(np.median(self.times))
        left = per_it * (self.max_iter - it)
        print(f"  {self.label}: iteration {it}/{self.max_iter} {dt:.0f} s, {text}; "
              f"≤ {left / 60:.1f} min left at {per_it:.0f} s/iteration (fewer if it converges)",
              flush=True)

    def warn(self, text):
        if self.enabled:
            if self.bar is not None:
                from tqdm.auto import tqdm
                tqdm.write(text)  # clears the bar, prints the line, draws the bar again
            else:
                print(text, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


#: the largest LM step in the fitted coordinates u (max-norm): a factor e^3 on a log-transformed
#: constant; beyond it the linearisation that proposes the step is not trusted
MAX_STEP = 3.0

#: the step in u (log / logit units: 1 % of a log-transformed constant) of the forward
#: differences of ``jacobian="difference"``: local enough to give as good a first step as
#: ``jacfwd`` at the demo's start, where 0.05 spans the forces' curvature (benchmarks/README.md,
#: "The starting Jacobian")
DIFFERENCE_STEP = 0.01

#: ``fit(chi2_tol=...)`` of the MPM stages: a step that lowers χ² by 0.1 moves the constants by
#: about a third of a standard error at most (Δχ² = δᵀJᵀJδ near the optimum), so the fit has
#: converged to well within its errors.  Statistics sets it, not any data set.
CONVERGED_CHI2 = 0.1


def error_steps(J, floor: float = DIFFERENCE_STEP) -> np.ndarray:
    """Difference steps in ``u`` of one standard error each, from a Jacobian ``J``
    ``(rows, free)`` of the normalised residuals (the stated uncertainties: ``(JᵀJ)⁻¹``'s
    diagonal).

    The errors a Jacobian gives describe the loss over about a standard error, so that is the
    secant to take (centred, so that its length adds no first-order error): a particle
    method's forces are rough in the constants on shorter scales
    (a 0.01 step's columns differ from ``jacfwd``'s by up to a third at the demo's start,
    benchmarks/README.md, "The starting Jacobian"), and a Jacobian from such short differences
    changes with every small move of the answer.  Each step is at least ``floor`` and at most
    1 (a constant known to worse than 100 % is undetermined anyway)."""
    J = np.asarray(J, dtype=float)
    _, S, Vt = np.linalg.svd(J, full_matrices=True)
    S = np.concatenate([S, np.zeros(J.shape[1] - S.size)])  # (fewer rows than constants)
    weight = Vt.T**2  # (constant, direction)
    with np.errstate(divide="ignore", invalid="ignore"):
        # a direction the data do not see (S = 0, or round-off) gives its constants no bound
        inverse = np.where(S > 1e-10 * S.max(initial=0.0), 1.0 / S**2, np.inf)
        variance = np.where(weight > 1e-24, weight * inverse[None, :], 0.0).sum(axis=1)
    return np.clip(np.sqrt(variance), floor, 1.0)

#: refused trials (constants that are not a usable soil) within one LM iteration before the
#: fit stops on the edge of the usable soils
_MAX_REFUSALS = 30


def _scaled_jacobian(J, tests, r, r_other):
    """Another model's Jacobian ``J`` scaled row by row to this model's forces, ``F / F_other``
    (from the residuals ``r`` and ``r_other`` of both at the same constants): the same relative
    sensitivities."""
    y, s = np.asarray(tests.values), np.asarray(tests.uncertainties)
    ratio = (y - s * r) / (y - s * np.asarray(r_other))
    ok = np.isfinite(ratio) & (ratio > 0)
    return J * np.where(ok, ratio, 1.0)[:, None]


def _gauss_newton_gain(J, g) -> float:
    """The loss decrease an undamped Gauss–Newton step would predict from the Jacobian ``J``
    of the residuals and the loss's gradient ``g = Jᵀ r``: ``½ gᵀ (JᵀJ)⁺ g``."""
    return 0.5 * float(g @ np.linalg.pinv(J.T @ J) @ g)


def _run_lm(_, u0, trial, ev, max_iter, state_path, saved, fingerprint, report, callback,
            ftol, xtol, gtol, start_values, chi2_tol=None, max_step=MAX_STEP, broyden=False,
            J0=None, J0_residuals=None, difference_step=None, difference_ev=None,
            refresh=False, max_accepted=None, **__):
    """Levenberg–Marquardt (damping ``lam I`` in ``u``) with Nielsen's damping update.

    An iteration is one evaluated trial step, accepted or rejected (a trial that is not a
    usable soil is refused and retried with more damping within the iteration, see
    ``_MAX_REFUSALS``); the saved state (``u``, ``lam``,
    ``nu``) determines the rest of the run, and ``r, J`` are recomputed from ``u`` on resume
    (the same deterministic function, so the same numbers).  With ``broyden`` a trial costs
    a forward evaluation only and ``J`` follows Broyden's update; ``r`` and ``J`` are then
    part of the saved state.  With ``refresh`` a rejected trial replaces ``J`` by forward
    differences of ``ev`` at ``u`` (once until a step is accepted; ``refreshed`` in the
    history).  With ``max_accepted`` it stops once the history holds that many accepted steps.
    """
    if saved is None:
        state = _new_state(fingerprint, u0, start_values)
        state.update(lam=None, nu=2.0)
    else:
        state = saved
    u = np.asarray(state["u"], dtype=float)
    unusable = ev.soil_problems(u)
    if unusable:
        raise ValueError("the starting constants are not a usable soil: " + unusable[0])
    if broyden and "J" in state:
        r, J = np.asarray(state["r"], dtype=float), np.asarray(state["J"], dtype=float)
    elif broyden and difference_step is not None:
        source = ev if difference_ev is None else difference_ev
        report.warn(f"  the starting Jacobian by forward differences of {source.model.label}: "
                    f"{len(u) + 1} forward runs"
                    + ("" if source is ev else " of it, scaled to this model's forces"))
        r_source, J = source.residuals_and_difference_jacobian(u, difference_step)
        if source is not ev:
            r = ev.residuals(u)
            J = _scaled_jacobian(J, ev.tests, r, r_source)
        else:
            r = r_source
    elif broyden and J0 is not None:
        r, J = ev.residuals(u), J0
        if J0_residuals is not None:
            J = _scaled_jacobian(J0, ev.tests, r, J0_residuals)
    else:
        r, J = ev.residuals_and_jacobian(u)
    if broyden:
        trial = ev.residuals
        state["r"], state["J"] = r.tolist(), J.tolist()
    # the residuals at the start: a chain of fits compares them with the previous stage's at
    # the same constants (how much the resolution moves the predictions, calibrate.stages)
    if saved is None:
        state["r_start"] = [float(v) for v in r]
        if broyden and difference_step is not None:
            _save(state_path, state, None)  # the difference Jacobian cost a run per constant
    if not np.all(np.isfinite(r)):
        raise ValueError("at the starting constants these tests go unstable (NaN or CFL > 1): "
                         + "; ".join(ev.unstable_rows(r)) + ". Start from other constants, or "
                         "run them with `jaxpen simulate` to see why")
    loss = 0.5 * float(r @ r)
    state["loss"] = loss
    report(state["iteration"], u, loss)

    def enough_accepted():
        return max_accepted is not None and sum(
            bool(h.get("accepted")) for h in state["history"]) >= max_accepted

    while state["iteration"] < max_iter and not state["converged"] and not enough_accepted():
        lam, nu = state["lam"], state["nu"]
        g = J.T @ r
        H = J.T @ J
        if lam is None:  # first iteration: damping on the scale of the curvature
            lam = 1e-3 * float(np.max(np.diag(H)))
        # Levenberg's damping lam * I (not Marquardt's lam * diag(H)): u is already a
        # dimensionless log / logit coordinate, and diag(H) scaling would make steps along
        # weakly-sensitive constants huge, throwing them into the flat tails of their
        # transforms where the gradient vanishes.  The cap bounds one step (a factor e^3).
        # A trial in constants that are not a usable soil (a non-monotone loading curve, ...)
        # is refused before anything runs and retried with more damping, which turns the step
        # toward steepest descent and shortens it.  A refusal costs no solver run, so it is not
        # an iteration: a fit whose optimum lies on the edge of the usable soils (a coarse
        # model softening the sand) moves along that edge instead of spending its iteration
        # budget on refused steps.
        refusals, why, lam_earned, refreshed = 0, None, lam, False
        while True:
            step = np.linalg.solve(H + lam * np.eye(len(u)), -g)
            big = np.max(np.abs(step))
            if big > max_step:
                step = step * (max_step / big)
            u_try = u + step
            unusable = ev.soil_problems(u_try)
            if not unusable or refusals == _MAX_REFUSALS or lam > 1e16:
                break
            refusals, why = refusals + 1, why or unusable[0]
            lam, nu = lam * nu, nu * 2.0
        # one short line per iteration; the full reasons stay in the history (the report)
        if refusals:
            report.warn("  " + refusal_line(refusals, why))
        unstable = []
        if unusable:  # every damping tried leaves the usable soils: u is on their edge
            report.warn(f"  trial step rejected: not a usable soil ({short_reason(unusable[0])})")
            accepted = False
            state["lam"], state["nu"] = lam, nu
            state["converged"] = True
            state["message"] = ("stopped on the edge of the usable soils: the data pull the "
                                f"constants past it ({unusable[0]})")
        else:
            r_try = trial(u_try)
            unstable = ev.unstable_rows(r_try)
            if unstable:
                more = f" and {len(unstable) - 2} more" if len(unstable) > 2 else ""
                report.warn(f"  trial step rejected: unstable run of {'; '.join(unstable[:2])}"
                            + more)
            loss_try = 0.5 * float(r_try @ r_try) if not unstable else math.inf
            if broyden and not unstable:  # secant update along the step taken
                J = J + np.outer(r_try - r - J @ step, step) / float(step @ step)
            predicted = -(g @ step + 0.5 * step @ H @ step)
            rho = (loss - loss_try) / predicted if predicted > 0 else -1.0
            accepted = bool(rho > 1e-4)
            if accepted:
                decrease = loss - loss_try
                u = u_try
                r, J = (r_try, J) if broyden else ev.residuals_and_jacobian(u)
                loss = 0.5 * float(r @ r)
                # Refusals cost no run and say nothing about how well the quadratic model
                # predicted the loss, so the damping they needed is not carried over: the next
                # iteration starts from what the accepted step earned, and damps again within
                # the iteration if its step leaves the usable soils.
                state["lam"] = lam_earned * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                state["nu"] = 2.0
                g_new = J.T @ r
                if decrease <= ftol * max(loss, 1e-300) or loss == 0.0:
                    state["converged"] = True
                    state["message"] = "relative loss decrease below ftol"
                elif np.max(np.abs(step)) < xtol:
                    state["converged"], state["message"] = True, "step below xtol"
                elif np.max(np.abs(g_new)) < gtol:
                    state["converged"], state["message"] = True, "gradient below gtol"
                elif (chi2_tol is not None and 2.0 * decrease < chi2_tol
                      and 2.0 * _gauss_newton_gain(J, g_new) < chi2_tol):
                    state["converged"] = True
                    state["message"] = (f"converged within its errors: the last step and a "
                                        f"Gauss-Newton one lower chi^2 by less than {chi2_tol:g}")
            else:
                state["lam"] = lam * nu
                state["nu"] = nu * 2.0
                if state["lam"] > 1e16:
                    state["converged"] = True
                    state["message"] = "damping diverged (no descent step)"
                elif (broyden and refresh and not state.get("refreshed_here")
                      and state["iteration"] + 1 < max_iter):  # (an iteration left to use it)
                    # the secant Jacobian no longer predicts the loss: more damping alone
                    # would only shorten the steps; re-measure it where the fit stands
                    report.warn(f"  step rejected: the Jacobian re-measured by {len(u)} forward "
                                f"differences of {ev.model.label}")
                    J = ev.difference_jacobian(u, r, DIFFERENCE_STEP)
                    state["lam"], state["nu"], refreshed = lam_earned, 2.0, True
                    state["refreshed_here"] = True
        if accepted:
            state["refreshed_here"] = False
        state["iteration"] += 1
        state["u"] = [float(x) for x in u]
        state["loss"] = loss
        if broyden:
            state["r"], state["J"] = r.tolist(), J.tolist()
        state["history"].append({"iteration": state["iteration"], "loss": loss,
                                 "accepted": accepted, "lam": state["lam"],
                                 **({"refusals": refusals, "refused_because": why}
                                    if refusals else {}),
                                 **({"refreshed": True} if refreshed else {}),
                                 **({"unusable_soil": unusable[0]} if unusable else {}),
                                 **({"unstable": unstable} if unstable else {})})
        _save(state_path, state, callback)
        report(state["iteration"], u, loss, {"lam": f"{state['lam']:.1e}"})
    if not state["converged"]:
        state["message"] = (f"stopped after {max_accepted} accepted step(s) (max_accepted)"
                            if enough_accepted() else f"stopped at max_iter = {max_iter}")
    _save(state_path, state, None)
    return state


def _run_optax(name, u0, trial, ev, max_iter, state_path, saved, fingerprint, report,
               callback, learning_rate, start_values, **__):
    """optax adam / lbfgs on ``½ Σ r²`` with the forward-mode gradient ``Jᵀ r``.

    The optax state pytree is saved leaf by leaf to ``optax_state.npz`` beside the JSON state
    and restored into the structure of a fresh ``init`` (same optimiser, same shapes).
    """
    import optax

    # The line search of lbfgs evaluates trial points inside the jitted update: they use the
    # compilation (for the MPM model: the time step) of the start point.
    residuals = ev.traceable_residuals(np.asarray(u0))

    def loss_fn(u):
        r = residuals(u)
        return 0.5 * jnp.sum(r * r)

    def value_and_grad(u):
        r, J = ev.residuals_and_jacobian(np.asarray(u))
        return 0.5 * float(r @ r), jnp.asarray(J.T @ r)

    if name == "adam":
        opt = optax.adam(learning_rate)
    else:
        # Backtracking (Armijo) line search needs only loss values: no reverse-mode pass through
        # the model, the gradient stays forward-mode.
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=30, store_grad=False))
    npz_path = (os.path.join(os.path.dirname(state_path), OPTAX_FILE) if state_path else None)
    u = jnp.asarray(u0)
    opt_state = opt.init(u)
    if saved is None:
        state = _new_state(fingerprint, u0, start_values)
    else:
        state = saved
        u = jnp.asarray(np.asarray(state["u"], dtype=float))
        leaves, treedef = jax.tree_util.tree_flatten(opt.init(u))
        try:
            with np.load(npz_path) as z:
                loaded = [jnp.asarray(z[f"leaf{i}"], dtype=leaf.dtype) for i, leaf in
                          enumerate(leaves)]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise StateFileError(f"{npz_path} (the optimiser's state) is missing or corrupted "
                                 f"({str(err).splitlines()[0] if str(err) else type(err).__name__}"
                                 f"); {_RESTART}") from None
        if any(a.shape != leaf.shape for a, leaf in zip(loaded, leaves)):
            raise StateFileError(f"{npz_path} (the optimiser's state) does not match this fit; "
                                 f"{_RESTART}")
        opt_state = jax.tree_util.tree_unflatten(treedef, loaded)

    @jax.jit
    def update(u, opt_state, value, grad):
        if name == "adam":
            updates, opt_state = opt.update(grad, opt_state, u)
        else:
            updates, opt_state = opt.update(grad, opt_state, u, value=value, grad=grad,
                                            value_fn=loss_fn)
        return optax.apply_updates(u, updates), opt_state

    value, grad = value_and_grad(u)
    state["loss"] = float(value)
    report(state["iteration"], np.asarray(u), float(value))
    while state["iteration"] < max_iter:
        u, opt_state = update(u, opt_state, value, grad)
        value, grad = value_and_grad(u)
        state["iteration"] += 1
        state["u"] = [float(x) for x in np.asarray(u)]
        state["loss"] = float(value)
        state["history"].append({"iteration": state["iteration"], "loss": float(value)})
        if npz_path:
            leaves = jax.tree_util.tree_leaves(opt_state)
            tmp = npz_path + ".tmp.npz"
            np.savez(tmp, **{f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)})
            os.replace(tmp, npz_path)
        _save(state_path, state, callback)
        report(state["iteration"], np.asarray(u), float(value))
        if not np.isfinite(float(value)):
            state["message"] = "loss is not finite; lower the learning rate"
            break
    if not state["message"]:
        state["message"] = f"stopped at max_iter = {max_iter}"
    _save(state_path, state, None)
    return state
