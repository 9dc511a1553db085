"""The hydraulic winch actuator: pure model (cdv_hydraulic_model) and the HydraulicWinch FMU."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

from cdvsim.fmus.hydraulic import cdv_hydraulic_model as hm
from cdvsim.fmus.hydraulic import measure_hydraulic
from cdvsim.master import build
from fmi_helpers import open_fmu, rejection_log

P = hm.HydraulicParams()
DT = 1e-3  # communication step of these tests, s


@pytest.fixture(scope="module")
def winch_fmu(tmp_path_factory):
    """Only this FMU, built from the sources (independent of the other FMUs' state)."""
    return build.build_fmu("HydraulicWinch", tmp_path_factory.mktemp("hydraulic"))


def run(p: hm.HydraulicParams, u, omega=0.0, T=0.3, dt=DT):
    """Pure-function run: tau_s and states at t = dt, 2 dt, ..., T; u and omega constants or
    functions of the communication time."""
    x = hm.initial_state()
    line = hm.DelayLine(p.T_d) if p.T_d > 0.0 else None
    taus, xs = [], []
    for k in range(int(round(T / dt))):
        t = k * dt
        uk = u(t) if callable(u) else u
        wk = omega(t) if callable(omega) else omega
        x = hm.advance(t, x, uk, wk, dt, p, line)
        taus.append(hm.delivered_torque(x, uk, p))
        xs.append(x)
    return np.array(taus), np.array(xs)


def settling_time(t, y, target, band=0.02):
    out = np.nonzero(np.abs(y - target) > band * abs(target))[0]
    return 0.0 if out.size == 0 else t[out[-1]] + (t[1] - t[0])


# --- ideal mode ------------------------------------------------------------------------------

def test_ideal_mode_is_sat_exactly():
    p = replace(P, ideal=True, T_d=0.05, x_dz=0.3)  # the hydraulic settings are ignored
    x = hm.initial_state()
    for u in (0.0, 1e-300, -3.7, 499.999999, 500.0, 500.0000001, -500.0, -777.0, 1e12, -1e12):
        x = hm.advance(0.0, x, u, 1.3, DT, p, hm.DelayLine(p.T_d))
        expected = 500.0 if u >= 500.0 else (-500.0 if u <= -500.0 else u)
        assert hm.delivered_torque(x, u, p) == expected  # exactly
    assert x == hm.initial_state()


def test_ideal_mode_through_the_fmu(winch_fmu):
    f = open_fmu(winch_fmu, instance="ideal", start={"ideal": True, "tau_max": 320.0})
    rng = np.random.default_rng(1)
    for k, u in enumerate(rng.uniform(-900.0, 900.0, 50)):
        f.set(u=float(u), omega=float(rng.normal()))
        assert f.get("tau_s") == [max(-320.0, min(320.0, float(u)))]  # feedthrough, same step
        f.slave.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
    f.close()


# --- dynamic model: step response --------------------------------------------------------------

@pytest.mark.parametrize("u", [50.0, -120.0, 250.0, 450.0])
def test_static_gain_is_one_within_the_limit(u):
    tau, _ = run(P, u, T=0.6)
    assert tau[-1] == pytest.approx(u, rel=2e-3)
    assert np.all(np.abs(tau) <= P.tau_max)


@pytest.mark.parametrize("u", [500.0, 700.0, -1e5])
def test_the_limit_is_respected(u):
    tau, _ = run(P, u, T=0.6)
    assert np.all(np.abs(tau) <= P.tau_max)
    assert abs(tau[-1]) == pytest.approx(P.tau_max, rel=3e-3)


def test_relief_valve_clips_a_pressure_driven_by_the_motor():
    # the drum turns backwards at 1 rad/s while +250 N.m is commanded: the motor pumps the
    # load pressure up to the relief before the loop catches it
    tau, xs = run(P, 250.0, omega=-1.0, T=0.4)
    assert tau.max() == pytest.approx(P.tau_max, rel=1e-12)
    assert np.all(np.abs(xs[:, hm.PL]) <= P.p_max)
    assert tau[-1] == pytest.approx(250.0, rel=1e-3)


def linear_model(p: hm.HydraulicParams):
    """The loop linearised at x_v = 0, p_L = 0, omega = 0: states [x_v, tau_s/tau_max, z],
    input the normalised reference."""
    a = p.K_q0 / (p.p_max * p.C_h)  # 1/s per unit spool fraction
    b = p.C_tm / p.C_h
    A = np.array([[-1.0 / p.T_v, -p.K_P / p.T_v, p.K_P / p.T_v],
                  [a, -b, 0.0],
                  [0.0, -1.0 / p.T_I, 0.0]])
    B = np.array([p.K_P / p.T_v, 0.0, 1.0 / p.T_I])
    return A, B


def test_small_step_matches_the_linearised_loop_and_its_bandwidth():
    A, B = linear_model(P)
    t = (np.arange(300) + 1) * DT
    # exact step response of the linear model: x(t) = A^-1 (e^{At} - I) B
    y_lin = np.array([(np.linalg.solve(A, (scipy.linalg.expm(A * tk) - np.eye(3)) @ B))[1]
                      for tk in t])
    u = 10.0  # small: K_q changes by 0.75 % at this load pressure
    tau, _ = run(P, u, T=0.3)
    assert np.max(np.abs(tau / u - y_lin)) < 0.01
    ts_lin, ts = settling_time(t, y_lin, 1.0), settling_time(t, tau, u)
    assert ts == pytest.approx(ts_lin, abs=2e-3)
    assert 0.030 < ts < 0.060  # the parameters' bandwidth: 2 % settling in ~43 ms
    # closed-loop -3 dB bandwidth of the linear loop: tens of Hz
    w = np.logspace(0, 4, 2000)
    C = np.array([0.0, 1.0, 0.0])
    mag = np.array([abs(C @ np.linalg.solve(1j * wi * np.eye(3) - A, B)) for wi in w])
    f3db = w[np.argmax(mag < 1 / math.sqrt(2))] / (2 * math.pi)
    assert 15.0 < f3db < 40.0


def test_large_step_is_slower_near_the_limit():
    # the valve's flow gain falls as sqrt(p_s - p_L): the approach to 500 N.m is slower
    t = (np.arange(600) + 1) * DT
    ts250 = settling_time(t, run(P, 250.0, T=0.6)[0], 250.0)
    ts500 = settling_time(t, run(P, 500.0, T=0.6)[0], 500.0)
    assert 0.015 < ts250 < 0.04 and ts500 > 2 * ts250


def test_valve_flow_limits_the_torque_at_high_speed():
    # 1.5 rad/s on the drum is 300 rad/s at the motor, 573 L/min: more than the valve passes
    # at this load pressure, so the spool saturates and tau_s falls short of the command
    tau, xs = run(P, 250.0, omega=1.5, T=0.6)
    assert xs[-1, hm.XV] == pytest.approx(1.0, abs=1e-9)
    assert 150.0 < tau[-1] < 240.0
    # at 1 rad/s the flow feedforward and the integrator deliver the command
    tau, _ = run(P, 250.0, omega=1.0, T=0.6)
    assert tau[-1] == pytest.approx(250.0, rel=1e-3)


# --- integrator accuracy --------------------------------------------------------------------

def reference(p: hm.HydraulicParams, u: float, omega: float, T: float, dt: float = DT):
    """solve_ivp (DOP853, rtol 1e-12) of the same rhs, the command switched on at T_d."""
    t_eval = (np.arange(int(round(T / dt))) + 1) * dt
    pieces = [(0.0, p.T_d, 0.0), (p.T_d, T, u)] if p.T_d > 0 else [(0.0, T, u)]
    x0, sols = hm.initial_state(), []
    for a, b, val in pieces:
        s = solve_ivp(lambda t, x: hm.rhs(t, x, val, omega, p), (a, b), x0, method="DOP853",
                      rtol=1e-12, atol=[1e-14, 1e-3, 1e-14], dense_output=True)
        assert s.success
        x0 = s.sol(b)
        sols.append((a, b, s.sol))
    return np.array([next(sol(t) for a, b, sol in sols if a <= t <= b) for t in t_eval])


@pytest.mark.parametrize("kw,u,omega,tol", [
    ({}, 250.0, 0.0, 1e-5),
    ({"T_d": 0.0123}, 250.0, 0.3, 1e-5),  # delay not on the grid, motor turning
    ({}, -600.0, -0.4, 1e-5),             # beyond the limit
    ({"x_dz": 0.05}, 100.0, 0.0, 1e-3),   # the dead-zone's kink costs RK4 its order
])
def test_internal_integrator_against_solve_ivp(kw, u, omega, tol):
    p = replace(P, **kw)
    tau, xs = run(p, u, omega=omega, T=0.2)
    ref = reference(p, u, omega, 0.2)
    assert np.max(np.abs(tau - p.D_m * ref[:, hm.PL])) < tol  # N.m
    assert np.max(np.abs(xs[:, hm.XV] - ref[:, hm.XV])) < 1e-6


def test_internal_step_is_shortened_for_stiff_settings():
    m, h = P.step_length(DT)
    assert (m, h) == (10, DT / 10)  # h_internal = 1e-4 s governs with the defaults
    p = replace(P, h_internal=1.0)  # far too long: limited to 1 / lambda_bound
    m, h = p.step_length(DT)
    assert h * p.lambda_bound() <= 1.0 and m == math.ceil(DT * p.lambda_bound())
    coarse, _ = run(p, 250.0, T=0.1)
    fine, _ = run(P, 250.0, T=0.1)
    assert np.max(np.abs(coarse - fine)) < 0.05  # N.m, no instability


# --- dead-zone and delay -------------------------------------------------------------------------

def test_spool_dead_zone_delays_but_does_not_change_the_static_gain():
    p = replace(P, x_dz=0.05)
    u = 100.0
    tau, _ = run(p, u, T=0.6)
    t = (np.arange(tau.size) + 1) * DT
    # the spool stays inside the overlap until the integrator has raised the command to
    # x_dz: K_P (e + t/T_I e) = x_dz with e = u/tau_max (and the spool lags the command)
    e = u / p.tau_max
    t_dead = p.T_I * (p.x_dz / (p.K_P * e) - 1.0)
    assert np.all(tau[t <= t_dead] == 0.0)
    assert tau[t <= t_dead + 0.02].max() > 0.0
    assert tau[-1] == pytest.approx(u, rel=2e-3)


def test_delay_on_the_grid_shifts_the_response_exactly():
    k = 17
    cmd = lambda t: 300.0 * math.sin(9.0 * t) + (120.0 if t >= 0.05 else 0.0)
    tau0, _ = run(P, cmd, T=0.3)
    tau_d, _ = run(replace(P, T_d=k * DT), cmd, T=0.3)
    assert np.all(tau_d[:k] == 0.0)
    assert np.max(np.abs(tau_d[k:] - tau0[:-k])) < 1e-9


def test_delay_between_grid_points_is_exact():
    p = replace(P, T_d=0.0123)
    tau, _ = run(p, 200.0, T=0.05)
    t = (np.arange(tau.size) + 1) * DT
    assert np.all(tau[t < 0.0123] == 0.0) and tau[t > 0.0123][0] != 0.0
    # equal to the undelayed response to a step at t = 0.0123 (solve_ivp checks the values)


def test_delay_line_keeps_only_what_it_needs():
    line = hm.DelayLine(0.0105)
    for k in range(1000):
        line.push(k * DT, float(k))
        segs = line.segments(k * DT, DT)
        assert sum(b - a for a, b, _ in segs) == pytest.approx(DT, rel=1e-12)
    assert len(line.hist) <= 13
    # u(s - T_d) on [0.999, 1.0]: values pushed at 0.988 (until 0.9995) and 0.989
    assert [v for _, _, v in segs] == [988.0, 989.0]


# --- parameters ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name,value", [
    ("tau_max", 0.0), ("n", -1.0), ("D_m", 0.0), ("p_s", float("nan")), ("Q_n", -1.0),
    ("dp_n", 0.0), ("T_v", 0.0), ("beta_e", float("inf")), ("V_t", 0.0), ("C_tm", -1e-12),
    ("K_P", 0.0), ("T_I", -0.1), ("k_ff", -1.0), ("x_dz", 1.0), ("x_dz", -0.1), ("T_d", -1e-3),
    ("h_internal", 0.0), ("h_comm", -1e-3), ("J_load", -1.0),
])
def test_bad_parameters_are_named(name, value):
    with pytest.raises(ValueError, match=f"parameter {name} "):
        replace(P, **{name: value}).validate()


