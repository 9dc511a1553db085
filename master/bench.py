"""`cdvsim bench`: what a communication step costs, against the FMI floor.

Measured in one run, so that the ratios compare numbers taken under the same load:

* floor: two trivial pythonfmu FMUs of the project's interface shapes (`FloorPlant`: input
  tau, outputs x1..x6; `FloorController`: inputs x1..x6, output u), built by bench itself, in
  the plain loop;
* plain loop: set inputs, get outputs, doStep, nothing recorded, fmpy's FMU2Slave calls in the
  Gauss-Seidel order of the scenario's connections: the floor pair, the plant with each
  controller, and the hydraulic scenario (plant, winch, controller);
* whole run: `cdvsim run SCENARIO --no-plots` as a separate process (interpreter start,
  imports, instantiation, recording every variable of the scenario, results.csv, metrics),
  per step of the run, for Case 1 with each controller and the hydraulic scenario;
* libcosim: the exported Case 1 with each controller in libcosimpy (if installed), and the
  floor's two trivial FMUs in libcosim (its own cost per step, the rows' reference);
* monolithic: `--mode monolithic` (the same functions without FMI).

`--set INST.VAR=VALUE` (as `cdvsim run --set`) applies a start value to every run of the
project's FMUs (not to the floor): what a configuration costs against the same floor, e.g.
`--set controller.state_estimator=false`.

Every number is the median of `--repeat` runs; the runs of one repeat are taken one after the
other (alternating), so a change of load hits all of them. The table shows each row's range of
samples and each ratio's range over the repeats (the ratio of one repeat's samples): on a shared
VM the scatter within one run can be as large as a goal's margin.
"""
from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import build, metrics
from .errors import UsageError

CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
#: goals of issue 10: plain loop of plant + controller <= 2 x floor; whole run <= 1.3 x plain
GOAL_PLAIN = 2.0
GOAL_WHOLE = 1.3


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}", "load_average": load}


# --- the plain loop ----------------------------------------------------------------------

def plain_loop(fmus: dict, connections, start_values: dict, steps: int, h: float = 1e-3,
               algorithm: str = "gauss-seidel", in_process: bool = False) -> float:
    """Seconds per step of the plain fmpy loop over `steps` steps: the FMUs (instance ->
    path) instantiated and initialized with their start values, then per step the connected
    outputs read and the inputs set in the order of `algorithm`, and every FMU stepped. (The
    floor's trivial FMUs declare no dependencies, so they take the Jacobi order: the same
    calls per step, one get and one set per FMU.) `in_process`: fmus maps instance -> the
    project's FMU name, and the same calls go to its slave class in this process (get_real,
    set_real, do_step, as pythonfmu's wrapper makes them), without FMI: the models' own cost."""
    from .cosim import Connection, Master
    from .slaves import FmuSlave, InProcessSlave

    slaves = {inst: (InProcessSlave(fmu, inst) if in_process else FmuSlave(fmu, inst))
              for inst, fmu in fmus.items()}
    try:
        master = Master(slaves, [Connection(s, d) for s, d in connections], h, steps * h,
                        algorithm=algorithm, start_values=start_values)
        for name, s in slaves.items():
            s.setup_experiment(0.0, steps * h)
            if start_values.get(name):
                s.set_start_values(start_values[name])
        for s in slaves.values():
            s.enter_initialization_mode()
        for s in slaves.values():
            s.exit_initialization_mode()

        def calls(s):   # (getReal, setReal, doStep) of fmpy's FMU2Slave or the slave class
            return ((s.slave.get_real, s.slave.set_real, s.slave.do_step) if in_process
                    else (s.fmu.getReal, s.fmu.setReal, s.fmu.doStep))
        plan = []
        for a in master.actions:
            s = slaves[a.instance]
            vrs = [s.variables[x].vr for x in a.names]
            get, set_, _ = calls(s)
            plan.append((a.kind == "get", get if a.kind == "get" else set_, vrs, a.slots))
        steppers = [calls(s)[2] for s in slaves.values()]
        vals = [0.0] * master.n_slots
        t0 = time.perf_counter()
        for k in range(steps):
            t = k * h
            for is_get, call, vrs, slots in plan:
                if is_get:
                    vals[slots[0]:slots[-1] + 1] = call(vrs)
                else:
                    call(vrs, [vals[i] for i in slots])
            for do_step in steppers:
                do_step(t, h)
        wall = time.perf_counter() - t0
        failed = [f"{i}: {s.slave._failure}" for i, s in slaves.items()
                  if in_process and s.slave._failure is not None]
        if failed:   # (an FMU's failed doStep raises in fmpy; the slave class returns False)
            raise RuntimeError(f"the in-process plain loop failed: {'; '.join(failed)}")
        return wall / steps
    finally:
        for s in slaves.values():
            s.free()


