"""The ``jaxpen`` command end to end, and its bad-input handling."""

import csv
import json
import subprocess
import sys

import pytest

from jaxpen.cli import main

FAST = ["--cells-per-radius", "3", "--duration", "30e-6"]


def test_simulate_writes_json(tmp_path, capsys):
    out = tmp_path / "run.json"
    plot = tmp_path / "run.png"
    code = main(["simulate", "--nose", "cone", "--half-angle", "30", "--velocity", "225",
                 "--drive", "free", "--mass", "0.044", "--friction", "0.3", *FAST,
                 "--json", str(out), "--plot", str(plot)])
    assert code == 0
    record = json.loads(out.read_text())
    for key in ("peak_force", "quasi_steady_force", "drag_coefficient"):
        assert isinstance(record[key], float) and record[key] > 0
    assert set(record["analytic"]) == {"drag_coefficient_seed", "drag_coefficient_refined"}
    assert record["unstable"] is False
    assert plot.stat().st_size > 5000
    assert "peak force" in capsys.readouterr().out


def test_simulate_vtk_snapshots(tmp_path):
    import meshio

    code = main(["simulate", "--nose", "flat", "--velocity", "276", *FAST, "--vtk",
                 str(tmp_path / "vtk"), "--snapshots", "2"])
    assert code == 0
    files = sorted((tmp_path / "vtk").glob("*.vtu"))
    assert len(files) == 2 and (tmp_path / "vtk" / "particles.pvd").exists()
    mesh = meshio.read(files[-1])
    assert {"density", "pressure", "velocity"} <= set(mesh.point_data)
    assert mesh.point_data["density"].max() > 1760.0  # the nose compacted the sand


def test_sweep_writes_csv(tmp_path):
    out = tmp_path / "sweep.csv"
    code = main(["sweep", "--nose", "flat", "--velocities", "150,250", *FAST, "--csv", str(out),
                 "--plot", str(tmp_path / "sweep.png")])
    assert code == 0
    rows = list(csv.DictReader(out.open()))  # headers carry their SI units
    assert [float(r["velocity [m/s]"]) for r in rows] == [150.0, 250.0]
    assert float(rows[1]["peak_force [N]"]) > float(rows[0]["peak_force [N]"])
    assert float(rows[0]["quasi_steady_force_3_1 [N]"]) > 0


@pytest.mark.parametrize("argv", [
    ["simulate", "--nose", "sphere"],
    ["sweep", "--velocities", "100,abc"],
    ["simulate", "--velocity", "276", "--cells-per-radius", "0"],
])
def test_bad_input_one_line_exit_2(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exit_:  # the parser's own refusals
        code = exit_.code
    assert code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "error" in lines[0], lines


def test_bad_input_from_the_command_line_exits_2_with_one_line():
    # the entry point as a process: nothing but the one line reaches stderr
    proc = subprocess.run([sys.executable, "-m", "jaxpen.cli", "simulate", "--velocity", "-5"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "error" in lines[0], proc.stderr