def test_limit_above_the_supply_is_rejected():
    with pytest.raises(ValueError, match="parameter tau_max .* supply"):
        replace(P, tau_max=1000.0).validate()  # 31.4 MPa > p_s = 21 MPa
    replace(P, tau_max=1000.0, D_m=2 * P.D_m).validate()


@pytest.mark.parametrize("name,value", [("D_m", -1.0), ("tau_max", 700.0), ("x_dz", 1.0),
                                        ("h_internal", float("nan"))])
def test_fmu_rejects_bad_parameters(winch_fmu, name, value):
    assert f"parameter {name}" in rejection_log(winch_fmu, name, value)


# --- the FMU --------------------------------------------------------------------------------------

def test_fmu_validates_and_declares_its_feedthrough(winch_fmu):
    assert validate_fmu(str(winch_fmu)) == []
    from fmpy import read_model_description
    md = read_model_description(str(winch_fmu))
    deps = {o.variable.name: [d.name for d in o.dependencies] for o in md.outputs}
    assert deps == {"tau_s": ["u", "omega"], "tau_now": ["u"], "p_L": [], "x_v": []}
    starts = {v.name: v.start for v in md.modelVariables if v.causality == "input"}
    assert starts == {"u": "0", "omega": "0"}


@pytest.mark.parametrize("settings", [{"T_d": 0.0123, "x_dz": 0.02}, {"J_load": 200.0}])
def test_fmu_gives_the_pure_functions_numbers(winch_fmu, settings):
    p = replace(P, **settings)
    cmd = lambda t: 600.0 * math.sin(4.0 * t) + (150.0 if t > 0.1 else 0.0)
    omega = lambda t: 0.8 * math.sin(3.0 * t)
    f = open_fmu(winch_fmu, instance="vs_pure", start=settings)
    x, line, load = hm.initial_state(), hm.DelayLine(p.T_d), hm.LoadObserver()
    for k in range(400):
        t = k * DT
        f.set(u=cmd(t), omega=omega(t))
        tau_s, tau_now = f.get("tau_s", "tau_now")  # read before the step, as a master does
        x_new, mean = hm.step_with_mean(t, x, cmd(t), omega(t), DT, p, line, load)
        # equal to rounding: the FMU's clock is t_k-1 + h, the master's k h
        assert tau_s == pytest.approx(mean, rel=1e-12, abs=1e-9)
        assert tau_now == pytest.approx(hm.delivered_torque(x, cmd(t), p), rel=1e-12, abs=1e-9)
        f.slave.doStep(currentCommunicationPoint=t, communicationStepSize=DT)
        x = x_new
        assert f.get("p_L", "x_v") == pytest.approx([x[hm.PL], x[hm.XV]], rel=1e-12, abs=1e-9)
    f.close()


