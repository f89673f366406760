"""Write the notebooks in notebooks/ from the cell sources below (outputs stripped).

The notebooks are real .ipynb files kept in git without outputs; this script is their source of
truth so that a change is reviewed as Python.  Each notebook reads
``JAXPEN_NOTEBOOK_RESOLUTION`` (``smoke`` in CI, ``full`` for the figures in docs/figures/).

    python scripts/build_notebooks.py
"""

import os

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "notebooks")

SETUP = '''\
import os
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import matplotlib
import matplotlib.pyplot as plt
RESOLUTION = os.environ.get("JAXPEN_NOTEBOOK_RESOLUTION", "full")
SMOKE = RESOLUTION == "smoke"
FIGURES = os.path.join(os.path.dirname(os.path.abspath("__file__")), "..", "docs", "figures")
os.makedirs(FIGURES, exist_ok=True)

def save(fig, name):
    """Full-resolution figures go to docs/figures/ (shown in the README); smoke runs write nothing."""
    if not SMOKE:
        fig.savefig(os.path.join(FIGURES, name), dpi=120, bbox_inches="tight")
'''

NOTEBOOKS = {}

NOTEBOOKS["01_soil_model"] = [
    new_markdown_cell("# 01 — The soil model (the paper's Fig. 1)\n\n"
                      "Loading diagram of sand in Grigoryan's model: power law, Bézier junction, "
                      "Hugoniot, and the family of relief lines (the project's two-segment reading "
                      "of the paper's unloading law — an assumption, see the README)."),
    new_code_cell(SETUP),
    new_code_cell('''\
from jaxpen import SandParams, soil
from jaxpen.plots import loading_diagram
params = SandParams()
fig = loading_diagram(params, unloading_from=(1900.0, 2050.0, 2150.0, 2250.0))
save(fig, "fig1_loading_diagram.png")
fig'''),
    new_markdown_cell("Sound speeds on loading and on the relief line from ρ* = 2250 kg/m³:"),
    new_code_cell('''\
rho = jnp.linspace(1765.0, 2300.0, 400)
c_load = jnp.sqrt(soil.loading_slope(rho, params))
rho_u = jnp.linspace(2150.0, 2250.0, 400)
c_unload = soil.sound_speed(rho_u, 2250.0, params)
fig, ax = plt.subplots(figsize=(6, 4))
ax.plot(rho, c_load, label="loading  √f′(ρ)")
ax.plot(rho_u, c_unload, label="relief from ρ* = 2250")
ax.set_xlabel("ρ (kg/m³)"); ax.set_ylabel("sound speed (m/s)"); ax.legend(); ax.grid(alpha=0.3)
save(fig, "soil_sound_speeds.png")
assert float(c_load[-1]) > float(c_load[0])'''),
]


SIM_SETUP = SETUP + """
import jaxpen
from jaxpen import SandParams, analytic, problems, signals
params = SandParams()
# smoke: a few cells per radius and a short window, so CI checks that the notebook runs;
# full: the resolution of the figures in docs/figures/.
CPR = 3 if SMOKE else 8
DURATION = 30e-6 if SMOKE else 150e-6
"""

