"""The run store: a program's result at the same constants is read back, not run again."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate import runstore
from jaxpen import SandParams


class Counting:
    """A stand-in for a solver program: counts its runs."""

    def __init__(self):
        self.calls = 0

    def __call__(self, params):
        self.calls += 1
        return jnp.stack([params.n * 2.0, params.alpha])[None, :]


@pytest.fixture
def store(tmp_path):
    runstore.enable_store(str(tmp_path / "runs"))
    yield runstore.active_store()
    runstore.disable_store()


def test_a_repeated_run_is_read_back(store):
    program = Counting()
    run = runstore.stored(program, "demo-program")
    first = run(SandParams())
    again = runstore.stored(program, "demo-program")(SandParams())  # another process's
    assert program.calls == 1 and (store.written, store.read) == (1, 1)
    np.testing.assert_array_equal(np.asarray(first), np.asarray(again))
    assert "1 run, 1 read from the store" in store.line()


def test_another_point_or_program_runs(store):
    program = Counting()
    run = runstore.stored(program, "demo-program")
    run(SandParams())
    n = float(SandParams().n)
    run(SandParams(n=np.nextafter(n, 2.0 * n)))  # one ulp away: another point
    runstore.stored(program, "another-program")(SandParams())
    assert program.calls == 3 and store.read == 0


def test_traced_constants_and_no_store_run_the_program(store):
    program = Counting()
    run = runstore.stored(program, "demo-program")
    traced = jax.jit(run)(SandParams())  # (traced once: the program, not the store)
    assert program.calls == 1 and store.written == 0
    np.testing.assert_array_equal(np.asarray(traced), np.asarray(program(SandParams())))
    runstore.disable_store()
    run(SandParams())
    run(SandParams())
    assert program.calls == 4 and store.written == 0


def test_identity_without_memory_addresses():
    with pytest.raises(ValueError, match="memory address"):
        runstore.stored(Counting(), repr(object()))


def test_the_models_programs_are_named_by_value():
    """An MPM model's programs name their configuration completely and without addresses
    (building them compiles nothing)."""
    import calibrate
    tests = calibrate.load_tests(calibrate.data_path("continuum_twin.csv"))
    model = calibrate.MPMModel(resolution=4, dtype="float32")
    programs = model.predictor(tests, model.static_key(tests, SandParams())).programs
    names = [p.identity for p in programs]
    assert len(set(names)) == len(names) == 9
    assert all("SimConfig(" in n and "float32" in n for n in names)


def test_off_by_default_and_switched_by_the_environment(monkeypatch, tmp_path):
    assert runstore.active_store() is None  # a library call keeps nothing
    monkeypatch.setenv(runstore.STORE_ENV, "")
    assert runstore.enable_store() is None and runstore.active_store() is None
    monkeypatch.setenv(runstore.STORE_ENV, str(tmp_path / "mine"))
    assert runstore.enable_store() == str(tmp_path / "mine")
    runstore.disable_store()


RUN = """
import json, jax.numpy as jnp
from calibrate import runstore
from jaxpen import SandParams
calls = []
def program(params):
    calls.append(1)
    return jnp.stack([params.n, params.A])
runstore.enable_store()
value = runstore.stored(program, "fresh-process")(SandParams())
print(json.dumps({"calls": len(calls), "value": [float(v) for v in value],
                  "line": runstore.active_store().line()}))
"""


def test_a_second_process_reads_the_first_ones_runs(tmp_path):
    """The key holds nothing of the process (a second `make demo` is a fresh interpreter)."""
    import json
    import os
    import subprocess
    import sys
    env = {**os.environ, runstore.STORE_ENV: str(tmp_path / "runs")}
    out = [json.loads(subprocess.run([sys.executable, "-c", RUN], env=env, cwd=tmp_path,
                                     capture_output=True, text=True, timeout=120,
                                     check=True).stdout.strip().splitlines()[-1])
           for _ in range(2)]
    assert [o["calls"] for o in out] == [1, 0] and out[0]["value"] == out[1]["value"]
    assert out[1]["line"] == "solver runs: 0 run, 1 read from the store in runs"
