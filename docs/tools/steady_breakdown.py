"""Where a steady communication step of plant + controller goes, in process (no FMI).

The numbers of docs/cases_bench.md's breakdowns: the scenario's plant and controller slave
classes (the FMUs' Python, as `--mode monolithic` runs them) connected as `cdvsim bench`'s
plain loop connects the FMUs (x1..x6 to the controller, u to the plant's tau), stepped past the
transient, then timed per step with each listed method wrapped in a timer (inclusive times;
the wrappers add about 0.2 us per call), and the compiled straight-line functions (cdv_autodiff)
timed alone on the inputs of the last step (the best of 5 timeit repeats). The chain and the
estimator's prediction are also timed where the loop calls them ("..., in the loop"): the same
function costs more there than alone, where the processor's caches and predictors hold only it.

    python docs/tools/steady_breakdown.py [--controller IBTSMC] [--warmup 3000] [--steps 6000]
    python docs/tools/steady_breakdown.py --plain     # the whole step alone, no wrappers
    python docs/tools/steady_breakdown.py --budget    # what 2 x the floor leaves the models
    python docs/tools/steady_breakdown.py --interference  # the two, alternating, cost more

`--budget`: cdvsim bench's rows "floor", "plain C" and "in process C" alone, alternating,
`--repeat` times over the first 5 s of Case 1: the floor (bench's two trivial FMUs), the plant +
controller FMUs in bench's plain loop, and the same calls to their slave classes in process (no
FMI). The FMI path's own cost is the FMU loop less the in-process loop; the floor includes the
trivial models' Python (a few us), so the budget is an upper bound: 2 x floor less the FMI path
is what plant, estimator and controller together may cost in process (bench.budget_of).

`--interference`: the floor's FMU step (its four FMI calls and two doSteps) alone, a steady
in-process step of plant + controller alone, and the two alternating (one of each per step),
alternately `--repeat` times: what the alternation costs beyond the sum of the two (the
processor's caches and predictors shared by the two working sets; the FMI path of the project's
FMUs costs more than the floor's whole step by about this much).

Instructions per step, which do not depend on the load of a shared machine (an A/B of two
trees that times cannot resolve): the steps alone under callgrind, Collected / steps,

    valgrind --tool=callgrind --collect-atstart=no --toggle-collect=builtin_eval \
        --callgrind-out-file=/dev/null python docs/tools/steady_breakdown.py --count-only --steps 1000
"""
from __future__ import annotations

import argparse
import time
import timeit

from cdvsim.fmus.controller import cdv_chain_core as chain
from cdvsim.fmus.controller import cdv_controller_core as core
from cdvsim.fmus.controller import cdv_state_estimator as est
from cdvsim.fmus.plant import cdv_plant_model as plant
from cdvsim.master import run_cmd
from cdvsim.master.slaves import InProcessSlave

#: (class, method, label): timed inclusively; an indented label is a part of the one above
METHODS = [
    (core.Controller, "output", "Controller.output (u at t_k)"),
    (est.StateEstimator, "correct", "  StateEstimator.correct"),
    (est.StateEstimator, "rate_sigma", "  StateEstimator.rate_sigma"),
    (core.Controller, "_shaped", "  Controller._shaped"),
    (chain.ChainCore, "output", "  ChainCore.output"),
    (chain.ChainCore, "evaluate", "    ChainCore.evaluate (compiled chain + torque terms)"),
    (core.Controller, "_outputs", "  Controller._outputs"),
    (core.Controller, "advance", "Controller.advance (t_k -> t_k+1)"),
    (chain.ChainCore, "advance", "  ChainCore.advance"),
    (est.StateEstimator, "predict", "  StateEstimator.predict"),
    (est.StateEstimator, "adaptive_gains", "    StateEstimator.adaptive_gains"),
    (est.StateEstimator, "_observe_noise", "    StateEstimator._observe_noise"),
    (est.StateEstimator, "_detect_jump", "    StateEstimator._detect_jump"),
    (core.Controller, "_adapt_radius", "  Controller._adapt_radius"),
]


