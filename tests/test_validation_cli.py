"""The ``jaxpen`` command refuses every bad input before any compute: one line on stderr naming
the problem and the fix, exit code 2.  Only the last test runs the solver (3 cells per radius,
10 µs), for the units of the JSON output."""

import json
import os

import pytest

from jaxpen.cli import main

SMALL = ["--radius", "0.005", "--cells-per-radius", "3", "--duration", "10e-6"]


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as e:  # argparse errors
        code = e.code
    cap = capsys.readouterr()
    return code, [line for line in cap.err.splitlines() if line.strip()], cap.out


def refused(argv, capsys, *fragments):
    code, err, out = run(argv, capsys)
    assert code == 2, (code, err)
    assert len(err) == 1 and "error" in err[0], err
    for text in fragments:
        assert text in err[0], err[0]
    return err[0], out


@pytest.mark.parametrize("argv, fragments", [
    # the cases
    (["--radius", "5", "--cells-per-radius", "3", "--duration", "20e-6"],
     ["--radius: '5' is outside [0.001, 1] m", "give it in metres"]),
    (["--radius", "0.5", "--cells-per-radius", "3", "--duration", "20e-6"],
     ["0.033 of a cell", "lengthen the duration to >= 0.000151 s"]),
    (["--cells-per-radius", "1"], ["'1' is outside [3, inf)", "2236 kN at 1"]),
    (["--velocity", "1e-6"], ["--velocity: '1e-6' is outside [1, 2000] m/s"]),
    (["--friction", "-0.5"], ["--friction: '-0.5' is outside [0, 2]"]),
    (["--friction", "5"], ["'5' is outside [0, 2]", "Coulomb coefficient"]),
    # what a hostile user tries next
    (["--friction", "inf"], ["'inf' is outside [0, 2]"]),
    (["--velocity", "nan"], ["'nan' is outside"]),
    (["--velocity", "1e308"], ["'1e308' is outside [1, 2000] m/s"]),
    (["--velocity", "fast"], ["expected a number in m/s, got 'fast'"]),
    (["--cells-per-radius", "2.5"], ["expected an integer, got '2.5'"]),
    (["--velocity", "100", "--velocity", "200"], ["--velocity: given twice (100.0, then 200.0)"]),
    (["--radius", "0.01", "--rad", "0.02"], ["--radius: given twice"]),
    (["--half-angle", "30"], ["--half-angle applies to --nose cone only"]),
    (["--nose", "cone", "--half-angle", "1"], ["'1' is outside [5, 85] deg"]),
    (["--mass", "0.1"], ["--mass applies to --drive free only"]),
    (["--drive", "free", "--mass", "1e-6", *SMALL], ["free-flight mass 1e-06 kg is below"]),
    (["--duration", "20.5e-6"], ["not a whole number of 1 µs output intervals; use 2e-05 or"]),
    (["--duration", "0"], ["--duration: '0' is outside (0, inf) s"]),
    (["--filter-width", "50e-6", "--duration", "100e-6"], ["over a quarter of --duration"]),
    (["--snapshots", "3"], ["--snapshots applies with --vtk only"]),
    (["--snapshots", "0"], ["--snapshots: '0' is outside [1, inf)"]),
    (["--nose", "sphere"], ["invalid choice: 'sphere'"]),
])
def test_simulate_refuses(argv, fragments, capsys):
    refused(["simulate", *argv], capsys, *fragments)


def test_too_many_snapshots(tmp_path, capsys):
    refused(["simulate", *SMALL, "--vtk", str(tmp_path / "v"), "--snapshots", "11"], capsys,
            "--snapshots 11 is more than the 10 output samples")


def test_memory_budget_refused_unless_force(capsys):
    err, out = refused(["simulate", "--cells-per-radius", "200"], capsys,
                       "over the 8 GiB memory budget", "or pass --force")
    assert "estimate: 17280000 particles × 22200 steps" in out and "h on a 2-core CPU" in out


def test_output_paths_checked_before_the_run(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    cases = [
        (["--json", str(tmp_path / "missing" / "r.json")], "does not exist; create it"),
        (["--json", str(tmp_path)], "is a folder; give a file name inside it"),
        (["--json", str(tmp_path / "r.txt")], "unsupported file type '.txt'"),
        (["--plot", str(tmp_path / "p.xyz")], "unsupported file type '.xyz'"),
        (["--plot", str(tmp_path / "file" / "p.png")], "is a file, not a folder"),
        (["--vtk", str(tmp_path / "file")], "is a file, not a folder"),
    ]
    if os.path.isdir("/proc"):  # unwritable even for root
        cases.append((["--json", "/proc/r.json"], "cannot write in folder /proc"))
    for argv, text in cases:
        refused(["simulate", *argv], capsys, text)
    assert sorted(os.listdir(tmp_path)) == ["file"]  # nothing was written


@pytest.mark.parametrize("argv, fragments", [
    (["--velocities", "100,100"], ["velocities repeat in '100,100'"]),
    (["--velocities", "100,nan"], ["velocity nan is outside [1, 2000] m/s"]),
    (["--velocities", "100,1e9"], ["velocity 1e+09 is outside"]),
    (["--velocities", ","], ["no velocities in ','"]),
    (["--velocities", "100", "--velocities", "200"], ["--velocities: given twice"]),
    (["--velocities", "2,300", *SMALL], ["at 2 m/s the body moves", "lengthen the duration"]),
    (["--velocities", "100", "--csv", "/nonexistent-dir/s.csv"], ["does not exist"]),
    (["--velocities", "100", "--csv", "s.txt"], ["unsupported file type '.txt'; use one of .csv"]),
])
def test_sweep_refuses(argv, fragments, capsys):
    refused(["sweep", *argv], capsys, *fragments)


def test_sweep_memory_counts_every_velocity(capsys):
    v = ",".join(str(100 + i) for i in range(60))
    refused(["sweep", "--velocities", v, "--cells-per-radius", "40"], capsys, "× 60 runs")


def test_json_has_units_and_flags_a_transient_quasi_steady_value(tmp_path, capsys):
    out = tmp_path / "r.json"
    code, err, stdout = run(["simulate", *SMALL, "--json", str(out)], capsys)
    assert code == 0, err
    assert stdout.startswith("estimate: ")
    assert any("short of the quasi-steady window" in line for line in err)
    record = json.loads(out.read_text())
    units = record["units"]
    assert units["peak_force"] == "N" and units["velocity"] == "m/s"
    assert units["radius"] == "m" and units["drag_coefficient"] == "1"
    assert units["quasi_steady_force_3_1"] == "N"  # the analytic block too
    numeric = [k for k, v in record.items() if isinstance(v, float)]
    assert all(k in units for k in numeric), set(numeric) - set(units)
    assert record["quasi_steady_reached"] is False
