"""cdvsim sweep loses nothing: rows as they arrive, SIGINT/SIGTERM, --resume (byte-identical
summary), refused resumes, bounded submission; and the reusable pieces (master/resumable.py)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess

import pytest

from cdvsim.master import cli, resumable, sweep, sweep_runner
from sweep_helpers import (cli as run_cli, dask, port_of, rows, scheduler, short_scenario, stop,
                           wait_for, wait_rows)

ARGS = ["--samples", "16", "--seed", "4", "--controller", "IBC", "--workers", "1",
        "--in-flight", "2", "--no-plots"]


@pytest.fixture(scope="module")
def scen(tmp_path_factory):
    # 0.4 s runs: the tests that stop or kill a part of a running sweep must find it
    # unfinished after they saw its first rows, also when another test process loads the
    # machine. With 0.1 s runs (16 rows in 1.2 s) one of them failed once in ten runs of
    # `pytest -n 2` (its log was lost; these are the tests of the suite with such a race)
    return short_scenario(tmp_path_factory.mktemp("scen"), 0.4)


@pytest.fixture(scope="module")
def reference_out(scen, tmp_path_factory):
    """The folder of the uninterrupted sweep."""
    out = tmp_path_factory.mktemp("ref")
    assert cli.main(["sweep", str(scen), *ARGS, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def reference(reference_out) -> bytes:
    """summary.csv of the uninterrupted sweep."""
    return (reference_out / "summary.csv").read_bytes()


# --- the reusable pieces -------------------------------------------------------------------

def test_rowlog_appends_whole_lines_and_drops_a_torn_one(tmp_path):
    p = tmp_path / "rows.csv"
    with resumable.RowLog(p, ["a", "b"]) as log:
        log.append(["1", "x,y"])
        log.append(["2", 'say "hi"'])
        with pytest.raises(ValueError):
            log.append(["3"])
    assert p.read_text() == 'a,b\n1,"x,y"\n2,"say ""hi"""\n'
    with open(p, "ab") as fh:          # a writer killed in the middle of a line
        fh.write(b"3,tor")
    log = resumable.RowLog(p, ["a", "b"], resume=True)
    assert log.rows == [["1", "x,y"], ["2", 'say "hi"']]
    log.append(["3", "z"])
    log.close()
    assert resumable.read_rows(p) == (["a", "b"], [["1", "x,y"], ["2", 'say "hi"'], ["3", "z"]])
    with pytest.raises(resumable.RowLogError, match="columns"):
        resumable.RowLog(p, ["a", "c"], resume=True)


def test_stop_guard_raises_outside_and_defers_inside_a_shielded_section():
    # the handlers it restores: Python's default_int_handler, or SIG_IGN when the suite runs
    # as a background job of a non-interactive shell (which starts it with SIGINT ignored)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with resumable.StopGuard() as guard:
        with guard.shielded():
            os.kill(os.getpid(), signal.SIGTERM)
            done = True                  # reached: the signal did not cut the section short
        assert done and guard.signum == signal.SIGTERM
        with pytest.raises(resumable.Interrupted) as stop:
            guard.check()
        assert stop.value.exit_status == 143 and stop.value.name == "SIGTERM"
    with resumable.StopGuard() as guard:
        with pytest.raises(resumable.Interrupted) as stop:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):        # the handler runs between bytecodes
                pass
        assert stop.value.exit_status == 130
        os.kill(os.getpid(), signal.SIGINT)   # while stopping: recorded, not raised
    assert {s: signal.getsignal(s) for s in before} == before


def test_definition_names_the_first_difference(tmp_path):
    d = resumable.Definition(tmp_path / "job.json", {"samples": 4, "seed": 0})
    d.write()
    resumable.Definition(tmp_path / "job.json", {"samples": 4, "seed": 0}).check()
    with pytest.raises(resumable.DefinitionMismatch, match=r"seed differs .*\(0 in job.json, now 1\)"):
        resumable.Definition(tmp_path / "job.json", {"samples": 4, "seed": 1}).check()
    with pytest.raises(resumable.DefinitionMismatch, match="nothing to resume"):
        resumable.Definition(tmp_path / "other.json", {}).check()


def test_progress_line_shows_rate_and_time_left():
    assert sweep.progress_text(10, 100, 5.0).endswith("10/100  2.00 runs/s  45s left")
    # resumed: 40 rows were there before; the rate is this session's
    assert sweep.progress_text(10, 100, 5.0, before=40).endswith("50/100  2.00 runs/s  25s left")
    assert "? left" in sweep.progress_text(0, 100, 0.0)
    assert "1h23m left" in sweep.progress_text(1, 5001, 1.0)


# --- the command ---------------------------------------------------------------------------

