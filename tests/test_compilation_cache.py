"""The persistent compilation cache of the calibration commands and their count of compilations
(:mod:`calibrate.compilation`), on a tiny program rather than the solver."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from calibrate.compilation import CompilationCounter, CompilationCounts, enable_cache

# A fresh interpreter each time, as a second `make demo` is: the cache must outlive the process.
# Every program is written (no compile-time floor) since this one compiles in milliseconds.
RUN = """
import json, jax, jax.numpy as jnp
from calibrate.compilation import CompilationCounter, enable_cache
directory = enable_cache(min_compile_time_s=0)
with CompilationCounter(directory) as counter:
    y = jax.jit(lambda x: jnp.sin(x) * 2.0 + x)(jnp.arange(5.0)).block_until_ready()
c = counter.counts()
print(json.dumps({"compilations": c.compilations, "from_cache": c.from_cache,
                  "directory": directory, "line": c.line(), "y": float(y.sum())}))
"""


def run_fresh(cache_dir, cwd):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["JAXPEN_CACHE_DIR"] = str(cache_dir)
    out = subprocess.run([sys.executable, "-c", RUN], env=env, cwd=cwd, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_programs_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = run_fresh(cache, tmp_path)
    assert first["directory"] == str(cache)
    assert first["compilations"] >= 1 and first["from_cache"] == 0, first
    entries = set(os.listdir(cache))
    assert entries, "the first run wrote nothing to the cache"
    second = run_fresh(cache, tmp_path)
    # every program the first run compiled is read back; nothing compiles afresh
    assert second["compilations"] == first["compilations"], (first, second)
    assert second["from_cache"] == second["compilations"], second
    assert second["y"] == first["y"]
    assert set(os.listdir(cache)) == entries
    # the folder as the working directory sees it
    n = second["compilations"]
    assert second["line"] == f"compilations: {n} ({n} from the cache in cache, 0 s saved)"


def test_the_counter_counts_compilations_while_active():
    def f(x):
        return jnp.cos(x) * x  # a function of its own: nothing compiled it before

    g = jax.jit(f)
    x3, x4, x5 = (jnp.ones(n) for n in (3, 4, 5))  # made outside: each a compilation of its own
    with CompilationCounter() as counter:
        g(x3)
        g(x3)  # already compiled: held in memory, not counted
        g(x4)  # another shape, another program
    n = counter.counts().compilations
    assert n == 2, counter.counts()
    assert counter.counts().compile_s > 0
    g(x5)
    assert counter.counts().compilations == n  # stopped: no longer counting
    assert "compilations: 2 (no persistent cache)" in counter.counts().line()


def test_the_cache_is_off_with_an_empty_variable_and_warns_on_an_unusable_folder(
        tmp_path, monkeypatch):
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAXPEN_CACHE_DIR", "")
    assert enable_cache() is None
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.warns(UserWarning, match="compilation cache off: cannot create or write .*a_file/jax"):
        assert enable_cache(str(blocker / "jax")) is None
    assert jax.config.jax_compilation_cache_dir == before  # left as it was


def test_the_line():
    c = CompilationCounts(compilations=14, from_cache=9, compile_s=4.2, saved_s=150.4,
                          directory=os.path.abspath(os.path.join(".cache", "jax")))
    assert c.line() == ("compilations: 14 (9 from the cache in .cache/jax, 150 s saved); 4 s "
                        "compiling the other 5")
    # the solver's programs counted apart, and the wall time where threads compiled together
    c = dataclasses.replace(c, large=3, compile_s=40.0, wall_s=25.0)
    assert c.line() == ("compilations: 14 (3 over 0.5 s; 9 from the cache in .cache/jax, 150 s "
                        "saved); 40 s compiling the other 5, 25 s of wall time")


def test_wall_time_is_the_union_of_the_compilations_spans():
    from calibrate.compilation import _union_length
    assert _union_length([]) == 0.0
    assert _union_length([(0.0, 2.0), (1.0, 3.0), (5.0, 6.0)]) == 4.0
    assert _union_length([(0.0, 1.0), (0.2, 0.5)]) == 1.0


def test_the_commands_take_no_cache():
    from calibrate.cli import parse_args

    assert parse_args(["data.csv", "--no-cache"]).no_cache
    assert not parse_args(["data.csv"]).no_cache
