"""The plant: pure equations (eq. 1, 2, 4) and the CableDrivenVehicle FMU."""
from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from scipy.integrate import solve_ivp

from cdvsim.fmus.plant import cdv_plant_model as pm
from fmi_helpers import open_fmu, rejection_log

P = pm.PlantParams()
H = 0.01  # communication step of these tests, s (10 internal RK4 steps of 1 ms)


def torque_profile(t: float) -> float:
    """A smooth open-loop winch torque, N*m (small: g = n/J1 = 1 rad/s^2 per N*m)."""
    return 0.8 * math.sin(0.7 * t) + 0.3 * math.cos(1.9 * t)


# --- pure functions ----------------------------------------------------------------------

def test_tensions_closed_form():
    x = [0.3, 0.0, 0.1, 0.0, 0.5, 0.0]  # x, -, q2, -, q1, -
    d1, d2, d3 = 0.5 - 0.3, 0.3 - 0.1, 0.1 - 0.5
    F1, F2, F3 = pm.tensions(x, P)
    assert F1 == pytest.approx(250 * d1 + 120 * d1 ** 3, rel=1e-14)
    assert F2 == pytest.approx(250 * d2 + 120 * d2 ** 3, rel=1e-14)
    assert F3 == pytest.approx(250 * d3 + 120 * d3 ** 3, rel=1e-14)