def test_interrupt_then_resume_gives_the_uninterrupted_summary(scen, reference, tmp_path):
    out = tmp_path / "out"
    partial = out / "summary.partial.csv"
    cmd = ["sweep", str(scen), *ARGS, "--out", str(out)]
    kept = 0
    for sig, status in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
        log = tmp_path / f"{sig.name}.log"
        proc = run_cli(cmd + (["--resume"] if kept else []), log)
        wait_rows(partial, kept + 1, proc, log)
        proc.send_signal(sig)
        assert proc.wait(60) == status, log.read_text()
        lines = log.read_text().strip().splitlines()
        kept_now = len(rows(partial))
        assert kept < kept_now < 16
        assert lines[-1].startswith(f"cdvsim sweep: interrupted by {sig.name}: {kept_now} of 16 "
                                    f"rows kept in {partial}; resume with: cdvsim sweep")
        assert lines[-1].endswith(" --resume")
        assert not any("Traceback" in x for x in lines)
        timing = json.loads((out / "timing.json").read_text())
        assert timing["state"] == "interrupted" and timing["signal"] == sig.name
        assert timing["rows_kept"] == kept_now
        assert not (out / "summary.csv").exists()
        # whole rows only, each task once
        got = rows(partial)
        assert all(r["status"] == "ok" and r["z1_max_abs"] for r in got)
        assert len({r["sample"] for r in got}) == len(got)
        kept = kept_now
    # a fresh run into the unfinished folder is refused (it would throw the rows away)
    assert cli.main(cmd) == 2
    assert len(rows(partial)) == kept
    assert cli.main(cmd + ["--resume"]) == 0
    assert (out / "summary.csv").read_bytes() == reference
    assert json.loads((out / "timing.json").read_text())["tasks_run"] == 16 - kept