NOTEBOOKS["02_flat_rod"] = [
    new_markdown_cell("# 02 — Flat-ended rod (the paper's Figs. 2 and 3)\n\n"
                      "Inverse experiment: a container of sand hits the 20 mm rod at 276 m/s. "
                      "Rigid nose, the elastic steel rod (yield 1.8 GPa) and the soft rod "
                      "(0.3 GPa). Then peak and quasi-steady force against velocity with the "
                      "paper's (3.1) and the exact uniaxial piston-shock force."),
    new_code_cell(SIM_SETUP),
    new_code_cell("""\
runs = {}
for label, rod in (("rigid", None), ("steel rod", "steel"), ("0.3 GPa rod", "soft")):
    cfg = problems.inverse_experiment("flat", rod=rod, cells_per_radius=CPR, duration=DURATION)
    runs[label] = jaxpen.simulate(cfg, params, 276.0).check()
fig, ax = plt.subplots(figsize=(7, 4))
for (label, r), c in zip(runs.items(), ("k", "C0", "C3")):
    ax.plot(r.t * 1e6, signals.filtered(r) / 1e3, c, label=f"{label}: contact force")
    if r.rod_force is not None:
        ax.plot(r.t * 1e6, r.rod_force / 1e3, c + "--", lw=1, label=f"{label}: rod gauge")
ax.set_xlabel("t (µs)"); ax.set_ylabel("force (kN)"); ax.grid(alpha=0.3); ax.legend(fontsize=8)
save(fig, "fig2_flat_rod_force.png")
for label, r in runs.items():
    print(f"{label:12s} peak {float(signals.peak_force(r)) / 1e3:7.1f} kN, "
          f"quasi-steady {float(signals.quasi_steady_force(r)) / 1e3:7.1f} kN")"""),
    new_code_cell("""\
velocities = jnp.array([100.0, 200.0, 300.0] if SMOKE else [100.0, 200.0, 300.0, 400.0, 500.0, 600.0])
cfg = problems.inverse_experiment("flat", cells_per_radius=CPR, duration=DURATION,
                                  max_velocity=float(velocities.max()),
                                  soil_depth=0.12 if SMOKE else 0.14)
batch = jax.vmap(lambda v: jaxpen.simulate(cfg, params, v))(velocities)
assert not bool(batch.unstable.any())
peak = jax.vmap(signals.peak_force)(batch)
qs = jax.vmap(signals.quasi_steady_force)(batch)
vv = jnp.linspace(100.0, float(velocities.max()), 50)
fig, ax = plt.subplots(figsize=(7, 4))
ax.plot(velocities, peak / 1e3, "ko-", label="MPM peak")
ax.plot(velocities, qs / 1e3, "ks--", label="MPM quasi-steady")
ax.plot(vv, analytic.quasi_steady_force(vv, "flat", params, radius=0.01) / 1e3, "C0-",
        label="(3.1), Cx = 1")
ax.plot(vv, jax.vmap(lambda v: analytic.piston_shock(v, params).stress)(vv) * np.pi * 1e-4 / 1e3,
        "C3-.", label="piston shock σ·S")
ax.set_xlabel("V (m/s)"); ax.set_ylabel("force (kN)"); ax.grid(alpha=0.3); ax.legend()
save(fig, "fig3_flat_rod_velocity.png")"""),
]

NOTEBOOKS["03_hemisphere"] = [
    new_markdown_cell("# 03 — Hemispherical nose (the paper's Fig. 4)\n\n"
                      "Peak and quasi-steady force against velocity, with the paper's sand, "
                      "with shear-free sand (G = 0, α = 0), and with Coulomb friction 0.3."),
    new_code_cell(SIM_SETUP),
    new_code_cell("""\
velocities = jnp.array([150.0, 300.0] if SMOKE else [150.0, 200.0, 250.0, 300.0, 350.0, 400.0])
cfg = problems.inverse_experiment("hemisphere", cells_per_radius=CPR, duration=DURATION,
                                  max_velocity=float(velocities.max()))
cases = {"paper's sand": (params, 0.0),
         "shear-free (G = 0, α = 0)": (params.replace(G=0.0, alpha=0.0), 0.0),
         "friction 0.3": (params, 0.3)}
table = {}
for label, (q, k) in cases.items():
    batch = jax.vmap(lambda v: jaxpen.simulate(cfg, q, v, k))(velocities)
    assert not bool(batch.unstable.any()), label
    table[label] = (jax.vmap(signals.peak_force)(batch), jax.vmap(signals.quasi_steady_force)(batch))
fig, ax = plt.subplots(figsize=(7, 4))
for (label, (pk, qs)), c in zip(table.items(), ("k", "C0", "C3")):
    ax.plot(velocities, pk / 1e3, c + "o-", label=f"peak, {label}")
    ax.plot(velocities, qs / 1e3, c + "s--", label=f"quasi-steady, {label}")
vv = jnp.linspace(float(velocities.min()), float(velocities.max()), 50)
ax.plot(vv, analytic.quasi_steady_force(vv, "hemisphere", params, radius=0.01) / 1e3, "g-",
        label="(3.1), Cx = 1")
ax.set_xlabel("V (m/s)"); ax.set_ylabel("force (kN)"); ax.grid(alpha=0.3); ax.legend(fontsize=7)
save(fig, "fig4_hemisphere.png")
sand = table["paper's sand"]
for label in ("shear-free (G = 0, α = 0)", "friction 0.3"):
    for q, name in enumerate(("peak", "quasi-steady")):
        ratio = np.asarray(table[label][q] / sand[q])
        print(f"{label} / paper's sand, {name}:", np.round(ratio, 3))"""),
]

