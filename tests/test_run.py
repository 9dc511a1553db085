"""`cdvsim run` end to end: files, exit codes, failures that keep their partial results, the
algebraic-loop error, each controller on a short horizon, external reference table."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cdvsim.master import build, cli
from cdvsim.master.metrics import read_csv

REPO = Path(__file__).resolve().parent.parent
CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
needs_controllers = pytest.mark.skipif(
    not all(c in build.FMU_SOURCES for c in CONTROLLERS),
    reason="controller FMUs not registered in master/build.py yet")


def run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.out, cap.err


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_failing_fmu_keeps_partial_results(tmp_path, capsys):
    """A plant whose state overflows at t = 0.1 s: exit 1, the reason with instance, call and
    time, results.csv up to the last good point, metrics.json "failed"."""
    write(tmp_path / "kick.csv", "time,plant.tau\n0,0\n0.1,1e300\n0.5,1e300\n")
    sc = write(tmp_path / "fail.toml", """
[simulation]
stop_time = 0.5
[analysis]
window = [0.0, 0.5]
[components.plant]
fmu = "CableDrivenVehicle"
start = { tau_max = 1e300 }
[[inputs]]
file = "kick.csv"
interpolation = "hold"
""")
    out = tmp_path / "out"
    rc, _, err = run(capsys, "run", sc, "--out", out, "--no-plots")
    assert rc == 1
    assert "plant: fmi2DoStep at t = 0.1 s failed" in err and "non-finite" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "failed" and "fmi2DoStep" in m["message"]
    assert m["steps_completed"] == 100
    cols, t, data = read_csv(out / "results.csv")
    assert t[-1] == pytest.approx(0.1) and len(t) == 101
    assert not list(out.glob(".*part"))


@needs_controllers
@pytest.mark.parametrize("setting,name", [("plant.M=-5", "parameter M"),
                                          ("plant.K11=nan", "parameter K11"),
                                          ("controller.k1=-1", "k1")])
def test_invalid_parameter_fails_the_run_naming_it(tmp_path, capsys, setting, name):
    """The FMU's own reason reaches the message (each instance's log goes to its own
    callback: a plant's reason once arrived in the controller's log)."""
    rc, _, err = run(capsys, "run", REPO / "scenarios" / "case1.toml", "--set", setting,
                     "--out", tmp_path / "o", "--no-plots")
    assert rc in (1, 2) and name in err
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["status"] == "failed"


def test_algebraic_loop_is_bad_input(tmp_path, capsys):
    sc = write(tmp_path / "loop.toml", """
