"""`cdvsim sweep`: Monte Carlo robustness sweeps on Dask, from this machine to a cluster.

The parts are separate, as in FMPy's parameter-variation example:
- `Variation`: one `INSTANCE.PARAM=DIST` (uniform, normal with optional bounds, or +-percent
  about the nominal value);
- `sample_table`: sample i draws from its own generator `default_rng([seed, i])`, so the
  values, and the summary, do not depend on how samples are spread over workers;
- `run_tasks`: the tasks (sample x controller) on a Dask client, either an embedded
  LocalCluster of single-threaded worker processes (FMU instances are not thread-safe,
  FMPy #363) or an existing scheduler (`--scheduler tcp://HOST:PORT`). Each worker process
  keeps its runners, with their FMU instances, across samples (reset between samples);
- `write_outputs`: summary.csv (one row per sample and controller, no timing), timing.json,
  plots.
A sample that fails is recorded with its error and the sweep goes on.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import shlex
import sys
import time
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from .metrics import atomic_write
from .resumable import Interrupted, StopGuard, signal_name
from .scenario import CONTROLLERS
from .sweep_runner import Task

#: the default variations: vehicle mass and added mass, cable stiffnesses (+-20 %),
#: disturbance amplitude and initial position
DEFAULT_VARY = (
    "plant.M=pct(20)", "plant.dM=pct(20)",
    "plant.K11=pct(20)", "plant.K12=pct(20)", "plant.K21=pct(20)", "plant.K22=pct(20)",
    "plant.K31=pct(20)", "plant.K32=pct(20)",
    "plant.disturbance_scale=uniform(0.5,1.5)",
    "plant.x1_0=normal(0,0.1,-0.3,0.3)",
)

_SPEC = re.compile(r"^\s*([A-Za-z_]\w*)\.([A-Za-z_][\w.]*)\s*=\s*([a-z_]+)\s*\(([^()]*)\)\s*$")
_ARITY = {"uniform": (2,), "normal": (2, 4), "pct": (1,), "const": (1,)}


class SweepError(ValueError):
    """Bad sweep input (exit status 2)."""


@dataclass(frozen=True)
class Variation:
    instance: str
    param: str
    kind: str
    args: tuple[float, ...]

    @property
    def column(self) -> str:
        return f"{self.instance}.{self.param}"

    def sample(self, rng: np.random.Generator, nominal: float | None) -> float:
        a = self.args
        if self.kind == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.kind == "const":
            return a[0]
        if self.kind == "pct":
            if nominal is None:
                raise SweepError(f"{self.column}=pct(...) needs a nominal value; use uniform(lo,hi)")
            return float(nominal * (1.0 + rng.uniform(-a[0], a[0]) / 100.0))
        # normal, truncated to [lo, hi] by rejection (bounded number of draws)
        mean, std = a[0], a[1]
        lo, hi = (a[2], a[3]) if len(a) == 4 else (-math.inf, math.inf)
        for _ in range(10000):
            v = float(rng.normal(mean, std))
            if lo <= v <= hi:
                return v
        raise SweepError(f"{self.column}: normal{a} almost never falls inside its bounds")


def parse_variation(spec: str) -> Variation:
    """`INSTANCE.PARAM=uniform(lo,hi)` | `normal(mean,std[,lo,hi])` | `pct(p)` (+-p % uniform
    about the nominal value) | `const(v)`."""
    m = _SPEC.match(spec)
    if not m:
        raise SweepError(f"--vary '{spec}': expected INSTANCE.PARAM=DIST(args), e.g. "
                         "plant.M=uniform(90,110)")
    inst, param, kind, argtext = m.groups()
    if kind not in _ARITY:
        raise SweepError(f"--vary '{spec}': unknown distribution '{kind}' "
                         f"(known: {', '.join(_ARITY)})")
    try:
        args = tuple(float(s) for s in argtext.split(",")) if argtext.strip() else ()
    except ValueError:
        raise SweepError(f"--vary '{spec}': arguments must be numbers") from None
    if len(args) not in _ARITY[kind]:
        raise SweepError(f"--vary '{spec}': {kind} takes {' or '.join(map(str, _ARITY[kind]))} "
                         "arguments")
    if not all(math.isfinite(v) for v in args):
        raise SweepError(f"--vary '{spec}': arguments must be finite")
    if kind == "uniform" and not args[0] <= args[1]:
        raise SweepError(f"--vary '{spec}': uniform(lo,hi) needs lo <= hi")
    if kind == "normal" and (args[1] < 0 or (len(args) == 4 and not args[2] <= args[3])):
        raise SweepError(f"--vary '{spec}': normal needs std >= 0 and lo <= hi")
    if kind == "pct" and not 0 <= args[0] < 100:
        raise SweepError(f"--vary '{spec}': pct(p) needs 0 <= p < 100")
    return Variation(inst, param, kind, args)


def merge_variations(specs: Iterable[str], defaults: Iterable[str] = DEFAULT_VARY) -> list[Variation]:
    """The defaults, each replaced by a --vary of the same INSTANCE.PARAM, plus the others."""
    out: dict[str, Variation] = {}
    for s in defaults:
        v = parse_variation(s)
        out[v.column] = v
    for s in specs:
        v = parse_variation(s)
        out[v.column] = v
    return list(out.values())


def sample_values(variations: Sequence[Variation], i: int, seed: int,
                  nominal: Callable[[str, str], float | None]) -> dict[str, float]:
    """Sample i: it depends on (seed, i) only."""
    rng = np.random.default_rng([seed, i])
    return {v.column: v.sample(rng, nominal(v.instance, v.param)) for v in variations}


def sample_table(variations: Sequence[Variation], n: int, seed: int,
                 nominal: Callable[[str, str], float | None]) -> list[dict[str, float]]:
    """n samples; sample i depends on (seed, i) only."""
    return [sample_values(variations, i, seed, nominal) for i in range(n)]


def make_tasks(samples: list[dict], controllers: Sequence[str]) -> list[Task]:
    """Every sample for every controller (common random numbers: the controllers see the same
    plants)."""
    return [Task(i, c, values) for i, values in enumerate(samples) for c in controllers]


def iter_tasks(variations: Sequence[Variation], n: int, seed: int, nominal,
               controllers: Sequence[str], skip=frozenset()) -> Iterator[Task]:
    """The tasks of `make_tasks(sample_table(...))`, drawn one sample at a time, without those
    whose (sample, controller) is in `skip`."""
    for i in range(n):
        if all((i, c) in skip for c in controllers):
            continue
        values = sample_values(variations, i, seed, nominal)
        for c in controllers:
            if (i, c) not in skip:
                yield Task(i, c, values)


# --- execution -------------------------------------------------------------------------------

def connect(scheduler: str | None, workers: int, security=None):
    """(client, cluster or None): an embedded LocalCluster of single-threaded worker
    processes, or a client of an existing scheduler."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        # the connection timeout (and the time to reconnect after losing the scheduler) is
        # Dask's distributed.comm.timeouts.connect (30 s unless configured)
        return Client(scheduler, security=security), None
    # the worker processes inherit an ignored SIGINT: a Ctrl-C at the terminal (sent to the
    # whole process group) is the client's to act on, not theirs (no tracebacks from them)
    import signal
    import threading
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        # no dashboard; the scheduler's other HTTP routes (health, metrics) on a free port:
        # with dashboard_address=None they take 8787, and a second sweep on the machine
        # warned that the port was in use
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", scheduler_kwargs={"dashboard": False},
                               silence_logs=logging.ERROR)
    finally:
        if main:
            signal.signal(signal.SIGINT, old)
    try:
        return Client(cluster), cluster
    except BaseException:
        cluster.close()
        raise


