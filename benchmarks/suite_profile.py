"""What the test suite's time is made of, test by test (not a test).

Runs ``make test``'s command (``pytest -q -n 2 --dist loadfile``) with this module as a pytest
plugin, which adds up JAX's own compile-time events (:mod:`jax.monitoring`) while each test
runs: tracing to a jaxpr, lowering to MLIR, XLA's backend compilation, and the rest (running
the programs, Python, the tests' subprocesses).  Then it prints the sums over the suite, in
worker-seconds, and the tests that take longest, with their parts::

    .venv/bin/python benchmarks/suite_profile.py              # the whole suite (about 5 minutes)
    .venv/bin/python benchmarks/suite_profile.py --top 20 -- tests/test_mpm.py

Arguments after ``--`` go to pytest.  The sums count each worker's time, so with two workers
they are about twice the suite's wall time.  A compilation cached on disk still counts as a
backend compilation (the suite keeps no such cache).
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import subprocess
import sys
import tempfile
import time

import pytest

OUT_ENV = "JAXPEN_SUITE_PROFILE_DIR"
#: the events of :mod:`jax.monitoring` this profile adds up, and their columns
PHASES = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}

_seconds = collections.Counter()
_rows: list[dict] = []
_listening = False


def _on_duration(name, secs, **_):
    if name in PHASES:
        _seconds[PHASES[name]] += secs


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    global _listening
    if not _listening:  # (imported here: the suite's conftest sets XLA's flags first)
        import jax
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        _listening = True
    _seconds.clear()
    start = time.perf_counter()
    yield
    wall = time.perf_counter() - start
    row = {"test": item.nodeid, "wall": wall, **{p: _seconds[p] for p in PHASES.values()}}
    row["rest"] = wall - sum(row[p] for p in PHASES.values())
    _rows.append(row)


def pytest_unconfigure(config):
    folder = os.environ.get(OUT_ENV)
    if folder and _rows:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(os.path.join(folder, f"{worker}.json"), "w") as fh:
            json.dump(_rows, fh)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=15, help="tests listed (default 15)")
    parser.add_argument("--workers", type=int, default=2, help="pytest workers (default 2)")
    parser.add_argument("pytest_args", nargs="*", help="after --: pytest's own arguments")
    a = parser.parse_args(argv)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as folder:
        env = dict(os.environ, MPLBACKEND="Agg", **{OUT_ENV: folder})
        env["PYTHONPATH"] = os.pathsep.join(
            [os.path.dirname(os.path.abspath(__file__))] + env.get("PYTHONPATH", "").split(
                os.pathsep)).rstrip(os.pathsep)
        command = [sys.executable, "-m", "pytest", "-q", "-p", "suite_profile",
                   "-n", str(a.workers), "--dist", "loadfile", *a.pytest_args]
        start = time.perf_counter()
        code = subprocess.run(command, cwd=root, env=env).returncode
        wall = time.perf_counter() - start
        rows = [row for path in sorted(glob.glob(os.path.join(folder, "*.json")))
                for row in json.load(open(path))]
    if not rows:
        sys.exit(f"no test ran (pytest exit code {code})")
    columns = ("wall", *PHASES.values(), "rest")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{len(rows)} tests, {wall:.0f} s of wall time with {a.workers} workers "
          f"(pytest exit code {code}; load average {load:.2f} at the end); worker-seconds:")
    print("  " + "  ".join(f"{c} {sum(r[c] for r in rows):.0f}" for c in columns))
    print(f"\nthe {a.top} longest tests (s):")
    print("  " + "".join(f"{c:>8}" for c in columns) + "  test")
    for r in sorted(rows, key=lambda r: -r["wall"])[:a.top]:
        print("  " + "".join(f"{r[c]:8.1f}" for c in columns) + "  " + r["test"])
    return code


if __name__ == "__main__":
    sys.exit(main())
