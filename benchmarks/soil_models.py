"""The second soil model (TabulatedSoil, its defaults) beside Grigoryan's sand on the
verification rungs that apply to both: the exact shock, the 1D column and the 2D wide flat
piston.  A study, not a test (the tests assert bounds on the same cases); about a minute on a
2-core CPU.

    .venv/bin/python benchmarks/soil_models.py
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxpen  # noqa: E402
from jaxpen import analytic, column  # noqa: E402


def main():
    T, P = jaxpen.TabulatedSoil(), jaxpen.SandParams()
    for v in (100.0, 276.0, 400.0):
        a, b = analytic.piston_shock(v, T), analytic.piston_shock(v, P)
        print(f"exact shock {v:.0f} m/s: tabulated rho {float(a.density):.2f} kg/m^3, "
              f"sigma {float(a.stress) / 1e6:.2f} MPa; sand {float(b.density):.2f}, "
              f"{float(b.stress) / 1e6:.2f} MPa ({float(a.stress) / float(b.stress) - 1:+.4f})")
    shock = analytic.piston_shock(276.0, T)
    for cells in (50, 100, 200):
        r = column.piston(276.0, T, cells=cells)
        plateau = float(column.plateau_mean(r, 25e-6))
        level = 0.5 * (float(T.rho0) + float(shock.density))
        x_s = float(column.front_position(r.positions[-1], r.density[-1], level))
        t_end = float(r.snapshot_times[-1])
        print(f"1D column, {cells} cells: plateau {plateau / float(shock.stress) - 1:+.2e}, "
              f"shock position {x_s / (float(shock.shock_speed) * t_end) - 1:+.2e}")
    R = 0.004
    for cpr in (4, 6):
        cfg = jaxpen.SimConfig(nose=jaxpen.FlatNose(R), container_radius=R, cells_per_radius=cpr,
                               soil_depth=0.05, headroom=0.004, duration=30e-6,
                               output_interval=1e-6, cfl=0.4,
                               wave_speed=analytic.max_wave_speed(300.0, T))
        for soil in (T, P):
            res = jaxpen.simulate(cfg, soil, 276.0).check(soil)
            stress = np.asarray(res.force) / (np.pi * R**2)
            plateau = stress[np.asarray(res.t) > 10e-6].mean()
            exact = float(analytic.piston_shock(276.0, soil).stress)
            print(f"2D wide piston, {cpr} cells/R, {type(soil).__name__}: plateau "
                  f"{plateau / exact - 1:+.4f} of the exact shock stress")


if __name__ == "__main__":
    main()
