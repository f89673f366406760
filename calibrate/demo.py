"""`make demo` (for now): the soil model's check numbers and the loading diagram (Fig. 1)."""

import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from jaxpen import SandParams, soil  # noqa: E402
from jaxpen.plots import loading_diagram  # noqa: E402


def main(out_dir: str = "out"):
    params = SandParams()
    (r1, r2, r3, r4), (p1, p2, p3, p4) = soil.bezier_control_points(params)
    c = jnp.sqrt(soil.loading_slope(jnp.array([float(r1), float(r4)]), params))
    print("Grigoryan sand, the source paper's constants (SI units)")
    print(f"  f(rho1 = {float(r1):.0f}) = {float(p1) / 1e6:8.2f} MPa")
    print(f"  f(rho4 = {float(r4):.0f}) = {float(p4) / 1e6:8.2f} MPa")
    print(f"  Bezier r2 = ({float(r2):.1f} kg/m^3, {float(p2) / 1e6:.2f} MPa)")
    print(f"  Bezier r3 = ({float(r3):.1f} kg/m^3, {float(p3) / 1e6:.2f} MPa)")
    print(f"  loading sound speed: {float(c[0]):.1f} m/s at rho1, {float(c[1]):.1f} m/s at rho4")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "loading_diagram.png")
    loading_diagram(params).savefig(path, dpi=120)
    print(f"  wrote {path}")


if __name__ == "__main__":
    main()
