"""`cdvsim reproduce` and `cdvsim bench` end to end on a short horizon."""
from __future__ import annotations

import json
import shutil

import pytest

from cdvsim.master import build, cli, reproduce

needs_controllers = pytest.mark.skipif(
    not all(c in build.FMU_SOURCES for c in ("IBTSMC", "ABTSMC", "IBC")),
    reason="controller FMUs not registered in master/build.py yet")


@needs_controllers
def test_reproduce_short_horizon_in_parallel(tmp_path, capsys):
    out = tmp_path / "results"
    rc = cli.main(["reproduce", "--out", str(out), "--stop-time", "0.3", "--jobs", "2"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert rc == 0, err
    for case, figs in (("case1", range(6, 13)), ("case2", range(13, 20))):
        for n in figs:
            assert len(list(out.glob(f"fig{n:02d}_{case}_*.png"))) == 1, (case, n)
        for c in ("IBTSMC", "ABTSMC", "IBC", "IBTSMC_no_aw"):
            m = json.loads((out / case / c / "metrics.json").read_text())
            assert m["status"] == "ok"
            assert (out / case / c / "results.csv").is_file()
    assert (out / "fig20_tensions.png").is_file()
    report = (out / "report.md").read_text()
    assert "## Case 1" in report and "## Case 2" in report
    # the report's numbers are the runs' metrics.json
    m = json.loads((out / "case1" / "IBTSMC" / "metrics.json").read_text())
    assert format(m["errors"]["z1"]["mean_abs"], ".3g") in report
    assert "cdvsim run" in report and "anti_windup=false" in report
    # the figures were drawn in two forked processes (--jobs 2); drawn here, in this process,
    # Fig. 20 (both cases' runs) has the same bytes
    results = json.loads((out / "summary.json").read_text())
    again = reproduce.tension_figure(tmp_path / "again", results)
    assert [p.name for p in again] == ["fig20_tensions.png"]
    assert again[0].read_bytes() == (out / "fig20_tensions.png").read_bytes()


@needs_controllers
def test_bench_short(tmp_path, capsys):
    """bench on 50 steps (no whole-process runs): the floor, every plain loop, libcosim and
    monolithic measured, the ratios against the floor reported."""
    from cdvsim.master import bench
    rc = cli.main(["bench", "--repeat", "1", "--plain-seconds", "0.05", "--no-whole",
                   "--out", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "| plain IBTSMC / floor |" in cap.out and "| floor |" in cap.out
    b = json.loads((tmp_path / "bench.json").read_text())
    assert b["plain_steps"] == 50
    us = b["us_per_step"]
    for k in ("floor", "plain IBTSMC", "plain ABTSMC", "plain IBC", "plain hydraulic",
              "in process IBTSMC", "monolithic IBTSMC"):
        assert us[k] > 0, k
    # the 2 x budget: what the goal leaves the models after the FMI path, from the medians
    bud = b["budget"]
    assert bud["FMI path"] == pytest.approx(us["plain IBTSMC"] - us["in process IBTSMC"])
    assert bud["models' budget at 2 x the floor"] == pytest.approx(
        2.0 * us["floor"] - bud["FMI path"])
    assert "| models' budget at 2 x the floor |" in cap.out
    # no ordering of the timings is asserted: 50 steps beside another test worker are noise
    # (the CI of 2026-12-15 measured libcosim's floor above libcosim's I-BTSMC); the ratios
    # are what bench reports, computed from the same medians
    assert b["ratios"]["plain IBTSMC / floor"] == pytest.approx(us["plain IBTSMC"] / us["floor"])
    # the scatter within the run: each repeat's own ratio, and each row's range of samples
    s = b["samples_us"]
    assert b["ratio_samples"]["plain IBTSMC / floor"] == pytest.approx(
        [x / y for x, y in zip(s["plain IBTSMC"], s["floor"])])
    assert "| ratio | measured | per repeat | goal |" in cap.out
    # a verdict that the repeats alone would have given both ways says so
    assert bench.spans_goal([1.25, 1.31], 1.3) and not bench.spans_goal([1.31, 1.4], 1.3)
    assert not bench.spans_goal([1.2, 1.29], 1.3) and not bench.spans_goal([], 1.3)
    b2 = dict(b, ratios={"whole IBC / plain IBC": 1.33},
              ratio_samples={"whole IBC / plain IBC": [1.27, 1.33, 1.39]})
    assert "| whole IBC / plain IBC | 1.330 | 1.270-1.390 | <= 1.3 (NOT met), the repeats on both sides |" \
        in bench.table(b2)
    assert f"| floor | {us['floor']:.1f} | {min(s['floor']):.1f}-{max(s['floor']):.1f} |" in cap.out
    if us.get("libcosim floor") is not None:   # libcosimpy installed: its own floor, and ours
        assert us["libcosim floor"] > 0 and us["libcosim IBTSMC"] > 0
        assert b["ratios"]["libcosim IBTSMC / libcosim floor"] == pytest.approx(
            us["libcosim IBTSMC"] / us["libcosim floor"])


@needs_controllers
def test_bench_set_reaches_every_run_of_the_projects_fmus(tmp_path, capsys, monkeypatch):
    """`bench --set`: the start values apply to every kind of run of the project's FMUs (a
    controller parameter out of range fails each of them, by its name), not to the floor; the
    table and bench.json say which; an unknown variable is a one-line usage error."""
    from cdvsim.master import bench
    bad = ["controller.tau_m=-1"]
    fmus, conns, sv = bench.scenario_pair("case1", "IBTSMC", pair=True, sets=bad)
    with pytest.raises(RuntimeError, match="tau_m"):
        bench.plain_loop(fmus, conns, sv, 5)
    names, conns, sv = bench.scenario_pair("case1", "IBTSMC", pair=True, names=True, sets=bad)
    with pytest.raises(RuntimeError, match="tau_m"):
        bench.plain_loop(names, conns, sv, 5, in_process=True)
    with pytest.raises(RuntimeError, match="tau_m"):
        bench.monolithic_run("case1", "IBTSMC", 5, bad)
    with pytest.raises(RuntimeError, match="tau_m"):
        bench.whole_run("case1", "IBTSMC", bad)
    # libcosim ends the whole process on an FMU's failed initialization (an uncaught
    # cosim::error), so its run is stopped at the export, where the start values are read
    from cdvsim.master import export
    seen = {}

    def stop_at_export(prep, out):
        seen.update(prep.bound.start_values["controller"])
        raise RuntimeError("stopped at the export")
    monkeypatch.setattr(export, "export", stop_at_export)
    try:
        import libcosimpy  # noqa: F401
    except ImportError:
        pass
    else:
        with pytest.raises(RuntimeError, match="stopped at the export"):
            bench.libcosim_run("case1", "IBTSMC", 5, bad)
        assert seen["tau_m"] == -1.0
    # a configuration that runs: measured against the untouched floor, and said so
    rc = cli.main(["bench", "--repeat", "1", "--plain-seconds", "0.02", "--no-whole",
                   "--no-libcosim", "--set", "controller.state_estimator=false",
                   "--out", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "the project's FMUs with --set controller.state_estimator=false" in cap.out
    b = json.loads((tmp_path / "bench.json").read_text())
    assert b["sets"] == ["controller.state_estimator=false"] and b["us_per_step"]["floor"] > 0
    assert cli.main(["bench", "--set", "controller.nosuch=1", "--no-whole"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cdvsim bench: error: --set controller.nosuch=1: instance 'controller' "
                   "(IBTSMC) has no variable 'nosuch'"]


def test_reproduce_bad_input(tmp_path, capsys):
    assert cli.main(["reproduce", "--out", str(tmp_path), "--preset", "fast"]) == 2
    assert "unknown preset 'fast'" in capsys.readouterr().err
    assert cli.main(["reproduce", "--out", str(tmp_path), "--jobs", "0"]) == 2
    assert cli.main(["bench", "--repeat", "0"]) == 2


def test_run_phases_tool_runs():
    """docs/tools/run_phases.py (the README's phases of a whole run) on 50 steps: every phase
    measured, and together they are the process's wall."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "docs" / "tools" / "run_phases.py"
    spec = importlib.util.spec_from_file_location("run_phases", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    p = mod.phases("case1", None, 0.05)
    assert p.pop("status") == "ok"
    wall = p.pop("wall")
    assert all(v > 0.0 for v in p.values()), p
    assert sum(p.values()) == pytest.approx(wall)


def test_whole_run_cost_variants_step_the_same_loop():
    """docs/tools/whole_run_cost.py (the README's cost of a whole run's stepping): its three
    variants of the scenario's master give the same u and x1 bit for bit (the tau_s connection
    and the recording change what is read, not what is computed) over the first 0.3 s of
    Case 2 (the transient, saturated), in process and through the FMUs; `full` records the
    scenario's variables, the others nothing."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "docs" / "tools" / "whole_run_cost.py"
    spec = importlib.util.spec_from_file_location("whole_run_cost", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    probe = [("controller", "u"), ("plant", "x1")]
    for in_process in (True, False):
        rows = {v: mod.run_variant("case2", None, v, 0.3, in_process, record=probe).rows
                for v in mod.VARIANTS}
        assert len(rows["full"]) == 301
        assert rows["no-record"] == rows["full"] and rows["bare"] == rows["full"]
    assert len(mod.prepared_for("case1", None, "full", 0.01).bound.record) == 27
    assert mod.prepared_for("case1", None, "no-record", 0.01).bound.record == []
    assert mod.run_variant("case1", "IBC", "bare", 0.01, True).wall_time_s > 0.0
    with pytest.raises(ValueError, match="unknown variant 'none'"):
        mod.prepared_for("case1", None, "none", 0.01)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_native_probe_gives_the_same_bits(tmp_path):
    """docs/tools/native_probe.py (the note's estimate of native code): the models with every
    compiled function in C give the interpreted models' u bit for bit over the first 300 steps
    of Case 1 (the transient: saturation, the shaping, the estimator's start)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "docs" / "tools" / "native_probe.py"
    spec = importlib.util.spec_from_file_location("native_probe", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    py = mod.step_us("python", "IBTSMC", 30, tmp_path, check=300, warmup=300)
    nat = mod.step_us("native", "IBTSMC", 30, tmp_path, check=300, warmup=300)
    assert len(list(tmp_path.glob("*.so"))) >= 4   # chain, prediction, plant RK4, observer
    assert len(py["u"]) == 300 and py["u"] == nat["u"]
    assert py["median_us"] > 0 and nat["median_us"] > 0


def test_steady_breakdown_tool_runs(capsys):
    """docs/tools/steady_breakdown.py (the in-process breakdowns of docs/cases_bench.md) on a
    few steps: every listed part was called (a renamed method would leave a zero or raise),
    the slaves' methods are restored afterwards."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "docs" / "tools" / "steady_breakdown.py"
    spec = importlib.util.spec_from_file_location("steady_breakdown", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.breakdown("IBTSMC", warmup=20, steps=40)
    assert set(out) >= {"step", "compiled chain", "compiled prediction", "compiled plant RK4 step",
                        "compiled chain, in the loop", "compiled prediction, in the loop"}
    assert all(v > 0.0 for v in out.values()), [k for k, v in out.items() if not v > 0.0]
    assert all(getattr(cls, name).__qualname__.endswith(name) for cls, name, _ in mod.METHODS)
    # --budget (the note's 2 x budget): every loop measured, the budget what 2 x the floor
    # leaves after the FMI path
    b = mod.budget("IBTSMC", repeat=1, steps=20)
    assert all(b[k] > 0.0 for k in ("floor", "plain IBTSMC", "in process IBTSMC")), b
    assert b["models' budget at 2 x the floor"] == pytest.approx(
        2.0 * b["floor"] - (b["plain IBTSMC"] - b["in process IBTSMC"]))
    # --interference: the floor's FMU step and the models' step, alone and alternating
    i = mod.interference("IBTSMC", repeat=1, steps=20, warmup=20)
    assert all(i[k] > 0.0 for k in ("floor FMUs alone", "models in process alone",
                                    "the two alternating")), i
    assert i["alternation beyond the sum"] == pytest.approx(
        i["the two alternating"] - i["floor FMUs alone"] - i["models in process alone"])


def test_figure_jobs_run_in_processes_unless_this_is_a_daemon(monkeypatch):
    """plots.draw: with processes > 1 the jobs run in other processes, in order; with 1,
    where no pool can be made, or inside a daemonic process (a pool's worker may not start
    processes), in this one."""
    import os
    from types import SimpleNamespace

    from cdvsim.master import plots
    jobs = [(os.getpid, (), {})] * 3
    pids = plots.draw(jobs, 2)
    assert len(pids) == 3 and os.getpid() not in pids and len(set(pids)) <= 2
    assert plots.draw(jobs, 1) == [os.getpid()] * 3
    # where processes cannot be started (here: no semaphores), in this one too
    def no_pool(*a, **k):
        raise ImportError("This platform lacks a functioning sem_open implementation")
    monkeypatch.setattr(plots.mp, "get_context", lambda *a: SimpleNamespace(Pool=no_pool))
    assert plots.draw(jobs, 2) == [os.getpid()] * 3
    monkeypatch.setattr(plots.mp, "current_process", lambda: SimpleNamespace(daemon=True))
    assert plots.draw(jobs, 2) == [os.getpid()] * 3
