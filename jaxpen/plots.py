"""Matplotlib figures of the model and of solver results (all return a ``Figure``)."""

from __future__ import annotations

import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import soil  # noqa: E402

__all__ = ["loading_diagram", "piston_face_stress"]


def loading_diagram(params: soil.SandParams | None = None, rho_max: float | None = None,
                    unloading_from: tuple[float, ...] | None = None):
    """The source paper's Fig. 1: loading diagram p(rho) of the sand.

    Power law (curve 1), Hugoniot (curve 2), the Bézier junction (dashed) and relief lines
    (curve 3) from the densities ``unloading_from`` (kg/m³; default one line from 2250 kg/m³).
    Axes: density in kg/m³, pressure in MPa.
    """
    params = soil.SandParams() if params is None else params
    rho0, rho1, rho4 = (float(params.rho0), float(params.rho1), float(params.rho4))
    if unloading_from is None:
        unloading_from = (rho_max,) if rho_max is not None else (2250.0,)
    fig, ax = plt.subplots(figsize=(6.0, 4.5))
    r_pow = np.linspace(rho0, rho1, 200)
    r_bez = np.linspace(rho1, rho4, 200)
    r_hug = np.linspace(rho4, max(max(unloading_from), rho4) * 1.03, 200)
    mpa = 1e-6
    ax.plot(r_pow, np.asarray(soil.loading_pressure(jnp.asarray(r_pow), params)) * mpa, "k-",
            label="1: power law  p = M εⁿ")
    ax.plot(r_bez, np.asarray(soil.loading_pressure(jnp.asarray(r_bez), params)) * mpa, "k--",
            label="Bézier junction")
    ax.plot(r_hug, np.asarray(soil.loading_pressure(jnp.asarray(r_hug), params)) * mpa, "k-.",
            label="2: Hugoniot  p = ρ0A²ε/(1−Bε)²")
    for i, rs in enumerate(unloading_from):
        r = np.linspace(rho0, rs, 400)
        p = np.asarray(soil.pressure(jnp.asarray(r), rs, params)) * mpa
        ax.plot(r, p, "C3:", lw=1.6, label="3: relief line (assumed law)" if i == 0 else None)
    return _finish(fig, ax, "density ρ (kg/m³)", "pressure p (MPa)",
                   "Loading diagram of sand (Grigoryan's model)", "upper left")


def piston_face_stress(velocities=(100.0, 276.0, 400.0), params: soil.SandParams | None = None,
                       **column_kwargs):
    """Piston-face stress history of the 1D uniaxial-strain column against the exact shock
    stress (docs/design.md, "Analytic relations"), one curve per piston speed.

    Args:
        velocities: piston speeds, m/s.
        params: soil constants (default sand if ``None``).
        **column_kwargs: passed to :func:`jaxpen.column.piston` (``cells``, ``duration``, ...).

    Returns:
        A ``Figure``: time in µs against compressive face stress in MPa; dashed lines are the
        exact plateau values :func:`jaxpen.analytic.piston_shock`.
    """
    from .reference import analytic, column  # local: keep `import jaxpen.plots` light

    params = soil.SandParams() if params is None else params
    fig, ax = plt.subplots(figsize=(6.0, 4.5))
    for i, u in enumerate(velocities):
        result = column.piston(float(u), params, **column_kwargs)
        exact = float(analytic.piston_shock(float(u), params).stress)
        t_us = np.asarray(result.t) * 1e6
        ax.plot(t_us, np.asarray(result.face_stress) * 1e-6, color=f"C{i}", lw=1.2,
                label=f"U = {u:g} m/s (1D column)")
        ax.axhline(exact * 1e-6, color=f"C{i}", ls="--", lw=1.0,
                   label=f"exact σ = {exact * 1e-6:.1f} MPa")
    return _finish(fig, ax, "time t (µs)", "piston-face stress (MPa, compression > 0)",
                   "Piston driven into sand: face stress vs the exact shock state", "lower right")


def _finish(fig, ax, xlabel, ylabel, title, legend_loc):
    """The house style of every figure: labels, title, a light grid, a small legend."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend_loc, fontsize=8)
    fig.tight_layout()
    return fig
