"""What the estimator's Riccati solutions cost in a run behind noisy sensors, and the 3 x 3
solver against the list code it replaced (docs/cases_bench.md, twelfth round).

    python docs/tools/riccati_share.py [--stop-time 8] [--models 3000]

Runs: the bundled noisy scenarios, monolithic, shortened to --stop-time; for each, the wall
time of the run and the time spent in `solve_filter_dare` (every new cell of the adaptive
gains' tables: behind noise the fast gains' boost moves with the measured level, so their
tables are new at each update while a jump is being followed).

Solver: `--models` random axis models (dt 1e-4..1e-1 s, q and sigma over the grid's range
and beyond), each solved by the unrolled 3 x 3 path and by the list code (`_dare_doubling`,
any n); the mean time of each and whether every solution is the same bit for bit.
"""
from __future__ import annotations

import argparse
import random
import time

from cdvsim.fmus.controller import cdv_state_estimator as se
from cdvsim.master import run_cmd

SCENARIOS = ("case1_sensors", "case2_sensors", "case2_realistic", "case1")


def share(stop_time: float) -> None:
    spent = [0.0, 0]
    solve = se.solve_filter_dare

    def timed(*args, **kw):
        t = time.perf_counter()
        try:
            return solve(*args, **kw)
        finally:
            spent[0] += time.perf_counter() - t
            spent[1] += 1

    se.solve_filter_dare = timed
    try:
        print("| scenario | controller | run, s | in the Riccati solver, s | share | solves |")
        print("|---|---|---|---|---|---|")
        for scen in SCENARIOS:
            for ctrl in ("IBTSMC", "ABTSMC", "IBC"):
                spent[:] = [0.0, 0]
                prep = run_cmd.shorten(run_cmd.prepare(scen, ctrl, None, []), stop_time)
                t = time.perf_counter()
                res = run_cmd.execute(prep, "monolithic")
                wall = time.perf_counter() - t
                print(f"| {scen} | {ctrl} | {wall:.2f} | {spent[0]:.3f} | "
                      f"{100.0 * spent[0] / wall:.1f} % | {spent[1]} |"
                      + ("" if res.status == "ok" else f" {res.status}"))
    finally:
        se.solve_filter_dare = solve


def solver(models: int) -> None:
    rng = random.Random(1)
    t_fast = t_list = 0.0
    same = 0
    for _ in range(models):
        A, Q = se.axis_model(10.0 ** rng.uniform(-4, -1), 10.0 ** rng.uniform(-6, 2),
                             10.0 ** rng.uniform(-6, 4), 1)
        r_pos, r_rate = 10.0 ** rng.uniform(-14, -2), 10.0 ** rng.uniform(-12, 0)
        t = time.perf_counter()
        a = se._dare_doubling3(A, Q, r_pos, r_rate, 1e-13, 200)
        t_fast += time.perf_counter() - t
        t = time.perf_counter()
        b = se._dare_doubling(A, Q, r_pos, r_rate, 1e-13, 200)
        t_list += time.perf_counter() - t
        same += [v.hex() for r in a for v in r] == [v.hex() for r in b for v in r]
    print(f"\n{models} models: 3 x 3 path {1e6 * t_fast / models:.0f} us, list code "
          f"{1e6 * t_list / models:.0f} us per solution ({t_list / t_fast:.2f} x); "
          f"{same} of {models} the same bit for bit")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stop-time", type=float, default=8.0)
    ap.add_argument("--models", type=int, default=3000)
    a = ap.parse_args()
    share(a.stop_time)
    solver(a.models)


if __name__ == "__main__":
    main()