#: the interface both pairs are connected by in the plain loop: x1..x6 to the controller, u
#: to the plant's tau (the shape of the floor; the scenarios also connect tau_s)
PAIR_CONNECTIONS = ([(("plant", f"x{i}"), ("controller", f"x{i}")) for i in range(1, 7)]
                    + [(("controller", "u"), ("plant", "tau"))])


def floor_pair(out_dir: Path) -> dict:
    paths = build.ensure_fmus(build.FLOOR_SOURCES, out_dir)
    return {"plant": paths["FloorPlant"], "controller": paths["FloorController"]}


def scenario_pair(scenario: str, controller: str | None, pair: bool, names: bool = False,
                  sets=()):
    """(FMUs, connections, start values) of a scenario with `sets` (--set INST.VAR=VALUE); with
    `pair`, its plant and controller connected as the floor is (PAIR_CONNECTIONS), else with
    the scenario's connections. FMUs: instance -> path, or with `names` -> the project's FMU
    name (plain_loop's in_process)."""
    from . import run_cmd
    prep = run_cmd.prepare(scenario, controller, None, list(sets))
    if pair:
        fmus = {k: (prep.scenario.components[k].fmu if names else prep.fmus[k])
                for k in ("plant", "controller")}
        sv = {k: prep.bound.start_values.get(k, {}) for k in fmus}
        return fmus, PAIR_CONNECTIONS, sv
    return prep.fmus, list(prep.bound.connections), prep.bound.start_values


# --- whole run, libcosim, monolithic -----------------------------------------------------

def whole_run(scenario: str, controller: str | None, sets=()) -> float:
    """Seconds per step of `cdvsim run SCENARIO --no-plots [--set ...]` as a process of its own."""
    from . import run_cmd
    n = run_cmd.prepare(scenario, controller, None, list(sets)).scenario.n_steps
    with tempfile.TemporaryDirectory(prefix="cdvsim_bench_") as tmp:
        cmd = [sys.executable, "-m", "cdvsim.master.cli", "run", scenario, "--out", tmp,
               "--no-plots"] + (["--controller", controller] if controller else [])
        cmd += [a for s in sets for a in ("--set", s)]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[2:])} failed: {r.stderr.strip().splitlines()[-1:]}")
    return wall / n


def libcosim_floor(fmus: dict, steps: int) -> float | None:
    """Seconds per step of the floor's two trivial FMUs in libcosim, connected as PAIR_CONNECTIONS
    (None without libcosimpy): libcosim's own cost per step with pythonfmu FMUs, against which
    its project rows compare (libcosim steps the FMUs from its worker threads)."""
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimSlave import CosimLocalSlave
    except ImportError:
        return None
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_step_size(step_size=round(1e-3 * 1e9))
    index = {inst: ex.add_local_slave(CosimLocalSlave(str(path), inst)) for inst, path in fmus.items()}
    refs = {inst: {v.name.decode(): v.reference for v in ex.slave_variables(i)}
            for inst, i in index.items()}
    for (si, sv), (di, dv) in PAIR_CONNECTIONS:
        ex.connect_real_variables(index[si], refs[si][sv], index[di], refs[di][dv])
    t0 = time.perf_counter()
    ok = ex.simulate_until(target_time=round(steps * 1e-3 * 1e9))
    wall = time.perf_counter() - t0
    if not ok:
        raise RuntimeError("libcosim run of the floor FMUs failed")
    return wall / steps


def libcosim_run(scenario: str, controller: str, steps: int, sets=()) -> float | None:
    """Seconds per step of the exported scenario (with `sets`) in libcosim (None without
    libcosimpy). (An FMU whose initialization fails ends this process here: libcosim lets its
    cosim::error escape. bench runs the plain loops of the same configuration first, where
    such a failure is reported.)"""
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    except ImportError:
        return None
    from . import export, run_cmd
    log_output_level(CosimLogLevel.ERROR)
    with tempfile.TemporaryDirectory(prefix="cdvsim_bench_cosim_") as tmp:
        export.export(run_cmd.prepare(scenario, controller, None, list(sets)), Path(tmp))
        ex = CosimExecution.from_osp_config_file(osp_path=str(Path(tmp) / "OspSystemStructure.xml"))
        t0 = time.perf_counter()
        ok = ex.simulate_until(target_time=round(steps * 1e-3 * 1e9))
        wall = time.perf_counter() - t0
    if not ok:
        raise RuntimeError(f"libcosim run of {scenario} with {controller} failed")
    return wall / steps


