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

from grid import print_table, run_all, true_error

VARIANTS = {
    "every channel at 100 Hz": [f"sensors.sample_period{k}=0.01" for k in range(1, 7)],
    "every channel 3 ms late, not declared": [f"sensors.delay{k}=0.003" for k in range(1, 7)],
    "biases 2 mm, 5 mm/s, 1 mrad, 10 mrad/s": [
        f"sensors.bias{k}={b}" for k, b in zip(range(1, 7), (2e-3, 5e-3, 1e-3, 1e-2, 1e-3, 1e-2))],
    "a 1 mm encoder on the vehicle, no noise": ["sensors.sigma1=0", "sensors.quantum1=1e-3"],
}


def cell(job):
    name, case = job
    _, e, m = true_error(f"case{case}_sensors", "IBTSMC", VARIANTS[name])
    return job, ("failed" if e is None else f"{100 * e:.3g} cm, {m['tau_s_rms']:.0f} N.m")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    out = run_all(cell, [(n, c) for n in VARIANTS for c in (1, 2)], a.workers)
    print_table(["sensors (row 2's noise)", "Case 1", "Case 2"],
                [[n, out[(n, 1)], out[(n, 2)]] for n in VARIANTS])


if __name__ == "__main__":
    main()