def _timed(acc: dict, label: str, fn):
    clock = time.perf_counter

    def wrapper(*args, **kwargs):
        t0 = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[label] += clock() - t0
    wrapper.__wrapped__ = fn
    return wrapper


def pair(scenario: str, controller: str, stop_time: float, sets=(), step_size=None):
    """The scenario's plant and controller slaves, initialised with its start values, and
    their value references: (plant, controller, plant x1..x6, controller x1..x6, [u],
    [plant tau]) (also docs/tools/host_orders.py's hosts)."""
    prep = run_cmd.prepare(scenario, controller, None, list(sets), step_size=step_size)
    sl = {k: InProcessSlave(prep.scenario.components[k].fmu, k) for k in ("plant", "controller")}
    for k, s in sl.items():
        s.setup_experiment(0.0, stop_time)
        if prep.bound.start_values.get(k):
            s.set_start_values(prep.bound.start_values[k])
    for s in sl.values():
        s.enter_initialization_mode()
    for s in sl.values():
        s.exit_initialization_mode()
    pv = [sl["plant"].variables[f"x{i}"].vr for i in range(1, 7)]
    cv = [sl["controller"].variables[f"x{i}"].vr for i in range(1, 7)]
    return (sl["plant"].slave, sl["controller"].slave, pv, cv,
            [sl["controller"].variables["u"].vr], [sl["plant"].variables["tau"].vr])


def steady_pair(controller: str, warmup: int, h: float = 1e-3, stop_time: float = 60.0):
    """(plant slave, controller slave, run) with run(n) taking n more steps of the plain
    loop's order, after `warmup` steps."""
    P, C, pv, cv, uv, tv = pair("case1", controller, stop_time)
    k = 0

    def run(n):
        nonlocal k
        for _ in range(n):
            t = k * h
            C.set_real(cv, P.get_real(pv))
            P.set_real(tv, C.get_real(uv))
            P.do_step(t, h)
            C.do_step(t, h)
            k += 1

    run(warmup)
    return P, C, run


