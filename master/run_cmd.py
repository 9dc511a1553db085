"""`cdvsim run SCENARIO`: one scenario, co-simulated (FMI) or monolithic, with its results.

Writes DIR/results.csv, DIR/metrics.json and the run's figures. Exit status 0 when the run
completed, 1 when it failed (an FMU error, a divergence; the partial results are kept and
metrics.json says "failed"), 2 for bad input. The functions `prepare`, `execute` and
`write_outputs` are shared with `reproduce`, `bench` and `sweep`.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from . import build, metrics
from .errors import UsageError
from .scenario import (CONTROLLER, PLANT, Bound, ScenarioError, apply_overrides, bind,
                       divides, find_scenario, load_scenario)

MODES = ("cosim", "monolithic")


@dataclass
class Prepared:
    bound: Bound
    fmus: dict[str, Path]                 # instance -> FMU file
    variables: dict[str, dict]            # instance -> name -> Variable

    @property
    def scenario(self):
        return self.bound.scenario

    def start_value(self, inst: str, name: str, default=None):
        """The value a variable starts with: the scenario's, else the model's start."""
        if name in self.bound.start_values.get(inst, {}):
            return self.bound.start_values[inst][name]
        v = self.variables.get(inst, {}).get(name)
        if v is None or v.start is None:
            return default
        return v.start


def resolve_fmus(sc) -> dict[str, Path]:
    """The FMU file of every component: project FMUs are built on demand (when missing or
    built from other sources, build.ensure_fmu) into the build folder; other names are paths to .fmu files,
    relative to the scenario file."""
    out = {}
    project = [c.fmu for c in sc.components.values() if c.fmu in build.FMU_SOURCES]
    try:
        built = build.ensure_fmus(project) if project else {}
    except Exception as err:  # a failing build is not bad input
        raise BuildError(f"building FMU(s) {', '.join(dict.fromkeys(project))} failed: "
                         f"{err}") from err
    for inst, c in sc.components.items():
        if c.fmu in built:
            out[inst] = built[c.fmu]
            continue
        p = Path(c.fmu).expanduser()
        if not p.is_absolute():
            p = sc.path.parent / p
        if p.suffix != ".fmu" or not p.is_file():
            raise ScenarioError(f"{sc.path}: components.{inst}.fmu: unknown FMU {c.fmu!r} "
                                f"(project FMUs: {', '.join(build.FMU_SOURCES)}; or a path to "
                                "an .fmu file)")
        out[inst] = p
    return out


class BuildError(RuntimeError):
    pass


def prepare(scenario: str | Path, controller: str | None = None, preset: str | None = None,
            sets: list[str] | None = None, step_size: float | None = None,
            stop_time: float | None = None) -> Prepared:
    """The scenario loaded, overridden (--controller, --preset, --set; `step_size`, `stop_time`:
    another communication step or end, s, the step dividing the run) and bound to its FMUs'
    variables."""
    from .slaves import load_fmu, variables_from_model_description

    sc = apply_overrides(load_scenario(find_scenario(scenario)), controller, preset, sets)
    if step_size is not None or stop_time is not None:
        h = sc.step_size if step_size is None else float(step_size)
        t1 = sc.stop_time if stop_time is None else float(stop_time)
        if not divides(h, sc.start_time, t1):
            raise ScenarioError(f"{sc.path}: step size {h} s does not divide "
                                f"stop_time - start_time = {t1 - sc.start_time} s")
        sc = replace(sc, step_size=h, stop_time=t1)
    fmus = resolve_fmus(sc)
    variables = {}
    for inst, p in fmus.items():
        try:
            md, _ = load_fmu(p)
        except Exception as err:
            raise ScenarioError(f"{sc.path}: components.{inst}.fmu: cannot read {p}: {err}") from None
        variables[inst] = variables_from_model_description(md)
    return Prepared(bind(sc, variables), fmus, variables)


def execute(prep: Prepared, mode: str = "cosim", progress=None, profile: bool = False):
    """Run the prepared scenario; returns a cosim.RunResult (status "ok" or "failed")."""
    b, sc = prep.bound, prep.scenario
    if mode not in MODES:
        raise UsageError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")
    from .cosim import Connection, Master, RunResult
    from .slaves import FmuSlave, InProcessSlave, SlaveError

    if mode == "monolithic":
        check_monolithic(prep)
    slaves = {}
    try:
        for inst, path in prep.fmus.items():
            slaves[inst] = (InProcessSlave(sc.components[inst].fmu, inst) if mode == "monolithic"
                            else FmuSlave(path, inst))
    except SlaveError as err:
        for s in slaves.values():
            s.free()
        cols = [f"{i}.{v}" for i, v in b.record]
        return RunResult(cols, [], [], status="failed", error=str(err))
    try:
        master = Master(slaves, [Connection(s, d) for s, d in b.connections], sc.step_size,
                        sc.stop_time, sc.start_time, sc.algorithm, sources=b.sources,
                        record=b.record, start_values=b.start_values, profile=profile)
    except ValueError as err:  # an algebraic loop, or an inconsistency bind() let through
        for s in slaves.values():
            s.free()
        raise ScenarioError(f"{sc.path}: {err}") from None
    return master.run(progress=progress)


def check_monolithic(prep: Prepared) -> None:
    """--mode monolithic runs the project's FMU slave classes in this process: every component
    must be one of them (not an FMU file)."""
    for inst, c in prep.scenario.components.items():
        if c.fmu not in build.FMU_SOURCES:
            raise ScenarioError(f"{prep.scenario.path}: --mode monolithic: components.{inst}.fmu "
                                f"= {c.fmu!r} is not one of the project's FMUs "
                                f"({', '.join(build.FMU_SOURCES)})")


def shorten(prep: Prepared, stop_time: float) -> Prepared:
    """A shorter horizon (tests, quick looks): stop at stop_time (on the step grid), the
    window becomes the second half of the run. Changes `prep` itself, and returns it."""
    from dataclasses import replace
    sc = prep.scenario
    n = max(1, round((stop_time - sc.start_time) / sc.step_size))
    stop = sc.start_time + n * sc.step_size
    prep.bound.scenario = replace(sc, stop_time=stop,
                                  window=(sc.start_time + (stop - sc.start_time) / 2, stop))
    return prep


ACTUATOR = "actuator"


def tau_max_of(prep: Prepared) -> float | None:
    """The torque limit that acts on u: the actuator's (instance `actuator`, e.g. the
    HydraulicWinch, whose scenarios lift the plant's own limit) if there is one, else the
    plant's."""
    inst = ACTUATOR if prep.start_value(ACTUATOR, "tau_max") is not None else PLANT
    v = prep.start_value(inst, "tau_max")
    return float(v) if v is not None else None


