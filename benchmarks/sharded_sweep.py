"""Sharded velocity sweep: ``jaxpen.sharded_vmap`` over all devices against a plain ``vmap``.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/sharded_sweep.py
    python benchmarks/sharded_sweep.py --cells-per-radius 10 --velocities 8   # on GPUs

Prints the device count, compile and median run times (several repeats) of both, their ratio,
the throughput in particle-steps per second, and the largest difference of the peak forces.
"""

import argparse
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxpen  # noqa: E402
from jaxpen import problems, signals  # noqa: E402
from jaxpen.config import layout  # noqa: E402


def timed(fn, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return out, first, statistics.median(runs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells-per-radius", type=int, default=6)
    ap.add_argument("--duration", type=float, default=60e-6)
    ap.add_argument("--velocities", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = problems.inverse_experiment("flat", cells_per_radius=args.cells_per_radius,
                                      duration=args.duration)
    v = jnp.linspace(150.0, 290.0, args.velocities)

    def peak(vel):
        return signals.peak_force(jaxpen.simulate(cfg, velocity=vel))

    plain = jax.jit(jax.vmap(peak))
    sharded = jaxpen.sharded_vmap(peak)
    ref, c_plain, t_plain = timed(lambda: plain(v), args.repeats)
    out, c_sharded, t_sharded = timed(lambda: sharded(v), args.repeats)
    lay = layout(cfg)
    particle_steps = len(lay.particles) * lay.n_out * lay.steps_per_output * args.velocities
    print(f"devices: {len(jax.devices())} ({jax.devices()[0].platform})")
    print(f"{args.velocities} velocities, {len(lay.particles)} particles, "
          f"{lay.n_out * lay.steps_per_output} steps each")
    print(f"vmap:         first call {c_plain:7.2f} s, median {t_plain:7.2f} s, "
          f"{particle_steps / t_plain / 1e6:6.2f} M particle-steps/s")
    print(f"sharded_vmap: first call {c_sharded:7.2f} s, median {t_sharded:7.2f} s, "
          f"{particle_steps / t_sharded / 1e6:6.2f} M particle-steps/s")
    print(f"speed-up sharded / vmap: {t_plain / t_sharded:.2f}x")
    print(f"max |peak difference|: {float(np.max(np.abs(np.asarray(out) - np.asarray(ref)))):.3e} N")


if __name__ == "__main__":
    main()