NOTEBOOKS["04_cone"] = [
    new_markdown_cell("# 04 — Conical nose (the paper's Figs. 6–9)\n\n"
                      "The 2β = 60° cone (half-angle 30°) at 225 m/s, constant rate and 44 g free "
                      "flight; contact pressure along the generatrix at 2t* for c0 = 200 and "
                      "2000 m/s; Cx against velocity with both analytic methods; 60° and 100° "
                      "cones."),
    new_code_cell(SIM_SETUP),
    new_code_cell("""\
R, beta = 0.01, 30.0
H = R / np.tan(np.radians(beta))          # cone length
t_star = H / 225.0
dur = min(DURATION, 2.2 * t_star) if SMOKE else max(DURATION, 2.2 * t_star)
runs = {}
for c0 in (200.0, 2000.0):
    for label, maker in (("constant", lambda: problems.constant_rate("cone", cells_per_radius=CPR, duration=dur, outputs=jaxpen.Outputs(pressure_bins=16))),
                         ("44 g", lambda: problems.free_flight("cone", 0.044, cells_per_radius=CPR, duration=dur, outputs=jaxpen.Outputs(pressure_bins=16)))):
        runs[(c0, label)] = jaxpen.simulate(maker(), params.replace(c0=c0), 225.0, 0.3).check()
fig, ax = plt.subplots(figsize=(7, 4))
for (c0, label), r in runs.items():
    ax.plot(r.t / t_star, signals.filtered(r) / (0.5 * 1760 * 225.0**2 * np.pi * R**2),
            "-" if c0 == 200 else "--", label=f"{label}, c0 = {c0:g} m/s")
ax.set_xlabel("t / t*"); ax.set_ylabel("F / (½ρ0V²πR²)"); ax.grid(alpha=0.3); ax.legend(fontsize=8)
save(fig, "fig8_cone_force_time.png")"""),
    new_code_cell("""\
r = runs[(200.0, "constant")]
assert r.contact_pressure is not None
if True:
    fig, ax = plt.subplots(figsize=(7, 4))
    for (c0, label), res in runs.items():
        cp = res.contact_pressure
        k = int(np.argmin(np.abs(np.asarray(res.t) - min(2 * t_star, float(res.t[-1])))))
        ax.plot(cp.distance / H, cp.dimensionless()[k],
                "-" if c0 == 200 else "--", label=f"{label}, c0 = {c0:g} m/s")
    ax.set_xlabel("arc length along the generatrix from the vertex / H"); ax.set_ylabel("p / (½ρ0V²)")
    ax.grid(alpha=0.3); ax.legend(fontsize=8)
    save(fig, "fig6_cone_contact_pressure.png")"""),
    new_code_cell("""\
velocities = jnp.array([150.0, 300.0] if SMOKE else [150.0, 200.0, 250.0, 300.0, 350.0, 400.0])
fig, ax = plt.subplots(figsize=(7, 4))
vv = jnp.linspace(100.0, 400.0, 40)
for half_angle, style in ((30.0, "-"), (50.0, "--")):
    L = R / np.tan(np.radians(half_angle))
    # long enough for the slowest run to immerse the nose and travel one diameter more
    dur = DURATION if SMOKE else max(DURATION, 1.1 * (L + 2 * R) / float(velocities.min()))
    cfg = problems.constant_rate("cone", half_angle_deg=half_angle, cells_per_radius=CPR,
                                 duration=dur, max_velocity=float(velocities.max()),
                                 soil_depth=max(0.12, float(velocities.max()) * dur + 4 * R))
    batch = jax.vmap(lambda v: jaxpen.simulate(cfg, params, v, 0.3))(velocities)
    assert not bool(batch.unstable.any())
    cx = jax.vmap(signals.quasi_steady_drag_coefficient)(batch)
    ax.plot(velocities, cx, "ko" + style, label=f"MPM, 2β = {2 * half_angle:g}°")
    for method, c in (("seed", "C0"), ("refined", "C3")):
        ax.plot(vv, analytic.cone_drag_coefficient(vv, half_angle, params, method=method),
                c + style, label=f"{method}, 2β = {2 * half_angle:g}°")
ax.set_xlabel("V (m/s)"); ax.set_ylabel("Cx"); ax.grid(alpha=0.3); ax.legend(fontsize=7)
save(fig, "fig7_9_cone_cx.png")"""),
]

