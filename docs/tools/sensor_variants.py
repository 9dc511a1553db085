"""Sensor variants of docs/robustness.md's "Slower sensors" paragraph (not table rows).

I-BTSMC (default preset) on `caseN_sensors.toml` (row 2's noise) with: every channel sampled
at 100 Hz (`sensors.sample_periodK=0.01`), every channel 3 ms late and not declared
(`sensors.delayK=0.003`), biases of 2 mm, 5 mm/s, 1 mrad, 10 mrad/s, 1 mrad, 10 mrad/s
(`sensors.biasK`), and a 1 mm encoder on the vehicle without noise (`sensors.sigma1=0
sensors.quantum1=1e-3`); monolithic; the TRUE error max |plant.x1 - x1d| over [10, 20] s in
cm and the RMS applied torque over the same window (metrics' tau_s_rms), N.m.

    python docs/tools/sensor_variants.py [--workers 2]
"""
from __future__ import annotations

import argparse
from multiprocessing import Pool

from cdvsim.master import run_cmd

VARIANTS = {
    "every channel at 100 Hz": [f"sensors.sample_period{k}=0.01" for k in range(1, 7)],
    "every channel 3 ms late, not declared": [f"sensors.delay{k}=0.003" for k in range(1, 7)],
    "biases 2 mm, 5 mm/s, 1 mrad, 10 mrad/s": [
        f"sensors.bias{k}={b}" for k, b in zip(range(1, 7), (2e-3, 5e-3, 1e-3, 1e-2, 1e-3, 1e-2))],
    "a 1 mm encoder on the vehicle, no noise": ["sensors.sigma1=0", "sensors.quantum1=1e-3"],
}


def cell(job):
    name, case = job
    prep = run_cmd.prepare(f"case{case}_sensors", "IBTSMC", None, VARIANTS[name])
    res = run_cmd.execute(prep, mode="monolithic")
    if res.status != "ok":
        return job, "failed"
    m = run_cmd.summary(prep, res, "monolithic")
    return job, f"{100 * m['errors']['x1_true']['max_abs']:.3g} cm, {m['tau_s_rms']:.0f} N.m"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    with Pool(a.workers) as pool:
        out = dict(pool.imap_unordered(cell, [(n, c) for n in VARIANTS for c in (1, 2)]))
    print("| sensors (row 2's noise) | Case 1 | Case 2 |\n|---|---|---|")
    for n in VARIANTS:
        print(f"| {n} | {out[(n, 1)]} | {out[(n, 2)]} |")


if __name__ == "__main__":
    main()
