"""`cdvsim run` and `cdvsim reproduce` stopped by a signal keep what they have (the signal is
sent by the process to itself from inside the run, so the moment is deterministic)."""
from __future__ import annotations

import json
import os
import signal

from cdvsim.master import cli, metrics, reproduce, run_cmd
from sweep_helpers import short_scenario


def test_run_interrupted_keeps_partial_results_and_says_interrupted(tmp_path, monkeypatch,
                                                                     capsys):
    def printer(label):
        def show(k, n):
            if k >= n // 4:
                os.kill(os.getpid(), signal.SIGTERM)
        return show
    monkeypatch.setattr(run_cmd, "progress_printer", printer)
    out = tmp_path / "run"
    scen = short_scenario(tmp_path, 0.2)
    rc = cli.main(["run", str(scen), "--controller", "IBC", "--no-plots", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 143, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and "interrupted by SIGTERM at t = " in m["message"]
    cols, t, data = metrics.read_csv(out / "results.csv")
    n = m["steps"] + 1
    assert 0 < len(t) < n / 2 and m["steps_completed"] == len(t) - 1
    assert len(err) == 1 and err[0].startswith("cdvsim run: interrupted by SIGTERM at t = ")
    assert f"partial results in {out}" in err[0] and f"{len(t)} of {n} points" in err[0]


def test_reproduce_interrupted_keeps_the_finished_runs(tmp_path, monkeypatch, capsys):
    finished = reproduce.Progress.finished

    def finish(self, summ, key):
        finished(self, summ, key)
        if len(self.done) == 2:
            os.kill(os.getpid(), signal.SIGINT)
    monkeypatch.setattr(reproduce.Progress, "finished", finish)
    out = tmp_path / "rep"
    rc = cli.main(["reproduce", "--out", str(out), "--stop-time", "0.05", "--jobs", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 130, err
    assert err[-1].startswith("cdvsim reproduce: interrupted by SIGINT: 2 of 8 runs finished")
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary) == ["case1/ABTSMC", "case1/IBTSMC"]
    for key, s in summary.items():
        assert s["status"] == "ok"
        assert (out / key / "results.csv").is_file() and (out / key / "metrics.json").is_file()
    assert not (out / "case1" / "IBC" / "metrics.json").exists()
    assert not (out / "report.md").exists()


def test_reproduce_interrupted_while_drawing_keeps_the_runs(tmp_path, monkeypatch, capsys):
    """A stop while the figure processes draw (--jobs 2: a pool forked from the command) ends
    them, keeps every run and summary.json, says so, and leaves no process behind."""
    import threading

    from cdvsim.master import plots
    run_all, pyplot, me = reproduce.run_all, plots.pyplot, os.getpid()
    # the runs in this process (cheaper), the figures in two
    monkeypatch.setattr(reproduce, "run_all", lambda tasks, jobs, *a, **k: run_all(tasks, 1, *a, **k))
    children = []

    def pyplot_then_stop():
        plt = pyplot()
        if os.getpid() == me and not children:   # the command, just before it forks
            children.append(threading.Timer(0.2, os.kill, (me, signal.SIGTERM)))
            children[0].start()
        return plt
    monkeypatch.setattr(plots, "pyplot", pyplot_then_stop)
    out = tmp_path / "rep"
    rc = cli.main(["reproduce", "--out", str(out), "--stop-time", "0.05", "--jobs", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 143, err
    assert err[-1].startswith("cdvsim reproduce: interrupted by SIGTERM while drawing the "
                              "figures: all 8 runs finished and kept"), err[-1]
    assert "Traceback" not in "\n".join(err)
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary) == 8 and all(s["status"] == "ok" for s in summary.values())
    assert not (out / "report.md").exists()
    assert not (out / "fig20_tensions.png").exists()
    import multiprocessing
    assert not multiprocessing.active_children()