def monolithic_run(scenario: str, controller: str, steps: int, sets=()) -> float:
    from . import run_cmd
    prep = run_cmd.shorten(run_cmd.prepare(scenario, controller, None, list(sets)), steps * 1e-3)
    r = run_cmd.execute(prep, "monolithic")
    if r.status != "ok":
        raise RuntimeError(f"monolithic run failed: {r.error}")
    return r.wall_time_s / steps


# --- the benchmark -----------------------------------------------------------------------

def bench(repeat: int = 3, plain_seconds: float = 5.0, controllers=CONTROLLERS,
          hydraulic: str = "case1_hydraulic", scenario: str = "case1",
          whole: bool = True, cosim: bool = True, sets=()) -> dict:
    """The measurements of the module docstring, `repeat` times each, alternating; `sets`
    (--set INST.VAR=VALUE) apply to every run of the project's FMUs (not to the floor)."""
    steps = round(plain_seconds / 1e-3)
    sets = list(sets)
    with tempfile.TemporaryDirectory(prefix="cdvsim_floor_") as tmp:
        floor = floor_pair(Path(tmp))
        jobs = {"floor": lambda: plain_loop(floor, PAIR_CONNECTIONS, {}, steps,
                                            algorithm="jacobi")}
        if cosim:
            jobs["libcosim floor"] = lambda: libcosim_floor(floor, steps)
        pairs = {}
        for c in controllers:
            pairs[c] = scenario_pair(scenario, c, pair=True, sets=sets)
        pairs["hydraulic"] = scenario_pair(hydraulic, None, pair=False, sets=sets)
        for name, (fmus, conns, sv) in pairs.items():
            jobs[f"plain {name}"] = (lambda f=fmus, c=conns, s=sv: plain_loop(f, c, s, steps))
        # the same loop on the slave classes in this process: the models' own cost, and what
        # is left of the FMI path (the 2 x budget below)
        main = controllers[0]
        names, conns, sv = scenario_pair(scenario, main, pair=True, names=True, sets=sets)
        jobs[f"in process {main}"] = lambda: plain_loop(names, conns, sv, steps, in_process=True)
        for c in controllers:
            jobs[f"monolithic {c}"] = (lambda c=c: monolithic_run(scenario, c, steps, sets))
            if cosim:
                jobs[f"libcosim {c}"] = (lambda c=c: libcosim_run(scenario, c, steps, sets))
            if whole:
                jobs[f"whole {c}"] = (lambda c=c: whole_run(scenario, c, sets))
        if whole:
            jobs["whole hydraulic"] = lambda: whole_run(hydraulic, None, sets)
        samples: dict[str, list] = {k: [] for k in jobs}
        for _ in range(repeat):
            for k, fn in jobs.items():
                samples[k].append(fn())
    us = {k: (None if any(v is None for v in vs) else 1e6 * statistics.median(vs))
          for k, vs in samples.items()}
    out = {"machine": machine(), "repeat": repeat, "plain_steps": steps, "sets": sets,
           "us_per_step": us,
           "samples_us": {k: [None if v is None else 1e6 * v for v in vs]
                          for k, vs in samples.items()},
           "ratios": {}}
    fl = us["floor"]
    for name in list(controllers) + ["hydraulic"]:
        out["ratios"][f"plain {name} / floor"] = us[f"plain {name}"] / fl
        if whole:
            out["ratios"][f"whole {name} / plain {name}"] = us[f"whole {name}"] / us[f"plain {name}"]
    if cosim and us.get("libcosim floor"):
        for c in controllers:
            if us.get(f"libcosim {c}") is not None:
                out["ratios"][f"libcosim {c} / libcosim floor"] = us[f"libcosim {c}"] / us["libcosim floor"]
    out["ratio_samples"] = {k: ratio_samples(out, k) for k in out["ratios"]}
    out["budget_controller"] = controllers[0]
    out["budget"] = budget_of(us, controllers[0])
    return out


def budget_of(us: dict, controller: str) -> dict:
    """What the plain-loop goal leaves the models (us per step, from bench's medians): the FMI
    path of the pair = its plain loop less the same loop in process; GOAL_PLAIN x the floor less
    that path is the models' budget in process, against their measured cost."""
    plain, inproc = us[f"plain {controller}"], us[f"in process {controller}"]
    fmi = plain - inproc
    return {"FMI path": fmi, "models in process": inproc,
            f"models' budget at {GOAL_PLAIN:g} x the floor": GOAL_PLAIN * us["floor"] - fmi}


def goal_of(ratio: str) -> float | None:
    """Issue 10's goals: the plain loop of plant + I-BTSMC <= 2 x the floor; every whole run
    <= 1.3 x its plain loop. The other ratios are reported without a goal."""
    if ratio == "plain IBTSMC / floor":
        return GOAL_PLAIN
    if ratio.startswith("whole "):
        return GOAL_WHOLE
    return None