#: times a task is sent again after its future failed for the cluster (not for the task)
RETRIES = 3


def run_tasks(tasks: Iterable[Task], run_one: Callable[[Task], dict],
              on_row: Callable[[Task, dict], None], *, total: int, workers: int = 1,
              scheduler: str | None = None, security=None, progress: bool = True,
              guard: StopGuard | None = None, in_flight: int | None = None,
              reconnect_s: float | None = None, progress_before: int = 0) -> dict:
    """Run the tasks on Dask, handing each result to `on_row(task, row)` as it arrives (in
    completion order); returns the timing, with "state": "complete", "interrupted" (a signal:
    "signal" names it) or "lost" (the scheduler went away and did not come back within
    reconnect_s). At most `in_flight` tasks are submitted at a time (default: 4 per worker
    thread, at least 16), so that the client holds a bounded number of futures whatever the
    number of tasks."""
    from concurrent.futures import CancelledError

    from dask.distributed import as_completed
    from distributed.client import FutureCancelledError

    import dask

    guard = guard or StopGuard()
    if reconnect_s is None:
        reconnect_s = dask.utils.parse_timedelta(
            dask.config.get("distributed.comm.timeouts.connect"), default="seconds")
    t0 = time.perf_counter()
    t_ready = t_end = None
    client = cluster = None
    walls = array("d")
    done = 0
    state, stop_reason, signum = "complete", "", None
    n_workers = 0
    it = iter(tasks)
    inflight: dict = {}                     # key -> (future, task)
    tries: dict = {}                        # (sample, key) -> failures for the cluster
    # a lost scheduler is reported in one line below, not by distributed's tracebacks
    quiet = logging.getLogger("distributed")
    old_level = quiet.level
    if not os.environ.get("CDVSIM_DEBUG"):
        quiet.setLevel(logging.CRITICAL)
    try:
        client, cluster = connect(scheduler, workers, security)
        client.wait_for_workers(1 if scheduler else workers, timeout=120)
        t_ready = time.perf_counter()
        info = client.scheduler_info().get("workers", {})
        n_workers = len(info)
        threads = sum(w.get("nthreads", 1) for w in info.values()) or 1
        limit = in_flight or max(16, 4 * threads)
        # the runner (with the FMUs' bytes) travels to each worker once
        [runner] = client.scatter([run_one], broadcast=True, hash=False)
        ac = as_completed()

        def submit_more(again=()) -> None:
            """Submit the tasks `again` (every one), then new ones up to the limit. Shielded: a
            signal that cut client.submit short left a half-made Future whose __del__ printed
            a traceback ("Exception ignored in: Future.__del__")."""
            def submit(task) -> None:
                fut = client.submit(_guarded, runner, task, pure=False)
                inflight[fut.key] = (fut, task)
                ac.add(fut)
            with guard.shielded():
                for task in again:
                    submit(task)
                while len(inflight) < limit:
                    task = next(it, None)
                    if task is None:
                        break
                    submit(task)
            guard.check()

        submit_more()
        while inflight:
            lost = False
            for fut in ac:
                _, task = inflight.pop(fut.key)
                try:
                    row = fut.result()
                except (CancelledError, FutureCancelledError):
                    inflight[fut.key] = (fut, task)
                    lost = True
                    break
                except Exception as err:
                    # KilledWorker: the task itself took its workers down, a recorded failure.
                    # Anything else comes from the cluster (a connection lost with the
                    # scheduler): the task is sent again, at most RETRIES times.
                    key = (task.sample, task.controller)
                    tries[key] = tries.get(key, 0) + 1
                    if (scheduler and type(err).__name__ != "KilledWorker"
                            and tries[key] <= RETRIES):
                        inflight[fut.key] = (fut, task)
                        lost = True
                        break
                    row = {"status": "failed", "error": f"{type(err).__name__}: {err}"
                           .replace("\n", " "), "_wall_s": math.nan}
                del fut
                walls.append(row.pop("_wall_s", math.nan))
                with guard.shielded():
                    on_row(task, row)
                guard.check()
                done += 1
                if progress:
                    _progress(done, total, time.perf_counter() - t_ready, progress_before)
                submit_more()
            if lost:
                # the scheduler went away: every future is cancelled. Wait for the client to
                # reconnect (the scheduler restarted), then send the runner and the tasks again.
                if not scheduler or not _reconnected(client, reconnect_s, guard):
                    state, stop_reason = "lost", f"lost the scheduler {scheduler or ''}".strip()
                    break
                with guard.shielded():
                    [runner] = client.scatter([run_one], broadcast=True, hash=False)
                    pending = [task for _, task in inflight.values()]
                    inflight.clear()
                    ac = as_completed()
                submit_more(pending)
        if progress and sys.stderr.isatty():
            print(file=sys.stderr)
    except Interrupted as stop:
        state, signum = "interrupted", stop.signum
        stop_reason = f"interrupted by {stop.name}"
    finally:
        guard.stop()                          # the clean-up runs to its end
        t_end = time.perf_counter()
        if client is not None:
            try:
                if inflight:
                    client.cancel([f for f, _ in inflight.values()], force=True)
                if not n_workers:
                    n_workers = len(client.scheduler_info().get("workers", {}))
            except Exception:
                pass
            try:
                client.close(timeout=10)
            except Exception:
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=20)
            except Exception:
                pass
        quiet.setLevel(old_level)
    if t_ready is None:
        t_ready = t_end
    run_time = t_end - t_ready
    return {"state": state, "stop_reason": stop_reason,
            "signal": signal_name(signum) if signum is not None else None,
            "tasks": total, "tasks_run": done, "workers": n_workers,
            "scheduler": scheduler or "LocalCluster",
            "startup_s": t_ready - t0, "run_s": run_time,
            "tasks_per_s": done / run_time if run_time > 0 else None,
            "task_wall_s": [None if math.isnan(w) else w for w in walls]}