NOTEBOOKS["05_calibration"] = [
    new_markdown_cell("# 05 — Calibration: the twin experiment, and your own data\n\n"
                      "The bundled `twin.csv` is SYNTHETIC (made by `scripts/make_twin_data.py` "
                      "with the paper's constants and noise from a fixed seed) — not "
                      "measurements. The fit starts 30% off the true constants."),
    new_code_cell(SETUP),
    new_code_cell("""\
import calibrate
from jaxpen import SandParams
# the analytic surrogate's own twin: the truth is recoverable up to the noise
tests = calibrate.load_tests(calibrate.data_path("twin_analytic.csv"))
true = SandParams()
free = ("M", "n", "A", "B", "G", "alpha")
start = {k: float(getattr(true, k)) * (1.3 if i % 2 == 0 else 0.7) for i, k in enumerate(free)}
result = calibrate.fit(tests, model="analytic", free=free, start=start, max_iter=10 if SMOKE else 60,
                       progress=False)
for k in free:
    print(f"{k:6s} true {float(getattr(true, k)):12.5g}  start {start[k]:12.5g}  "
          f"fitted {result.params[k]:12.5g} ± {result.stderr[k]:.2g}")"""),
    new_markdown_cell("The same surrogate fitted to the **MPM** twin (`twin.csv`, the solver at 16 cells "
                      "per radius) cannot recover the truth: the paper's analytic relations are not the "
                      "solver (its quasi-steady force is ≈ 1.28 × (3.1) at 10 cells per radius), so the "
                      "fitted constants absorb the model-form difference. Calibrate with `model=\"mpm\"` "
                      "(`calibrate.fit_stages`, `make demo`) to fit the solver itself."),
    new_code_cell("""\
mpm_twin = calibrate.load_tests(calibrate.data_path("twin.csv"))
biased = calibrate.fit(mpm_twin, model="analytic", free=free, start=start, max_iter=5 if SMOKE else 40,
                       progress=False)
for k in free:
    print(f"{k:6s} true {float(getattr(true, k)):12.5g}  fitted to the MPM twin {biased.params[k]:12.5g}")"""),
    new_markdown_cell("To fit your own tests, copy `calibrate/data/template.csv`, fill in one row "
                      "per measured quantity (SI units), then run\n\n"
                      "```\njaxpen-calibrate my_tests.csv --free M,n,A,B,G,alpha --model analytic --out fit/\n"
                      "jaxpen-calibrate my_tests.csv --free M,n,A,B,G,alpha --model mpm --resolution 6 --out fit/\n```"),
]