[components.a]
fmu = "CableDrivenVehicle"
[components.b]
fmu = "CableDrivenVehicle"
[[connections]]
from = "a.tau_s"
to = "b.tau"
[[connections]]
from = "b.tau_s"
to = "a.tau"
""")
    rc, _, err = run(capsys, "run", sc, "--out", tmp_path / "o")
    assert rc == 2
    assert "algebraic loop: a.tau_s -> b.tau -> b.tau_s -> a.tau -> a.tau_s" in err
    assert len(err.strip().splitlines()) == 1
    # with Jacobi the same wiring runs (one step of delay on each connection)
    sc.write_text(sc.read_text().replace("[components.a]",
                                         '[simulation]\nstop_time = 0.01\nalgorithm = "jacobi"\n'
                                         "[components.a]"))
    rc, _, err = run(capsys, "run", sc, "--out", tmp_path / "o", "--no-plots")
    assert rc == 0, err


def test_monolithic_runs_the_project_fmus_only(tmp_path, capsys, fmu_dir):
    """--mode monolithic is the master on the FMU slave classes in this process: any topology
    of the project's FMUs (here the hydraulic one, equal to its co-simulation bit for bit),
    but not an FMU file."""
    from cdvsim.master import run_cmd
    prep = run_cmd.shorten(run_cmd.prepare(REPO / "scenarios" / "case1_hydraulic.toml"), 0.2)
    co = run_cmd.execute(prep, "cosim")
    mono = run_cmd.execute(prep, "monolithic")
    assert co.status == mono.status == "ok" and co.rows == mono.rows
    import shutil
    shutil.copy(fmu_dir / "CableDrivenVehicle.fmu", tmp_path / "plant.fmu")
    sc = write(tmp_path / "p.toml", '[components.plant]\nfmu = "plant.fmu"\n')
    rc, _, err = run(capsys, "run", sc, "--mode", "monolithic", "--out", tmp_path / "o")
    assert rc == 2 and "is not one of the project's FMUs" in err


def short(tmp_path: Path, case: str, stop: float, **edits) -> Path:
    text = (REPO / "scenarios" / f"{case}.toml").read_text()
    text = text.replace("stop_time = 20.0", f"stop_time = {stop}")
    text = text.replace("window = [10.0, 20.0]", f"window = [{stop / 2}, {stop}]")
    for a, b in edits.items():
        text = text.replace(a, b)
    p = tmp_path / f"{case}.toml"
    p.write_text(text)
    for csv in (REPO / "scenarios").glob("*.csv"):
        (tmp_path / csv.name).write_text(csv.read_text())
    return p


@needs_controllers
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_each_controller_end_to_end(tmp_path, capsys, controller):
    sc = short(tmp_path, "case1", 0.5)
    out = tmp_path / controller
    args = ["run", sc, "--controller", controller, "--out", out]
    if controller != "IBTSMC":
        args.append("--no-plots")
    rc, stdout, err = run(capsys, *args)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["controller"] == controller and m["preset"] == "tuned"
    assert m["mode"] == "cosim" and m["window"] == [0.25, 0.5]
    assert set(m["errors"]) == {f"z{i}" for i in range(1, 7)} | {"x1_true"}
    for z in m["errors"].values():
        assert set(z) == {"mean_abs", "max_abs", "mse"}
    assert set(m["estimation"]) == {"d2", "d4", "d6"}
    assert m["saturated_time_s"] is not None and m["wall_time_s"] > 0
    cols, t, data = read_csv(out / "results.csv")
    assert len(t) == 501 and t[-1] == pytest.approx(0.5)
    assert {"plant.x1", "controller.u", "controller.z1", "controller.d2_hat"} <= set(cols)
    # the metrics are those of the CSV
    z1 = data[:, cols.index("controller.z1")][t >= 0.25 - 1e-9]
    assert m["errors"]["z1"]["mean_abs"] == pytest.approx(np.mean(np.abs(z1)), rel=1e-6)
    if controller == "IBTSMC":
        for f in ("tracking", "errors", "estimation", "input", "tensions"):
            assert (out / f"{f}.png").stat().st_size > 1000


@needs_controllers
def test_preset_and_set_reach_the_fmu(tmp_path, capsys):
    sc = short(tmp_path, "case1", 0.2)
    out = tmp_path / "p"
    rc, _, err = run(capsys, "run", sc, "--preset", "paper", "--set", "plant.disturbance_scale=0",
                     "--out", out, "--no-plots")
    assert rc in (0, 1), err
    m = json.loads((out / "metrics.json").read_text())
    assert m["preset"] == "paper"
    cols, t, data = read_csv(out / "results.csv")
    assert np.all(data[:, cols.index("plant.d2")] == 0.0)


@needs_controllers
def test_external_reference_table_equals_builtin(tmp_path, capsys):
    """trajectory_case = 0 with the CSV reference gives the numbers of trajectory_case = 1."""
    a = short(tmp_path, "case1", 0.5)
    b = short(tmp_path, "case1_external_reference", 0.5)
    rc, _, err = run(capsys, "run", a, "--out", tmp_path / "a", "--no-plots")
    assert rc == 0, err
    rc, _, err = run(capsys, "run", b, "--out", tmp_path / "b", "--no-plots")
    assert rc == 0, err
    ca, ta, da = read_csv(tmp_path / "a" / "results.csv")
    cb, tb, db = read_csv(tmp_path / "b" / "results.csv")
    assert ca == cb
    assert np.max(np.abs(da[:, ca.index("plant.x1")] - db[:, cb.index("plant.x1")])) < 1e-9


@needs_controllers
@pytest.mark.parametrize("case,horizon", [("case1", 3.0), ("case2", 6.0),
                                          ("case2_realistic", 1.0)])
def test_cosim_equals_monolithic(case, horizon):
    """The FMI path against the same slave classes in this process, over 6 s in Case 2 (its
    first switch, t = 5 s, included) and 3 s in Case 1 (no switch; the transient): the same
    numbers bit for bit (the same Python code on the same floats), so a longer run proves
    nothing more. The realistic suite (plant, Sensors,
    HydraulicWinch, controller; the 10 Hz DVL, latencies, the winch's load observer) over 1 s:
    the tests of its rows run monolithic on these grounds (tests/test_actuator_aware.py)."""
    from cdvsim.master import run_cmd
    prep = run_cmd.shorten(run_cmd.prepare(REPO / "scenarios" / f"{case}.toml"), horizon)
    co = run_cmd.execute(prep, "cosim")
    mono = run_cmd.execute(prep, "monolithic")
    assert co.status == mono.status == "ok", (co.error, mono.error)
    assert co.columns == mono.columns and co.times == mono.times
    assert co.rows == mono.rows
