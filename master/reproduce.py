"""`cdvsim reproduce`: the paper's Sec. IV (Cases 1 and 2, Figs. 6-20) in one command.

Both cases with the three controllers, plus I-BTSMC with the anti-windup compensator switched
off (for the "with against without the compensator" figures 12 and 19), run in parallel
processes with a progress display. Each run is exactly `cdvsim run` (same functions, same files:
DIR/<case>/<controller>/results.csv and metrics.json); the figures are drawn from those
results.csv files and report.md tabulates those metrics.json files.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import metrics
from .errors import UsageError
from .resumable import Interrupted, StopGuard
from .scenario import CONTROLLERS, PRESETS

CASES = ("case1", "case2")
#: the anti-windup switch of the controller FMUs (fmus/controller/cdv_controller_core.py)
AW_SWITCH = "anti_windup"
NO_AW = "IBTSMC_no_aw"
#: figure numbers of the paper per case: tracking, z1-z3, z4-z6, bars z1-z3, bars z4-z6,
#: estimation, input
FIGS = {"case1": (6, 7, 8, 9, 10, 11, 12), "case2": (13, 14, 15, 16, 17, 18, 19)}


@dataclass
class Task:
    case: str
    label: str                      # IBTSMC, ABTSMC, IBC or IBTSMC_no_aw
    controller: str
    preset: str
    mode: str
    out: str
    sets: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        return f"{self.case}/{self.label}"

    def command(self, scenario: str) -> str:
        cmd = f"cdvsim run {scenario} --controller {self.controller}"
        if self.preset:
            cmd += f" --preset {self.preset}"
        if self.mode != "cosim":
            cmd += f" --mode {self.mode}"
        for s in self.sets:
            cmd += f" --set {s}"
        return cmd + " --no-plots"


def scenario_arg(case: str) -> str:
    from .scenario import find_scenario
    return str(find_scenario(case))


def _display_path(p: str) -> str:
    try:
        return os.path.relpath(p)
    except ValueError:
        return p


# --- worker (a separate process) ---------------------------------------------------------

_QUEUE = None


def _init(queue) -> None:
    """In a worker process: the parent decides what a Ctrl-C does (it ends the pool)."""
    import signal
    global _QUEUE
    _QUEUE = queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_task(task: Task, stop_time: float | None = None) -> dict:
    """One run, as `cdvsim run` does it; never raises (a failure is in the summary)."""
    from . import run_cmd
    t0 = time.perf_counter()
    try:
        prep = run_cmd.prepare(scenario_arg(task.case), task.controller, task.preset, task.sets)
        if stop_time is not None:
            prep = run_cmd.shorten(prep, stop_time)
        q = _QUEUE

        def progress(k, n):
            if q is not None:
                q.put((task.key, k, n))
        run_cmd.clear_outputs(Path(task.out))
        result = run_cmd.execute(prep, task.mode, progress=progress)
        summ = run_cmd.write_outputs(prep, result, Path(task.out), task.mode, plots=False)
    except Exception as err:  # reported in the table, never a traceback
        summ = {"scenario": task.case, "controller": task.controller, "preset": task.preset,
                "mode": task.mode, "status": "failed", "message": f"{type(err).__name__}: {err}",
                "errors": {}, "estimation": {}}
    summ["label"] = task.label
    summ["shortened"] = stop_time is not None
    try:
        summ["command"] = task.command(_display_path(scenario_arg(task.case)))
    except Exception:
        summ["command"] = task.command(task.case)
    summ["out"] = task.out
    summ["task_wall_time_s"] = time.perf_counter() - t0
    return summ


# --- the parent --------------------------------------------------------------------------

def make_tasks(out: Path, preset: str | None, mode: str, cases=CASES,
               compensator: bool = True) -> list[Task]:
    tasks = []
    for case in cases:
        for c in CONTROLLERS:
            tasks.append(Task(case, c, c, preset, mode, str(out / case / c)))
        if compensator:
            tasks.append(Task(case, NO_AW, "IBTSMC", preset, mode, str(out / case / NO_AW),
                              [f"controller.{AW_SWITCH}=false"]))
    return tasks


class Progress:
    def __init__(self, tasks: list[Task], stream=None):
        stream = stream if stream is not None else sys.stderr
        self.frac = {t.key: 0.0 for t in tasks}
        self.done: set[str] = set()
        self.t0 = time.perf_counter()
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0

    def update(self, key: str, k: int, n: int) -> None:
        self.frac[key] = k / n if n else 1.0
        now = time.perf_counter()
        if self.tty and now - self.last > 0.2:
            self.last = now
            total = sum(self.frac.values()) / len(self.frac)
            running = [f"{k} {100 * f:3.0f}%" for k, f in self.frac.items()
                       if 0 < f < 1 and k not in self.done]
            line = (f"\rreproduce {100 * total:5.1f}%  [{len(self.done)}/{len(self.frac)} done]"
                    f"  {now - self.t0:5.0f} s  " + "  ".join(running))
            self.stream.write(line[:160].ljust(160))
            self.stream.flush()

    def finished(self, summ: dict, key: str) -> None:
        self.done.add(key)
        self.frac[key] = 1.0
        el = time.perf_counter() - self.t0
        msg = f"{key}: {summ.get('status')} ({summ.get('task_wall_time_s', 0):.1f} s)"
        if summ.get("status") != "ok":
            msg += f": {summ.get('message')}"
        if self.tty:
            self.stream.write("\r" + " " * 160 + "\r")
        self.stream.write(f"[{len(self.done)}/{len(self.frac)}] {el:5.0f} s  {msg}\n")
        self.stream.flush()


def run_all(tasks: list[Task], jobs: int, stop_time: float | None = None,
            results: dict[str, dict] | None = None) -> dict[str, dict]:
    """Run the tasks in `jobs` processes; returns key -> summary. The summaries are put into
    `results` as the runs finish, so that a caller interrupted (resumable.Interrupted) keeps
    those of the finished runs; the unfinished ones are ended with the pool."""
    progress = Progress(tasks)
    results = {} if results is None else results
    if jobs <= 1:
        global _QUEUE
        _QUEUE = None
        for t in tasks:
            summ = run_task(t, stop_time)
            results[t.key] = summ
            progress.finished(summ, t.key)
        return results
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with ctx.Pool(processes=jobs, initializer=_init, initargs=(queue,)) as pool:
        pending = {t.key: pool.apply_async(run_task, (t, stop_time)) for t in tasks}
        while pending:
            until = time.perf_counter() + 0.25
            while time.perf_counter() < until:   # drain progress messages for a moment
                try:
                    key, k, n = queue.get(timeout=0.05)
                except Exception:
                    continue
                progress.update(key, k, n)
            for key in [k for k, r in pending.items() if r.ready()]:
                summ = pending.pop(key).get()
                results[key] = summ
                progress.finished(summ, key)
    return results


# --- figures and report ------------------------------------------------------------------

def _series(summ: dict):
    from .plots import Series
    p = Path(summ["out"]) / "results.csv"
    if not p.is_file():
        return None
    cols, t, data = metrics.read_csv(p)
    return Series(summ["label"] if summ["label"] in CONTROLLERS else summ["label"], cols, t, data)


def _case_runs(results: dict[str, dict], case: str) -> tuple[list, list]:
    """(the case's recorded runs as Series, in CONTROLLERS order; their summaries with
    metrics)."""
    runs = [s for s in (_series(results[f"{case}/{c}"]) for c in CONTROLLERS
                        if f"{case}/{c}" in results) if s is not None]
    summs = [results[f"{case}/{c}"] for c in CONTROLLERS if f"{case}/{c}" in results
             and results[f"{case}/{c}"].get("errors")]
    return runs, summs


def _main_run(runs: list):
    """The run the single-controller figures show: I-BTSMC's, else the first."""
    return next((r for r in runs if r.label == "IBTSMC"), runs[0])


