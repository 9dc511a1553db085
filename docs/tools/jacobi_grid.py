"""The controllers under a Jacobi host: docs/robustness.md's "Under a Jacobi host" numbers.

Each scenario (the bundled file with `algorithm = "jacobi"`: every slave steps, then every
output is read and every input set, as libcosim's fixed-step algorithm does, so u reaches the
plant one step late and, behind a sensor FMU, the measurement is one step old too) at
communication steps of 1, 5 and 10 ms, monolithic, the default (tuned) preset: with D16
(`read_ahead`, the outputs read before their instant's inputs evaluated at the estimator's
one-step prediction), with the outputs held at the last sample instead
(`controller.read_ahead=false`), with --declared with twice the step declared
(`controller.sample_period` = 2 h) and, with --latency, with the Jacobi host's step of
measurement latency behind a sensor FMU declared (`controller.est_delay1..6` = the scenario's
value + h). The TRUE error max |plant.x1 - x1d| over the scenario's
window in cm, "diverged" when a run fails or errs by more than 1 m.

    python docs/tools/jacobi_grid.py [--workers 2] [--declared] [--latency]
                                     [--scenarios case1,case2]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from grid import cm, diverged, print_table, run_all, true_error

from cdvsim.master import run_cmd
from cdvsim.master.scenario import find_scenario

CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
STEPS = (0.001, 0.005, 0.01)
SCENARIOS = ("case1", "case2", "case1_sensors", "case2_sensors", "point_to_point_sensors",
             "case1_hydraulic", "case2_hydraulic", "case1_realistic", "case2_realistic")
def _latency(path, h):
    """controller.est_delay1..6 = the scenario's declared latency + h."""
    prep = run_cmd.prepare(path)
    return [f"controller.est_delay{i}="
            f"{float(prep.start_value('controller', f'est_delay{i}', 0.0)) + h!r}"
            for i in range(1, 7)]


#: variant: the --set strings of the scenario file path for the step h
VARIANTS = {"D16": lambda path, h: [], "held": lambda path, h: ["controller.read_ahead=false"],
            "declared": lambda path, h: [f"controller.sample_period={2 * h!r}"],
            "latency": _latency}
#: variants without a 1 ms cell
LONG_ONLY = ("declared", "latency")


def jacobi_copy(case: str, folder: Path) -> Path:
    """The bundled scenario `case` with its algorithm replaced by jacobi (its tables beside)."""
    src = find_scenario(case)
    text = src.read_text()
    out = text.replace('algorithm = "gauss-seidel"', 'algorithm = "jacobi"')
    if out == text:
        raise SystemExit(f"{case}: no gauss-seidel algorithm line to replace")
    for table in src.parent.glob("*.csv"):
        shutil.copy(table, folder / table.name)
    path = folder / f"{case}_jacobi.toml"
    path.write_text(out)
    return path


def cell(job):
    path, controller, h, variant = job
    return job, true_error(path, controller, VARIANTS[variant](path, h), step_size=h)[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--declared", action="store_true", help="also with 2 h declared")
    ap.add_argument("--latency", action="store_true",
                    help="also with est_delay1..6 = the scenario's + h declared")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    a = ap.parse_args(argv)
    scenarios = a.scenarios.split(",")
    variants = (["D16", "held"] + (["declared"] if a.declared else [])
                + (["latency"] if a.latency else []))
    with tempfile.TemporaryDirectory() as tmp:
        paths = {c: str(jacobi_copy(c, Path(tmp))) for c in scenarios}
        jobs = [(paths[c], k, h, v) for c in scenarios for k in CONTROLLERS for h in STEPS
                for v in variants if not (h == STEPS[0] and v in LONG_ONLY)]
        out = run_all(cell, jobs, a.workers)
    print(f"max |x1 - x1d| in cm over each window under a Jacobi host: {' / '.join(variants)}"
          f" (1 ms: without {', '.join(LONG_ONLY)})\n")
    rows = [[c, k] + [" / ".join(cm(out[(paths[c], k, h, v)]) for v in variants
                                 if not (h == STEPS[0] and v in LONG_ONLY))
                      for h in STEPS]
            for c in scenarios for k in CONTROLLERS]
    print_table(["scenario", "controller"] + [f"{1000 * h:g} ms" for h in STEPS], rows)
    long = [j for j in jobs if j[2] > STEPS[0]]
    for v in variants:
        n = [j for j in long if j[3] == v]
        print(f"\n{v}: {sum(not diverged(out[j]) for j in n)} of {len(n)} cells longer than "
              f"1 ms tracked", end="")
    print()


if __name__ == "__main__":
    main()
