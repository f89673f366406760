"""What the demo's solver programs cost to compile against what a run of each costs (not a test).

For every test of ``calibrate/data/continuum_twin.csv`` at each ``--resolutions`` value (the
demo's model: APIC on the uniform grid, float32, one program per nose and velocity), the first
call (compilation and a run) and a second (the run alone), one program after the other in one
thread.  XLA reads ``XLA_FLAGS`` once, at its start, so compare settings in separate processes,
one after the other on an otherwise idle machine::

    .venv/bin/python benchmarks/compile_cost.py --resolutions 4,7
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false \\
        .venv/bin/python benchmarks/compile_cost.py --resolutions 4,7

A program worth compiling with more care is one that runs many times: the demo runs each of
its 4 and 7 cells/R programs about 30 times, each 10 cells/R one once.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import calibrate  # noqa: E402
from jaxpen import SandParams  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolutions", default="4,7", help="cells per radius (default 4,7)")
    a = p.parse_args(argv)
    tests = calibrate.load_tests(calibrate.data_path("continuum_twin.csv"))
    params = SandParams()
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    for res in (int(r) for r in a.resolutions.split(",")):
        model = calibrate.MPMModel(resolution=res, dtype="float32")
        programs = model.predictor(tests, model.static_key(tests, params)).programs
        compile_s, run_s = [], []
        for program in programs:
            t0 = time.perf_counter()
            jax.block_until_ready(program(params))
            t1 = time.perf_counter()
            jax.block_until_ready(program(params))
            t2 = time.perf_counter()
            run_s.append(t2 - t1)
            compile_s.append((t1 - t0) - run_s[-1])
        print(f"{res} cells/R, {len(programs)} programs: compiling {sum(compile_s):.1f} s "
              f"({min(compile_s):.1f}-{max(compile_s):.1f} each), a run of each "
              f"{sum(run_s):.1f} s ({min(run_s):.2f}-{max(run_s):.2f} each)", flush=True)


if __name__ == "__main__":
    main()
