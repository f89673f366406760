"""XLA settings the solver runs faster with, applied when :mod:`jaxpen` is imported.

On the CPU, XLA's experimental reduction fusion turns the small reductions of a time step
(sums over each particle's 3 × 3 stencil, over the particles of a cell) into separate library
calls; with it switched off they fuse into their neighbours, and the reference forward run
(flat nose, 276 m/s, 10 cells per radius) is 1.4–1.7 × faster with identical forces
(``benchmarks/solver_benchmark.py``).  XLA reads ``XLA_FLAGS`` once, when JAX's first backend
starts: import :mod:`jaxpen` before running anything with JAX, or set the flag yourself.
An ``XLA_FLAGS`` that already names the option is left as it is; ``JAXPEN_XLA_DEFAULTS=0``
leaves ``XLA_FLAGS`` untouched altogether.
"""

from __future__ import annotations

import os

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=-reduce",)


def apply_defaults() -> None:
    """Add :data:`CPU_FLAGS` to ``XLA_FLAGS`` unless the user set them or opted out."""
    if os.environ.get("JAXPEN_XLA_DEFAULTS", "1") == "0":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in CPU_FLAGS if f.split("=")[0] not in flags]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()
