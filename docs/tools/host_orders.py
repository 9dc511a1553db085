"""Three orders in which a host can couple the plant and a controller FMU, and what D16
(`read_ahead`) does in each: docs/robustness.md's "Host orders" numbers.

Hand-written hosts on the FMUs' slave classes (in process, the scenario's start values), plant
state x1..x6 to the controller, u to the plant's tau, every t_k = k h:

* gauss-seidel: set x(t_k) into the controller, read u, set it into the plant, step both
  (this project's default master);
* jacobi: read x and u, then set them, then step both (libcosim's fixed-step algorithm, and
  this project's master with `algorithm = "jacobi"`): after the first step, u is read before
  the measurement of its instant;
* step-first: step the controller from t_k, read u, set it into the plant, step the plant from
  t_k, read x(t_k+1), set it into the controller: the plant's step from t_k gets the
  controller's output of t_k+1 (FMI's time of the outputs after doStep), read before the
  measurement of t_k+1.

The TRUE error max |x1 - x1d| over [10, 20] s in cm ("diverged" over 1 m or non-finite), with
D16 and held (`read_ahead = false`).

    python docs/tools/host_orders.py [--case case2] [--workers 2]
"""
from __future__ import annotations

import argparse
import math

from grid import cm, print_table, run_all
from steady_breakdown import pair

from cdvsim.fmus.controller.cdv_reference import reference

ORDERS = ("gauss-seidel", "jacobi", "step-first")
CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
STEPS = (0.001, 0.005, 0.01)
T_END, WINDOW = 20.0, 10.0


def run(case: str, controller: str, h: float, order: str, sets=()) -> list:
    """The plant's x1 at t_0 .. t_N under the host order."""
    P, C, pv, cv, uv, tv = pair(case, controller, T_END, sets, step_size=h)
    n = int(round(T_END / h))
    x1 = [P.get_real(pv)[0]]
    if order == "step-first":
        C.set_real(cv, P.get_real(pv))
    for k in range(n):
        t = k * h
        if order == "gauss-seidel":
            C.set_real(cv, P.get_real(pv))
            P.set_real(tv, C.get_real(uv))
            P.do_step(t, h)
            C.do_step(t, h)
        elif order == "jacobi":
            x, u = P.get_real(pv), C.get_real(uv)
            C.set_real(cv, x)
            P.set_real(tv, u)
            P.do_step(t, h)
            C.do_step(t, h)
        else:
            C.do_step(t, h)
            P.set_real(tv, C.get_real(uv))
            P.do_step(t, h)
            C.set_real(cv, P.get_real(pv))
        x1.append(P.get_real(pv)[0])
        if not math.isfinite(x1[-1]) or abs(x1[-1]) > 1e3:
            break
    return x1


def true_error(case: str, x1: list, h: float):
    c = int(case[-1])
    if len(x1) < int(round(T_END / h)) + 1:
        return None
    e = max(abs(v - reference(k * h, c)[0]) for k, v in enumerate(x1) if k * h >= WINDOW - 1e-9)
    return e if math.isfinite(e) else None


def cell(job):
    case, controller, h, order, held = job
    sets = ["controller.read_ahead=false"] if held else []
    return job, true_error(case, run(case, controller, h, order, sets), h)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="case2")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    jobs = [(a.case, k, h, o, held) for k in CONTROLLERS for h in STEPS for o in ORDERS
            for held in (False, True)]
    out = run_all(cell, jobs, a.workers)
    print(f"{a.case}: max |x1 - x1d| in cm over [10, 20] s by host order: D16 / held\n")
    rows = [[o, k] + [f"{cm(out[(a.case, k, h, o, False)])} / {cm(out[(a.case, k, h, o, True)])}"
                      for h in STEPS] for o in ORDERS for k in CONTROLLERS]
    print_table(["host order", "controller"] + [f"{1000 * h:g} ms" for h in STEPS], rows)


if __name__ == "__main__":
    main()
