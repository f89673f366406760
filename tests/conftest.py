import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is compile-bound (reverse mode through a 30-step run: ~15 s to compile, 0.07 s to
# run), so it compiles with LLVM's cheapest optimisation level: 17 % less suite time, measured
# side by side.  Results are the same (no fast-math either way); performance is measured in
# benchmarks/ at XLA's default level.  Set before JAX starts; subprocesses inherit it.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
