"""Predictions made of independent compiled programs, run side by side.

An MPM model's prediction is one solver run per test (or per batch of velocities).  Compiled as
one XLA program they run one after the other, and the program is compiled again for every new
set of rows (the blind fit's subset, a check at another resolution).  A
:class:`ParallelPrediction` keeps them as separate programs instead: each is compiled once per
process (and per machine with JAX's persistent cache) and shared by every prediction that runs
it, and with concrete constants they run in a pool of threads, since XLA's CPU runtime keeps a
run of the solver on about one core (two runs side by side on 2 cores: 1.9 x the throughput,
``benchmarks/calibration_cost.py --workers 1,2``).  Traced constants (``jit``, ``jacfwd``) run
them in order, traced like any function.

The pool's size is :func:`workers`: ``$JAXPEN_WORKERS``, else the cores this process may use.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import jax

from jaxpen._util import is_traced

__all__ = ["WORKERS_ENV", "ParallelPrediction", "join", "run_programs", "workers"]

#: the environment variable that sets how many runs go side by side (1: one after the other)
WORKERS_ENV = "JAXPEN_WORKERS"

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOL_LOCK = threading.Lock()


def workers() -> int:
    """Runs executed side by side: ``$JAXPEN_WORKERS``, else the cores this process may use.

    Raises:
        ValueError: ``$JAXPEN_WORKERS`` is not a whole number ≥ 1.
    """
    text = os.environ.get(WORKERS_ENV, "").strip()
    if not text:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # (not on Linux)
            return max(1, os.cpu_count() or 1)
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{WORKERS_ENV}={text!r}: give a whole number of runs side by side, "
                         "at least 1 (1: one after the other)")
    return n


def _pool(n: int) -> ThreadPoolExecutor:
    with _POOL_LOCK:
        if n not in _POOLS:
            _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="jaxpen-run")
        return _POOLS[n]


def run_programs(programs: Sequence[Callable], params, costs: Sequence[float] | None = None,
                 n_workers: int | None = None) -> list:
    """``[program(params) for program in programs]``, side by side where ``params`` are
    concrete: the costliest first (``costs``, any unit), each waited for in its own thread, so
    that the pool stays busy to the end.  With traced ``params``, or one worker, in order."""
    n = workers() if n_workers is None else int(n_workers)
    if n <= 1 or len(programs) <= 1 or is_traced(params):
        return [p(params) for p in programs]
    order = sorted(range(len(programs)), key=lambda i: -(costs[i] if costs else 0.0))
    pool = _pool(min(n, len(programs)))
    futures = {i: pool.submit(lambda p=programs[i]: jax.block_until_ready(p(params)))
               for i in order}
    return [futures[i].result() for i in range(len(programs))]


@dataclasses.dataclass(frozen=True, eq=False)
class ParallelPrediction:
    """``predict(params) -> values``: ``assemble([program(params) for program in programs])``,
    the programs run by :func:`run_programs`.

    Attributes:
        programs: independent jitted functions of the constants.
        costs: each program's relative cost (for the order they start in).
        assemble: their outputs, in order → the prediction (shape ``(n_rows,)``).
    """

    programs: tuple[Callable, ...]
    costs: tuple[float, ...]
    assemble: Callable[[Sequence[jax.Array]], jax.Array]

    def __call__(self, params) -> jax.Array:
        return self.assemble(run_programs(self.programs, params, self.costs))


def join(parts: Sequence[ParallelPrediction],
         combine: Callable[[Sequence[jax.Array]], jax.Array]) -> ParallelPrediction:
    """One :class:`ParallelPrediction` running every program of ``parts`` in one pool:
    ``combine([part(params) for part in parts])``."""
    sizes = [len(p.programs) for p in parts]
    starts = [sum(sizes[:i]) for i in range(len(parts))]

    def assemble(outputs):
        return combine([p.assemble(outputs[s:s + k]) for p, s, k in zip(parts, starts, sizes)])

    return ParallelPrediction(sum((p.programs for p in parts), ()),
                              sum((p.costs for p in parts), ()), assemble)