NOTEBOOKS["06_sensitivity"] = [
    new_markdown_cell("# 06 — Sensitivity: what each test constrains\n\n"
                      "Relative sensitivities θ ∂F/∂θ / F of the peak and quasi-steady forces to "
                      "the six constants, against velocity, from forward-mode differentiation "
                      "through the MPM solver: one run per velocity carries the forces and their "
                      "six tangents together (a `jax.jvp` vmapped over the unit tangents), in "
                      "float64. The full figure is drawn at 6 cells per radius, not the other "
                      "notebooks' 8: its eight runs with six tangents each take about half an "
                      "hour there on a 2-core CPU, over an hour at 8."),
    new_code_cell(SIM_SETUP),
    new_code_cell("""\
import functools
import time
import equinox as eqx
names = ("M", "n", "A", "B", "G", "alpha")
velocities = [150.0, 300.0] if SMOKE else [100.0, 200.0, 300.0, 400.0]
CPR_SENSITIVITY = CPR if SMOKE else 6  # (the cost: see above)
def forces(theta, v, cfg):
    q = eqx.tree_at(lambda p: [getattr(p, k) for k in names], params, list(theta))
    r = jaxpen.simulate(cfg, q, v)
    return jnp.stack([signals.peak_force(r), signals.quasi_steady_force(r)])

@functools.partial(jax.jit, static_argnums=2)  # cfg: static configuration
def value_and_jacobian(theta, v, cfg):
    # the primal is not batched over the tangents, so the forces come with the Jacobian
    F, J = jax.vmap(lambda t: jax.jvp(lambda x: forces(x, v, cfg), (theta,), (t,)),
                    out_axes=(None, 1))(jnp.eye(theta.size, dtype=theta.dtype))
    return F, J

theta0 = jnp.array([float(getattr(params, k)) for k in names])
fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
for nose, style in (("flat", "-"), ("hemisphere", "--")):
    cfg = problems.inverse_experiment(nose, cells_per_radius=CPR_SENSITIVITY,
                                      duration=DURATION, max_velocity=max(velocities))
    rows = []
    for v in velocities:
        t0 = time.perf_counter()
        F, J = value_and_jacobian(theta0, jnp.asarray(v), cfg)
        rows.append(np.asarray(J * theta0[None, :] / F[:, None]))
        print(f"{nose} {v:.0f} m/s: {time.perf_counter() - t0:.0f} s", flush=True)
    rows = np.array(rows)  # (velocity, quantity, constant)
    for q, quantity in enumerate(("peak", "quasi-steady")):
        for v, row in zip(velocities, rows[:, q]):
            print(f"{nose:10s} {quantity:12s} {v:5.0f} m/s  "
                  + "  ".join(f"{k} {x:+.2f}" for k, x in zip(names, row)))
    for i, k in enumerate(names):
        for q, ax in enumerate(axes):
            ax.plot(velocities, rows[:, q, i], style, color=f"C{i}", label=f"{k} ({nose})")
axes[0].set_title("peak force"); axes[1].set_title("quasi-steady force")
for ax in axes:
    ax.set_xlabel("V (m/s)"); ax.grid(alpha=0.3)
axes[0].set_ylabel("θ ∂F/∂θ / F"); axes[1].legend(fontsize=6, ncol=2)
save(fig, "sensitivity.png")"""),
]


def main():
    os.makedirs(OUT, exist_ok=True)
    for name, cells in NOTEBOOKS.items():
        for i, cell in enumerate(cells):
            cell["id"] = f"{name}-{i}"  # stable ids: a rebuild changes only what changed
        nb = new_notebook(cells=cells, metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
            "language_info": {"name": "python"}})
        path = os.path.join(OUT, f"{name}.ipynb")
        nbformat.write(nb, path)
        print("wrote", os.path.relpath(path))


if __name__ == "__main__":
    main()
