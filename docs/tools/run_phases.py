"""Where a whole `cdvsim run` goes outside its steps: the phases of `cdvsim run SCENARIO
--no-plots` timed in one process (the command's own calls, in its order), in seconds.

    python docs/tools/run_phases.py [SCENARIO] [--controller IBTSMC] [--repeat 3] [--stop-time S]

Each repeat is a fresh interpreter (so that the imports are counted), run one after the
other; prints one line per repeat: imports (cdvsim.master.run_cmd and what it pulls in:
numpy, fmpy), prepare (scenario, --set, the FMUs' model descriptions), instantiation and
initialization (execute less its stepping), stepping (the master's loop), outputs
(results.csv and metrics.json), and the interpreter's start and exit (the wall of the
process less the rest).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CHILD = r"""
import json, sys, time, tempfile
t0 = time.perf_counter()
from cdvsim.master import run_cmd
t1 = time.perf_counter()
prep = run_cmd.prepare(sys.argv[1], sys.argv[2] or None, None, [],
                       stop_time=float(sys.argv[3]) if sys.argv[3] else None)
t2 = time.perf_counter()
res = run_cmd.execute(prep, "cosim")
t3 = time.perf_counter()
with tempfile.TemporaryDirectory() as out:
    run_cmd.write_outputs(prep, res, out, "cosim", plots=False)
t4 = time.perf_counter()
print(json.dumps({"status": res.status, "imports": t1 - t0, "prepare": t2 - t1,
                  "instantiation": (t3 - t2) - res.wall_time_s, "stepping": res.wall_time_s,
                  "outputs": t4 - t3, "in process": t4 - t0}))
"""


def phases(scenario: str, controller: str | None = None, stop_time: float | None = None) -> dict:
    """{phase: s} of one run in a fresh interpreter (the module docstring), and its status."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", CHILD, scenario, controller or "",
                        "" if stop_time is None else repr(stop_time)],
                       capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["interpreter start and exit"] = wall - out.pop("in process")
    out["wall"] = wall
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="case1")
    ap.add_argument("--controller", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--stop-time", type=float, default=None, help="another end of the run, s")
    a = ap.parse_args(argv)
    for _ in range(a.repeat):
        p = phases(a.scenario, a.controller, a.stop_time)
        print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in p.items()))


if __name__ == "__main__":
    main()
