"""Helpers of the sweep tests that run the CLI and Dask in subprocesses (loopback only)."""
from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def short_scenario(folder: Path, stop_time: float = 0.1) -> Path:
    """Case 1 cut to `stop_time` (window: its second half): a sweep task of a few tens of ms."""
    text = (ROOT / "scenarios" / "case1.toml").read_text()
    assert "stop_time = 20.0" in text and "window = [10.0, 20.0]" in text
    text = text.replace("stop_time = 20.0", f"stop_time = {stop_time}").replace(
        "window = [10.0, 20.0]", f"window = [{stop_time / 2}, {stop_time}]")
    p = Path(folder) / "case1_short.toml"
    p.write_text(text)
    return p


def scheduler(log: Path, *extra: str, port: int = 0, timeout: float = 90
              ) -> tuple[subprocess.Popen, str]:
    """`dask scheduler` on loopback, started and listening; returns it and its address.

    Port 0 lets the scheduler bind a free port itself: a port picked by the test and bound
    later can be taken in between by another process of the suite, and a worker that connects
    there waits in silence (the CI failure of stop 26)."""
    proc = dask(["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                 *extra], log)
    found = wait_for(lambda: re.search(r"Scheduler at:\s+(\S+)", log.read_text()), timeout,
                     "the scheduler to listen", proc, log)
    return proc, found.group(1)


def port_of(address: str) -> int:
    return int(address.rsplit(":", 1)[1])


def cli(args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    """`cdvsim ARGS` in a subprocess, stdout and stderr into `log`."""
    return subprocess.Popen([sys.executable, "-m", "cdvsim.master.cli", *args],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})})


def dask(args: list[str], log: Path) -> subprocess.Popen:
    """`dask ARGS` (scheduler or worker) in a subprocess."""
    exe = Path(sys.executable).with_name("dask")
    return subprocess.Popen([str(exe), *args], stdout=open(log, "w"), stderr=subprocess.STDOUT)


def rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None,
             log: Path | None = None):
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        v = cond()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended ({proc.returncode}) before {what}: "
                                 + (log.read_text()[-2000:] if log else ""))
        time.sleep(0.05)
    raise AssertionError(f"timeout waiting for {what}: " + (log.read_text()[-2000:] if log else ""))


def wait_rows(partial: Path, n: int, proc, log: Path, timeout: float = 60) -> int:
    return wait_for(lambda: len(rows(partial)) >= n and len(rows(partial)), timeout,
                    f"{n} rows in {partial}", proc, log)


def wait_text(log: Path, text: str, timeout: float, proc=None) -> None:
    wait_for(lambda: log.exists() and text in log.read_text(), timeout, f"{text!r} in {log}",
             proc, log)


def stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 15) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
