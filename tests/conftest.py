import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is compile-bound (reverse mode through a 30-step run: ~15 s to compile, 0.25 s to
# run), so it compiles cheaply: LLVM's lowest optimisation level (17 % less suite time,
# measured side by side) and XLA's older elemental emitters for CPU fusions instead of its
# MLIR fusion emitters (the MPM gradient test's programs compile in 1.0 / 3.9 / 7.5 s instead of
# 2.0 / 5.3 / 13.7 s for forward / jacfwd / grad, and run no slower at this level).  Results
# agree to round-off (1e-14; no fast-math either way).  And one LLVM module per program, not
# split for parallel code generation: with two pytest workers on two cores there is no idle
# core to split for (the four heaviest test files 12 % faster, measured side by side).
# The few long forward runs compile at level 2 instead (tests/helpers.py, LONG_RUN_OPTIONS:
# at level 0 they run 3-4x slower).  Performance is measured in benchmarks/ with XLA's
# defaults, where the MPM forward is 1.2-1.4x faster with the fusion emitters.  Set before
# JAX starts; subprocesses inherit them.
for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false",
              "--xla_cpu_parallel_codegen_split_count=1"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
