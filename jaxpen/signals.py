"""Force signals read from a simulation :class:`~jaxpen.Result`.

The raw contact force of an explicit solver fluctuates from step to step, and the *peak* of a
force record depends strongly on the bandwidth of whatever measured it.  So the filter here is
part of the model of the measurement: choose ``width`` to match the measuring bar (its rise time
/ bandwidth) and report it beside every peak.

Every function takes one ``Result`` (fields ``t`` (s), ``force`` (N, positive opposing
penetration), ``depth`` (m), ``velocity`` (m/s), ``nose`` (static) and ``rho0`` (kg/m³)) and is
differentiable in its array fields; all of them work unchanged under ``jax.vmap`` over a batch
of Results (a Result whose array fields carry a leading batch axis), e.g.
``jax.vmap(peak_force)(results)``.

Functions:

* :func:`filtered` — Gaussian-filtered force, zero-padded before impact, N.
* :func:`peak_force` — smooth (or hard) maximum of the filtered force, N.
* :func:`quasi_steady_force` — mean filtered force over a depth window with smooth edges, N.
* :func:`drag_coefficient` — ``Cx(t) = F / (½ ρ0 V² π r²)`` with the immersed radius ``r(t)``.
* :func:`quasi_steady_drag_coefficient` — the depth-window mean of ``Cx(t)``.
* :func:`window_mean` — the depth-window mean of any per-sample signal (used by the two above).
* :func:`default_window` — the default depth window of a nose, m.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "DEFAULT_FILTER_WIDTH",
    "DEFAULT_PEAK_TEMPERATURE",
    "filtered",
    "peak_force",
    "quasi_steady_force",
    "drag_coefficient",
    "quasi_steady_drag_coefficient",
    "window_mean",
    "default_window",
]

#: Standard deviation of the default Gaussian filter kernel, s.  2 µs is the order of the rise
#: time of a Hopkinson-type measuring bar of ~1 cm diameter; the paper does not state its
#: bandwidth, so this is an assumption to be matched to the actual bar.
DEFAULT_FILTER_WIDTH = 2e-6

#: Default temperature of the smooth maximum, as a fraction of the hard peak of the filtered
#: force (1 %): small enough that the smooth peak sits within ~0.5 % of the hard one on a
#: filtered (smooth) pulse, large enough to spread the gradient over the samples of the crest.
DEFAULT_PEAK_TEMPERATURE = 0.01


def filtered(result, width: ArrayLike = DEFAULT_FILTER_WIDTH) -> Float[Array, " n_out"]:
    """The force filtered by a normalised Gaussian kernel, N, zero before impact.

    ``F_f(t_i) = sum_j w_ij F_j / (sum_j w_ij + sum_k w_ik)`` with ``w_ij = exp(-(t_i - t_j)² /
    (2 width²))``.  The second sum runs over virtual samples before the record, at ``t_0 - k Δt``
    (``k = 1 .. n_out``, ``Δt = t_1 - t_0``), whose force is zero: the body has not touched the
    soil before ``t = 0``, so the record is zero-padded there, and no single early sample can
    become the peak by a one-sided average.  At the end of the record nothing is known of the
    future: the average there is one-sided over the samples that exist.

    The measured peak depends on the bar's bandwidth: ``width`` is part of the measurement
    model and must be reported with any peak read from the filtered signal.

    Args:
        result: a ``Result`` (uses ``t`` (s) and ``force`` (N), shape ``(n_out,)``, sampled
            uniformly from the start of the penetration).
        width: standard deviation of the Gaussian kernel, s (default
            :data:`DEFAULT_FILTER_WIDTH` = 2 µs).  May be traced (differentiable).

    Returns:
        Filtered force, N, shape ``(n_out,)``.  Cost and memory are O(n_out²): fine for the
        few thousand output samples of a run.
    """
    return _gaussian_filter(jnp.asarray(result.t), jnp.asarray(result.force), width)


# Each signal is one compiled program per shape: called eagerly (or under an unjitted grad or
# vmap) op by op, it would dispatch and compile each of its operations.
@jax.jit
def _gaussian_filter(t, f, width):
    d = (t[:, None] - t[None, :]) / width
    w = jnp.exp(-0.5 * d * d)
    n = t.shape[-1]
    spacing = t[1] - t[0] if n > 1 else t[0]
    before = t[0] - spacing * jnp.arange(1, n + 1, dtype=t.dtype)
    d0 = (t[:, None] - before[None, :]) / width
    padding = jnp.sum(jnp.exp(-0.5 * d0 * d0), axis=1)
    return (w @ f) / (jnp.sum(w, axis=1) + padding)


def peak_force(result, width: ArrayLike = DEFAULT_FILTER_WIDTH,
               temperature: ArrayLike = DEFAULT_PEAK_TEMPERATURE,
               hard: bool = False) -> Float[Array, ""]:
    """Peak of the filtered force, N: a smooth, differentiable maximum (or the plain one).

    The peak is defined on the force filtered by :func:`filtered` (Gaussian of standard
    deviation ``width``, the force taken as zero before impact), so it is the peak a measuring
    bar of that bandwidth would record; no single output sample (an engagement impulse at first
    contact, say) can become the peak by itself.

    Smooth maximum: the logsumexp-weighted mean ``sum_i softmax(F_f / T)_i F_f,i`` (the
    gradient of ``T logsumexp(F_f / T)`` dotted with ``F_f``), with ``T = temperature *
    max|F_f|``.  Unlike ``T logsumexp(F_f / T)`` itself, which overshoots the maximum by up to
    ``T log n_out`` and so depends on the sampling rate, this form never exceeds the hard
    maximum; on a smooth crest it sits about ``T / 2`` (≈ 0.5 % at the default) below it.

    Args:
        result: a ``Result`` (``t`` in s, ``force`` in N; with a ``test_end``, s, the peak is
            sought before it, the filtered force weighted by ``sigmoid((test_end - t) / (Δt /
            4))``).
        width: Gaussian filter width, s (see :func:`filtered`); the peak depends on it.
        temperature: smooth-max temperature as a fraction of the hard peak (default 1 %).
        hard: ``True`` returns the plain maximum of the filtered force (for reporting; its
            gradient is that of the single largest sample).

    Returns:
        Peak force, N (scalar).
    """
    return _peak(filtered(result, width), jnp.asarray(result.t),
                 getattr(result, "test_end", None), temperature, hard)


@functools.partial(jax.jit, static_argnames="hard")
def _peak(ff, t, end, temperature, hard):
    if end is not None:
        # A run that steps at its soil's own step records past the test's end by as much as
        # its static step count overruns (Result.test_end): the peak is sought before the end,
        # with an edge of a quarter sample so that it stays continuous as the samples move.
        spacing = t[..., 1:2] - t[..., 0:1]
        ff = ff * jax.nn.sigmoid((jnp.asarray(end)[..., None] - t) / (0.25 * spacing))
    if hard:
        return jnp.max(ff)
    scale = temperature * jnp.max(jnp.abs(ff))
    scale = jnp.where(scale > 0, scale, 1.0)  # an all-zero record: any T gives max = 0
    weights = jax.nn.softmax(ff / scale)
    return jnp.sum(weights * ff)


def default_window(result):
    """Default depth window ``(d0, d1)`` (m of tip depth) of the quasi-steady stage.

    From one to two diameters of penetration after the nose is fully immersed:
    ``d0 = L + D``, ``d1 = L + 2D`` (``L = nose.length``, ``D = 2 nose.radius``).  A run that
    does not reach ``d1`` has its window clipped to what it reached (``d_max = max(depth)``):
    ``d1 = min(L + 2D, d_max)``, ``d0 = min(L + D, d1 - D)`` (keep one diameter of averaging),
    but never before the nose is immersed, ``d0 >= min(L, d1 - D/4)``, unless the run is so
    short that only a quarter diameter is left.  Such a clipped window still mixes in the
    transient: give runs enough duration (``L + 2D`` of travel) for a true quasi-steady value.
    """
    return _default_window(jnp.asarray(result.depth), result.nose.length,
                           2.0 * result.nose.radius)


@jax.jit
def _default_window(depth, length, diameter):
    d_max = jnp.max(depth)
    d1 = jnp.minimum(length + 2.0 * diameter, d_max)
    d0 = jnp.minimum(length + diameter, d1 - diameter)
    d0 = jnp.maximum(d0, jnp.minimum(length, d1 - 0.25 * diameter))
    return d0, d1


def window_mean(result, values: ArrayLike, window=None, edge: ArrayLike | None = None
                ) -> Float[Array, ""]:
    """Mean of a per-sample signal over a depth window with smooth (sigmoid) edges.

    Weights ``w_i = sigmoid((depth_i - d0)/e) * sigmoid((d1 - depth_i)/e)``: samples are equally
    spaced in time, so this is a time average over the part of the run spent in the window.
    Smooth edges keep the mean differentiable when the depth record itself depends on the
    parameters (a free-flight drive).

    Args:
        result: a ``Result`` (uses ``depth``, m, and ``nose``).
        values: the signal, shape ``(n_out,)`` (any unit; the mean has the same).
        window: ``(d0, d1)`` tip depths, m; ``None`` uses :func:`default_window`.  An explicit
            window is used as given: one the run never reaches gives NaN (0/0).
        edge: sigmoid edge width, m; default 2 % of the nose diameter (sharp enough that a
            peak half a diameter outside the window leaks in by < 1e-8 of its height).
    """
    d0, d1 = default_window(result) if window is None else window
    e = 0.02 * 2.0 * result.nose.radius if edge is None else edge
    return _window_mean(jnp.asarray(result.depth), jnp.asarray(values), d0, d1, e)


@jax.jit
def _window_mean(depth, values, d0, d1, e):
    w = jax.nn.sigmoid((depth - d0) / e) * jax.nn.sigmoid((d1 - depth) / e)
    return jnp.sum(w * values) / jnp.sum(w)


def quasi_steady_force(result, window=None, width: ArrayLike = DEFAULT_FILTER_WIDTH
                       ) -> Float[Array, ""]:
    """Quasi-steady resistance, N: the filtered force averaged over a depth window.

    Args:
        result: a ``Result``.
        window: ``(d0, d1)`` tip depths, m; default :func:`default_window` (one to two
            diameters after full immersion, clipped to the depth the run reached).
        width: Gaussian filter width, s (see :func:`filtered`).
    """
    return window_mean(result, filtered(result, width), window)


def drag_coefficient(result, width: ArrayLike | None = None) -> Float[Array, " n_out"]:
    """Drag coefficient history (the paper's (3.4)): ``Cx(t) = F / (½ ρ0 V(t)² π r(t)²)``.

    ``r(t) = nose.radius_at(depth(t))`` is the radius of the immersed part of the nose (the full
    radius once the nose is in).  Where ``r = 0`` or ``V = 0`` (before impact, at the tip) the
    coefficient is undefined and 0 is returned, with a zero (not NaN) gradient.

    Args:
        result: a ``Result`` (``force`` N, ``velocity`` m/s, ``depth`` m, ``rho0`` kg/m³).
        width: ``None`` uses the raw force; a number (s) uses :func:`filtered` with that width.

    Returns:
        ``Cx``, dimensionless, shape ``(n_out,)``.
    """
    force = jnp.asarray(result.force) if width is None else filtered(result, width)
    r = result.nose.radius_at(jnp.maximum(jnp.asarray(result.depth), 0.0))
    v = jnp.asarray(result.velocity)
    q = 0.5 * jnp.asarray(result.rho0) * v * v * jnp.pi * r * r
    ok = q > 0
    return jnp.where(ok, force / jnp.where(ok, q, 1.0), 0.0)


def quasi_steady_drag_coefficient(result, window=None, width: ArrayLike = DEFAULT_FILTER_WIDTH
                                  ) -> Float[Array, ""]:
    """Drag coefficient of the quasi-steady stage: the depth-window mean (see
    :func:`window_mean`, default window :func:`default_window`) of ``drag_coefficient(result,
    width)`` — Cx of the filtered force, dimensionless."""
    return window_mean(result, drag_coefficient(result, width), window)
