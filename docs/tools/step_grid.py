"""The controllers at other communication steps than the scenarios' 1 ms (D13, sample_rule):
docs/robustness.md's "Communication step" table.

Each bundled scenario run with its step_size replaced by h (the sensors keep sampling at their
own periods; the command is held over h; for h below the scenario's step, a Sensors FMU's
communication grid h_comm is set to h, since each doStep must cover whole ticks of it),
monolithic, the default (tuned) preset: with the
rule as it comes (the gains made for h from the first doStep on), with h declared
(`--set controller.sample_period=h`: from the first command on) and without the rule
(`--set controller.sample_rule=false`); the TRUE error max |plant.x1 - x1d| over the
scenario's window in cm, "diverged" when a run fails or errs by more than 1 m.

    python docs/tools/step_grid.py [--workers 2] [--steps 0.001,0.005,0.01,0.02,0.05]
    python docs/tools/step_grid.py --steps 0.001,0.0005     # a host finer than the scenarios' step
"""
from __future__ import annotations

import argparse

from grid import cm, print_table, run_all, true_error

SCENARIOS = ("case1", "case2", "case1_sensors", "case2_sensors", "point_to_point_sensors",
             "case1_hydraulic", "case2_hydraulic", "case1_realistic", "case2_realistic")
CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")


def finer_grid(scenario: str, h: float) -> list[str]:
    """The --set strings that let the scenario's Sensors FMUs run at a step h finer than the
    scenario's: their h_comm = h (their sample periods and delays must be whole multiples of
    it; the default suite's 1 ms ones are for h = 0.5 and 0.25 ms)."""
    from cdvsim.master import run_cmd
    sc = run_cmd.prepare(scenario, None, None, []).scenario
    if h >= sc.step_size:
        return []
    return [f"{inst}.h_comm={h!r}" for inst, c in sc.components.items() if c.fmu == "Sensors"]


def cell(job):
    scenario, controller, h, rule = job
    sets = {"default": [], "declared": [f"controller.sample_period={h!r}"],
            "off": ["controller.sample_rule=false"]}[rule]
    return job, true_error(scenario, controller, finer_grid(scenario, h) + sets, step_size=h)[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", default="0.001,0.005,0.01,0.02,0.05")
    a = ap.parse_args(argv)
    hs = [float(v) for v in a.steps.split(",")]
    jobs = [(s, c, h, rule) for s in SCENARIOS for c in CONTROLLERS for h in hs
            for rule in (("default",) if h <= 1e-3 else ("default", "declared", "off"))]
    out = run_all(cell, jobs, a.workers)
    print("max |x1 - x1d| in cm over each scenario's window: the rule as it comes / h declared "
          "(the rule off)\n")
    rows = []
    for s in SCENARIOS:
        for c in CONTROLLERS:
            row = [s, c]
            for h in hs:
                on = cm(out[(s, c, h, "default")])
                row.append(on if h <= 1e-3 else f"{on} / {cm(out[(s, c, h, 'declared')])} "
                           f"({cm(out[(s, c, h, 'off')])})")
            rows.append(row)
    print_table(["scenario", "controller"] + [f"{1000 * h:g} ms" for h in hs], rows)


if __name__ == "__main__":
    main()