def _title(case: str) -> str:
    return "Case 1" if case == "case1" else ("Case 2" if case == "case2" else case)


def case_figures(out: Path, results: dict[str, dict], case: str) -> list[Path]:
    """Figs. 6-12 (Case 1) or 13-19 (Case 2) of `case` from its runs' results.csv."""
    from . import plots
    f = FIGS.get(case, FIGS["case1"])
    runs, summs = _case_runs(results, case)
    if not runs:
        return []
    w = next((s["window"] for s in summs if s.get("window")), [10.0, 20.0])
    title = _title(case)
    zoom = (w[0], min(w[0] + 0.5, w[1]))

    def name(n, what):
        return out / f"fig{n:02d}_{case}_{what}.png"
    plots.tracking(runs, name(f[0], "tracking"), f"{title}: tracking (Fig. {f[0]})", zoom)
    plots.errors(runs, name(f[1], "errors_z1-z3"), f"{title}: tracking errors z1-z3 "
                 f"(Fig. {f[1]})", (1, 2, 3), zoom=tuple(w))
    plots.errors(runs, name(f[2], "errors_z4-z6"), f"{title}: tracking errors z4-z6 "
                 f"(Fig. {f[2]})", (4, 5, 6), zoom=tuple(w))
    ok = [s for s in summs if s.get("status") == "ok"] or summs
    plots.bars(ok, name(f[3], "steady_state_z1-z3"), f"{title}: steady state z1-z3 "
               f"(Fig. {f[3]})", (1, 2, 3))
    plots.bars(ok, name(f[4], "steady_state_z4-z6"), f"{title}: steady state z4-z6 "
               f"(Fig. {f[4]})", (4, 5, 6))
    ib = _main_run(runs)
    plots.estimation(ib, name(f[5], "estimation"), f"{title}: disturbance estimation, "
                     f"{ib.name} (Fig. {f[5]})")
    tau_max = next((s.get("tau_max") for s in summs if s.get("tau_max")), None)
    no_aw = _series(results[f"{case}/{NO_AW}"]) if f"{case}/{NO_AW}" in results else None
    inputs = [ib] + ([no_aw] if no_aw is not None else [])
    plots.control_input(inputs, name(f[6], "input"), f"{title}: control input (Fig. {f[6]})",
                        tau_max, labels=["I-BTSMC with compensator",
                                         "I-BTSMC without compensator"][:len(inputs)],
                        zoom=(float(ib.t[0]), float(min(ib.t[0] + 2.0, ib.t[-1]))))
    return sorted(out.glob(f"fig*_{case}_*.png"))


