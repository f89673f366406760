"""Fitting the soil constants: transformed parameters, weighted residuals, LM / optax loops
that save their state after every iteration, and the statistics of the answer.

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

import dataclasses
import json
import math
import os
import time
import zipfile
from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxpen.soil import SandParams
from jaxpen.soil_model import AbstractSoil

from .data import TestSet
from .model import Model, make_model

__all__ = ["ParameterSpace", "FitResult", "fit", "residual_function", "DEFAULT_FREE",
           "TRANSFORMS", "StateMismatch", "StateFileError"]

#: The soil constants the calibration fits by default (the paper's M, n, A, B, G, alpha).
DEFAULT_FREE = SandParams.default_free

#: ``name -> ("log", x_ref)`` or ``("logit", lo, hi)``: the fitting space of Grigoryan's sand
#: (each soil model carries its own, ``AbstractSoil.fit_transforms``).
TRANSFORMS = SandParams.fit_transforms

STATE_FILE = "fit_state.json"
OPTAX_FILE = "optax_state.npz"


class StateMismatch(ValueError):
    """``resume`` found a saved state of a different fit (other data, model or constants)."""


class StateFileError(StateMismatch):
    """``resume`` found a state file that is empty, truncated, corrupted or not a fit state."""


class ParameterSpace:
    """Map between the free constants (physical units) and the unconstrained vector ``u``.

    Args:
        free: names of the free constants of the soil model, e.g. ``("M", "n", "A", "B")``
            (the model's ``fit_transforms`` name the ones it can fit).
        base: the soil whose other constants stay fixed (default the paper's sand); any
            :class:`~jaxpen.soil_model.AbstractSoil`.
        bounds: optional overrides ``{name: (lo, hi)}`` (logit) or ``{name: None}`` (log).
    """

    def __init__(self, free: Sequence[str], base: AbstractSoil | None = None,
                 bounds: dict | None = None):
        self.base = SandParams() if base is None else base
        transforms = type(self.base).fit_transforms
        free = tuple(free)
        unknown = [f for f in free if f not in transforms]
        if unknown:
            raise ValueError(f"cannot fit {', '.join(unknown)} of {type(self.base).__name__}: "
                             f"choose from {', '.join(transforms)}")
        if len(set(free)) != len(free):
            raise ValueError(f"free constants repeated: {','.join(free)}")
        if not free:
            raise ValueError("no free constants: give at least one, e.g. --free A,B")
        self.free = free
        self.specs = {}
        for name in free:
            spec = self.base.fit_transform(name)
            if bounds and name in bounds:
                b = bounds[name]
                spec = ("log", float(getattr(self.base, name))) if b is None else ("logit", *b)
                if name == "B" and spec[0] == "logit":  # still below the Hugoniot singularity
                    spec = ("logit", spec[1], min(spec[2], self.base.fit_transform("B")[2]))
            self.specs[name] = spec

    def describe(self) -> dict:
        return {n: list(s) for n, s in self.specs.items()}

    def _to_x(self, name, u):
        spec = self.specs[name]
        if spec[0] == "log":
            return spec[1] * jnp.exp(u)
        lo, hi = spec[1], spec[2]
        return lo + (hi - lo) * jax.nn.sigmoid(u)

    def _to_u(self, name, x):
        spec = self.specs[name]
        x = np.asarray(x, dtype=float)
        if spec[0] == "log":
            if not x > 0:
                raise ValueError(f"{name} = {x:g} must be > 0 to be fitted (log transform)")
            return float(np.log(x / spec[1]))
        lo, hi = spec[1], spec[2]
        if not lo < x < hi:
            raise ValueError(f"{name} = {x:g} lies outside the fitting bounds ({lo:g}, {hi:g}); "
                             "start inside them or change the bounds")
        y = (x - lo) / (hi - lo)
        return float(np.log(y) - np.log1p(-y))

    def to_physical(self, u) -> dict:
        """``{name: value}`` (physical units) of the vector ``u``; works on tracers."""
        return {n: self._to_x(n, u[i]) for i, n in enumerate(self.free)}

    def to_params(self, u) -> AbstractSoil:
        """The full soil (``base``'s model) for ``u``, other constants from ``base``;
        traceable."""
        x = self.to_physical(u)
        return eqx.tree_at(lambda p: [getattr(p, n) for n in self.free], self.base,
                           [jnp.asarray(x[n], dtype=jnp.result_type(float)) for n in self.free])

    def to_unconstrained(self, values: dict | AbstractSoil) -> np.ndarray:
        """``u`` of the physical values (a dict or a soil; missing names from ``base``)."""
        get = (lambda n: getattr(values, n)) if isinstance(values, AbstractSoil) else (
            lambda n: values.get(n, getattr(self.base, n)))
        return np.array([self._to_u(n, get(n)) for n in self.free], dtype=float)

    def dx_du(self, u) -> np.ndarray:
        """``d x_i / d u_i`` (the transforms are separable), physical units per unit ``u``."""
        return np.array([float(jax.grad(lambda t, n=n: self._to_x(n, t))(jnp.asarray(u[i])))
                         for i, n in enumerate(self.free)])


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


def _compiled(tests, model, space, key=None):
    """Jitted residual and (residual, Jacobian) functions, cached per (data, model, free
    constants, static key) so that a resumed or repeated fit in the same process does not
    recompile."""
    cache_key = json.dumps([type(model).__qualname__, model.describe(), tests.fingerprint(),
                            space.describe(), repr(space.base), repr(key)], default=str)
    if cache_key not in _COMPILED:
        if len(_COMPILED) > 8:
            _COMPILED.clear()
        residuals, predict = residual_function(tests, model, space, key)
        _COMPILED[cache_key] = (residuals, predict, jax.jit(residuals),
                                jax.jit(lambda u: (residuals(u), jax.jacfwd(residuals)(u))))
    return _COMPILED[cache_key]


class _Evaluator:
    """Residuals and Jacobian at a concrete ``u`` (NumPy in, NumPy out), each through the
    compilation for the model's static key at ``u`` (for the MPM model: the time step of the
    trial constants)."""

    def __init__(self, tests, model, space):
        self.tests, self.model, self.space = tests, model, space
        self._last = None  # (u, r, J) of the latest Jacobian evaluation

    def _functions(self, u):
        u = jnp.asarray(u)
        key = self.model.static_key(self.tests, self.space.to_params(u))
        return _compiled(self.tests, self.model, self.space, key), u

    def residuals(self, u):
        (_, _, res_jit, _), u = self._functions(u)
        return np.asarray(res_jit(u))

    def residuals_and_jacobian(self, u):
        u_np = np.asarray(u, dtype=float)
        if self._last is not None and np.array_equal(self._last[0], u_np):
            return self._last[1], self._last[2]
        (_, _, _, jac_jit), u = self._functions(u_np)
        r, J = (np.asarray(a) for a in jac_jit(u))
        self._last = (u_np.copy(), r, J)
        return r, J

    def soil_problems(self, u) -> list[str]:
        """Why the constants at ``u`` are not a usable soil (non-monotone loading curve, ...),
        checked before anything runs; empty when they are."""
        return self.space.to_params(jnp.asarray(u)).problems()

    def unstable_rows(self, r) -> list[str]:
        """Labels of the tests whose residual is not finite (an unstable or NaN run)."""
        return [self.tests.rows[i].label() for i in np.flatnonzero(~np.isfinite(r))]


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit` (physical units throughout).

    Attributes:
        params: fitted free constants ``{name: value}``.
        stderr: standard errors ``{name: value}`` from the linearised covariance
            ``s² (J_xᵀ J_x)⁻¹`` at the optimum, ``J_x`` the Jacobian of the residuals w.r.t. the
            physical constants and ``s² = 2 loss / (m - p)`` the residual variance (reduced
            χ²), as for ``scipy.optimize.curve_fit(absolute_sigma=False)``: errors then follow
            the actual scatter even if the stated uncertainties are off by a common factor.
            ``stderr_stated`` uses ``s² = 1`` (stated uncertainties trusted).  With ``m <= p``
            no variance can be estimated and ``s² = 1`` is used.
        correlation: correlation matrix (list of lists, order of ``free``).
        residuals: per-row normalised residuals ``(value - model)/uncertainty``.
        predictions: per-row model values, SI.
        singular_values: of the scaled Jacobian ``∂r/∂ln x`` (relative sensitivities),
            descending.
        undetermined: directions the data cannot determine, judged with the stated
            uncertainties: singular values below 1 (that combination of ln-constants has a
            standard error over 100 %) or below ``rcond × max``, plus any constant whose own
            relative standard error exceeds 100 %; each named by its dominant constants, e.g.
            ``"0.71 G -0.70 M"``.
        params_soil: the full fitted soil (the model of ``base``).
        start: the starting values of the free constants.
        jacobian_u: the Jacobian of the residuals in ``u`` at the answer, (rows, free).
        jacobian_kind: ``"exact"`` (``jacfwd`` at the answer) or ``"broyden"`` (secant-updated
            from an earlier one: the statistical errors are approximate).
    """

    free: tuple
    params: dict
    stderr: dict
    stderr_stated: dict
    correlation: list
    residuals: list
    predictions: list
    loss: float
    iterations: int
    converged: bool
    message: str
    singular_values: list
    singular_vectors: list
    undetermined: list
    chi2_reduced: float
    history: list
    params_soil: AbstractSoil
    optimizer: str
    model: dict
    skipped: list
    elapsed_s: float
    u: list
    start: dict | None = None
    jacobian_u: list | None = None
    jacobian_kind: str = "exact"

    def to_json(self, tests: TestSet | None = None, start: dict | None = None,
                true: dict | None = None) -> dict:
        rows = []
        if tests is not None:
            for m, r, p in zip(tests.rows, self.residuals, self.predictions):
                rows.append({"line": m.line, "nose": m.nose, "half_angle_deg": m.half_angle_deg,
                             "velocity": m.velocity, "quantity": m.quantity, "value": m.value,
                             "uncertainty": m.uncertainty, "model": p, "residual": r,
                             "source": m.source})
        out = {
            "params": self.params, "stderr": self.stderr, "stderr_stated": self.stderr_stated,
            "correlation": {"names": list(self.free), "matrix": self.correlation},
            "residuals": rows if rows else self.residuals,
            "loss": self.loss, "chi2_reduced": self.chi2_reduced,
            "iterations": self.iterations, "converged": self.converged, "message": self.message,
            "identifiability": {"singular_values": self.singular_values,
                                "singular_vectors": self.singular_vectors,
                                "undetermined": self.undetermined},
            "optimizer": self.optimizer, "jacobian": self.jacobian_kind,
            "model": self.model, "skipped_rows": self.skipped,
            "elapsed_s": self.elapsed_s,
            "all_params": self.params_soil.to_dict(),
        }
        start = self.start if start is None else start
        if start is not None:
            out["start"] = start
        if true is not None:
            out["true"] = true
        return out


# ----------------------------------------------------------------------------------------------
# State files
# ----------------------------------------------------------------------------------------------

def _write_json_atomic(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)  # a crash mid-write leaves the previous state intact


_RESTART = "run without --resume to start over (the new fit overwrites it)"


def _load_state(path, fingerprint, optimizer, n_free) -> dict:
    """The saved state of this fit, checked: ``StateFileError`` for an unreadable, truncated or
    foreign file, ``StateMismatch`` for the state of another fit; both name the file and say
    how to start over."""
    try:
        with open(path, encoding="utf-8") as fh:
            saved = json.load(fh)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        what = "empty" if isinstance(err, json.JSONDecodeError) and not err.doc.strip() else (
            f"not valid JSON, truncated or corrupted ({str(err).splitlines()[0]})")
        raise StateFileError(f"{path} is {what}; {_RESTART}") from None
    except OSError as err:
        raise StateFileError(f"cannot read {path} ({err.strerror or err}); {_RESTART}") from None
    keys = {"fingerprint", "u", "iteration", "history", "converged"}
    if optimizer == "lm":
        keys |= {"lam", "nu"}
    if not isinstance(saved, dict) or not keys <= set(saved):
        missing = sorted(keys - set(saved)) if isinstance(saved, dict) else []
        raise StateFileError(f"{path} is not a jaxpen-calibrate fit state"
                             f"{' (no ' + ', '.join(missing) + ')' if missing else ''}; {_RESTART}")
    if saved["fingerprint"] != json.loads(json.dumps(fingerprint)):
        raise StateMismatch(f"the state in {path} belongs to another fit (different data, model, "
                            f"free constants or optimizer); use another --out, or {_RESTART}")
    u, it = saved["u"], saved["iteration"]
    ok = (isinstance(u, list) and len(u) == n_free
          and all(isinstance(x, (int, float)) and math.isfinite(x) for x in u)
          and isinstance(it, int) and not isinstance(it, bool) and it >= 0
          and isinstance(saved["history"], list))
    if ok and optimizer == "lm":
        lam, nu = saved["lam"], saved["nu"]
        ok = (lam is None or (isinstance(lam, (int, float)) and lam > 0)) and (
            isinstance(nu, (int, float)) and nu > 0)
    if not ok:
        raise StateFileError(f"{path} has corrupted values (u, iteration, history or damping); "
                             f"{_RESTART}")
    return saved


def _fingerprint(tests, model, space, optimizer, options):
    base = {f: x for f, x in space.base.to_dict().items() if f not in space.free}
    return {"data": tests.fingerprint(), "model": model.describe(), "free": list(space.free),
            "fixed": base, "transforms": space.describe(), "optimizer": optimizer,
            "options": options}


# ----------------------------------------------------------------------------------------------
# The fit
# ----------------------------------------------------------------------------------------------

def fit(tests: TestSet, model: Model | str = "analytic", free: Sequence[str] | None = None,
        start: dict | AbstractSoil | None = None, base: AbstractSoil | None = None,
        optimizer: str = "lm", max_iter: int = 50, state_dir: str | None = None,
        resume: bool = False, progress: bool = True, learning_rate: float = 0.05,
        ftol: float = 1e-10, xtol: float = 1e-10, gtol: float = 1e-10, rcond: float = 1e-8,
        skip_unsupported: bool = True, bounds: dict | None = None,
        callback: Callable | None = None, jacobian: str = "exact",
        initial_jacobian=None) -> FitResult:
    """Fit the free soil constants to a test set.

    Args:
        tests: validated data (:func:`calibrate.load_tests`).
        model: a :class:`Model` or its name (``"analytic"``, ``"piston"``, ``"mpm"``).
        free: names of the fitted constants (default: the soil model's ``default_free``;
            for Grigoryan's sand M, n, A, B, G, alpha).
        start: starting values of (some of) the free constants; others from ``base``.
        base: the soil whose non-free constants are kept, any
            :class:`~jaxpen.soil_model.AbstractSoil` (default: the paper's sand).
        optimizer: ``"lm"`` (Levenberg–Marquardt), ``"adam"`` or ``"lbfgs"`` (optax).
        max_iter: iterations in all (a resumed fit counts the ones already done).
        state_dir: where the state is saved after each iteration (``None``: not saved).
        resume: continue from ``state_dir``'s saved state (error if it is another fit).
        progress: show a tqdm bar (iteration, loss, current constants).
        learning_rate: adam's step in ``u`` (log / logit units).
        ftol, xtol, gtol: LM stops when the relative loss decrease, the step in ``u``
            (max-norm) or the gradient (max-norm) falls below these.
        rcond: singular values of the scaled Jacobian below ``max(rcond × max, 1)`` mark
            undetermined directions (below 1: known to worse than ±100 % given the stated
            uncertainties).
        skip_unsupported: drop rows the model cannot predict (listed in ``skipped``) instead
            of raising.
        bounds: overrides of the transform bounds (see :class:`ParameterSpace`).
        callback: called as ``callback(iteration, u, loss)`` after each saved iteration (for
            tests that simulate an interruption by raising).
        jacobian: LM only.  ``"exact"``: the forward-mode Jacobian at every accepted point
            (trial points evaluated with it too, so it comes free on acceptance).
            ``"broyden"``: one Jacobian at the start — ``initial_jacobian`` if given (e.g. the
            previous, coarser stage's, :attr:`FitResult.jacobian_u`), else ``jacfwd`` — then
            Broyden's rank-one secant update from every trial step, so that an iteration costs
            one forward evaluation; the statistical errors then come from that updated
            Jacobian (an approximation: said so in :attr:`FitResult.jacobian_kind`).
        initial_jacobian: ``(rows, free)`` Jacobian of the residuals in ``u`` for
            ``jacobian="broyden"``; ignored when its shape does not match.
    """
    t_start = time.perf_counter()
    model = make_model(model) if isinstance(model, str) else model
    if optimizer not in ("lm", "adam", "lbfgs"):
        raise ValueError(f"unknown optimizer {optimizer!r}; use lm, adam or lbfgs")
    if jacobian not in ("exact", "broyden") or (jacobian == "broyden" and optimizer != "lm"):
        raise ValueError(f"jacobian={jacobian!r}: use 'exact', or 'broyden' with optimizer lm")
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
    if jacobian == "broyden":
        options["jacobian"] = "broyden"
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
        state = runner(optimizer, u0, trial, ev, max_iter, state_path, saved, fingerprint,
                       reporter, callback, learning_rate=learning_rate, ftol=ftol, xtol=xtol,
                       gtol=gtol, start_values={n: float(v) for n, v in
                                                space.to_physical(jnp.asarray(u0)).items()},
                       broyden=jacobian == "broyden", J0=J0)
    finally:
        reporter.close()
    u = np.asarray(state["u"], dtype=float)
    return _summarise(u, state, used, model, space, ev, rcond, skipped,
                      optimizer, time.perf_counter() - t_start)


class _Progress:
    """Per-iteration progress: a tqdm bar for a cheap model; for an expensive one a line per
    iteration with its time and an estimate of the time left (printed, so that a log of a
    long MPM fit shows it too)."""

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
            self.bar = tqdm(total=max_iter, desc=self.label, unit="it", dynamic_ncols=True)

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
                self.bar.write(text)
            else:
                print(text, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _new_state(fingerprint, u0, start_values):
    return {"fingerprint": fingerprint, "u": [float(x) for x in u0], "iteration": 0,
            "loss": None, "converged": False, "message": "", "history": [], "start": start_values}


def _save(state_path, state, callback):
    if state_path:
        _write_json_atomic(state_path, state)
    if callback is not None:
        callback(state["iteration"], np.asarray(state["u"]), state["loss"])


def _run_lm(_, u0, trial, ev, max_iter, state_path, saved, fingerprint, report, callback,
            ftol, xtol, gtol, start_values, max_step=3.0, broyden=False, J0=None, **__):
    """Levenberg–Marquardt (damping ``lam I`` in ``u``) with Nielsen's damping update.

    An iteration is one trial step, accepted or rejected; the saved state (``u``, ``lam``,
    ``nu``) determines the rest of the run, and ``r, J`` are recomputed from ``u`` on resume
    (the same deterministic function, so the same numbers).  With ``broyden`` a trial costs
    a forward evaluation only and ``J`` follows Broyden's update; ``r`` and ``J`` are then
    part of the saved state.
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
    elif broyden and J0 is not None:
        r, J = ev.residuals(u), J0
    else:
        r, J = ev.residuals_and_jacobian(u)
    if broyden:
        trial = ev.residuals
        state["r"], state["J"] = r.tolist(), J.tolist()
    if not np.all(np.isfinite(r)):
        raise ValueError("at the starting constants these tests go unstable (NaN or CFL > 1): "
                         + "; ".join(ev.unstable_rows(r)) + ". Start from other constants, or "
                         "run them with `jaxpen simulate` to see why")
    loss = 0.5 * float(r @ r)
    state["loss"] = loss
    report(state["iteration"], u, loss)
    while state["iteration"] < max_iter and not state["converged"]:
        lam, nu = state["lam"], state["nu"]
        g = J.T @ r
        H = J.T @ J
        if lam is None:  # first iteration: damping on the scale of the curvature
            lam = 1e-3 * float(np.max(np.diag(H)))
        # Levenberg's damping lam * I (not Marquardt's lam * diag(H)): u is already a
        # dimensionless log / logit coordinate, and diag(H) scaling would make steps along
        # weakly-sensitive constants huge, throwing them into the flat tails of their
        # transforms where the gradient vanishes.  The cap bounds one step (a factor e^3).
        step = np.linalg.solve(H + lam * np.eye(len(u)), -g)
        big = np.max(np.abs(step))
        if big > max_step:
            step = step * (max_step / big)
        u_try = u + step
        unusable = ev.soil_problems(u_try)
        if unusable:  # refused before running anything: it could only go unstable
            r_try, unstable = np.full_like(r, np.nan), []
            report.warn(f"  trial step rejected: not a usable soil ({unusable[0]})")
        else:
            r_try = trial(u_try)
            unstable = ev.unstable_rows(r_try)
            if unstable:
                report.warn(f"  trial step rejected: unstable run of {'; '.join(unstable)}")
        loss_try = 0.5 * float(r_try @ r_try) if not (unstable or unusable) else math.inf
        if broyden and not (unstable or unusable):  # secant update along the step taken
            J = J + np.outer(r_try - r - J @ step, step) / float(step @ step)
        predicted = -(g @ step + 0.5 * step @ H @ step)
        rho = (loss - loss_try) / predicted if predicted > 0 else -1.0
        accepted = bool(rho > 1e-4)
        state["iteration"] += 1
        if accepted:
            decrease = loss - loss_try
            u = u_try
            r, J = (r_try, J) if broyden else ev.residuals_and_jacobian(u)
            loss = 0.5 * float(r @ r)
            state["lam"] = lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            state["nu"] = 2.0
            g_new = J.T @ r
            if decrease <= ftol * max(loss, 1e-300) or loss == 0.0:
                state["converged"], state["message"] = True, "relative loss decrease below ftol"
            elif np.max(np.abs(step)) < xtol:
                state["converged"], state["message"] = True, "step below xtol"
            elif np.max(np.abs(g_new)) < gtol:
                state["converged"], state["message"] = True, "gradient below gtol"
        else:
            state["lam"] = lam * nu
            state["nu"] = nu * 2.0
            if state["lam"] > 1e16:
                state["converged"], state["message"] = True, "damping diverged (no descent step)"
        state["u"] = [float(x) for x in u]
        state["loss"] = loss
        if broyden:
            state["r"], state["J"] = r.tolist(), J.tolist()
        state["history"].append({"iteration": state["iteration"], "loss": loss,
                                 "accepted": accepted, "lam": state["lam"],
                                 **({"unstable": unstable} if unstable else {}),
                                 **({"unusable_soil": unusable[0]} if unusable else {})})
        _save(state_path, state, callback)
        report(state["iteration"], u, loss, {"lam": f"{state['lam']:.1e}"})
    if not state["converged"]:
        state["message"] = f"stopped at max_iter = {max_iter}"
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
    residuals = ev._functions(np.asarray(u0))[0][0]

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


def _name_direction(names, v, threshold=0.3):
    """``("0.71 G -0.70 M", ["G", "M"])``: the components of a unit vector above ``threshold``."""
    order = np.argsort(-np.abs(v))
    sign = 1.0 if v[order[0]] >= 0 else -1.0
    dominant = [names[i] for i in order if abs(v[i]) >= threshold]
    parts = [f"{sign * v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) >= threshold]
    return " ".join(parts).lstrip("+"), dominant


def _summarise(u, state, tests, model, space, ev, rcond, skipped, optimizer, elapsed):
    if "J" in state:  # Broyden: the updated Jacobian the fit ended with
        r, J_u = np.asarray(state["r"], dtype=float), np.asarray(state["J"], dtype=float)
        kind = "broyden"
    else:
        r, J_u = ev.residuals_and_jacobian(u)
        kind = "exact"
    names = list(space.free)
    x = space.to_physical(jnp.asarray(u))
    x = np.array([float(x[n]) for n in names])
    J_x = J_u / space.dx_du(u)[None, :]          # ∂r/∂x, physical units
    scale = np.where(x != 0, np.abs(x), 1.0)
    J_rel = J_x * scale[None, :]                  # ∂r/∂ln x: relative sensitivities
    m, p = J_rel.shape
    loss = 0.5 * float(r @ r)
    s2 = 2.0 * loss / (m - p) if m > p else 1.0
    U, S, Vt = np.linalg.svd(J_rel, full_matrices=True)
    # fewer rows than constants: the missing singular values are zeros (null space of J)
    S = np.concatenate([S, np.zeros(p - S.size)])
    S_safe = np.where(S > 0, S, np.nan)
    cov_rel = (Vt.T / S_safe**2) @ Vt            # (J_relᵀ J_rel)⁻¹ in the basis of ln x
    with np.errstate(invalid="ignore"):
        rel_err_stated = np.sqrt(np.diag(cov_rel))
    rel_err_stated = np.where(np.isfinite(rel_err_stated), rel_err_stated, np.inf)
    err_stated = rel_err_stated * scale
    err = err_stated * math.sqrt(s2)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_rel / np.outer(rel_err_stated, rel_err_stated)
    corr = np.where(np.isfinite(corr), corr, np.nan)
    # Identifiability is judged against the *stated* uncertainties (a property of the test
    # design, not of one noise draw): the residuals are normalised by them, so S_k is the
    # inverse standard error of the combination V_k of ln-constants.  S_k < 1 means that
    # combination is known to worse than ±100 %; S_k < rcond S_max flags numerical rank loss.
    undetermined = []
    smax = float(S[0]) if S.size else 0.0
    for k in range(len(S)):
        if smax == 0 or S[k] < max(rcond * smax, 1.0):
            text, dominant = _name_direction(names, Vt[k])
            undetermined.append({"singular_value": float(S[k]),
                                 "relative": float(S[k] / smax) if smax else 0.0,
                                 "direction": text, "constants": dominant})
    poorly = [n for n, e in zip(names, rel_err_stated) if not e < 1.0]
    for n in poorly:
        if not any(n in d["constants"] for d in undetermined):
            undetermined.append({"singular_value": None, "relative": None,
                                 "direction": f"{n} (relative standard error > 100 %)",
                                 "constants": [n]})
    # residual = (value - model) / uncertainty: the predictions without another model run
    preds = np.asarray(tests.values) - r * np.asarray(tests.uncertainties)

    def clean(a):
        return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]

    return FitResult(
        free=tuple(names), params=dict(zip(names, map(float, x))),
        stderr={n: (float(e) if np.isfinite(e) else None) for n, e in zip(names, err)},
        stderr_stated={n: (float(e) if np.isfinite(e) else None) for n, e in zip(names, err_stated)},
        correlation=[clean(row) for row in corr], residuals=[float(v) for v in r],
        predictions=[float(v) for v in preds], loss=loss, iterations=int(state["iteration"]),
        converged=bool(state.get("converged", False)), message=state.get("message", ""),
        singular_values=[float(s) for s in S], singular_vectors=[clean(v) for v in Vt],
        undetermined=undetermined, chi2_reduced=float(s2) if m > p else float("nan"),
        history=state["history"], params_soil=space.to_params(jnp.asarray(u)),
        optimizer=optimizer, model=model.describe(), skipped=skipped, elapsed_s=elapsed,
        u=[float(v) for v in u], start=state.get("start"),
        jacobian_u=[[float(x) for x in row] for row in J_u], jacobian_kind=kind)