@pytest.mark.parametrize("change,field", [
    (["--samples", "17"], "samples"),
    (["--seed", "5"], "seed"),
    (["--vary", "plant.M=uniform(90,110)"], "variations"),
    (["--controller", "IBTSMC"], "controllers"),
    (["--preset", "paper"], "preset"),
    ("scenario", "scenario"),
])
def test_resume_with_another_definition_is_refused(scen, reference_out, tmp_path, capsys,
                                                  change, field):
    out = reference_out
    base = ["sweep", str(scen), *ARGS, "--out", str(out)]
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    args = list(base)
    if change == "scenario":   # same file name, other content
        other = tmp_path / scen.name
        other.write_text(scen.read_text().replace("uncertainty_case = 1", "uncertainty_case = 2"))
        assert other.read_text() != scen.read_text()
        args[1] = str(other)
    elif change[0] in args:
        args[args.index(change[0]) + 1] = change[1]
    else:
        args += change
    capsys.readouterr()
    assert cli.main(args + ["--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--resume: {field} differs" in err[0], err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("extra,text", [
    (["--scheduler", "tls://127.0.0.1:1"], "needs --tls-ca-file and --tls-cert"),
    (["--tls-cert", "c.pem"], "--tls-cert needs --scheduler tls://"),
    (["--scheduler", "tls://127.0.0.1:1", "--tls-ca-file", "nope.pem", "--tls-cert", "x"],
     "--tls-ca-file nope.pem: no such file"),
    (["--in-flight", "0"], "--in-flight 0"),
])
def test_bad_tls_and_in_flight_input_exits_2(scen, tmp_path, capsys, extra, text):
    args = ["sweep", str(scen), "--samples", "1", "--out", str(tmp_path / "x"), *extra]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0], err


def test_submission_is_bounded_and_rows_stream_out(scen):
    """run_tasks draws tasks from a generator only as results come back: never more than
    in_flight outstanding."""
    vs = sweep.merge_variations([], sweep.DEFAULT_VARY)
    spec = sweep_runner.prepare(scen, vs, ["IBC"])
    drawn, seen, worst = [0], [], [0]

    def tasks():
        for t in sweep.iter_tasks(vs, 10, 0, spec.nominal, ["IBC"], skip={(3, "IBC")}):
            drawn[0] += 1
            yield t

    def on_row(task, row):
        seen.append(task.sample)
        worst[0] = max(worst[0], drawn[0] - len(seen) + 1)

    timing = sweep.run_tasks(tasks(), spec.runner(), on_row, total=9, workers=1, in_flight=3,
                             progress=False)
    assert timing["state"] == "complete" and timing["tasks_run"] == 9
    assert sorted(seen) == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    assert worst[0] <= 3


# --- a cluster the sweep did not start, on loopback -----------------------------------------

def _remote_args(extra: list[str]) -> list[str]:
    args = list(ARGS)
    i = args.index("--workers")
    del args[i:i + 2]
    return args + extra


def _worker_processes(nanny_host: subprocess.Popen) -> list:
    import psutil
    return [p for p in psutil.Process(nanny_host.pid).children()
            if "spawn_main" in " ".join(p.cmdline())]


def test_a_killed_worker_and_a_restarted_scheduler_lose_nothing(scen, reference, tmp_path):
    """SIGKILL one of two workers mid-sweep (Dask reruns its tasks), then SIGKILL the scheduler
    and start a new one on the same port with a new worker: the client reconnects, sends its
    runner and the pending tasks again, and the summary is the uninterrupted one."""
    procs = []
    out, log = tmp_path / "out", tmp_path / "sweep.log"
    partial = out / "summary.partial.csv"
    try:   # worker and sweep started together: the sweep waits for a worker
        s1, addr = scheduler(tmp_path / "s1.log")
        procs.append(s1)
        w1 = dask(["worker", addr, "--nthreads", "1", "--nworkers", "2", "--no-dashboard"],
                  tmp_path / "w1.log")
        procs.append(w1)
        sw = run_cli(["sweep", str(scen), *_remote_args(["--scheduler", addr]), "--out",
                      str(out)], log)
        procs.append(sw)
        wait_for(lambda: (tmp_path / "w1.log").read_text().count("Registered to") >= 2, 60,
                 "two workers", w1, tmp_path / "w1.log")
        n = wait_rows(partial, 1, sw, log)
        victims = _worker_processes(w1)
        assert len(victims) == 2
        victims[0].kill()
        n = wait_rows(partial, n + 2, sw, log)
        assert n < 16, "the sweep ended before the scheduler could be restarted"
        s1.kill()
        s1.wait()
        s2, _ = scheduler(tmp_path / "s2.log", port=port_of(addr))
        procs.append(s2)
        w2 = dask(["worker", addr, "--nthreads", "1", "--no-dashboard"], tmp_path / "w2.log")
        procs.append(w2)
        assert sw.wait(90) == 0, log.read_text()
        assert (out / "summary.csv").read_bytes() == reference
        assert "Traceback" not in log.read_text()
    finally:
        for p in reversed(procs):
            stop(p)


def _certificates(folder):
    """With the openssl command: a CA, and certificates it signed for the scheduler, the worker
    and the client; and a client certificate of another CA."""
    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    (folder / "ext.cnf").write_text("basicConstraints=CA:FALSE\n"
                                    "subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for ca, members in (("ca", ("scheduler", "worker", "client")), ("other_ca", ("intruder",))):
        ssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "1",
            "-subj", f"/CN={ca}")
        for m in members:
            ssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                "-keyout", f"{m}.key", "-out", f"{m}.csr", "-subj", f"/CN={m}")
            ssl("x509", "-req", "-in", f"{m}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
                "-CAcreateserial", "-out", f"{m}.pem", "-days", "1", "-extfile", "ext.cnf")
    return folder


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_scheduler_accepts_its_clients_only(scen, reference, tmp_path, capsys):
    """--scheduler tls://: the sweep runs with a certificate of the cluster's CA (same summary),
    and a client with a certificate of another CA is refused (exit 1, one line)."""
    import dask as dask_config

    c = _certificates(tmp_path)

    def tls(who, ca="ca"):
        return ["--tls-ca-file", str(c / f"{ca}.pem"), "--tls-cert", str(c / f"{who}.pem"),
                "--tls-key", str(c / f"{who}.key")]
    procs = []
    try:
        s, addr = scheduler(tmp_path / "s.log", "--protocol", "tls", *tls("scheduler"))
        procs.append(s)
        procs.append(dask(["worker", addr, "--nthreads", "1", "--no-dashboard", *tls("worker")],
                          tmp_path / "w.log"))
        out = tmp_path / "out"
        assert cli.main(["sweep", str(scen), *_remote_args(["--scheduler", addr, *tls("client")]),
                         "--out", str(out)]) == 0, (tmp_path / "s.log").read_text()[-3000:]
        assert (out / "summary.csv").read_bytes() == reference
        capsys.readouterr()
        with dask_config.config.set({"distributed.comm.timeouts.connect": "3s"}):
            rc = cli.main(["sweep", str(scen), *_remote_args(["--scheduler", addr]),
                           "--tls-ca-file", str(c / "other_ca.pem"),
                           "--tls-cert", str(c / "intruder.pem"),
                           "--tls-key", str(c / "intruder.key"), "--out", str(tmp_path / "no")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and "cdvsim sweep: error:" in err[0], err
        assert not (tmp_path / "no" / "summary.csv").exists()
    finally:
        for p in reversed(procs):
            stop(p)
