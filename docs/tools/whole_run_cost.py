"""What a whole `cdvsim run` steps per communication point beyond `cdvsim bench`'s plain loop:
the scenario's master loop in three variants, counted in instructions (which do not depend on
the load of a shared machine) or timed.

    python docs/tools/whole_run_cost.py --count [SCENARIO] [--controller IBTSMC] [--in-process]
    python docs/tools/whole_run_cost.py --time [SCENARIO] [--repeat 6] [--stop-time 5]

The variants, each the scenario run as `cdvsim run` runs it (run_cmd.execute: the
co-simulation master on the scenario's FMUs, or with `--in-process` on their slave classes,
without FMI, as `--mode monolithic`), with other connections or recording:

- `full`: the scenario as `cdvsim run` steps it: its connections, its recorded variables;
- `no-record`: the same without recording (nothing read beyond what the connections read);
- `bare`: neither recording nor the tau_s connection (the plant's applied torque to the
  controller, D17): the calls of bench's plain loop, x1..x6 to the controller and u to the
  plant's tau. The tuned controllers give the same u either way (tau_s is only read in doStep,
  for the estimator, and equals sat(u) behind the plant's ideal winch).

`--count` runs each variant under callgrind (valgrind on PATH) to two stop times, 1 s and 2 s,
and prints the difference over the 1000 steps between them: instructions per step of t = 1..2 s,
the fixed costs (imports, instantiation, the first second) cancelled. `--time` runs the three
alternately `--repeat` times in this process and prints the median us per step of each (the
master's stepping only; bench's whole row adds the process: docs/tools/run_phases.py).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys

VARIANTS = ("full", "no-record", "bare")


def prepared_for(scenario: str, controller: str | None, variant: str, stop_time: float,
                 record=None):
    """The scenario prepared as `cdvsim run` prepares it, to `stop_time` s, with the
    connections and recording of `variant` (module docstring); `record` ((instance, variable)
    pairs) replaces the variant's recording."""
    from dataclasses import replace

    from cdvsim.master import run_cmd

    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)})")
    prep = run_cmd.prepare(scenario, controller, None, [], stop_time=stop_time)
    b = prep.bound
    conns = [(s, d) for s, d in b.connections if variant != "bare" or s[1] != "tau_s"]
    rec = record if record is not None else list(b.record) if variant == "full" else []
    return replace(prep, bound=replace(b, connections=conns, record=rec))


def run_variant(scenario: str, controller: str | None, variant: str, stop_time: float,
                in_process: bool = False, record=None):
    """One run of `variant` through `cdvsim run`'s execute (the FMUs, or with `in_process`
    their slave classes: --mode monolithic); its status must be ok. Returns the RunResult
    (wall_time_s / n_steps: seconds per step)."""
    from cdvsim.master import run_cmd

    prep = prepared_for(scenario, controller, variant, stop_time, record)
    r = run_cmd.execute(prep, "monolithic" if in_process else "cosim")
    if r.status != "ok":
        raise RuntimeError(f"{variant}: {r.error}")
    return r


def count(scenario: str, controller: str | None, variant: str, in_process: bool = False,
          t1: float = 1.0, t2: float = 2.0, h: float = 1e-3) -> float:
    """Instructions per step between t1 and t2 (callgrind, the module docstring)."""
    collected = []
    for t in (t1, t2):
        cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
               __file__, "--child", variant, "--stop-time", repr(t), scenario]
        cmd += (["--controller", controller] if controller else [])
        cmd += (["--in-process"] if in_process else [])
        r = subprocess.run(cmd, capture_output=True, text=True,
                           env=dict(os.environ, PYTHONHASHSEED="0"))
        m = re.search(r"Collected : (\d+)", r.stderr)
        if r.returncode != 0 or m is None:
            raise RuntimeError(f"{' '.join(cmd)} failed: {r.stderr.strip().splitlines()[-1:]}")
        collected.append(int(m.group(1)))
    return (collected[1] - collected[0]) / round((t2 - t1) / h)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="case1")
    ap.add_argument("--controller", default=None)
    ap.add_argument("--in-process", action="store_true", help="the slave classes, without FMI")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--count", action="store_true", help="instructions per step (callgrind)")
    g.add_argument("--time", action="store_true", help="us per step, the variants alternately")
    g.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=6)
    ap.add_argument("--stop-time", type=float, default=5.0)
    a = ap.parse_args(argv)
    if a.child:
        run_variant(a.scenario, a.controller, a.child, a.stop_time, a.in_process)
        return
    if a.count:
        if shutil.which("valgrind") is None:
            sys.exit("whole_run_cost.py --count: valgrind is not on PATH")
        base = None
        for v in VARIANTS[::-1]:
            n = count(a.scenario, a.controller, v, a.in_process)
            base = base or n
            print(f"{v:10s} {n:10.0f} instructions per step ({n / base:.3f} x bare)")
        return
    us = {v: [] for v in VARIANTS}
    for _ in range(a.repeat):
        for v in VARIANTS:
            r = run_variant(a.scenario, a.controller, v, a.stop_time, a.in_process)
            us[v].append(1e6 * r.wall_time_s / r.n_steps)
    for v in VARIANTS[::-1]:
        print(f"{v:10s} {statistics.median(us[v]):7.1f} us per step "
              f"({min(us[v]):.1f}-{max(us[v]):.1f}, {a.repeat} runs)")


if __name__ == "__main__":
    main()
