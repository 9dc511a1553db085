"""What the grid tools of docs/tools share (step_grid, latency_grid, jacobi_grid,
sensor_variants): one monolithic run of a scenario and its TRUE error, the divergence rule of
`cdvsim robustness`, and the markdown table they print."""
from __future__ import annotations

import math
from multiprocessing import Pool

from cdvsim.master import run_cmd
from cdvsim.master.robustness import DIVERGED_M as DIVERGED


def true_error(scenario, controller: str, sets, step_size: float | None = None):
    """(status, max |plant.x1 - x1d| over the scenario's window in m or None, the metrics) of
    one monolithic run of `scenario` with `controller` and the --set strings `sets`; the error
    is None when the run failed or the error is not finite."""
    prep = run_cmd.prepare(scenario, controller, None, list(sets), step_size=step_size)
    res = run_cmd.execute(prep, mode="monolithic")
    m = run_cmd.summary(prep, res, "monolithic")
    e = m["errors"]["x1_true"]["max_abs"]
    if res.status != "ok" or e is None or not math.isfinite(e):
        e = None
    return res.status, e, m


def diverged(e) -> bool:
    """The robustness study's rule: a failed run, or an error over DIVERGED_M (1 m)."""
    return e is None or e > DIVERGED


def cm(e) -> str:
    """A cell of error in cm (3 digits), or "diverged"."""
    return "diverged" if diverged(e) else f"{100 * e:.3g}"


def run_all(cell, jobs, workers: int) -> dict:
    """{job: cell(job)} over a process pool (cell returns (job, value))."""
    with Pool(workers) as pool:
        return dict(pool.imap_unordered(cell, jobs))


def print_table(head, rows) -> None:
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        print("| " + " | ".join(row) + " |")