def test_fmu_steps_correctly_when_tau_s_is_not_read(winch_fmu):
    # the lookahead is a cache: a master that never reads tau_s gets the same trajectory
    p = replace(P, J_load=200.0)
    f = open_fmu(winch_fmu, instance="no_read", start={"J_load": 200.0})
    x, load = hm.initial_state(), hm.LoadObserver()
    for k in range(200):
        t = k * DT
        f.set(u=300.0 * math.sin(7.0 * t), omega=0.5 * t)
        if k % 3 == 0:
            f.get("tau_s")
        x = hm.advance(t, x, 300.0 * math.sin(7.0 * t), 0.5 * t, DT, p, None, load)
        f.slave.doStep(currentCommunicationPoint=t, communicationStepSize=DT)
    assert f.get("p_L", "x_v") == [x[hm.PL], x[hm.XV]]
    f.close()


def test_fmu_output_at_the_communication_point_when_asked(winch_fmu):
    f = open_fmu(winch_fmu, instance="instant", start={"output_mean": False})
    x = hm.initial_state()
    for k in range(50):
        f.set(u=250.0)
        assert f.get("tau_s") == f.get("tau_now") == [hm.delivered_torque(x, 250.0, P)]
        f.slave.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
        x = hm.advance(k * DT, x, 250.0, 0.0, DT, P)
    f.close()