def _reconnected(client, timeout: float, guard: StopGuard) -> bool:
    """Whether the client is connected to a scheduler again within `timeout` seconds."""
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        guard.check()
        if client.status == "running":
            try:
                client.wait_for_workers(1, timeout=max(1.0, until - time.monotonic()))
                return True
            except Exception:   # the scheduler went away meanwhile: wait for it again
                time.sleep(0.2)
                continue
        if client.status in ("closed", "closing"):
            return False
        time.sleep(0.2)
    return False


def _guarded(run_one: Callable[[Task], dict], task: Task) -> dict:
    """Run one task; a failure becomes a recorded row, never a lost sweep."""
    t0 = time.perf_counter()
    try:
        row = dict(run_one(task))
        row.setdefault("status", "ok")
        row.setdefault("error", "")
    except Exception as err:  # recorded, not fatal
        row = {"status": "failed", "error": f"{type(err).__name__}: {err}".replace("\n", " ")}
    row["_wall_s"] = time.perf_counter() - t0
    return row


def _duration(s: float) -> str:
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def progress_text(done: int, total: int, elapsed: float, before: int = 0) -> str:
    """`done` of `total` tasks finished in this session (`before` more came from a resumed
    folder), with the rate and the time remaining."""
    width = 30
    n = before + done
    filled = int(width * n / total) if total else width
    rate = done / elapsed if elapsed > 0 else 0.0
    left = f"{_duration((total - n) / rate)} left" if rate > 0 else "? left"
    return (f"sweep [{'#' * filled}{'.' * (width - filled)}] {n}/{total}  {rate:.2f} runs/s  "
            f"{left}")


