"""cdvsim sweep: variations, deterministic sampling, a real Dask LocalCluster, failures kept."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from cdvsim.master import cli, sweep

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def short_case1(tmp_path_factory) -> Path:
    """Case 1 cut to 0.3 s (window [0.1, 0.3] s): a sweep sample of a fraction of a second."""
    text = (ROOT / "scenarios" / "case1.toml").read_text()
    text = text.replace("stop_time = 20.0", "stop_time = 0.3").replace(
        "window = [10.0, 20.0]", "window = [0.1, 0.3]")
    p = tmp_path_factory.mktemp("scen") / "case1_short.toml"
    p.write_text(text)
    return p


def test_parse_variation():
    v = sweep.parse_variation("plant.M=uniform(90, 110)")
    assert (v.instance, v.param, v.kind, v.args) == ("plant", "M", "uniform", (90.0, 110.0))
    assert sweep.parse_variation("plant.x1_0=normal(0,0.1,-0.3,0.3)").args == (0, 0.1, -0.3, 0.3)
    for bad, text in [("plant.M", "expected"), ("plant.M=beta(1,2)", "unknown distribution"),
                      ("plant.M=uniform(1)", "takes 2"), ("plant.M=uniform(2,1)", "lo <= hi"),
                      ("plant.M=normal(0,-1)", "std >= 0"), ("plant.M=pct(120)", "pct"),
                      ("plant.M=uniform(a,b)", "numbers")]:
        with pytest.raises(sweep.SweepError, match=text):
            sweep.parse_variation(bad)


def test_sampling_is_per_sample_and_respects_the_distributions():
    vs = sweep.merge_variations([], sweep.DEFAULT_VARY)
    nominal = {"M": 100.0, "dM": 10.0, "K11": 250.0, "K12": 120.0, "K21": 250.0, "K22": 120.0,
               "K31": 250.0, "K32": 120.0, "disturbance_scale": 1.0, "x1_0": 0.0}
    table = sweep.sample_table(vs, 200, seed=7, nominal=lambda i, p: nominal[p])
    # sample i depends on (seed, i) only: the first 5 of 200 are the 5 of a sweep of 5
    assert table[:5] == sweep.sample_table(vs, 5, seed=7, nominal=lambda i, p: nominal[p])
    assert table != sweep.sample_table(vs, 200, seed=8, nominal=lambda i, p: nominal[p])
    m = np.array([r["plant.M"] for r in table])
    assert m.min() >= 80.0 and m.max() <= 120.0 and abs(m.mean() - 100.0) < 2.0
    x0 = np.array([r["plant.x1_0"] for r in table])
    assert x0.min() >= -0.3 and x0.max() <= 0.3 and 0.07 < x0.std() < 0.11
    # a --vary replaces the default of the same parameter
    vs2 = sweep.merge_variations(["plant.M=const(50)"], sweep.DEFAULT_VARY)
    assert [v.column for v in vs2] == [v.column for v in vs]
    assert sweep.sample_table(vs2, 3, 0, lambda i, p: nominal[p])[2]["plant.M"] == 50.0


def _read(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_sweep_on_a_local_cluster_is_deterministic_and_keeps_failures(short_case1, tmp_path):
    # plant.M ~ normal(60, 100): some samples have a negative mass and fail initialization
    # (fmi2Fatal: the worker drops that instance and the next sample gets a new one)
    args = ["sweep", str(short_case1), "--samples", "6", "--seed", "3", "--controller", "IBTSMC",
            "--vary", "plant.M=normal(60,100)", "--no-plots"]
    assert cli.main(args + ["--workers", "2", "--out", str(tmp_path / "w2")]) == 0
    assert cli.main(args + ["--workers", "1", "--out", str(tmp_path / "w1")]) == 0
    a, b = (tmp_path / "w1" / "summary.csv").read_bytes(), (tmp_path / "w2" / "summary.csv").read_bytes()
    assert a == b  # whatever the number of workers
    rows = _read(tmp_path / "w1" / "summary.csv")
    assert [int(r["sample"]) for r in rows] == list(range(6))
    failed = [r for r in rows if r["status"] == "failed"]
    ok = [r for r in rows if r["status"] == "ok"]
    assert failed and ok
    for r in failed:
        assert float(r["plant.M"]) <= 0 and "parameter M" in r["error"]
    for r in ok:
        assert float(r["plant.M"]) > 0 and math.isfinite(float(r["z1_max_abs"]))
    timing = (tmp_path / "w2" / "timing.json").read_text()
    header = (tmp_path / "w1" / "summary.csv").read_text().splitlines()[0]
    assert "\"workers\": 2" in timing and "wall" not in header and "_s," not in header.replace("saturated_time_s,", "")


def test_sweep_runs_the_three_controllers_on_the_same_plants(short_case1, tmp_path):
    out = tmp_path / "all"
    # (one worker: the rows' order and plants are the property; that the number of workers
    # changes nothing is the test above)
    assert cli.main(["sweep", str(short_case1), "--samples", "2", "--workers", "1",
                     "--out", str(out)]) == 0
    rows = _read(out / "summary.csv")
    assert [(r["sample"], r["controller"]) for r in rows] == [
        (str(i), c) for i in range(2) for c in sweep.CONTROLLERS]
    assert rows[0]["plant.K11"] == rows[1]["plant.K11"] == rows[2]["plant.K11"]
    assert all(r["status"] == "ok" for r in rows)
    assert (out / "sweep_distribution.png").stat().st_size > 0
    assert (out / "sweep_parameters.png").stat().st_size > 0


@pytest.mark.parametrize("extra,text", [
    (["--vary", "plant.M=beta(1,2)"], "unknown distribution"),
    (["--vary", "plant.Mass=uniform(1,2)"], "no variable 'Mass'"),
    (["--vary", "ship.M=uniform(1,2)"], "no instance 'ship'"),
    (["--vary", "controller.preset=uniform(1,2)"], "only Real or Integer"),
    (["--samples", "0"], "--samples"),
])
def test_sweep_bad_input_exits_2_with_one_line(short_case1, tmp_path, capsys, extra, text):
    args = ["sweep", str(short_case1), "--samples", "2", "--out", str(tmp_path / "x")]
    if extra[0] == "--samples":
        args = ["sweep", str(short_case1), *extra, "--out", str(tmp_path / "x")]
    else:
        args += extra
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0]


def test_sweep_sends_the_same_work_to_an_existing_scheduler(short_case1, tmp_path):
    """--scheduler tcp://HOST:PORT: the sweep runs on a cluster it did not start (here one on
    this machine's loopback) and gives the embedded cluster's summary."""
    from dask.distributed import LocalCluster

    args = ["sweep", str(short_case1), "--samples", "3", "--seed", "5", "--controller", "IBC",
            "--no-plots"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0", scheduler_kwargs={"dashboard": False}) as cluster:
        assert cli.main(args + ["--scheduler", cluster.scheduler_address,
                                "--out", str(tmp_path / "remote")]) == 0
    assert cli.main(args + ["--workers", "1", "--out", str(tmp_path / "local")]) == 0
    assert ((tmp_path / "remote" / "summary.csv").read_bytes()
            == (tmp_path / "local" / "summary.csv").read_bytes())


def test_two_embedded_clusters_at_once_do_not_warn():
    """Two sweeps on one machine: each embedded cluster's scheduler serves its HTTP routes on
    a port of its own, without a dashboard (with dashboard_address=None both took 8787 and
    the second warned "Port 8787 is already in use")."""
    import warnings

    opened = []
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        try:
            for _ in range(2):
                opened.append(sweep.connect(None, 0))
            ports = {cluster.scheduler.http_server.port for _, cluster in opened}
        finally:
            for client, cluster in reversed(opened):
                client.close()
                cluster.close()
    assert len(ports) == 2 and 8787 not in ports
    assert not [w for w in seen if "already in use" in str(w.message)]