def test_fmu_without_omega_connected_is_a_locked_shaft_torque_source(winch_fmu):
    f = open_fmu(winch_fmu, instance="no_omega")
    for k in range(300):
        f.set(u=250.0)
        f.slave.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
    assert f.get("tau_now")[0] == pytest.approx(run(P, 250.0, T=0.3)[0][-1], rel=1e-14)
    f.close()


# --- coupled with the plant (the documented step-size limit) -----------------------------------

def moderate_command(t: float) -> float:
    """N.m at the motor (x n = 200 on the drum): the drum stays below 0.4 rad/s."""
    return 0.6 * math.sin(3.0 * t) + 0.3 * math.sin(17.0 * t)


def coupled(p: hm.HydraulicParams, h: float, T: float, cmd=None):
    """Plant and actuator stepped together from the values at t_k, as the master does, with
    omega connected: the plant holds the FMU's tau_s over the step (the README's measurement
    loop). Returns t_k, tau_s(t_k), x1(t_k), x6(t_k)."""
    return measure_hydraulic.coupled(p, h, T, cmd or moderate_command)[:, [0, 1, 3, 4]]


@pytest.fixture(scope="module")
def fine_coupled():
    """The reference: observer and step-mean output at 0.1 ms."""
    return coupled(replace(P, J_load=200.0), 1e-4, 1.0)