def _progress(done: int, total: int, elapsed: float, before: int = 0) -> None:
    """A progress bar on a terminal; elsewhere (logs, CI) a line at every tenth."""
    text = progress_text(done, total, elapsed, before)
    n = before + done
    if sys.stderr.isatty():
        print("\r" + text, end="", file=sys.stderr, flush=True)
    elif n == total or (10 * n) // total != (10 * (n - 1)) // total:
        print(text, file=sys.stderr, flush=True)


# --- outputs -----------------------------------------------------------------------------------

def summary_columns(variations: Sequence[Variation], metric_cols: Sequence[str]) -> list[str]:
    """Columns of summary.csv (and summary.partial.csv): sample, controller, the sampled
    values, status, error, then the metrics."""
    return ["sample", "controller", *[v.column for v in variations], "status", "error",
            *metric_cols]


def row_values(cols: Sequence[str], task: Task, res: dict) -> list[str]:
    """One summary row as the strings written to the CSV files."""
    row = {"sample": task.sample, "controller": task.controller, **task.values}
    row.update({"status": res.get("status", "failed"), "error": res.get("error", "")})
    row.update({k: v for k, v in res.items() if k not in row})
    return [_fmt(row.get(c, "")) for c in cols]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def sorted_rows(rows: Iterable[list[str]], controllers: Sequence[str]) -> list[list[str]]:
    """The rows of summary.csv: one per (sample, controller), the first one found of each,
    in the order (sample, controller order)."""
    order = {c: k for k, c in enumerate(controllers)}
    seen: dict[tuple[int, int], list[str]] = {}
    for r in rows:
        key = (int(r[0]), order.get(r[1], len(order)))
        seen.setdefault(key, r)
    return [seen[k] for k in sorted(seen)]


