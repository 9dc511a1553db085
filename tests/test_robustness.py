"""`cdvsim robustness` on a tiny horizon: every study runs through Dask, the files appear, the
table is aggregated as documented, an interrupted study resumes to the same bytes."""
from __future__ import annotations

import json
import math

import pytest

from cdvsim.master import cli, robustness


def _run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("robustness")
    rc = cli.main(["robustness", "--controller", "IBTSMC", "--stop-time", "0.02", "--samples",
                   "2", "--workers", "2", "--out", str(out)])
    assert rc == 0
    return out


def test_every_study_runs_and_the_report_is_written(study):
    plan = robustness.prepare(["IBTSMC"], 2, 0, 0.02)
    rows = (study / "robustness.csv").read_text().splitlines()
    assert len(rows) - 1 == robustness.total_tasks(plan)
    for f in ("robustness.md", "table.json", "timing.json", "robustness_noise_curve.png",
              "robustness_mismatch.png"):
        assert (study / f).stat().st_size > 0, f
    table = json.loads((study / "table.json").read_text())
    for row in robustness.ROWS:
        for case in (1, 2):
            assert f"{row}/case{case}/IBTSMC" in table["cells"]
    md = (study / "robustness.md").read_text()
    assert "## Ablation" in md and "without disturbance observers" in md


def test_an_interrupted_study_resumes_to_the_same_summary(study, tmp_path, capsys):
    import shutil
    part = tmp_path / "part"
    shutil.copytree(study, part)
    (part / "robustness.csv").unlink()
    lines = (part / "robustness.partial.csv").read_text().splitlines(keepends=True)
    # as a Ctrl-C leaves it: some rows, the last one torn
    (part / "robustness.partial.csv").write_text("".join(lines[:len(lines) // 2]) + lines[-1][:7])
    rc, _, err = _run(capsys, "robustness", "--controller", "IBTSMC", "--stop-time", "0.02",
                      "--samples", "2", "--workers", "1", "--out", part)
    assert rc == 2 and "--resume" in err   # an unfinished study is not overwritten
    rc, _, err = _run(capsys, "robustness", "--controller", "IBTSMC", "--stop-time", "0.02",
                      "--samples", "2", "--workers", "1", "--out", part, "--resume")
    assert rc == 0, err
    assert (part / "robustness.csv").read_bytes() == (study / "robustness.csv").read_bytes()
    rc, _, err = _run(capsys, "robustness", "--controller", "IBTSMC", "--stop-time", "0.02",
                      "--samples", "3", "--out", part, "--resume")
    assert rc == 2 and "samples differs" in err


def test_bad_input_is_one_line(tmp_path, capsys):
    rc, _, err = _run(capsys, "robustness", "--samples", "0", "--out", tmp_path)
    assert rc == 2 and err.count("\n") == 1 and "--samples" in err


def test_aggregation_percentile_divergence_and_verdicts():
    cols = ["sample", "controller", "status", "error", "x1_true_max_abs", "tau_s_rms"]
    rows = [[str(i), "mismatch|1|IBTSMC", "ok", "", repr(0.001 * (i + 1)), "50.0"]
            for i in range(19)]
    rows.append(["19", "mismatch|1|IBTSMC", "failed", "boom", "", ""])
    rows += [["0", "ideal|1|IBTSMC", "ok", "", "0.0004", "10.0"],
             ["0", "noise|1|IBTSMC", "ok", "", "0.02", "120.0"]]
    agg = robustness.aggregate(cols, rows)
    a = agg[("mismatch", 1, "IBTSMC")]
    assert a["n"] == 20 and a["diverged"] == 1 and math.isinf(a["max_m"])
    assert a["p95_m"] == pytest.approx(0.019)   # nearest rank: the 19th of 20 (failed = inf)
    assert robustness.met(agg, "mismatch", 1, "IBTSMC") is False   # one diverged
    assert robustness.met(agg, "ideal", 1, "IBTSMC") is True       # 0.04 cm <= 0.05 cm
    assert robustness.met(agg, "noise", 1, "IBTSMC") is False      # 2 cm > 1 cm
    assert robustness.met(agg, "rms", 1, "IBTSMC") is False        # 120 > 100 N.m
    assert robustness.met(agg, "hydraulic", 1, "IBTSMC") is None   # not run


def test_monolithic_mode_gives_the_cosim_rows():
    """--mode monolithic (the slave classes in the worker, no FMI): the same row as the FMUs,
    value for value, for the first sample of every study in Case 2 (the one with the switch)."""
    plan = robustness.prepare(["IBTSMC"], 2, 0, 0.01)
    cosim, mono = robustness.runner(plan, "cosim"), robustness.runner(plan, "monolithic")
    assert not mono.blobs   # (no FMU files for the workers)
    tasks = [t for t in robustness.iter_tasks(plan) if t.sample == 0 and "|2|" in t.controller]
    assert len(tasks) == len(plan.studies)
    for t in tasks:
        a, b = cosim(t), mono(t)
        assert a["status"] == b["status"] == "ok", (t, a.get("error"), b.get("error"))
        assert a == b, t
    fields = robustness.definition_fields(plan, ["IBTSMC"])
    assert "mode" not in fields   # a study begun before the option resumes as it was
    assert robustness.definition_fields(plan, ["IBTSMC"], "monolithic")["mode"] == "monolithic"