@pytest.mark.parametrize("h,tol_x1", [(1e-3, 5e-4), (5e-3, 2.5e-3), (1e-2, 5e-3)])
def test_observer_and_mean_output_couple_stably_with_the_plant(fine_coupled, h, tol_x1):
    co = coupled(replace(P, J_load=200.0), h, 1.0)  # J_load = the plant's J1
    ref = fine_coupled[::int(round(h / 1e-4))]
    assert np.max(np.abs(co[:, 2] - ref[:, 2])) < tol_x1  # x1, m: first order in h
    assert np.max(np.abs(co[:, 3] - ref[:, 3])) < 2 * tol_x1  # x6, rad/s (it reaches 0.36)
    late = co[:, 0] > 0.3
    u = np.array([moderate_command(t) for t in co[:, 0]])
    assert np.max(np.abs(co[late, 1] - u[late])) < 0.1  # the torque follows the command


def test_instantaneous_output_limits_the_step_to_1ms():
    p = replace(P, J_load=200.0, output_mean=False)
    assert np.max(np.abs(coupled(p, 1e-3, 1.0)[:, 1])) < 1.0  # stable at 1 ms
    assert np.max(np.abs(coupled(p, 2e-3, 1.0)[:, 1])) == pytest.approx(P.tau_max)  # bangs


