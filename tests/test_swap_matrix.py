"""The swap matrix (issue 5, item 5): every controller x actuator x case, co-simulated on a
short horizon, by scenario alone.

* controller: IBTSMC, ABTSMC, IBC (`--controller`, the tuned preset);
* actuator: ideal (the paper's tau_s = sat(u) inside the plant: scenarios/caseN.toml) or
  hydraulic (the HydraulicWinch FMU between controller and plant:
  scenarios/caseN_hydraulic.toml);
* case: 1 and 2.

Horizon 3 s (the full runs are in docs/reproduction.md, "Actuator: the hydraulic winch"), the
window the second half [1.5, 3] s (run_cmd.shorten). Bounds, with their reasons:

* |z1| <= 1.5 m over the whole run: the tuned preset removes the initial error (1 m, 1 m/s)
  along a prescribed transient that peaks at 1.29 m (Case 1, t = 0.5 s; 1 m at t = 0 in
  Case 2);
* max |z1| <= 0.8 m over the window [1.5, 3] s (the transient there: 0.72 m at 1.5 s in
  Case 1, 0.43 m in Case 2) and <= 0.3 m over [2.5, 3] s (measured at most 0.225 m, every
  controller, ideal or hydraulic: the transient decays like e^(-t/0.5)). A controller that
  the actuator destabilises does not get there: with the drum speed connected to the
  hydraulic winch (its flow limit at speed, see the scenario files) |z1| is 1.6..4.7 m over
  [2.5, 3] s;
* the delivered torque never exceeds the limit (500 N.m) and the plant receives it unchanged.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cdvsim.master import run_cmd

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = {("ideal", c): ROOT / "scenarios" / f"case{c}.toml" for c in (1, 2)} | \
    {("hydraulic", c): ROOT / "scenarios" / f"case{c}_hydraulic.toml" for c in (1, 2)}
MATRIX = [(k, a, c) for c in (1, 2) for a in ("ideal", "hydraulic")
          for k in ("IBTSMC", "ABTSMC", "IBC")]
HORIZON = 3.0
Z1_RUN_BOUND = 1.5      # m, the prescribed transient's peak (1.29 m) plus margin
Z1_WINDOW_BOUND = 0.8   # m, over the window [1.5, 3] s
Z1_END_BOUND = 0.3      # m, over [2.5, 3] s
TAU_M = 500.0           # N.m, the paper's tau_m = the actuator's tau_max


def run(scenario: Path, controller: str, horizon: float = HORIZON, sets=None):
    prep = run_cmd.shorten(run_cmd.prepare(scenario, controller, None, sets or []), horizon)
    res = run_cmd.execute(prep, "cosim")
    return prep, res, run_cmd.summary(prep, res, "cosim")


@pytest.mark.parametrize("controller,actuator,case", MATRIX,
                         ids=[f"{k}-{a}-case{c}" for k, a, c in MATRIX])
def test_swap(controller, actuator, case):
    prep, res, summ = run(SCENARIOS[(actuator, case)], controller)
    assert res.status == "ok", res.error
    assert summ["steps_completed"] == summ["steps"] == round(HORIZON / 1e-3)
    assert summ["controller"] == controller
    data = np.asarray(res.rows, dtype=float)
    assert np.all(np.isfinite(data)), [c for c, ok in zip(res.columns, np.isfinite(data).all(0))
                                      if not ok]
    col = {c: data[:, i] for i, c in enumerate(res.columns)}
    z1 = col["controller.z1"]
    assert np.max(np.abs(z1)) <= Z1_RUN_BOUND
    err = summ["errors"]
    assert summ["window"] == [HORIZON / 2, HORIZON]
    for i in range(1, 7):
        assert math.isfinite(err[f"z{i}"]["max_abs"])
    assert err["z1"]["max_abs"] <= Z1_WINDOW_BOUND
    t = np.asarray(res.times)
    assert np.max(np.abs(z1[t >= 2.5 - 1e-9])) <= Z1_END_BOUND
    assert np.max(np.abs(col["plant.tau_s"])) <= TAU_M
    # the saturation measure refers to the limit that acts: the plant's, or the actuator's
    assert summ["tau_max"] == TAU_M
    assert 0.0 <= summ["saturated_time_s"] <= HORIZON
    if actuator == "hydraulic":
        assert set(prep.scenario.components) == {"plant", "controller", "actuator"}
        np.testing.assert_array_equal(col["plant.tau_s"], col["actuator.tau_s"])
        assert np.max(np.abs(col["actuator.tau_s"])) <= TAU_M


def test_hydraulic_scenario_with_the_ideal_actuator_is_the_plain_case():
    """`--set actuator.ideal=true controller.act_bw=0` turns the hydraulic scenario into the
    paper's sat(u): the same run as the plain case file (the controller's measured tau_s = its
    own sat(u); act_bw = 0: the controller knows the actuator is ideal)."""
    _, plain, _ = run(SCENARIOS[("ideal", 1)], "IBTSMC", 1.0)
    _, hyd, _ = run(SCENARIOS[("hydraulic", 1)], "IBTSMC", 1.0,
                    ["actuator.ideal=true", "controller.act_bw=0"])
    assert plain.status == hyd.status == "ok"
    p = np.asarray(plain.rows, dtype=float)
    q = np.asarray(hyd.rows, dtype=float)
    for c in plain.columns:
        np.testing.assert_array_equal(q[:, hyd.columns.index(c)], p[:, plain.columns.index(c)],
                                      err_msg=c)
