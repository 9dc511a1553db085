"""The three controller FMUs: validity, feedthrough, the pure core's numbers, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.master import loop
from fmi_helpers import open_fmu, rejection_log

KINDS = ("IBTSMC", "ABTSMC", "IBC")
STATE = [f"x{i}" for i in range(1, 7)]


@pytest.mark.parametrize("kind", KINDS)
def test_fmu_declares_feedthrough(fmu_dir, kind):
    """(fmpy's validation of every FMU: tests/test_model_description.py)"""
    path = fmu_dir / f"{kind}.fmu"
    md = read_model_description(str(path))
    deps = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.outputs}
    feed = sorted(STATE + ["x1d", "x1d_dot", "x1d_ddot"])
    assert set(deps) == set(cc.OUTPUT_NAMES)
    assert deps["u"] == feed and deps["z1"] == feed and deps["w"] == []
    names = {v.name: v for v in md.modelVariables}
    for g in ("k1", "lambda", "tau", "sigma", "r", "Psi", "r21", "r61", "v", "lambda6", "r62",
              "alpha6", "beta3", "zeta5", "tau_m", "k6", "r_i", "tau_i", "n_i", "rbf_width",
              "k_aw", "mu_aw"):
        assert names[g].causality == "parameter"
    assert names["preset"].type == "String" and names["trajectory_case"].type == "Integer"


@pytest.mark.parametrize("kind", KINDS)
def test_u_changes_after_set_real_before_any_do_step(fmu_dir, kind):
    f = open_fmu(fmu_dir / f"{kind}.fmu", instance=f"feed_{kind}")
    u0 = f.get("u")[0]
    f.set(x1=0.5)
    u1, z1 = f.get("u", "z1")
    assert u1 != u0 and math.isfinite(u1)
    assert z1 == pytest.approx(0.5 - 1.0)   # x1 - x1d(0), Case 1
    f.close()


def test_outputs_read_before_the_inputs_are_the_prediction(fmu_dir):
    """After doStep and before any setReal (what a Jacobi master such as libcosim reads) the
    outputs are those of the new instant at the estimator's one-step prediction; setting the
    inputs re-samples at once; without an estimator (the paper preset) they hold the last
    sample."""
    f = open_fmu(fmu_dir / "IBTSMC.fmu", instance="ahead")
    f.set(x1=0.2, x2=0.1)
    u0, z0 = f.get("u", "z1")
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
    u1, z1 = f.get("u", "z1")
    # z1 = x1_hat - x1d(1 ms) at the prior: x1 moved by x2 dt = 1e-4 m (and by the model's
    # acceleration, a few um), the reference by 1 mm
    assert u1 != u0 and z1 == pytest.approx(0.2 + 1e-4 - (1.0 + 1e-3), abs=2e-5)
    assert f.get("u", "z1") == [u1, z1]           # read again: the same evaluation
    f.set(x1=0.21, x2=0.1)                        # the measurement of 1 ms: a new sample
    u2, z2 = f.get("u", "z1")
    assert u2 != u1 and z2 > z1 + 5e-5            # the correction moved x1_hat towards 0.21
    f.close()
    f = open_fmu(fmu_dir / "IBTSMC.fmu", instance="hold", start={"preset": "paper"})
    f.set(x1=0.2, x2=0.1)
    u0, z0 = f.get("u", "z1")
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
    assert f.get("u", "z1") == [u0, z0]           # held: no evaluation at t = 1 ms with stale x
    f.set(x1=0.2, x2=0.1)                         # the same values, but a new sample at 1 ms
    u1, z1 = f.get("u", "z1")
    assert u1 != u0 and z1 == pytest.approx(0.2 - (1.0 + 1e-3))
    f.close()


def test_fmu_closed_loop_gives_the_pure_numbers(fmu_dir):
    """Gauss-Seidel loop with the plant FMU over 0.3 s equals simulate_closed_loop."""
    c = open_fmu(fmu_dir / "IBTSMC.fmu", instance="loop_c", start={"trajectory_case": 2})
    p = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", instance="loop_p", start={"uncertainty_case": 2})
    h, n = 1e-3, 300
    us = []
    for k in range(n):
        t = k * h
        c.set(**dict(zip(STATE, p.get(*STATE))))
        u = c.get("u")[0]
        us.append(u)
        p.set(tau=u)
        p.slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        c.slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
    ref = loop.simulate_closed_loop("IBTSMC", "tuned", 2, t_end=(n - 1) * h)
    # equal up to rounding of the communication times (t0 + k h vs accumulated), amplified
    # by the 1e-4 s differences of the exact derivatives
    us = np.asarray(us)
    assert np.max(np.abs(us - ref["u"])) <= 1e-6 * np.max(np.abs(ref["u"]))
    c.close()
    p.close()


def test_fmu_external_reference_and_preset(fmu_dir):
    f = open_fmu(fmu_dir / "ABTSMC.fmu", instance="ext", start={"trajectory_case": 0, "preset": "paper"})
    f.set(x1=0.2, x1d=0.7, x1d_dot=0.1, x1d_ddot=0.0)
    z1, z2 = f.get("z1", "z2")
    assert z1 == pytest.approx(-0.5)
    assert z2 == pytest.approx(0.0 - (0.1 - 12.0 * (-0.5)))   # paper k1 = 12
    f.close()


@pytest.mark.parametrize("name,value,text", [
    ("k1", 0.0, "parameter k1"), ("r", 1.2, "parameter r"), ("lambda2", -1.0, "parameter lambda2"),
    ("tau_m", float("nan"), "parameter tau_m"), ("preset", "best", "parameter preset"),
    ("trajectory_case", 5, "parameter trajectory_case"), ("mu_aw", 0.0, "parameter mu_aw"),
    ("est_delay2", -0.01, "parameter est_delay2"), ("est_delay6", 11.0, "parameter est_delay6"),
    ("est_jump_q", 0.5, "parameter est_jump_q"),
])
def test_fmu_rejects_bad_parameters(fmu_dir, name, value, text):
    assert text in rejection_log(fmu_dir / "IBTSMC.fmu", name, value, statuses=(3, 4))


def test_fmu_rejects_non_finite_input(fmu_dir):
    f = open_fmu(fmu_dir / "IBC.fmu", instance="nan_in")
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
    good = f.get("u")[0]
    f.set(x3=float("nan"))
    assert f.get("u")[0] == good          # never NaN: the last good value
    with pytest.raises(FMICallException, match="status 2"):
        f.slave.doStep(currentCommunicationPoint=1e-3, communicationStepSize=1e-3)
    assert "input x3 = nan" in f.messages() and "t = 0.001" in f.messages()
    f.close()


def test_fmu_internal_state_turning_non_finite_fails_the_step(fmu_dir):
    f = open_fmu(fmu_dir / "IBTSMC.fmu", instance="blowup",
                 start={"preset": "paper", "r21": 1e300})
    f.set(x1=5.0)
    h = 1e-3
    failed = None
    for k in range(20):
        try:
            f.slave.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
        except FMICallException as err:
            failed = (k, str(err))
            break
    assert failed is not None and "status 2" in failed[1]    # fmi2Discard
    assert "non-finite" in f.messages() or "not finite" in f.messages()
    assert all(math.isfinite(v) for v in f.get(*cc.OUTPUT_NAMES))   # never a NaN output
    f.close()


def test_analyze_command():
    from cdvsim.master.cli import main
    assert main(["analyze", "--controller", "IBC", "--preset", "paper"]) == 0
    assert main(["analyze", "--controller", "PID"]) == 2