def test_held_omega_coupling_is_not_useful():
    # without the observer the spool lag leaves the winch's acceleration flow uncompensated
    # (poor tracking even at 1 ms), and at 2 ms the ~98 Hz hydraulic resonance (J1/n^2 at
    # the motor) is sampled too coarsely
    co = coupled(P, 1e-3, 1.0)
    late = co[:, 0] > 0.3
    u = np.array([moderate_command(t) for t in co[:, 0]])
    assert np.max(np.abs(co[late, 1] - u[late])) > 0.5
    assert np.max(np.abs(coupled(P, 2e-3, 1.0)[:, 1])) > 100.0


def test_observer_must_be_off_when_omega_is_not_connected():
    # J_load > 0 with omega stuck at 0 reads as a huge holding torque: far from the locked
    # shaft. That is why J_load defaults to 0.
    x, obs = hm.initial_state(), hm.LoadObserver()
    p = replace(P, J_load=200.0)
    worst = 0.0
    for k in range(300):
        x, mean = hm.step_with_mean(k * DT, x, 250.0, 0.0, DT, p, None, obs)
        worst = max(worst, abs(mean - 250.0))
    assert worst > 300.0


@pytest.fixture(scope="module")
def plant_fmu(tmp_path_factory):
    return build.build_fmu("CableDrivenVehicle", tmp_path_factory.mktemp("plant_for_hydraulic"))


def fmu_loop(winch_fmu, plant_fmu, h, T, order, name):
    """Both FMUs through fmpy, omega connected, J_load = 200: 'gauss-seidel' reads the
    plant's x6, sets omega and u, then reads tau_s; 'jacobi' reads every output first (with
    the previous inputs), then sets the inputs (as libcosim does)."""
    act = open_fmu(winch_fmu, instance=f"act_{name}", start={"J_load": 200.0})
    plant = open_fmu(plant_fmu, instance=f"plant_{name}", start={"tau_max": 1e9})
    out = []
    for k in range(int(round(T / h))):
        t = k * h
        if order == "gauss-seidel":
            x1, x6 = plant.get("x1", "x6")
            act.set(omega=x6, u=moderate_command(t))
            tau = act.get("tau_s")[0]
        else:
            (x1, x6), tau = plant.get("x1", "x6"), act.get("tau_s")[0]
            act.set(omega=x6, u=moderate_command(t))
        plant.set(tau=tau)
        out.append((t, tau, x1, x6))
        act.slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        plant.slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
    act.close()
    plant.close()
    return np.array(out)


def test_fmus_coupled_gauss_seidel_match_the_pure_loop(winch_fmu, plant_fmu, fine_coupled):
    co = fmu_loop(winch_fmu, plant_fmu, 1e-2, 1.0, "gauss-seidel", "gs")
    pure = coupled(replace(P, J_load=200.0), 1e-2, 1.0)
    # the plant FMU integrates with its 1 ms internal step, the pure loop with the same
    assert np.max(np.abs(co[:, 1:] - pure[:, 1:])) < 1e-9
    assert np.max(np.abs(co[:, 2] - fine_coupled[::100, 2])) < 5e-3


def test_fmus_coupled_jacobi_need_1ms(winch_fmu, plant_fmu):
    co = fmu_loop(winch_fmu, plant_fmu, 1e-3, 0.5, "jacobi", "jac")
    # stable at 1 ms (|u| <= 0.9 N.m); at 2 ms a Jacobi master bangs it to the limit (README)
    assert np.max(np.abs(co[:, 1])) < 2.0