def write_csv_atomic(path: Path, cols: list[str], rows: Iterable[Sequence[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        w.writerow(r)
    atomic_write(path, buf.getvalue())


def write_json_atomic(path: Path, data) -> None:
    atomic_write(path, json.dumps(data, indent=2) + "\n")


def plot_summary(out: Path, cols: list[str], rows: list[dict], metric: str = "z1_max_abs") -> list[Path]:
    """The distribution of `metric` per controller, the success rate, and `metric` against each
    varied parameter."""
    from . import plots
    plt = plots.pyplot()

    controllers = [c for c in CONTROLLERS if any(r["controller"] == c for r in rows)]
    controllers += sorted({r["controller"] for r in rows} - set(controllers))
    ok = [r for r in rows if r["status"] == "ok" and r.get(metric) not in ("", None)]
    paths = []

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 1]})
    data = [[float(r[metric]) for r in ok if r["controller"] == c] for c in controllers]
    if any(data):
        ax1.boxplot([d if d else [math.nan] for d in data], showfliers=True)
        ax1.set_xticks(range(1, len(controllers) + 1), controllers)
        for k, d in enumerate(data):
            ax1.plot(np.full(len(d), k + 1.0) + np.linspace(-0.08, 0.08, len(d)), d, ".", alpha=0.5)
        ax1.set_yscale("log")
    ax1.set_ylabel(f"{metric} over the window")
    ax1.set_title("steady-state error per controller")
    rate = [sum(1 for r in rows if r["controller"] == c and r["status"] == "ok") /
            max(1, sum(1 for r in rows if r["controller"] == c)) for c in controllers]
    ax2.bar(controllers, rate, color="tab:green")
    ax2.set_ylim(0, 1.05)
    ax2.set_title("success rate")
    fig.tight_layout()
    p = out / "sweep_distribution.png"
    plots.save(fig, p)
    paths.append(p)

    value_cols = [c for c in cols[2:] if c not in ("status", "error") and "." in c]
    if value_cols and ok:
        ncol = min(4, len(value_cols))
        nrow = math.ceil(len(value_cols) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.6 * nrow), squeeze=False)
        for ax, col in zip(axes.flat, value_cols):
            for c in controllers:
                pts = [(float(r[col]), float(r[metric])) for r in ok if r["controller"] == c]
                if pts:
                    xs, ys = zip(*pts)
                    ax.plot(xs, ys, ".", label=c)
            ax.set_xlabel(col)
            ax.set_yscale("log")
        for ax in list(axes.flat)[len(value_cols):]:
            ax.axis("off")
        axes.flat[0].set_ylabel(metric)
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        p = out / "sweep_parameters.png"
        plots.save(fig, p)
        paths.append(p)
    return paths


# --- command line --------------------------------------------------------------------------