def _spread(values, digits: int = 1) -> str:
    vals = [v for v in values if v is not None]
    return f"{min(vals):.{digits}f}-{max(vals):.{digits}f}" if vals else "n/a"


def ratio_samples(b: dict, ratio: str) -> list:
    """The ratio `a / b` of bench's dict in each repeat (the samples of one repeat are taken
    one after the other): the scatter within the run behind the ratio of the medians."""
    num, den = (x.strip() for x in ratio.split(" / "))
    s = b["samples_us"]
    return [x / y for x, y in zip(s.get(num, []), s.get(den, []))
            if x is not None and y is not None]


def spans_goal(samples, goal: float) -> bool:
    """Whether a ratio's repeats lie on both sides of its goal: the machine's scatter within
    the run is as large as the margin, and the median's verdict could have gone either way."""
    vals = [v for v in samples if v is not None]
    return bool(vals) and min(vals) <= goal < max(vals)


def table(b: dict) -> str:
    mc, us = b["machine"], b["us_per_step"]
    load = f", load average {mc['load_average']:.1f}" if mc.get("load_average") is not None else ""
    lines = [f"{mc['cpu']}, {mc['cores']} cores, Python {mc['python']}{load}; medians of "
             f"{b['repeat']} (plain loops over {b['plain_steps']} steps of 1 ms)"
             + (f"; the project's FMUs with --set {', '.join(b['sets'])}" if b.get("sets") else ""),
             "",
             "| what | us per step | samples |", "|---|---|---|"]
    for k, v in us.items():
        lines.append(f"| {k} | {'n/a' if v is None else f'{v:.1f}'} | "
                     f"{_spread(b['samples_us'].get(k, []))} |")
    lines += ["", "| ratio | measured | per repeat | goal |", "|---|---|---|---|"]
    for k, v in b["ratios"].items():
        goal = goal_of(k)
        verdict = ("none" if goal is None else
                   f"<= {goal} {'(met)' if v <= goal else '(NOT met)'}")
        if goal is not None and spans_goal(b["ratio_samples"][k], goal):
            # the verdict is the median's; the repeats alone would have given both
            verdict += ", the repeats on both sides"
        lines.append(f"| {k} | {v:.3f} | {_spread(b['ratio_samples'][k], 3)} | {verdict} |")
    if b.get("budget"):
        lines += ["", f"| plant + {b['budget_controller']}, per step | us |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in b["budget"].items()]
    return "\n".join(lines)


def _cmd_bench(args) -> int:
    if args.repeat < 1:
        raise UsageError(f"--repeat: {args.repeat} must be >= 1")
    if not args.plain_seconds > 0:
        raise UsageError(f"--plain-seconds: {args.plain_seconds} must be > 0")
    try:
        b = bench(args.repeat, args.plain_seconds, whole=not args.no_whole,
                  cosim=not args.no_libcosim, sets=args.set)
    except RuntimeError as err:
        print(f"cdvsim bench: {err}", file=sys.stderr)
        return 1
    text = table(b)
    print(text)
    if args.out:
        out = Path(args.out)
        metrics.write_json(out / "bench.json", b)
        metrics.atomic_write(out / "bench.md", text + "\n")
    return 0


def register(sub) -> None:
    p = sub.add_parser("bench", help="cost per step against the FMI floor (plain loop, whole "
                       "run, libcosim, monolithic)",
                       description="Measure, in one run, the cost per communication step of "
                       "two trivial FMUs (the floor), of the project's FMUs in the same plain "
                       "fmpy loop, of whole `cdvsim run` processes, of libcosim and of the "
                       "monolithic mode; print medians and the ratios against the goals.")
    p.add_argument("--repeat", type=int, default=3, help="runs of each measurement (median)")
    p.add_argument("--plain-seconds", type=float, default=5.0, metavar="S",
                   help="simulated seconds of each plain loop, libcosim and monolithic run "
                   "(default 5)")
    p.add_argument("--no-whole", action="store_true", help="skip the whole-process runs")
    p.add_argument("--no-libcosim", action="store_true", help="skip libcosim")
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="INSTANCE.VAR=VALUE",
                   help="start values for every run of the project's FMUs (plain loops, in "
                   "process, monolithic, libcosim, whole runs; not the floor), as `cdvsim run "
                   "--set`: what a configuration costs, e.g. controller.state_estimator=false "
                   "(--set a.x=1 b.y=2, repeatable)")
    p.add_argument("--out", metavar="DIR", help="also write DIR/bench.json and DIR/bench.md")
    p.set_defaults(func=_cmd_bench)