def reference_of(prep: Prepared):
    """x1d(t) of the scenario, for the true tracking error: the controller's built-in
    reference for trajectory_case 1 or 2 (the one definition, cdv_reference.reference),
    the input table driving controller.x1d for trajectory_case 0; None otherwise (the
    metrics then use a recorded controller.x1d, if any)."""
    if CONTROLLER not in prep.scenario.components:
        return None
    case = prep.start_value(CONTROLLER, "trajectory_case")
    if case in (1, 2):
        from ..fmus.controller.cdv_reference import reference
        return lambda t: reference(t, case)[0]
    return prep.bound.sources.get((CONTROLLER, "x1d"))


def summary(prep: Prepared, result, mode: str) -> dict:
    sc = prep.scenario
    comp = sc.components.get(CONTROLLER)
    m = metrics.compute(result.columns, result.times, result.rows, sc.window, sc.step_size,
                        tau_max_of(prep), reference_of(prep))
    return {
        "scenario": sc.name,
        "controller": comp.fmu if comp else None,
        "preset": prep.start_value(CONTROLLER, "preset") if comp else None,
        "mode": mode,
        "window": list(sc.window),
        "status": result.status,
        "errors": m["errors"],
        "estimation": m["estimation"],
        "saturated_time_s": m["saturated_time_s"],
        "tau_s_rms": m["tau_s_rms"],
        "wall_time_s": result.wall_time_s,
        "tau_max": tau_max_of(prep),
        "message": result.error,
        "step_size": sc.step_size,
        "steps": sc.n_steps,
        "steps_completed": max(0, len(result.times) - 1),
        "scenario_file": str(sc.path),
    }