def test_signs_of_the_cable_forces():
    # cable 1 stretched (vehicle behind the winch's cable): it pulls the vehicle forward and
    # holds the winch back; cable 2 is slack by as much and pushes the wheel backwards
    x = [-0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
    a2, a4, a6 = pm.nominal_accelerations(x, 0.0, P)
    F1, F2, F3 = pm.tensions(x, P)
    assert F1 > 0 and F2 < 0 and F3 == 0 and a2 > 0 and a4 < 0 and a6 < 0
    # cable 3 stretched (wheel ahead of the winch): as printed in eq. (1) it turns the winch
    # backwards (-K31*R*d3), the energy-consistent sign forwards
    x = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    F3 = pm.tensions(x, P)[2]
    printed = pm.nominal_accelerations(x, 0.0, P)[2]
    consistent = pm.nominal_accelerations(x, 0.0, pm.PlantParams(energy_consistent_cable3=True))[2]
    assert F3 > 0
    assert printed == pytest.approx((-pm.tensions(x, P)[0] * P.R - F3 * P.R) / P.J1, rel=1e-14)
    assert consistent == pytest.approx((-pm.tensions(x, P)[0] * P.R + F3 * P.R) / P.J1, rel=1e-14)
    # drag opposes the motion in both directions
    assert pm.drag(1.0, P) > 0 and pm.drag(-1.0, P) == pytest.approx(-pm.drag(1.0, P))


def test_symmetric_configuration_is_force_free():
    # x = R*q2 = R*q1: no cable is stretched; a rigid rotation of the whole loop
    x = [2.0, 0.0, 2.0 / P.R, 0.0, 2.0 / P.R, 0.0]
    assert pm.tensions(x, P) == (0.0, 0.0, 0.0)
    assert pm.rhs(0.0, x, 0.0, P, pm.CASE_NONE) == [0.0] * 6
    # and the torque only accelerates the winch
    dx = pm.rhs(0.0, x, 10.0, P, pm.CASE_NONE)
    assert dx[5] == pytest.approx(P.n * 10.0 / P.J1) and dx[1] == 0.0 and dx[3] == 0.0


def test_known_f_is_the_strict_feedback_form_of_eq4():
    x = [0.3, 0.2, 0.1, -0.4, 0.5, 0.7]
    f2, f4, f6 = pm.known_f(x, P)
    dx = pm.rhs(0.0, x, 7.0, P, pm.CASE_NONE)
    assert dx[1] == pytest.approx(x[2] + f2, rel=1e-14)
    assert dx[3] == pytest.approx(x[4] + f4, rel=1e-14)
    assert dx[5] == pytest.approx(P.g * 7.0 + f6, rel=1e-14)


def test_uncertainties_as_printed():
    t = 1.3
    d = pm.uncertainties(t, [0.0] * 6, pm.CASE_1)
    assert d == pytest.approx((math.sin(0.5 * t) + 1, 1.5 * math.sin(t) + 1,
                               3 * math.sin(2 * t) + 3, 0.01 * math.cos(t),
                               0.01 * math.cos(t), 0.01 * math.cos(t)), rel=1e-15)
    x = [0.0, 0.7, 0.0, -0.2, 0.0, 1.1]
    # t <= 5 belongs to the first piece, t > 15 to the last
    assert pm.uncertainties(5.0, x, pm.CASE_2)[0] == pytest.approx(0.7 * math.sin(5.0))
    assert pm.uncertainties(5.0 + 1e-9, x, pm.CASE_2)[0] == pytest.approx(
        1.5 * 0.49 * math.sin(2 * (5.0 + 1e-9)) + 0.1)
    assert pm.uncertainties(15.0, x, pm.CASE_2)[5] == pytest.approx(0.01 * 1.21 * math.cos(30.0) + 0.1)
    assert pm.uncertainties(15.5, x, pm.CASE_2)[2] == pytest.approx(2 * 1.1 * math.sin(15.5))
    with pytest.raises(ValueError, match="uncertainty_case"):
        pm.uncertainties(0.0, x, 3)
    assert pm.uncertainties(15.5, x, pm.CASE_2, scale=0.5)[2] == pytest.approx(1.1 * math.sin(15.5))


def test_saturation():
    assert pm.saturate(600.0, 500.0) == 500.0
    assert pm.saturate(-600.0, 500.0) == -500.0
    assert pm.saturate(123.0, 500.0) == 123.0


def test_energy_is_conserved_with_the_consistent_sign():
    """No input, drag or uncertainty: relative energy drift <= 1e-8 over 100 s."""
    p = pm.PlantParams(Cd=0.0, energy_consistent_cable3=True)
    x = [0.2, 0.0, -0.1, 0.3, 0.1, 0.0]
    e0 = pm.energy(x, p)
    drift = 0.0
    for k in range(100):
        x = pm.advance(float(k), x, 0.0, 1.0, p, pm.CASE_NONE)
        drift = max(drift, abs(pm.energy(x, p) - e0) / e0)
    assert drift <= 1e-8
    # the printed sign is not conservative: the same test shows it
    p_printed = pm.PlantParams(Cd=0.0)
    x = [0.2, 0.0, -0.1, 0.3, 0.1, 0.0]
    e0 = pm.energy(x, p_printed)
    x = pm.advance(0.0, x, 0.0, 20.0, p_printed, pm.CASE_NONE)
    assert abs(pm.energy(x, p_printed) - e0) / e0 > 1e-3


def _reference(case: int, t_end: float, p: pm.PlantParams = P) -> np.ndarray:
    """solve_ivp (DOP853, rtol = atol = 1e-12) of the same equations, interval by interval with
    the torque held over each communication step, as a master holds it (and Case 2's piece
    taken from the interval's interior)."""
    x = np.zeros(6)
    out = [x.copy()]
    for k in range(round(t_end / H)):
        t0, t1 = k * H, (k + 1) * H
        tau = pm.saturate(torque_profile(t0), p.tau_max)
        sol = solve_ivp(lambda t, y: pm.rhs(t, y, tau, p, case, 0.5 * (t0 + t1)), (t0, t1), x,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        x = sol.y[:, -1]
        out.append(x.copy())
    return np.array(out)


def _pure(case: int, t_end: float, p: pm.PlantParams = P) -> np.ndarray:
    x = [0.0] * 6
    out = [x]
    for k in range(round(t_end / H)):
        x = pm.advance(k * H, x, torque_profile(k * H), H, p, case)
        out.append(x)
    return np.array(out)


@pytest.mark.parametrize("case,t_end,tol", [(pm.CASE_NONE, 20.0, 1e-6), (pm.CASE_1, 20.0, 1e-6),
                                            (pm.CASE_2, 7.0, 1e-6)])
def test_rk4_matches_solve_ivp(case, t_end, tol):
    """At the communication points the default internal step (RK4, 1 ms) agrees with a
    tight-tolerance solve_ivp to 1e-6 (Case 2 too: its switch at 5 s falls on a communication
    point; open loop, its x_i^2 uncertainty drives the plant to a finite escape near 9 s)."""
    err = np.max(np.abs(_pure(case, t_end) - _reference(case, t_end)))
    assert err <= tol, err


# --- the FMU -------------------------------------------------------------------------------

def test_fmu_declares_feedthrough_of_tau_s_only(fmu_dir):
    from fmpy import read_model_description
    md = read_model_description(str(fmu_dir / "CableDrivenVehicle.fmu"))
    deps = {u.variable.name: [d.name for d in u.dependencies] for u in md.outputs}
    assert deps["tau_s"] == ["tau"]
    assert all(deps[n] == [] for n in deps if n != "tau_s")


@pytest.mark.parametrize("case", [0, 1, 2])
def test_fmu_gives_the_pure_functions_numbers(fmu_dir, case):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", start={"uncertainty_case": case})
    names = [f"x{i}" for i in range(1, 7)]
    x = [0.0] * 6
    for k in range(300):
        t = k * H
        f.set(tau=torque_profile(t))
        assert f.get("tau_s") == [pytest.approx(torque_profile(t), abs=0)]
        f.slave.doStep(currentCommunicationPoint=t, communicationStepSize=H)
        x = pm.advance(t, x, torque_profile(t), H, P, case)
        got = f.get(*names)
        assert got == pytest.approx(x, rel=0, abs=1e-13)
    t = 300 * H
    assert f.get("F1", "F2", "F3") == pytest.approx(list(pm.tensions(x, P)), abs=1e-12)
    assert f.get("d2", "d4", "d6", "df2", "df4", "df6") == pytest.approx(
        list(pm.uncertainties(t, x, case)), abs=1e-12)
    f.close()


def test_fmu_reports_the_initial_state_during_initialization(fmu_dir):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", initialize=False, instance="init_x")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.set(x1_0=0.7)
    assert f.get("x1") == [0.7]
    f.slave.exitInitializationMode()
    assert f.get("x1") == [0.7]
    f.close()


def test_fmu_initial_states_and_saturation(fmu_dir):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", start={"x1_0": 1.5, "x6_0": -0.5, "tau_max": 100.0})
    assert f.get("x1", "x6") == [1.5, -0.5]
    f.set(tau=250.0)
    assert f.get("tau_s") == [100.0]
    f.close()


@pytest.mark.parametrize("name,value", [
    ("M", -200.0), ("M", -5.0), ("J1", 0.0), ("J2", -1.0), ("R", 0.0), ("n", -5.0), ("tau_max", 0.0),
    ("K11", float("nan")), ("Cd", float("inf")), ("x3_0", float("nan")), ("h_internal", 0.0),
    ("disturbance_scale", -1.0), ("T0", -1.0), ("c_wheel", -0.1), ("c_winch", float("nan")),
])
def test_fmu_rejects_bad_parameters(fmu_dir, name, value):
    # pythonfmu 0.7.0 maps the Python exception to fmi2Fatal (there is no fmi2Error from Python)
    assert f"parameter {name}" in rejection_log(fmu_dir / "CableDrivenVehicle.fmu", name, value)


def test_fmu_rejects_uncertainty_case(fmu_dir):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", initialize=False, instance="bad_case")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.set(uncertainty_case=7)
    with pytest.raises(FMICallException):
        f.slave.exitInitializationMode()
    assert "uncertainty_case" in f.messages()
    f.close(fatal=True)


def test_fmu_rejects_non_finite_tau(fmu_dir):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", instance="nan_tau")
    f.set(tau=3.0)
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=H)
    good = f.get("x1", "x6")
    f.set(tau=float("nan"))
    with pytest.raises(FMICallException, match="status 2"):  # fmi2Discard
        f.slave.doStep(currentCommunicationPoint=H, communicationStepSize=H)
    assert "input tau = nan" in f.messages() and "t = 0.01" in f.messages()
    assert f.get("x1", "x6") == good  # the last good state, never NaN
    f.set(tau=3.0)  # and the instance refuses to go on from a failed step
    with pytest.raises(FMICallException, match="status 2"):
        f.slave.doStep(currentCommunicationPoint=H, communicationStepSize=H)
    f.close()


def test_fmu_fails_when_the_state_turns_non_finite(fmu_dir):
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", instance="blowup", start={"x1_0": 1e120})
    with pytest.raises(FMICallException, match="status 2"):
        f.slave.doStep(currentCommunicationPoint=2.0, communicationStepSize=H)
    assert "non-finite" in f.messages() and "[2, 2.001] s" in f.messages()
    assert f.get("x1") == [1e120]
    f.close()


# --- realism options: slack cables with pretension, bearing damping (issue 9, item 4) -------

def test_default_options_are_the_printed_model():
    """Off by default, and then bit for bit the printed law (the controllers' known model)."""
    assert (P.slack, P.T0, P.c_wheel, P.c_winch) == (False, 0.0, 0.0, 0.0)
    x = [0.3, -0.2, 0.9, 0.4, 0.1, -0.7]  # cable 1 and 3 compressed
    d = pm.deformations(x, P)
    assert pm.tensions(x, P) == tuple(250 * e + 120 * e * e * e for e in d)
    F1, F2, F3 = pm.tensions(x, P)
    assert pm.nominal_accelerations(x, 3.0, P) == (
        (F1 - F2 - pm.drag(x[1], P)) / P.mass, (F2 * P.R - F3 * P.R) / P.J2,
        (P.n * 3.0 - F1 * P.R - F3 * P.R) / P.J1)


def test_slack_cables_cannot_push():
    p = pm.PlantParams(slack=True, T0=30.0)
    x = [0.3, 0.0, 0.9, 0.0, 0.1, 0.0]  # d = (-0.2, -0.6, 0.8)
    d = pm.deformations(x, p)
    law = [30.0 + 250 * e + 120 * e ** 3 for e in d]
    assert law[0] < 0 and law[1] < 0 and law[2] > 0
    assert pm.tensions(x, p) == (0.0, 0.0, law[2])
    # pretension holds a slightly compressed cable taut: -0.1 m gives 30 - 25 - 0.12 > 0
    assert pm.tensions([0.1, 0, 0, 0, 0, 0], p)[0] == pytest.approx(30 - 25 - 0.12, rel=1e-12)
    # without slack the pretension just adds (the printed law for T0 = 0)
    q = pm.PlantParams(T0=30.0)
    assert pm.tensions(x, q) == pytest.approx(law, rel=1e-14)
    with pytest.raises(ValueError, match="parameter K21 = 0.0 must be > 0 with slack"):
        pm.PlantParams(slack=True, K21=0.0).validate()


@pytest.mark.parametrize("k1,k2,T0", [(250.0, 120.0, 0.0), (250.0, 120.0, 75.0),
                                      (250.0, 0.0, 40.0), (10.0, 1e4, 1e3)])
def test_slack_deformation_is_the_root(k1, k2, T0):
    d = pm.slack_deformation(k1, k2, T0)
    assert d <= 0.0 and abs(T0 + k1 * d + k2 * d ** 3) <= 1e-9 * max(1.0, T0)


@pytest.mark.parametrize("opts", [{"slack": True, "T0": 20.0}, {"slack": True},
                                  {"T0": 50.0}])
def test_energy_is_the_potential_of_the_tensions(opts):
    """dE/dx1 = F1 - F2... : -dV/dd from the energy equals the tension law, taut and slack."""
    p = pm.PlantParams(**opts)
    # states off the kink F = 0 itself (where a central difference averages both sides)
    for x in ([0.3, 0, 0.9, 0, 0.1, 0], [-0.05, 0, 0.02, 0, 0.04, 0], [0.5, 0, 0.02, 0, -0.03, 0]):
        F1, F2, F3 = pm.tensions(x, p)
        eps = 1e-6
        def grad(i):
            xp, xm = list(x), list(x)
            xp[i] += eps
            xm[i] -= eps
            return (pm.energy(xp, p) - pm.energy(xm, p)) / (2 * eps)
        # V(d1, d2, d3): d1 = R x5 - x1, d2 = x1 - R x3, d3 = R x3 - R x5
        assert grad(0) == pytest.approx(F2 - F1, abs=1e-5)
        assert grad(2) == pytest.approx(P.R * (F3 - F2), abs=1e-5)
        assert grad(4) == pytest.approx(P.R * (F1 - F3), abs=1e-5)


def test_energy_is_conserved_with_slack_cables_and_pretension():
    """Energy-consistent sign, no input, drag or uncertainty; cables going slack and taut
    again (the tension law has a kink there, so RK4 loses order: measured drift 5.9e-7 over
    20 s, bound 1e-6)."""
    p = pm.PlantParams(Cd=0.0, energy_consistent_cable3=True, slack=True, T0=20.0)
    x = [0.5, 0.0, 0.0, 0.3, 0.1, 0.0]
    e0 = pm.energy(x, p)
    drift, slack_seen = 0.0, set()
    for k in range(200):
        x = pm.advance(0.1 * k, x, 0.0, 0.1, p, pm.CASE_NONE)
        drift = max(drift, abs(pm.energy(x, p) - e0) / e0)
        slack_seen |= {i for i, F in enumerate(pm.tensions(x, p)) if F == 0.0}
        assert min(pm.tensions(x, p)) >= 0.0
    assert slack_seen == {0, 1, 2}  # every cable went slack at some point
    assert drift <= 1e-6


def test_bearing_damping_opposes_motion_and_dissipates_energy():
    p = pm.PlantParams(Cd=0.0, energy_consistent_cable3=True, c_wheel=20.0, c_winch=35.0)
    # opposes motion: rates alone (no cable stretched) decelerate the wheel and the winch
    a2, a4, a6 = pm.nominal_accelerations([0, 0, 0, 1.5, 0, -2.0], 0.0, p)
    assert a2 == 0.0 and a4 == pytest.approx(-20.0 * 1.5 / P.J2) and a6 == pytest.approx(
        35.0 * 2.0 / P.J1)
    # dissipates: E non-increasing, dE/dt = -c_wheel x4^2 - c_winch x6^2 (trapezoidal in time)
    x, h = [0.2, 0.0, -0.1, 0.3, 0.1, 0.5], 0.01
    power = lambda x: -p.c_wheel * x[3] ** 2 - p.c_winch * x[5] ** 2
    e0 = e = pm.energy(x, p)
    for k in range(1000):
        xn = pm.advance(k * h, x, 0.0, h, p, pm.CASE_NONE)
        en = pm.energy(xn, p)
        assert en <= e + 1e-12 * e0
        assert (en - e) / h == pytest.approx(0.5 * (power(x) + power(xn)), abs=1e-4 * e0)
        x, e = xn, en
    assert e < 0.5 * e0  # and the damping is felt


def test_fmu_with_slack_and_damping(fmu_dir):
    """The options reach the FMU: F >= 0 with slack, the pretension, damping on the winch."""
    start = {"slack": True, "T0": 10.0, "c_winch": 50.0, "x1_0": 0.5, "x6_0": 1.0}
    f = open_fmu(fmu_dir / "CableDrivenVehicle.fmu", instance="slack", start=start)
    p = pm.PlantParams(slack=True, T0=10.0, c_winch=50.0)
    x = [0.5, 0, 0, 0, 0, 1.0]
    assert f.get("F1") == [0.0]  # cable 1 slack at the start (the vehicle ahead of the winch)
    for k in range(50):
        F = f.get("F1", "F2", "F3")
        assert F == list(pm.tensions(x, p)) and min(F) >= 0.0
        f.slave.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        x = pm.advance(k * H, x, 0.0, H, p, pm.CASE_NONE)
        assert f.get(*[f"x{i}" for i in range(1, 7)]) == pytest.approx(x, rel=1e-12, abs=1e-15)
    f.close()


def test_equal_parameter_sets_share_the_compiled_step():
    """A new but equal PlantParams per call does not trace the RK4 step again (it did: 7 ms
    per pm.advance call); another parameter set gets its own step."""
    f = pm.step_function(pm.PlantParams(), 1)
    assert f is not None and pm.step_function(pm.PlantParams(), 1) is f
    assert pm.step_function(pm.PlantParams(M=120.0), 1) is not f


def test_slack_step_is_compiled_and_equals_the_float_formulas():
    """Slack cables are traced (cdv_autodiff's pos = max(0, .)): the compiled RK4 step equals
    rk4_stages on floats bit for bit, through states where each cable is slack and taut."""
    from cdvsim.fmus import cdv_autodiff as ad
    for v in (-2.5, -0.0, 0.0, 1e-300, 3.0, math.nan):
        assert math.copysign(1.0, ad.pos(v)) == math.copysign(1.0, max(0.0, v))
        assert ad.pos(v) == max(0.0, v) or (math.isnan(v) and ad.pos(v) == 0.0)
    p = pm.PlantParams(slack=True, T0=20.0, c_wheel=5.0)
    slack_seen = set()
    for case in (pm.CASE_NONE, 1, 2):
        fn = pm.step_function(p, case, 1 if case == 2 else 0)
        assert fn is not None
        f = pm._plant_f(p, case, 1 if case == 2 else 0, 30.0, math.sin, math.cos)
        x, seen = [0.5, 0.0, 0.0, 0.3, 0.1, 0.0], set()
        for k in range(150):   # (Case 2's state-dependent terms diverge after about 1.6 s)
            t = 5.0 + 0.01 * k
            ref = pm.rk4_stages(f, x, 0.01, t, t + 0.005, t + 0.01)
            assert math.isfinite(sum(ref))
            assert list(fn((*x, 30.0, t, t + 0.005, t + 0.01, 0.01))) == ref
            seen |= {i for i, F in enumerate(pm.tensions(x, p)) if F == 0.0}
            x = ref
        assert seen   # some cable went slack in each case
        slack_seen |= seen
    assert slack_seen == {0, 1, 2}
