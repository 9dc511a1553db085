"""The hydraulic winch's cost per 1 ms communication step, in process (no FMI): `rk4_steps`
over one step, with the default parameters (10 internal steps) and with the drum speed
connected as the coupled and realistic scenarios have it (J_load = 200, Q_n = 0.0439: 20
internal steps). Medians of --repeat timings of 1000 steps (docs/cases_bench.md).

    python docs/tools/winch_cost.py [--repeat 7]
"""
from __future__ import annotations

import argparse
import statistics
import time

from cdvsim.fmus.hydraulic import cdv_hydraulic_model as hm

CASES = (("default", {}), ("drum speed connected", {"J_load": 200.0, "Q_n": 0.0439}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args()
    for label, kw in CASES:
        p = hm.HydraulicParams(**kw)
        m, h = p.step_length(1e-3)
        rest = 5.0 if p.J_load > 0.0 else None     # the load observer's torque, N.m
        x = [0.1, 1e6, 0.01] + ([0.2] if rest is not None else []) + [0.0]
        times = []
        for _ in range(a.repeat):
            t = time.perf_counter()
            for _ in range(1000):
                hm.rk4_steps(x, 200.0, 0.2, h, m, p, rest)
            times.append((time.perf_counter() - t) * 1e3)   # us per step
        print(f"{label}: {m} internal steps, {statistics.median(times):.1f} us per 1 ms step "
              f"(median of {a.repeat})")


if __name__ == "__main__":
    main()