def block_times(run, steps: int) -> list:
    """us per step of 7 blocks of steps / 3 steps each of run(n), sorted (the median is [3])."""
    n = max(1, steps // 3)
    blocks = []
    for _ in range(7):
        t0 = time.perf_counter()
        run(n)
        blocks.append((time.perf_counter() - t0) / n * 1e6)
    return sorted(blocks)


def breakdown(controller: str = "IBTSMC", warmup: int = 3000, steps: int = 6000,
              h: float = 1e-3) -> dict:
    """{label: us per step}; "step" the whole step with the wrappers in place."""
    P, C, run = steady_pair(controller, warmup, h)
    k = warmup + steps + 1   # (the step of the compiled functions' timing below)
    acc = {label: 0.0 for _, _, label in METHODS}
    saved = [(cls, name, getattr(cls, name)) for cls, name, _ in METHODS]
    slave_calls = [("plant", P, "get_real"), ("plant", P, "set_real"), ("plant", P, "do_step"),
                   ("controller", C, "set_real"), ("controller", C, "get_real"),
                   ("controller", C, "do_step")]
    for inst, obj, name in slave_calls:
        acc[f"{inst} slave {name}"] = 0.0
    # the compiled chain and prediction timed where the loop calls them, against the same
    # functions alone below (the processor's caches and predictors then hold only them)
    ctrl = C.ctrl
    cc, e = ctrl.core, ctrl.est
    chains = dict(cc._compiled)
    in_loop = {"compiled chain, in the loop": 0.0}
    if e is not None:
        in_loop["compiled prediction, in the loop"] = 0.0
    acc.update(in_loop)
    try:
        for (cls, name, fn), (_, _, label) in zip(saved, METHODS):
            setattr(cls, name, _timed(acc, label, fn))
        for inst, obj, name in slave_calls:
            setattr(obj, name, _timed(acc, f"{inst} slave {name}", getattr(obj, name)))
        for key, fn in chains.items():
            cc._compiled[key] = _timed(acc, "compiled chain, in the loop", fn)
        if e is not None:
            e._predict = _timed(acc, "compiled prediction, in the loop", e.__dict__["_predict"])
        t0 = time.perf_counter()
        run(steps)
        total = time.perf_counter() - t0
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)
        for _, obj, name in slave_calls:
            obj.__dict__.pop(name, None)
        cc._compiled.update(chains)
        if e is not None:
            e._predict = e._predict.__wrapped__
    out = {"step": 1e6 * total / steps}
    out.update({label: 1e6 * v / steps for label, v in acc.items()})
    # the compiled functions alone, on the inputs of the last step
    captured = {}
    key = (cc.fast, bool(cc._dhat_rate) and cc._two)
    fn = cc._compiled[key]
    cc._compiled[key] = lambda inputs: captured.setdefault("chain", list(inputs)) and fn(inputs)
    try:
        run(1)
    finally:
        cc._compiled[key] = fn
    funcs = {"compiled chain": (fn, captured["chain"])}
    if cc.fast in cc._est_fn:   # (only with the uncertainty input: A-BTSMC has none)
        funcs["compiled observer model"] = (cc._est_fn[cc.fast], [*P.x, *cc.S])
    if e is not None:
        funcs["compiled prediction"] = (e._predict, (*e.x, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                     0.0, 0.5 * h, h, h))
    funcs["compiled plant RK4 step"] = (plant.step_function(P.p, P.case, 0),
                                        (*P.x, 0.0, k * h, (k + 0.5) * h, (k + 1) * h, h))
    for label, (f, args) in funcs.items():
        n = 5000
        out[label] = 1e6 * min(timeit.repeat(lambda: f(args), number=n, repeat=5)) / n
    return out


def budget(controller: str = "IBTSMC", repeat: int = 3, steps: int = 5000,
           h: float = 1e-3) -> dict:
    """Medians (us per step) of the floor, the FMU loop and the in-process loop over the first
    `steps` steps, measured alternately (cdvsim bench's plain_loop, its rows "floor", "plain
    C" and "in process C" alone), and bench's 2 x budget of them (bench.budget_of)."""
    import statistics
    import tempfile
    from pathlib import Path

    from cdvsim.master import bench

    fmus, conns, sv = bench.scenario_pair("case1", controller, pair=True)
    names, _, _ = bench.scenario_pair("case1", controller, pair=True, names=True)
    rows = {"floor": [], f"plain {controller}": [], f"in process {controller}": []}
    with tempfile.TemporaryDirectory(prefix="cdvsim_floor_") as tmp:
        floor = bench.floor_pair(Path(tmp))
        for _ in range(repeat):
            rows["floor"].append(bench.plain_loop(floor, bench.PAIR_CONNECTIONS, {}, steps, h,
                                                  algorithm="jacobi"))
            rows[f"plain {controller}"].append(bench.plain_loop(fmus, conns, sv, steps, h))
            rows[f"in process {controller}"].append(
                bench.plain_loop(names, conns, sv, steps, h, in_process=True))
    us = {k: 1e6 * statistics.median(v) for k, v in rows.items()}
    out = dict(us)
    out["ratio"] = us[f"plain {controller}"] / us["floor"]
    out.update(bench.budget_of(us, controller))
    return out