def write_outputs(prep: Prepared, result, out: Path, mode: str, plots: bool = True,
                  label: str | None = None, processes: int = 1) -> dict:
    """results.csv, metrics.json and (optionally) the run's figures in `out` (drawn in
    `processes` processes: plots.draw)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics.write_csv(out / "results.csv", result.columns, result.times, result.rows)
    summ = summary(prep, result, mode)
    if plots and result.times:
        from . import plots as plotting
        try:
            plotting.run_figures(out, summ, result.columns, result.times, result.rows,
                                 tau_max_of(prep), processes)
        except Exception as err:  # a figure must never hide the run's numbers
            summ["plot_error"] = f"{type(err).__name__}: {err}"
    metrics.write_json(out / "metrics.json", summ)
    return summ


def clear_outputs(out: Path) -> None:
    """Remove a previous run's result files, so that an interrupted run leaves none that could
    pass as its result."""
    for name in ("results.csv", "metrics.json"):
        try:
            (Path(out) / name).unlink()
        except FileNotFoundError:
            pass


def default_out(prep: Prepared, mode: str) -> Path:
    sc = prep.scenario
    comp = sc.components.get(CONTROLLER)
    parts = [sc.name] + ([comp.fmu] if comp else []) + ([str(prep.start_value(CONTROLLER, "preset"))]
                                                       if comp else []) + [mode]
    return Path("out") / "_".join(parts)


def progress_printer(label: str):
    """A one-line stderr progress display (only on a terminal)."""
    if not sys.stderr.isatty():
        return None
    t0 = time.perf_counter()

    def show(k: int, n: int) -> None:
        el = time.perf_counter() - t0
        sys.stderr.write(f"\r{label}: {100.0 * k / n:5.1f}%  {el:6.1f} s")
        if k >= n:
            sys.stderr.write("\n")
        sys.stderr.flush()
    return show


def _stopped_error():
    """The exception a progress callback raises to end a run early: both masters catch it
    (the co-simulation master catches SlaveError, the monolithic one ValueError) and return
    the rows recorded so far."""
    from .slaves import SlaveError

    class RunStopped(SlaveError, ValueError):
        pass
    return RunStopped


def interruptible(progress, guard):
    """A progress callback that ends the run at the next communication point it reports
    after a signal (about every 1 % of the run); `progress` (or None) is shown meanwhile."""
    stopped_error = _stopped_error()
    raised = []

    def callback(k: int, n: int) -> None:
        if guard.stop_requested and not raised and k < n:
            raised.append(k)
            raise stopped_error("master", "run", None, "interrupted")
        if progress is not None:
            progress(k, n)
    callback.stopped = raised
    return callback


def _cmd_run(args) -> int:
    from .resumable import StopGuard, signal_name

    with StopGuard() as guard:     # until the run starts, a signal stops at once (nothing to keep)
        prep = prepare(args.scenario, args.controller, args.preset, args.set)
        out = Path(args.out) if args.out else default_out(prep, args.mode)
        clear_outputs(out)
        progress = interruptible(progress_printer(prep.scenario.name), guard)
        with guard.shielded():     # from here on a signal ends the run and keeps its rows
            try:
                result = execute(prep, args.mode, progress=progress)
            except BuildError as err:
                print(f"cdvsim run: error: {err}", file=sys.stderr)
                return 1
            if progress.stopped:
                guard.stop()
                result.status = "interrupted"
                t = result.times[-1] if result.times else prep.scenario.start_time
                result.error = f"interrupted by {signal_name(guard.signum)} at t = {t:.9g} s"
            # (the figures in two processes where there are two cores: about 1 s of 2.5)
            summ = write_outputs(prep, result, out, args.mode, plots=not args.no_plots,
                                 processes=min(2, os.cpu_count() or 1))
        if progress.stopped:
            print(f"cdvsim run: {result.error}: partial results in {out} (results.csv, "
                  f"{len(result.times)} of {summ['steps'] + 1} points; metrics.json status "
                  "\"interrupted\")", file=sys.stderr)
            return 128 + guard.signum
        # a signal after the last step: the run is complete, its outputs are written
    z1 = summ["errors"]["z1"]["mean_abs"]
    if result.status == "ok":
        print(f"{out}: ok, {summ['steps']} steps in {result.wall_time_s:.2f} s"
              + (f", mean |z1| over {summ['window']} = {z1:.3g} m" if z1 is not None else ""))
        return 0
    print(f"cdvsim run: run failed: {result.error} (partial results in {out})", file=sys.stderr)
    return 1


def register(sub) -> None:
    from .scenario import CONTROLLERS, PRESETS
    p = sub.add_parser("run", help="run one scenario (co-simulation or monolithic)",
                       description="Run a scenario file and write results.csv, metrics.json "
                       "and figures. Exit 0 = completed, 1 = the run failed, 2 = bad input.")
    p.add_argument("scenario", help="scenario file (TOML), or the name of a bundled one (case1)")
    p.add_argument("--controller", metavar="|".join(CONTROLLERS),
                   help="FMU of the instance 'controller'")
    p.add_argument("--preset", metavar="|".join(PRESETS), help="the controller's preset")
    p.add_argument("--mode", default="cosim", choices=MODES,
                   help="cosim: FMUs on the fmpy master (default); monolithic: the same model "
                   "and controller functions in one process without FMI")
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="INSTANCE.VAR=VALUE",
                   help="start values of parameters or inputs (--set a.x=1 b.y=2, repeatable)")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/<scenario>_...)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=_cmd_run)