def tension_figure(out: Path, results: dict[str, dict], cases=CASES) -> list[Path]:
    """Fig. 20: the cable tensions of each case's main run."""
    from . import plots
    runs, titles = [], []
    for case in cases:
        # (only the main run's results.csv is read, when it is there)
        ib = _series(results[f"{case}/IBTSMC"]) if f"{case}/IBTSMC" in results else None
        if ib is None:
            case_runs, _ = _case_runs(results, case)
            ib = _main_run(case_runs) if case_runs else None
        if ib is not None:
            runs.append(ib)
            titles.append(f"{_title(case)}: cable tensions, {ib.name}")
    if not runs:
        return []
    plots.tensions(runs, out / "fig20_tensions.png", titles)
    return [out / "fig20_tensions.png"]


def figures(out: Path, results: dict[str, dict], cases=CASES, jobs: int = 1) -> list[Path]:
    """Every figure (each case's, then Fig. 20); with jobs > 1 drawn in that many processes
    (plots.draw): each job reads its runs' results.csv."""
    from . import plots
    drawn = [(case_figures, (out, results, c), {}) for c in cases]
    drawn.append((tension_figure, (out, results, cases), {}))
    return [p for paths in plots.draw(drawn, jobs) for p in paths]


def _aw_effect(a: dict, b: dict) -> str:
    """What the compensator changes: max |w| with it, max |u_with - u_without|."""
    import numpy as np
    sa, sb = _series(a), _series(b)
    if sa is None or sb is None or not sa.has("controller.u") or not sb.has("controller.u"):
        return ""
    n = min(len(sa.t), len(sb.t))
    du = float(np.max(np.abs(sa["controller.u"][:n] - sb["controller.u"][:n]))) if n else 0.0
    w = float(np.max(np.abs(sa["controller.w"]))) if sa.has("controller.w") else None
    text = f"; max |u_with - u_without| = {du:.3g} N.m"
    if w is not None:
        text += f", max |w| = {w:.3g}"
    if du == 0.0:
        text += " (identical: the compensator never acts in this run)"
    return text