class ResumableJob:
    """What `sweep` and `robustness` share: a set of tasks run on Dask whose rows stream to
    DIR/<partial> (an append-only CSV), a definition fingerprinted in DIR/<definition> that
    --resume must match, SIGINT/SIGTERM keeping every finished row (exit 130/143 with one line
    saying how many and how to resume), and at the end DIR/<final> (sorted) and timing.json,
    both written atomically."""

    def __init__(self, command: str, out: Path, partial: str, final: str, definition: str,
                 fields: dict, cols: list[str]):
        from . import resumable
        self.command, self.out, self.cols = command, Path(out), cols
        self.partial, self.final = self.out / partial, self.out / final
        self.definition = resumable.Definition(self.out / definition, fields)

    def run(self, tasks_for, runner, total: int, sort_rows, *, resume: bool, workers=None,
            scheduler=None, security=None, in_flight=None, hint: str = "", extra=None):
        """(None, sorted rows, timing) when complete; (exit status, [], timing) when stopped.
        `tasks_for(done)` yields the tasks whose (sample, key) is not in `done`."""
        from . import resumable
        from .bench import machine
        from .errors import UsageError

        self.out.mkdir(parents=True, exist_ok=True)
        if resume:
            try:
                self.definition.check()
            except resumable.DefinitionMismatch as err:
                raise UsageError(str(err)) from None
        elif (self.partial.exists() and not self.final.exists()
              and resumable.read_rows(self.partial)[1]):
            raise UsageError(f"{self.out} holds an unfinished {self.command} "
                             f"({self.partial.name}): add --resume to continue it, or choose "
                             "another --out")
        else:
            resumable.remove([self.final, self.out / "timing.json", self.partial])
            self.definition.write()
        try:
            log = resumable.RowLog(self.partial, self.cols, resume=resume)
        except resumable.RowLogError as err:
            raise UsageError(str(err)) from None
        done = {(int(r[0]), r[1]) for r in log.rows}
        kept_before = len(done)
        del log.rows
        cols = self.cols

        def on_row(task: Task, row: dict) -> None:
            log.append(row_values(cols, task, row))

        with resumable.StopGuard() as guard:
            try:
                if kept_before < total:
                    timing = run_tasks(tasks_for(done), runner, on_row, total=total,
                                       workers=workers or (os.cpu_count() or 1),
                                       scheduler=scheduler, security=security, guard=guard,
                                       in_flight=in_flight, progress_before=kept_before)
                else:
                    timing = {"state": "complete", "stop_reason": "", "signal": None,
                              "tasks": total, "tasks_run": 0, "run_s": 0.0}
            finally:
                log.close()
            guard.stop()
            kept = len(resumable.read_rows(self.partial)[1])
            mc = machine()
            timing.update({"rows_kept": kept, "resumed_rows": kept_before, **(extra or {}),
                           "machine": f"{mc['cpu']}, {mc['cores']} cores, "
                                      f"Python {mc['python']}"})
            if timing["state"] != "complete":
                write_json_atomic(self.out / "timing.json", timing)
                print(f"cdvsim {self.command}: {timing['stop_reason']}: {kept} of {total} rows "
                      f"kept in {self.partial}; {hint}", file=sys.stderr)
                status = (resumable.exit_status(guard.signum)
                          if timing["state"] == "interrupted" else 1)
                return status, [], timing
            rows = sort_rows(resumable.read_rows(self.partial)[1])
            write_csv_atomic(self.final, cols, rows)
            write_json_atomic(self.out / "timing.json", timing)
        return None, rows, timing


def register(sub) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo robustness sweep on Dask")
    p.add_argument("scenario", help="scenario file (TOML)")
    p.add_argument("--samples", type=int, required=True, help="number of sampled plants")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="worker processes of the embedded LocalCluster (default: the cores)")
    g.add_argument("--scheduler", help="address of an existing Dask scheduler, tcp://HOST:PORT "
                   "or tls://HOST:PORT")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--vary", action="append", default=[], metavar="INSTANCE.PARAM=DIST",
                   help="uniform(lo,hi) | normal(mean,std[,lo,hi]) | pct(p) | const(v); replaces "
                        "the default variation of the same parameter (repeatable)")
    p.add_argument("--no-default-vary", action="store_true", help="vary only the --vary ones")
    p.add_argument("--controller", action="append", choices=CONTROLLERS,
                   help="controller(s) to run (default: all three)")
    p.add_argument("--preset", choices=("paper", "tuned"), default=None)
    p.add_argument("--mode", choices=("cosim", "monolithic"), default="cosim")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted sweep in --out DIR (same arguments): run only "
                        "the tasks missing from DIR/summary.partial.csv")
    p.add_argument("--in-flight", type=int, default=None, metavar="N",
                   help="tasks submitted at a time (default: 4 per worker thread, at least 16)")
    p.add_argument("--tls-ca-file", metavar="PEM", help="CA that signed the cluster's "
                   "certificates (with --scheduler tls://...)")
    p.add_argument("--tls-cert", metavar="PEM", help="this client's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="this client's private key (if not in "
                   "--tls-cert)")
    p.set_defaults(func=_cmd_sweep)


