"""Two conditions of docs/robustness.md that no table row covers: runs longer than the
paper's 20 s, and a winch weaker than the paper's 500 N.m.

    python docs/tools/conditions.py [--workers 2]

Long runs: Case 1 (x1d = 1 + t) to 100 s, ideal and behind the row-2 noise, the default
presets; max |plant.x1 - x1d| over [10, 20], [20, 40], [40, 60] and [60, 100] s in cm, and the
same with D13 off (`controller.sample_rule=false`: the robust terms' layer as printed).
(Case 2's reference is a parabola after 15 s: extended past 20 s it reverses and runs back
at up to 8 m/s, not a path; it is not run.)

Weaker winch: Case 2 with the plant's torque limit tau_max = 300 and 200 N.m, the controller
told (`controller.tau_m`) or not, and not told with D17 off (`controller.limit_id=false`);
max |plant.x1 - x1d| over [10, 20] s in cm, "diverged" when a run fails or errs by more than
1 m; the same through the hydraulic winch (its `actuator.tau_max`, Case 2 and realistic Case
2, I-BTSMC), also with D15 off; at 300 N.m not told and told at a 5 ms step, and under a
Jacobi host (the `jacobi` master) at 1 ms; and I-BTSMC at 300 N.m with the levers that were
tried.
"""
from __future__ import annotations

import argparse
import math
import tempfile
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from cdvsim.master import run_cmd
from cdvsim.master.robustness import DIVERGED_M as DIVERGED
from grid import print_table
from jacobi_grid import jacobi_copy

CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
WINDOWS = ((10.0, 20.0), (20.0, 40.0), (40.0, 60.0), (60.0, 100.0))


def errors(job):
    """(job, [max |x1 - x1d| (m) per window that the run covers], status); job = (scenario,
    controller, sets, t_end[, communication step])."""
    scenario, controller, sets, t_end = job[:4]
    prep = run_cmd.prepare(scenario, controller, None, list(sets), stop_time=t_end,
                           step_size=job[4] if len(job) > 4 else None)
    res = run_cmd.execute(prep, mode="monolithic")
    t = np.asarray(res.times)
    if res.status != "ok" or len(t) < 2:
        return job, None, res.status
    ref = run_cmd.reference_of(prep)
    e = np.asarray(res.rows)[:, res.columns.index("plant.x1")] - np.array([ref(v) for v in t])
    out = []
    for t0, t1 in WINDOWS:
        m = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
        if t1 <= t_end + 1e-9 and m.any():
            out.append(float(np.max(np.abs(e[m]))))
    return job, out, res.status


def _cm(e) -> str:
    return "diverged" if e is None or not math.isfinite(e) or e > DIVERGED else f"{100 * e:.3g}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    long_jobs = [(s, c, r, 100.0) for s in ("case1", "case1_sensors") for c in CONTROLLERS
                 for r in ((), ("controller.sample_rule=false",))]
    off = "controller.limit_id=false"
    weak = [(), ("plant.tau_max=300", off), ("plant.tau_max=300",),
            ("plant.tau_max=300", "controller.tau_m=300"), ("plant.tau_max=200", off),
            ("plant.tau_max=200",), ("plant.tau_max=200", "controller.tau_m=200")]
    weak_jobs = [(s, c, w, 20.0) for s in ("case2", "case2_sensors") for c in CONTROLLERS for w in weak]
    winch = [(f"actuator.tau_max={L}",) + x for L in (300, 200)
             for x in ((off,), (), (f"controller.tau_m={L}",),
                       (f"controller.tau_m={L}", "controller.limit_rule=false"))]
    winch_jobs = [(s, "IBTSMC", w, 20.0) for s in ("case2_hydraulic", "case2_realistic")
                  for w in winch]
    tmp = tempfile.mkdtemp()
    jac = {c: str(jacobi_copy(c, Path(tmp))) for c in ("case2", "case2_sensors")}
    told = ("plant.tau_max=300", "controller.tau_m=300")
    both = (("plant.tau_max=300",), told)   # 300 N.m not told / told
    host_jobs = ([(c, "IBTSMC", w, 20.0, 0.005) for c in ("case2", "case2_sensors") for w in both]
                 + [(jac[c], "IBTSMC", w, 20.0) for c in ("case2", "case2_sensors")
                    for w in both])
    levers = [("controller.clamp_integral=true",), ("controller.lambda=10",),
              ("controller.act_bw=40",), ("controller.aw_start=true",),
              ("controller.est_jump_lambda=1",)]
    lever_jobs = [("case2", "IBTSMC", told + lv, 20.0)
                  for lv in levers] + [("case2", "IBTSMC", lv, 20.0) for lv in levers]
    with Pool(a.workers) as pool:
        out = {job: (e, st) for job, e, st in pool.imap_unordered(
            errors, long_jobs + weak_jobs + winch_jobs + host_jobs + lever_jobs)}

    def first(job) -> str:   # max |x1 - x1d| over [10, 20] s, in cm
        return _cm((out[job][0] or [None])[0])

    print("Case 1 to 100 s, max |x1 - x1d| in cm per window (D13 off in the second line):\n")
    print_table(["scenario", "controller", "D13"] + [f"[{a:g}, {b:g}] s" for a, b in WINDOWS],
                [[job[0], job[1], "off" if job[2] else "on"]
                 + [_cm(v) for v in (out[job][0] or [None] * len(WINDOWS))] for job in long_jobs])
    print("\nCase 2 through a weaker winch, max |x1 - x1d| over [10, 20] s in cm:\n")
    print_table(["scenario", "controller", "500 N.m", "300 N.m, not told, D17 off",
                 "300 N.m, not told", "300 N.m, told", "200 N.m, not told, D17 off",
                 "200 N.m, not told", "200 N.m, told"],
                [[s, c] + [first((s, c, w, 20.0)) for w in weak]
                 for s in ("case2", "case2_sensors") for c in CONTROLLERS])
    print("\nI-BTSMC through the hydraulic winch of the given limit (actuator.tau_max), max |x1 - "
          "x1d| over [10, 20] s in cm:\n")
    print_table(["scenario", "limit", "not told, D17 off", "not told", "told", "told, D15 off"],
                [[s, f"{L} N.m"] + [first((s, "IBTSMC", w, 20.0)) for w in winch
                                    if w[0] == f"actuator.tau_max={L}"]
                 for s in ("case2_hydraulic", "case2_realistic") for L in (300, 200)])
    print("\nI-BTSMC at 300 N.m, not told / told, at a 5 ms step (Gauss-Seidel) and under a "
          "Jacobi host at 1 ms, max |x1 - x1d| over [10, 20] s in cm:\n")
    print_table(["scenario", "5 ms", "Jacobi host, 1 ms"],
                [[c, " / ".join(first((c, "IBTSMC", w, 20.0, 0.005)) for w in both),
                  " / ".join(first((jac[c], "IBTSMC", w, 20.0)) for w in both)]
                 for c in ("case2", "case2_sensors")])
    print("\nI-BTSMC, Case 2, ideal sensors, with one lever set: at 300 N.m (told) / at 500 N.m:\n")
    print_table(["lever", "300 N.m", "500 N.m"],
                [[f"`{' '.join(lv)}`", first(("case2", "IBTSMC", told + lv, 20.0)),
                  first(("case2", "IBTSMC", lv, 20.0))] for lv in levers])

if __name__ == "__main__":
    main()
