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


def main():
    os.makedirs(OUT, exist_ok=True)
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells, metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
            "language_info": {"name": "python"}})
        path = os.path.join(OUT, f"{name}.ipynb")
        nbformat.write(nb, path)
        print("wrote", os.path.relpath(path))


if __name__ == "__main__":
    main()
