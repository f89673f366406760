"""Calibration input is refused before any fit: file encoding, delimiter, size and ranges named
with the line; repeated or inapplicable options; an unwritable --out; a corrupted, foreign or
mismatched state file named with "run without --resume to start over".  Exit code 2."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import calibrate
from calibrate import DataError, load_tests
from calibrate.cli import main as cli_main
from calibrate.data import MAX_ROWS, Measurement, TestSet
from calibrate.state import StateFileError, StateMismatch
from calibrate.model import Model

HEADER = "nose,half_angle_deg,velocity,quantity,value,uncertainty,source\n"
GOOD = HEADER + "flat,,100,peak_force,41266,1200,syn\nflat,,200,peak_force,111856,3300,syn\n"
RESTART = "run without --resume to start over"


def write(tmp_path, content, name="tests.csv"):
    p = tmp_path / name
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    return str(p)


def problem(path):
    with pytest.raises(DataError) as err:
        load_tests(path)
    return err.value.problems


@pytest.mark.parametrize("content, line, text", [
    (HEADER.replace(",", ";") + "flat;;100;peak_force;41266;1200;syn\n", 1,
     "cells are separated by semicolons (';'), not commas"),
    (HEADER.replace(",", "\t") + "flat\t\t100\tpeak_force\t41266\t1200\tsyn\n", 1,
     "separated by tabs"),
    ("# comment\n150;80000\n", 2, "semicolons"),
    ((HEADER + "flat,,100,peak_force,41266,1200,caf\xe9\n").encode("latin-1"), 2,
     "byte 0xe9 is not UTF-8"),
    (GOOD.encode("utf-16"), 1, "the file is UTF-16 text; save it as UTF-8"),
    (b"PK\x03\x04\x00\x00binary", 1, "a NUL byte: this is not a text CSV"),
    (HEADER + "flat,,1e308,peak_force,41266,1200,syn\n", 2,
     "velocity 1e+308 m/s is outside [1, 2000] m/s"),
    (HEADER + "flat,,0.5,peak_force,41266,1200,syn\n", 2, "velocity 0.5 m/s is outside"),
    (HEADER + "cone,2,200,drag_coefficient,0.5,0.05,syn\n", 2,
     "cone half_angle_deg 2 must lie in [5, 85] degrees"),
    (HEADER.strip() + ",radius\nflat,,200,peak_force,2000,100,syn,0.0005\n", 2,
     "radius 0.0005 m is outside [0.001, 1] m"),
    (HEADER + "flat,,200,peak_force,111856,200000,syn\n", 2, "larger than the value"),
    (HEADER + "flat,,200,peak_force,111856,150%,syn\n", 2, "over 100 % of the value"),
    (HEADER.strip() + ",velocity\nflat,,200,peak_force,111856,5%,syn,300\n", 1,
     "'velocity' appear more than once in the header"),
    (HEADER + "flat;;200;peak_force;111856;5%;syn\n", 2, "cells separated by semicolons, the "
                                                         "header by commas"),
])
def test_bad_files_are_named_with_the_line(tmp_path, content, line, text):
    (ln, msg), = problem(write(tmp_path, content))
    assert ln == line and text in msg, (ln, msg)


def test_row_limit_stops_before_the_fit(tmp_path):
    rows = "".join(f"flat,,{100 + i * 1e-3:.3f},peak_force,41266,1200,syn\n"
                   for i in range(MAX_ROWS + 1))
    (ln, msg), = problem(write(tmp_path, HEADER + rows))
    assert ln == MAX_ROWS + 2 and f"more than {MAX_ROWS} data rows" in msg


def test_oversize_file_is_refused_without_reading_it(tmp_path):
    path = tmp_path / "big.csv"
    with open(path, "wb") as fh:
        fh.truncate(100 * 2**20)  # sparse: 100 MiB that take no disk
    (ln, msg), = problem(str(path))
    assert ln == 0 and "the file has 100 MiB, over the limit of 16 MiB" in msg


# --- the command ------------------------------------------------------------------------------

def run(argv, capsys):
    try:
        code = cli_main(argv)
    except SystemExit as e:
        code = e.code
    return code, [line for line in capsys.readouterr().err.splitlines() if line.strip()]


def refused(argv, capsys, text):
    code, err = run(argv, capsys)
    assert code == 2 and len(err) == 1 and text in err[0], (code, err)
    return err[0]


@pytest.mark.parametrize("extra, text", [
    (["--free", "n,A", "--free", "alpha"], "--free: given twice ('n,A', then 'alpha')"),
    (["--model", "piston", "--model", "analytic"], "--model: given twice"),
    (["--free", "A,A"], "--free: A given more than once"),
    (["--free", ","], "--free is empty"),
    (["--free", "A", "--start", "A=inf"], "--start item 'A=inf' is not NAME=NUMBER"),
    (["--free", "A,B", "--start", "A=600,A=700"], "--start: A given twice"),
    (["--free", "M", "--start", "M=21e9"], "--start: invalid SandParams: the loading curve is "
                                           "not monotone: dp/drho < 0 on 1961–2049 kg/m^3"),
    (["--model", "analytic", "--resolution", "4"], "--resolution applies to --model mpm only"),
    (["--model", "piston", "--max-duration", "1e-4"], "--max-duration applies to --model mpm"),
    (["--optimizer", "lm", "--learning-rate", "0.1"], "--learning-rate applies to --optimizer "
                                                      "adam only"),
    (["--model", "mpm", "--resolution", "2"], "'2' is outside [3, inf)"),
    (["--model", "mpm", "--resolution", "4,3"], "coarse to fine"),
    (["--model", "mpm", "--resolution", "4,2"], "'2' is outside [3, inf)"),
    (["--model", "analytic", "--jacobian", "broyden"], "--jacobian applies to --model mpm"),
    (["--model", "analytic", "--dtype", "float32"], "--dtype applies to --model mpm"),
    (["--model", "analytic", "--extrapolate", "16"], "--extrapolate applies to --model mpm"),
    (["--model", "mpm", "--resolution", "4", "--extrapolate", "16"],
     "--extrapolate needs two resolutions"),
    (["--model", "mpm", "--resolution", "4,7", "--extrapolate", "6"],
     "not finer than the finest resolution 7"),
    (["--model", "mpm", "--resolution", "4,7", "--extrapolate", "-1"], "or inf for the continuum"),
    (["--model", "mpm", "--resolution", "4,7", "--no-extrapolate", "--order", "2"],
     "--order applies to an extrapolated fit only"),
    (["--model", "mpm", "--resolution", "5", "--order", "2"],
     "--order applies to an extrapolated fit only"),
    (["--model", "mpm", "--extrapolate", "16", "--no-extrapolate"], "contradict each other"),
    (["--model", "mpm", "--resolution", "4,7", "--check-resolution", "7"],
     "--check-resolution 7 is not finer than the finest resolution 7"),
    (["--model", "mpm", "--no-extrapolate", "--check-resolution", "10"],
     "--check-resolution applies to an extrapolated fit only"),
    (["--model", "analytic", "--check-resolution", "10"],
     "--check-resolution applies to --model mpm only"),
    (["--model", "analytic", "--no-extrapolate"], "--no-extrapolate applies to --model mpm"),
    (["--model", "piston", "--time-budget", "5"], "--time-budget applies to --model mpm"),
    (["--model", "mpm", "--time-budget", "0"], "'0' is outside (0, inf) min"),
    (["--model", "mpm", "--resolution", "4,6,8", "--max-iter", "1"],
     "--max-iter 1 is fewer than the 2 MPM stages"),
    (["--model", "mpm", "--jacobian", "broyden", "--optimizer", "adam"],
     "--jacobian broyden needs --optimizer lm"),
    (["--max-iter", "-1"], "--max-iter: '-1' is outside [0, 100000]"),
    (["--learning-rate", "nan", "--optimizer", "adam"], "'nan' is outside (0, 10]"),
])
def test_options_refused(tmp_path, capsys, extra, text):
    refused([write(tmp_path, GOOD), "--out", str(tmp_path / "o"), "--no-progress", *extra],
            capsys, text)
    assert not (tmp_path / "o").exists()


def test_out_checked_before_the_fit(tmp_path, capsys):
    data = write(tmp_path, GOOD)
    refused([data, "--out", data], capsys, "is a file, not a folder")
    refused([data, "--out", os.path.join(data, "sub")], capsys, "so the folder cannot be created")
    if os.path.isdir("/proc"):
        refused([data, "--out", "/proc/calib"], capsys, "cannot write in folder /proc")


@pytest.mark.parametrize("content, text", [
    ('{"fingerprint": {"data": "x"}, "u": [0', "is not valid JSON, truncated or corrupted"),
    ("", "is empty"),
    ('{"hello": 1}', "is not a jaxpen-calibrate fit state (no converged, fingerprint"),
    ("[1, 2, 3]", "is not a jaxpen-calibrate fit state"),
    (b"\xff\xfe\x00garbage", "not valid JSON"),
    ('{"fingerprint": {}, "u": [], "iteration": 0, "history": [], "converged": false, '
     '"lam": null, "nu": 2.0}', "belongs to another fit"),
])
def test_resume_with_a_bad_state_file(tmp_path, capsys, content, text):
    out = tmp_path / "o"
    out.mkdir()
    write(out, content, "fit_state.json")
    msg = refused([write(tmp_path, GOOD), "--model", "piston", "--free", "A,B", "--out", str(out),
                   "--resume", "--no-progress"], capsys, text)
    assert "fit_state.json" in msg and RESTART in msg


# --- state files through the Python API (a model that compiles at once) -----------------------

class Linear(Model):
    name = "linear"

    def unsupported(self, m):
        return None

    def _group_predictor(self, config, quantities, velocities):
        v = jnp.asarray(velocities)
        return lambda p: p.A * v


def linear_tests():
    return TestSet(tuple(Measurement("flat", 0.0, 0.01, v, "peak_force", 500.0 * v, 5.0 * v, "syn")
                         for v in (100.0, 200.0, 300.0)))


def test_corrupted_values_and_missing_optimiser_state(tmp_path):
    kw = dict(free=("A",), max_iter=1, progress=False)
    calibrate.fit(linear_tests(), Linear(), state_dir=str(tmp_path / "lm"), **kw)
    state = tmp_path / "lm" / "fit_state.json"
    saved = json.loads(state.read_text())
    saved["u"] = [float("nan")]
    state.write_text(json.dumps(saved))
    with pytest.raises(StateFileError, match=f"has corrupted values .*; {RESTART}"):
        calibrate.fit(linear_tests(), Linear(), state_dir=str(tmp_path / "lm"), resume=True, **kw)
    calibrate.fit(linear_tests(), Linear(), state_dir=str(tmp_path / "ad"), optimizer="adam", **kw)
    os.remove(tmp_path / "ad" / "optax_state.npz")
    with pytest.raises(StateFileError, match=f"optax_state.npz .* missing or corrupted.*{RESTART}"):
        calibrate.fit(linear_tests(), Linear(), state_dir=str(tmp_path / "ad"), optimizer="adam",
                      resume=True, **kw)
    assert issubclass(StateFileError, StateMismatch)  # the command's handler catches both
    # starting over (no --resume) replaces the broken state
    res = calibrate.fit(linear_tests(), Linear(), state_dir=str(tmp_path / "lm"), **kw)
    assert np.isfinite(res.loss)


def test_mpm_fit_over_the_memory_budget_is_refused(tmp_path, capsys):
    rows = HEADER + ("flat,,200,peak_force,111856,3300,syn\n"
                     "flat,,200,quasi_steady_force,60000,3000,syn\n")  # one run
    code, err = run([write(tmp_path, rows), "--model", "mpm", "--resolution", "100",
                     "--dtype", "float64", "--out", str(tmp_path / "o"), "--no-progress"],
                    capsys)
    assert code == 2 and len(err) == 1 and "over the 8 GiB memory budget" in err[0], err
    assert not (tmp_path / "o" / "fit_state.json").exists()


class Reached(Exception):
    """Raised by a stand-in for ``fit_stages``: the command got past its checks."""


@pytest.fixture
def no_fit(monkeypatch):
    """``fit_stages`` replaced by a stand-in that records the chain and runs nothing."""
    import calibrate.stages
    chains = []

    def stand_in(tests, stages, **kw):
        chains.append(list(stages))
        raise Reached
    monkeypatch.setattr(calibrate.stages, "fit_stages", stand_in)
    return chains


def test_mpm_fit_over_the_time_budget_is_refused_before_any_run(tmp_path, capsys, no_fit):
    argv = [write(tmp_path, GOOD), "--model", "mpm", "--resolution", "4,12", "--free", "A",
            "--time-budget", "0.01", "--out", str(tmp_path / "o"), "--no-progress"]
    code, err = run(argv, capsys)
    assert code == 2 and len(err) == 1 and not no_fit, err
    assert "solver runs" in err[0] and "min, over the --time-budget of 0.01 min" in err[0]
    assert "--force" in err[0] and not (tmp_path / "o").exists()
    # the estimate is printed before, and --force lifts the budget (up to the fit, which the
    # stand-in stops)
    with pytest.raises(Reached):
        cli_main(argv + ["--force"])
    out = capsys.readouterr().out
    assert "estimated cost of the MPM stages" in out and "solver runs" in out and "min" in out
    assert len(no_fit) == 1


def test_a_check_resolution_is_counted_and_given_to_the_working_stage(tmp_path, capsys,
                                                                      no_fit):
    argv = [write(tmp_path, GOOD), "--model", "mpm", "--free", "A", "--out",
            str(tmp_path / "o"), "--no-progress"]
    with pytest.raises(Reached):
        cli_main(argv + ["--check-resolution", "0"])  # none
    plain = capsys.readouterr().out
    with pytest.raises(Reached):
        cli_main(argv)  # the default: 10 cells/R, as make demo
    checked = capsys.readouterr().out
    with pytest.raises(Reached):
        cli_main(argv + ["--check-resolution", "12"])
    assert no_fit[0][-1].check_model is None and no_fit[1][-1].check_model.resolution == 10
    assert no_fit[2][-1].check_model.resolution == 12
    with pytest.raises(Reached):  # a finest resolution of 10: no default check run
        cli_main(argv + ["--resolution", "6,10"])
    assert no_fit[3][-1].check_model is None
    capsys.readouterr()

    def runs(out):
        return float(out.split("compilation excluded): ~")[1].split()[0])
    assert "10 cells/R at the answer" in checked and runs(checked) > runs(plain)


def test_mpm_defaults_are_the_demos_chain(tmp_path, capsys, no_fit):
    data = write(tmp_path, GOOD)
    with pytest.raises(Reached):
        cli_main([data, "--model", "mpm", "--free", "A", "--out", str(tmp_path / "o"),
                  "--no-progress"])
    (chain,) = no_fit
    # the surrogate's own 30 iterations, then 4 and 7 cells/R extrapolated to the continuum,
    # float32, from the coarse resolution's differences
    assert [(s.name, s.max_iter, s.jacobian) for s in chain] == [
        ("analytic", 30, "exact"), ("mpm4-7-to-inf", 10, "difference")]
    working = chain[-1]
    assert working.model.target_resolution is None and working.model.order == 2.0
    assert working.check_model.resolution == 10
    assert working.jacobian_model is working.model.coarse
    assert working.model.coarse.config_overrides == {"dtype": "float32"}
    # --max-iter: the MPM iterations in all; an explicit --jacobian applies to every MPM stage
    with pytest.raises(Reached):
        cli_main([data, "--model", "mpm", "--free", "A", "--resolution", "4,6,8",
                  "--no-extrapolate", "--max-iter", "12", "--jacobian", "difference",
                  "--dtype", "float64", "--out", str(tmp_path / "o"), "--no-progress"])
    mpm = no_fit[-1][1:]
    assert [s.name for s in mpm] == ["mpm4", "mpm6", "mpm8"]
    assert sum(s.max_iter for s in mpm) == 12
    assert all(s.jacobian == "difference" and s.jacobian_model is None for s in mpm)
    assert mpm[0].model.config_overrides == {"dtype": "float64"}
