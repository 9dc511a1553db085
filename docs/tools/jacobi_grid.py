"""The controllers under a Jacobi host: docs/robustness.md's "Under a Jacobi host" numbers.

Cases 1 and 2 (scenarios/caseN.toml with `algorithm = "jacobi"`: every slave steps, then the
values move, as libcosim's fixed-step algorithm does, so u reaches the plant one step late),
at communication steps of 1, 5 and 10 ms, monolithic, the default (tuned) preset, with the
step as it comes and with twice the step declared (`controller.sample_period` = 2 h); the TRUE
error max |plant.x1 - x1d| over [10, 20] s in cm, "diverged" when a run fails or errs by more
than 1 m.

    python docs/tools/jacobi_grid.py [--workers 2]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from grid import cm, print_table, run_all, true_error

from cdvsim.master.scenario import find_scenario

CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
STEPS = (0.001, 0.005, 0.01)


def jacobi_copy(case: str, folder: Path) -> Path:
    """The bundled scenario `case` with its algorithm replaced by jacobi."""
    text = find_scenario(case).read_text()
    out = text.replace('algorithm = "gauss-seidel"', 'algorithm = "jacobi"')
    if out == text:
        raise SystemExit(f"{case}: no gauss-seidel algorithm line to replace")
    path = folder / f"{case}_jacobi.toml"
    path.write_text(out)
    return path


def cell(job):
    path, controller, h, declared = job
    sets = [f"controller.sample_period={2 * h!r}"] if declared else []
    return job, cm(true_error(path, controller, sets, step_size=h)[1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {c: str(jacobi_copy(c, Path(tmp))) for c in ("case1", "case2")}
        jobs = [(paths[c], k, h, d) for c in paths for k in CONTROLLERS for h in STEPS
                for d in (False, True) if not (h == STEPS[0] and d)]
        out = run_all(cell, jobs, a.workers)
    print("max |x1 - x1d| in cm over [10, 20] s under a Jacobi host: the step as it comes "
          "(2 h declared)\n")
    rows = [[c, k] + [out[(paths[c], k, h, False)] if h == STEPS[0] else
                      f"{out[(paths[c], k, h, False)]} ({out[(paths[c], k, h, True)]})"
                      for h in STEPS]
            for c in paths for k in CONTROLLERS]
    print_table(["case", "controller"] + [f"{1000 * h:g} ms" for h in STEPS], rows)


if __name__ == "__main__":
    main()