def test_fmu_rejects_a_non_finite_input(winch_fmu):
    f = open_fmu(winch_fmu, instance="nan_omega")
    f.set(u=100.0)
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=DT)
    good = f.get("tau_now", "p_L")
    f.set(omega=float("nan"))
    assert f.get("tau_s") == [good[0]]  # no lookahead with a non-finite input
    with pytest.raises(FMICallException, match="status 2"):  # fmi2Discard
        f.slave.doStep(currentCommunicationPoint=DT, communicationStepSize=DT)
    assert "input omega = nan" in f.messages() and "t = 0.001" in f.messages()
    assert f.get("tau_now", "p_L") == good
    f.close()


def test_simulate_fmu_gives_the_pure_functions_numbers(winch_fmu):
    from fmpy import simulate_fmu
    res = simulate_fmu(str(winch_fmu), start_time=0.0, stop_time=0.1, step_size=DT,
                       output_interval=DT, start_values={"u": 250.0, "x_dz": 0.01},
                       output=["tau_s", "tau_now", "p_L"])
    p = replace(P, x_dz=0.01)
    tau, xs = run(p, 250.0, T=0.1)
    i = np.searchsorted(res["time"], (np.arange(tau.size) + 1) * DT - 1e-12)
    assert np.max(np.abs(res["tau_now"][i] - tau)) < 1e-9
    assert np.max(np.abs(res["p_L"][i] - xs[:, hm.PL])) < 1e-3  # Pa


def _textbook_rk4(x, u, omega, h, p, tau_rest=None):
    """One classical RK4 step on lists of `rhs` (with the load observer's drum speed when
    tau_rest is given, and the delivered torque's impulse as a last entry when x has one):
    the generic form the unrolled rk4_steps must equal bit for bit."""
    base = 3 if tau_rest is None else 4
    quad = len(x) > base

    def f(xx):
        if tau_rest is None:
            d = hm.rhs(0.0, xx[:3], u, omega, p)
        else:
            accel = (p.n * p.D_m * xx[hm.PL] + tau_rest) / p.J_load
            d = hm.rhs(0.0, xx[:3], u, xx[3], p, accel) + [accel]
        return d + ([p.D_m * hm.saturate(xx[hm.PL], p.p_max)] if quad else [])
    k1 = f(x)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)])
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)])
    k4 = f([a + h * b for a, b in zip(x, k3)])
    y = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    y[hm.PL] = hm.saturate(y[hm.PL], p.p_max)
    return y


@pytest.mark.parametrize("observed", [False, True])
@pytest.mark.parametrize("quad", [False, True])
def test_unrolled_rk4_equals_the_textbook_form(observed, quad):
    """rk4_steps (the integrator's unrolled loop over rhs_function) gives the same floats as
    the textbook RK4 of `rhs`, through the dead-zone, the saturated spool, the feedforward and
    the relief limit."""
    p = hm.HydraulicParams(x_dz=0.05, J_load=200.0 if observed else 0.0, Q_n=0.0439)
    m, h = p.step_length(DT)
    x = hm.initial_state() + ([0.2] if observed else []) + ([0.0] if quad else [])
    seen = set()
    for k in range(400):
        u = 700.0 * math.sin(9.0 * k * DT)          # beyond tau_max: the relief acts
        omega = 0.0 if observed else 0.3 * math.cos(5.0 * k * DT)
        tau_rest = -50.0 * math.sin(3.0 * k * DT) if observed else None
        want = x
        for _ in range(m):
            want = _textbook_rk4(want, u, omega, h, p, tau_rest)
        got = hm.rk4_steps(x, u, omega, h, m, p, tau_rest)
        assert got == want
        seen |= {"relief" if abs(got[hm.PL]) == p.p_max else "",
                 "dead-zone" if abs(got[hm.XV]) <= p.x_dz else "",
                 "saturated" if abs(got[hm.XV]) > 0.95 else ""}
        x = got
    # the drum held: the pressure reaches the relief; with the load observer the drum gives
    # way, the pressure stays below the relief and the spool saturates
    assert ({"dead-zone", "saturated"} if observed else {"dead-zone", "relief"}) <= seen
