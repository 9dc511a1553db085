"""The controllers behind late sensors: docs/robustness.md's "Sensor latency" table.

Every channel of `caseN_sensors.toml` late by the same latency (`sensors.delayK`, K = 1..6),
the noise exact (`sensors.sigmaK=0`), a tenth of row 2 (0.1 mm, 1 mm/s, 0.1 mrad, 1 mrad/s)
or row 2 (the scenario's), the latency declared to the controller (`controller.est_delayK`,
D9) or not (then the controller identifies the winch channels' latency, D11); monolithic, the
default (tuned) preset; the TRUE error max |plant.x1 - x1d| over [10, 20] s in cm, "diverged
(E m)" when it exceeds 1 m, "failed" when the run stopped (a non-finite state).

    python docs/tools/latency_grid.py [--workers 2] [--delays 0.002,0.005,0.01]

One cell by hand (I-BTSMC, Case 2, a tenth of row 2, 5 ms, declared; drop the est_delay sets
for the undeclared cell):

    cdvsim run scenarios/case2_sensors.toml --mode monolithic --no-plots \\
      $(for K in 1 2 3 4 5 6; do S=$([ $((K % 2)) = 1 ] && echo 1e-4 || echo 1e-3); \\
        echo --set sensors.sigma$K=$S --set sensors.delay$K=0.005 --set controller.est_delay$K=0.005; done)
"""
from __future__ import annotations

import argparse

from grid import diverged, print_table, run_all, true_error

CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
#: noise name -> the factor on row 2's sigmas (position channels 1 mm / 1 mrad, rates 1 cm/s
#: / 10 mrad/s)
NOISE = {"exact": 0.0, "0.1 x row 2": 0.1, "row 2": 1.0}


def sets(noise: float, delay: float, declared: bool) -> list[str]:
    out = []
    for k in range(1, 7):
        out.append(f"sensors.sigma{k}={noise * (1e-3 if k % 2 else 1e-2)!r}")
        out.append(f"sensors.delay{k}={delay!r}")
        if declared:
            out.append(f"controller.est_delay{k}={delay!r}")
    return out


def cell(job):
    controller, case, noise, delay, declared = job
    _, e, _ = true_error(f"case{case}_sensors", controller, sets(NOISE[noise], delay, declared))
    if e is None:
        return job, "failed"
    return job, (f"diverged ({e:.3g} m)" if diverged(e) else f"{100 * e:.3g} cm")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--delays", default="0.002,0.005,0.01")
    a = ap.parse_args(argv)
    delays = [float(v) for v in a.delays.split(",")]
    jobs = [(c, case, n, d, dec) for c in CONTROLLERS for case in (1, 2) for n in NOISE
            for d in delays for dec in (False, True)]
    out = run_all(cell, jobs, a.workers)
    head = ["controller", "case", "noise"]
    for d in delays:
        head += [f"{1000 * d:g} ms", f"{1000 * d:g} ms, declared"]
    print_table(head, [[c, str(case), n] + [out[(c, case, n, d, dec)] for d in delays
                                            for dec in (False, True)]
                       for c in CONTROLLERS for case in (1, 2) for n in NOISE])


if __name__ == "__main__":
    main()