def interference(controller: str = "IBTSMC", repeat: int = 5, steps: int = 4000,
                 h: float = 1e-3, warmup: int = 3000) -> dict:
    """Medians (us per step) of the floor's FMU step alone, the steady in-process step of plant
    + controller alone, the two alternating, and the alternation's cost beyond their sum."""
    import statistics
    import tempfile
    from pathlib import Path

    from cdvsim.master import bench
    from cdvsim.master.slaves import FmuSlave

    with tempfile.TemporaryDirectory(prefix="cdvsim_floor_") as tmp:
        sl = {i: FmuSlave(path, i) for i, path in bench.floor_pair(Path(tmp)).items()}
        try:
            for s in sl.values():
                s.setup_experiment(0.0, None)
            for s in sl.values():
                s.enter_initialization_mode()
            for s in sl.values():
                s.exit_initialization_mode()
            P, C = sl["plant"].fmu, sl["controller"].fmu
            pv = [sl["plant"].variables[f"x{i}"].vr for i in range(1, 7)]
            cv = [sl["controller"].variables[f"x{i}"].vr for i in range(1, 7)]
            uv, tv = [sl["controller"].variables["u"].vr], [sl["plant"].variables["tau"].vr]

            def floor_step(t):   # the plain loop's calls (Jacobi order, as bench's floor)
                x, u = P.getReal(pv), C.getReal(uv)
                C.setReal(cv, x)
                P.setReal(tv, u)
                P.doStep(t, h)
                C.doStep(t, h)
            _, _, models = steady_pair(controller, warmup, h)

            def alone_floor():
                t0 = time.perf_counter()
                for k in range(steps):
                    floor_step(k * h)
                return time.perf_counter() - t0

            def alone_models():
                t0 = time.perf_counter()
                models(steps)
                return time.perf_counter() - t0

            def alternating():
                t0 = time.perf_counter()
                for k in range(steps):
                    floor_step(k * h)
                    models(1)
                return time.perf_counter() - t0
            rows = {"floor FMUs alone": alone_floor, "models in process alone": alone_models,
                    "the two alternating": alternating}
            samples = {k: [] for k in rows}
            for _ in range(repeat):
                for k, fn in rows.items():
                    samples[k].append(fn() / steps)
        finally:
            for s in sl.values():
                s.free()
    out = {k: 1e6 * statistics.median(v) for k, v in samples.items()}
    out["alternation beyond the sum"] = (out["the two alternating"] - out["floor FMUs alone"]
                                         - out["models in process alone"])
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="IBTSMC")
    ap.add_argument("--warmup", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--count-only", action="store_true",
                    help="only the steps, inside eval(): the region that callgrind's "
                    "--toggle-collect=builtin_eval counts (instructions per step, see the "
                    "module docstring)")
    ap.add_argument("--plain", action="store_true",
                    help="only the whole step, without the wrappers: the median over 7 blocks "
                    "of --steps / 3 steps, in us")
    ap.add_argument("--budget", action="store_true",
                    help="the floor, the FMU loop and the in-process loop, alternating, and "
                    "what 2 x the floor leaves the models in process (see the docstring)")
    ap.add_argument("--interference", action="store_true",
                    help="the floor's FMU step and the models' in-process step, alone and "
                    "alternating (see the docstring)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="--budget, --interference: repeats (median)")
    a = ap.parse_args(argv)
    if a.interference:
        for label, v in interference(a.controller, max(a.repeat, 1)).items():
            print(f"| {label} | {v:.2f} |")
        return
    if a.budget:
        for label, v in budget(a.controller, a.repeat).items():
            print(f"| {label} | {v:.2f} |")
        return
    if a.plain:
        _, _, run = steady_pair(a.controller, a.warmup)
        blocks = block_times(run, a.steps)
        print(f"steady step in process: median {blocks[3]:.1f} us (blocks {blocks[0]:.1f}-{blocks[-1]:.1f})")
        return
    if a.count_only:
        _, _, run = steady_pair(a.controller, a.warmup)
        eval("run(n)", {"run": run, "n": a.steps})
        return
    for label, us in breakdown(a.controller, a.warmup, a.steps).items():
        print(f"| {label} | {us:.2f} |")


if __name__ == "__main__":
    main()
