"""calibrate.load_tests: the CSV format, the two-column export, and every bad-file case
reported at once with its line number; the CLI's exit status 2 on bad input."""

import json
import os

import numpy as np
import pytest

import calibrate
from calibrate import DataError, load_tests
from calibrate.cli import main as cli_main

HEADER = "nose,half_angle_deg,velocity,quantity,value,uncertainty,source\n"


def write(tmp_path, text, name="tests.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_bundled_analytic_twin_loads_and_says_it_is_synthetic():
    # (the MPM twin, twin.csv, the demo's nine tests at 16 cells/R: tests/test_stages.py)
    twin = load_tests(calibrate.data_path("twin_analytic.csv"))
    assert len(twin) >= 40
    assert all(m.source.startswith("synthetic") for m in twin)
    assert {m.nose for m in twin} == {"flat", "hemisphere", "cone"}
    assert {m.half_angle_deg for m in twin if m.nose == "cone"} == {30.0, 50.0}
    assert min(m.velocity for m in twin) == 100 and max(m.velocity for m in twin) == 400


def test_bundled_template_loads():
    template = load_tests(calibrate.data_path("template.csv"))
    assert len(template) == 1 and "measured" in template.rows[0].source


def test_a_good_file_with_percent_uncertainty_and_comments(tmp_path):
    path = write(tmp_path, "# a comment\n" + HEADER +
                 "flat,,276,peak_force,180000,10%,lab\n"
                 "cone,30,200,drag_coefficient,0.9,0.05,lab\n")
    t = load_tests(path)
    assert [m.line for m in t] == [3, 4]
    assert t.rows[0].uncertainty == pytest.approx(18000.0)
    assert t.rows[1].nose == "cone" and t.rows[1].half_angle_deg == 30.0
    assert t.rows[0].radius == 0.01


def test_every_problem_is_reported_once_with_its_line(tmp_path):
    path = write(tmp_path, HEADER +
                 "flat,,276,peak_force,180000,9000,lab\n"            # 2 ok
                 "ogive,,276,peak_force,180000,9000,lab\n"           # 3 unknown nose
                 "flat,,276,quasi_steady_force,lots,9000,lab\n"      # 4 non-numeric
                 "flat,,-200,peak_force,180000,9000,lab\n"           # 5 negative velocity
                 "flat,,276,quasi_steady_force,46,2,lab\n"           # 6 kN, not N
                 "flat,,276,peak_force,180000,9000,lab\n"            # 7 duplicate of 2
                 "cone,,276,peak_force,60000,3000,lab\n"             # 8 cone without angle
                 "flat,,276,peak_flow,1,1,lab\n"                     # 9 unknown quantity
                 "hemisphere,,276,peak_force,100000,0,\n")           # 10 zero unc, no source
    with pytest.raises(DataError) as err:
        load_tests(path)
    by_line = {}
    for ln, msg in err.value.problems:
        by_line.setdefault(ln, []).append(msg)
    assert sorted(by_line) == [3, 4, 5, 6, 7, 8, 9, 10]
    assert "unknown nose 'ogive'" in by_line[3][0]
    assert "not a finite number" in by_line[4][0]
    assert "must be > 0" in by_line[5][0]
    assert "looks like it is in kN" in by_line[6][0]
    assert "duplicate of line 2" in by_line[7][0]
    assert "half_angle_deg is empty" in by_line[8][0]
    assert "unknown quantity" in by_line[9][0]
    assert len(by_line[10]) == 2  # both the uncertainty and the source
    text = str(err.value)
    assert text.count("\n") == len(err.value.problems) and "nothing was fitted" in text


def test_missing_columns_are_named(tmp_path):
    path = write(tmp_path, "nose,velocity,quantity,value\nflat,276,peak_force,180000\n")
    with pytest.raises(DataError) as err:
        load_tests(path)
    (ln, msg), = err.value.problems
    assert ln == 1 and "uncertainty" in msg and "source" in msg


def test_two_column_export_with_metadata(tmp_path):
    path = write(tmp_path, "150,80000\n250,150000\n400,300000\n", "fig9.csv")
    with pytest.raises(DataError) as err:
        load_tests(path)
    assert "two-column" in str(err.value)
    t = load_tests(path, nose="cone", half_angle_deg=30, quantity="peak_force",
                   uncertainty="10%", source="digitised, Fig. 9")
    assert len(t) == 3 and t.rows[2].uncertainty == pytest.approx(30000.0)
    assert [m.line for m in t] == [1, 2, 3]
    # a header 'velocity,value' works too, and metadata may not contradict a column
    path2 = write(tmp_path, "velocity,value\n150,80000\n", "fig9b.csv")
    assert len(load_tests(path2, nose="flat", quantity="peak_force", uncertainty=5000,
                          source="fig")) == 1
    with pytest.raises(DataError):
        load_tests(write(tmp_path, HEADER + "flat,,276,peak_force,180000,9000,lab\n", "c.csv"),
                   nose="cone")


def test_cli_bad_file_prints_one_line_per_problem_and_exits_2(tmp_path, capsys):
    path = write(tmp_path, HEADER + "ogive,,276,peak_force,180000,9000,lab\n"
                 "flat,,276,quasi_steady_force,46,2,lab\n")
    code = cli_main([path, "--model", "piston", "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 2 and ":2:" in err[0] and ":3:" in err[1]
    assert not os.path.exists(tmp_path / "o" / "result.json")
    assert cli_main([path, "--free", "M,zeta", "--out", str(tmp_path / "o")]) == 2
    assert cli_main([str(tmp_path / "nope.csv")]) == 2


def test_cli_fits_and_writes_the_results(tmp_path, capsys):
    import numpy as np
    v = np.array([100.0, 200.0, 300.0, 400.0])
    # flat-nose peaks of the paper's sand (piston_shock stress × area), rounded
    peaks = [41266.19, 111856.4, 205885.7, 326254.7]
    path = write(tmp_path, HEADER + "".join(
        f"flat,,{a:g},peak_force,{f},{0.03 * f:.2f},synthetic\n" for a, f in zip(v, peaks)))
    out = tmp_path / "out"
    code = cli_main([path, "--model", "piston", "--free", "A,B", "--start", "A=600,B=2",
                     "--out", str(out), "--max-iter", "20", "--no-progress"])
    assert code == 0
    res = json.loads((out / "result.json").read_text())
    for key in ("params", "stderr", "correlation", "residuals", "identifiability", "start",
                "units"):
        assert key in res
    assert res["units"]["params"] == {"A": "m/s", "B": "1"}
    assert res["units"]["peak_force"] == "N"
    assert res["params"]["A"] == pytest.approx(500.0, rel=1e-6)
    assert res["params"]["B"] == pytest.approx(2.4, rel=1e-6)
    assert (out / "summary.md").exists() and (out / "fit_flat.png").exists()
    # resuming a converged fit changes nothing; resuming another fit is refused (exit 2)
    assert cli_main([path, "--model", "piston", "--free", "A,B", "--start", "A=600,B=2",
                     "--out", str(out), "--resume", "--no-progress", "--no-plots"]) == 0
    again = json.loads((out / "result.json").read_text())
    assert again["params"] == res["params"]
    assert cli_main([path, "--model", "piston", "--free", "A", "--out", str(out), "--resume",
                     "--no-progress"]) == 2


def test_the_continuum_twin_is_its_runs_extrapolated():
    """continuum_twin.csv against continuum_twin_runs.csv: each value is its row's limit with
    the stated noise, recomputed from the three resolutions' forces, and its uncertainty the
    noise and the grid convergence index in quadrature."""
    import csv
    from jaxpen.convergence import continuum_limit
    tests = calibrate.load_tests(calibrate.data_path("continuum_twin.csv"))
    twin = calibrate.load_tests(calibrate.data_path("twin.csv"))
    assert [m.label() for m in tests] == [m.label() for m in twin]  # the same tests
    with open(calibrate.data_path("continuum_twin_runs.csv")) as fh:
        runs = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    cells = [int(k.split("_")[1]) for k in runs[0] if k.startswith("cells_")]
    assert cells == [8, 12, 16]
    noise = []
    for m, row in zip(tests, runs):
        assert (row["nose"], float(row["velocity"]), row["quantity"]) == (
            m.nose, m.velocity, m.quantity)
        limit, order, observed, gci = continuum_limit(
            [float(row[f"cells_{c}"]) for c in cells], cells)
        assert limit == pytest.approx(float(row["limit"]), rel=1e-6)
        assert gci == pytest.approx(float(row["gci"]), rel=1e-5)  # six digits kept
        assert observed == (row["order_kind"] == "observed")
        # (the data file keeps four digits of an uncertainty)
        assert m.uncertainty == pytest.approx(np.hypot(0.04 * m.value, gci), rel=1e-3)
        noise.append(m.value / limit - 1.0)
    # 4 % noise: 18 draws within 4 standard deviations, their spread about 4 %
    assert np.max(np.abs(noise)) < 0.16 and 0.02 < np.std(noise) < 0.06