def _fmt(v, spec=".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def _presets(results: dict) -> str:
    return ", ".join(sorted({str(r.get("preset")) for r in results.values()})) or "?"


def _machine() -> str:
    from .bench import machine
    m = machine()
    return f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"


def report(out: Path, results: dict[str, dict], preset: str | None, mode: str, wall: float,
           cases=CASES) -> str:
    short = any(r.get("shortened") for r in results.values())
    lines = ["# Reproduction of the paper's Sec. IV (Cases 1 and 2)", "",
             *(["**Shortened horizon (--stop-time): not the paper's 20 s; the commands below "
                "run the full horizon.**", ""] if short else []),
             f"Generated by `cdvsim reproduce` (preset `{preset or _presets(results)}`, mode "
             f"`{mode}`) in {wall:.0f} s on {_machine()}. Every number below is the run's "
             "`metrics.json` (the same code as `cdvsim run`); the command next to each run "
             "reproduces it alone (without `--no-plots` it also draws its figures).", "",
             "Metrics: over the steady-state window, mean |z_i|, max |z_i| and the mean square "
             "error of the controller's tracking errors z1..z6 (Figs. 9-10, 16-17); RMS of "
             "d_i_hat - d_i for the disturbance observers (Figs. 11, 18); the time with "
             "|u| >= tau_m over the whole run (Figs. 12, 19).", ""]
    for case in cases:
        title = {"case1": "Case 1 (Sec. IV.B)", "case2": "Case 2 (Sec. IV.C)"}.get(case, case)
        rs = [results[f"{case}/{c}"] for c in CONTROLLERS if f"{case}/{c}" in results]
        if not rs:
            continue
        w = next((r["window"] for r in rs if r.get("window")), None)
        lines += [f"## {title}", "", f"Steady-state window: {w[0]:g}-{w[1]:g} s." if w else "", ""]
        lines += ["| controller | status | metric | z1 | z2 | z3 | z4 | z5 | z6 |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            for key, lab in (("mean_abs", "mean abs"), ("max_abs", "max abs"), ("mse", "MSE")):
                vals = [_fmt(r.get("errors", {}).get(f"z{i}", {}).get(key)) for i in range(1, 7)]
                lines.append(f"| {r['label']} | {r['status']} | {lab} | " + " | ".join(vals) + " |")
        lines += ["", "| controller | RMS d2 err | RMS d4 err | RMS d6 err | saturated (s) | "
                  "wall (s) | command |", "|---|---|---|---|---|---|---|"]
        for r in rs + ([results[f"{case}/{NO_AW}"]] if f"{case}/{NO_AW}" in results else []):
            est = r.get("estimation", {})
            lines.append(
                f"| {r['label']} | " + " | ".join(_fmt(est.get(d, {}).get("rms_error"))
                                                 for d in ("d2", "d4", "d6"))
                + f" | {_fmt(r.get('saturated_time_s'))} | {_fmt(r.get('wall_time_s'), '.1f')} | "
                f"`{r['command']}` |")
        failed = [r for r in rs + ([results.get(f"{case}/{NO_AW}")] if results.get(f"{case}/{NO_AW}")
                                   else []) if r["status"] != "ok"]
        for r in failed:
            lines.append(f"\n**{r['label']} failed**: {r.get('message')}")
        # claim 1: I-BTSMC smallest steady-state errors
        ok = {r["label"]: r for r in rs if r["status"] == "ok"}
        lines.append("")
        if "IBTSMC" in ok and len(ok) > 1:
            for key, lab in (("mean_abs", "mean |z1|"), ("max_abs", "max |z1|"), ("mse", "MSE z1")):
                v = {c: ok[c]["errors"]["z1"][key] for c in ok}
                best = min(v, key=lambda c: v[c])
                lines.append(f"- smallest {lab}: {best} ({', '.join(f'{c} {_fmt(x)}' for c, x in v.items())})")
        else:
            lines.append("- the comparison of the controllers needs I-BTSMC and at least one other "
                         "completed run")
        if f"{case}/{NO_AW}" in results and "IBTSMC" in ok:
            a, b = ok["IBTSMC"], results[f"{case}/{NO_AW}"]
            lines.append(f"- anti-windup compensator: saturated {_fmt(a.get('saturated_time_s'))} s "
                         f"with, {_fmt(b.get('saturated_time_s'))} s without (switch "
                         f"`controller.{AW_SWITCH}`)" + _aw_effect(a, b))
        figs = sorted(p.name for p in out.glob(f"fig*_{case}_*.png"))
        if figs:
            lines += ["", "Figures: " + ", ".join(f"[{n}]({n})" for n in figs)]
        lines.append("")
    if (out / "fig20_tensions.png").is_file():
        lines += ["## Cable tensions (Sec. IV.D)", "", "[fig20_tensions.png](fig20_tensions.png)", ""]
    text = "\n".join(lines)
    metrics.atomic_write(out / "report.md", text)
    return text


def _cmd_reproduce(args) -> int:
    if args.preset is not None and args.preset not in PRESETS:
        raise UsageError(f"--preset: unknown preset {args.preset!r} (known: {', '.join(PRESETS)})")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: {args.jobs} must be >= 1")
    if args.stop_time is not None and not args.stop_time > 0:
        raise UsageError(f"--stop-time: {args.stop_time} must be > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from . import run_cmd
    # resolve and build every FMU once, here, before the workers start
    for case in CASES:
        for c in CONTROLLERS:
            run_cmd.prepare(scenario_arg(case), c, args.preset, [])
    tasks = make_tasks(out, args.preset, args.mode)
    jobs = args.jobs or min(len(tasks), os.cpu_count() or 1)
    t0 = time.perf_counter()
    results: dict[str, dict] = {}
    with StopGuard() as guard:
        try:
            run_all(tasks, jobs, args.stop_time, results)
        except Interrupted as stop:
            guard.stop()
            # the finished runs, each DIR/<case>/<label>/ of its own; no figures or report
            # from an incomplete set
            metrics.write_json(out / "summary.json", {k: results[k] for k in sorted(results)})
            print(f"cdvsim reproduce: interrupted by {stop.name}: {len(results)} of "
                  f"{len(tasks)} runs finished and kept ({', '.join(sorted(results)) or 'none'}; "
                  f"listed in {out / 'summary.json'}); run the command again for all of them",
                  file=sys.stderr)
            return stop.exit_status
        metrics.write_json(out / "summary.json", {k: results[k] for k in sorted(results)})
        sys.stderr.write("drawing figures ...\n")
        try:
            figures(out, results, jobs=jobs)
            wall = time.perf_counter() - t0
            report(out, results, args.preset, args.mode, wall)
        except Interrupted as stop:
            guard.stop()
            print(f"cdvsim reproduce: interrupted by {stop.name} while drawing the figures: "
                  f"all {len(results)} runs finished and kept (listed in {out / 'summary.json'}); "
                  f"the figures and report.md are incomplete; run the command again for them",
                  file=sys.stderr)
            return stop.exit_status
    failed = [k for k, r in results.items() if r.get("status") != "ok"]
    print(f"{out / 'report.md'}: {len(results) - len(failed)}/{len(results)} runs ok, "
          f"{wall:.0f} s")
    if failed:
        print(f"cdvsim reproduce: failed runs: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="both cases with the three controllers: figures "
                       "(Figs. 6-20) and report.md",
                       description="Run the paper's Cases 1 and 2 with I-BTSMC, A-BTSMC and I-BC "
                       "(and I-BTSMC without anti-windup) in parallel processes; write the "
                       "figures and report.md. Exit 0 when every run completed, 1 otherwise.")
    p.add_argument("--out", default="results", metavar="DIR", help="output folder (default results)")
    p.add_argument("--preset", metavar="|".join(PRESETS), help="controller preset "
                   "(default: the scenario's, tuned)")
    p.add_argument("--mode", default="cosim", choices=("cosim", "monolithic"))
    p.add_argument("--jobs", type=int, metavar="N", help="parallel processes (default: cores)")
    p.add_argument("--stop-time", type=float, metavar="S",
                   help="shorter horizon for a quick look (window = its second half)")
    p.set_defaults(func=_cmd_reproduce)