PARTIAL = "summary.partial.csv"
DEFINITION = "sweep.json"


def _security(args):
    """Dask's Security for --scheduler tls://..., or None; UsageError for a bad combination."""
    from .errors import UsageError

    tls = {"--tls-ca-file": args.tls_ca_file, "--tls-cert": args.tls_cert,
           "--tls-key": args.tls_key}
    given = [k for k, v in tls.items() if v]
    if not (args.scheduler or "").startswith("tls://"):
        if given:
            raise UsageError(f"{given[0]} needs --scheduler tls://HOST:PORT")
        return None
    missing = [k for k in ("--tls-ca-file", "--tls-cert") if not tls[k]]
    if missing:
        raise UsageError(f"--scheduler {args.scheduler}: needs {' and '.join(missing)}")
    for k, v in tls.items():
        if v and not Path(v).is_file():
            raise UsageError(f"{k} {v}: no such file")
    from distributed.security import Security
    return Security(tls_ca_file=args.tls_ca_file, tls_client_cert=args.tls_cert,
                    tls_client_key=args.tls_key, require_encryption=True)


def _resume_hint(args, out: Path) -> str:
    argv = list(getattr(args, "argv", None) or [])
    if not argv:
        return f"rerun the same command with --resume --out {out}"
    if "--resume" not in argv:
        argv.append("--resume")
    return "resume with: " + shlex.join(["cdvsim", *argv])


def _cmd_sweep(args) -> int:
    from .errors import UsageError
    from . import sweep_runner

    if args.samples < 1:
        raise UsageError(f"--samples {args.samples}: must be >= 1")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    if args.in_flight is not None and args.in_flight < 1:
        raise UsageError(f"--in-flight {args.in_flight}: must be >= 1")
    security = _security(args)
    try:
        variations = merge_variations(args.vary, () if args.no_default_vary else DEFAULT_VARY)
    except SweepError as err:
        raise UsageError(str(err)) from None
    if not variations:
        raise UsageError("nothing to vary: give --vary INSTANCE.PARAM=DIST")
    controllers = list(dict.fromkeys(args.controller or CONTROLLERS))
    spec = sweep_runner.prepare(args.scenario, variations, controllers, preset=args.preset,
                                mode=args.mode)
    # bad sampling input (pct of a parameter without a nominal value) exits 2 before any run
    try:
        sample_values(variations, 0, args.seed, spec.nominal)
    except SweepError as err:
        raise UsageError(str(err)) from None
    out = Path(args.out)
    cols = summary_columns(variations, spec.metric_columns())
    fields = {
        "scenario": spec.scenario_hash, "samples": args.samples, "seed": args.seed,
        "variations": [f"{v.column}={v.kind}({','.join(repr(a) for a in v.args)})"
                       for v in variations],
        "controllers": controllers, "preset": args.preset, "mode": args.mode,
        "columns": cols}
    job = ResumableJob("sweep", out, PARTIAL, "summary.csv", DEFINITION, fields, cols)
    status, rows, timing = job.run(
        lambda done: iter_tasks(variations, args.samples, args.seed, spec.nominal, controllers,
                                done),
        spec.runner(), args.samples * len(controllers), lambda rows: sorted_rows(rows, controllers),
        resume=args.resume, workers=args.workers, scheduler=args.scheduler, security=security,
        in_flight=args.in_flight, hint=_resume_hint(args, out),
        extra={"samples": args.samples, "controllers": controllers, "seed": args.seed,
               "mode": args.mode})
    if status is not None:
        return status
    if not args.no_plots:
        metric = "x1_true_max_abs" if "x1_true_max_abs" in cols else "z1_max_abs"   # the true error
        plot_summary(out, cols, [dict(zip(cols, r)) for r in rows], metric)
    failed = sum(1 for r in rows if r[cols.index("status")] != "ok")
    print(f"{len(rows)} runs ({failed} failed) in {timing['run_s']:.1f} s on "
          f"{timing.get('workers', 0)} worker(s): {job.final}")
    return 0
