"""The robust design of issue 9: the controllers' state estimator and the default preset
under measurement noise and plant mismatch (short horizons; the full table is the harness's
job, master/robust_harness.py, numbers in docs/reproduction.md "## Robust design (issue 9)")."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.fmus.controller import cdv_state_estimator as se
from cdvsim.fmus.plant import cdv_plant_model as pm
from cdvsim.master import robust_harness as rh

H = 1e-3


@pytest.mark.parametrize("order,q", [(1, 1.0), (2, 100.0)])
def test_kalman_gain_solves_the_riccati_equation(order, q):
    scipy_linalg = pytest.importorskip("scipy.linalg")
    A, Q = se.axis_model(H, 0.0, q, order)
    P = np.array(se.solve_filter_dare(A, Q, 1e-6, 1e-4))
    n = len(A)
    Hm = np.zeros((2, n))
    Hm[0, 0] = Hm[1, 1] = 1.0
    ref = scipy_linalg.solve_discrete_are(np.array(A).T, Hm.T, np.array(Q), np.diag([1e-6, 1e-4]))
    assert np.max(np.abs(P - ref)) <= 1e-9 * np.max(np.abs(ref))
    K = np.array(se.kalman_gain(H, 1e-3, 1e-2, 0.0, q, order))
    poles = np.abs(np.linalg.eigvals((np.eye(n) - K @ Hm) @ np.array(A)))
    assert np.all(poles < 1.0)


def test_the_3x3_riccati_solver_equals_the_general_one_bit_for_bit():
    """The unrolled 3 x 3 path (order 1, every cell of the adaptive gains) against the list
    code it replaced, any n: the same floats (hex) on 300 random axis models over the grid's
    range and beyond; _inv3 against _inv on matrices with zeros, ties and singular ones."""
    import random
    rng = random.Random(1)
    for _ in range(300):
        dt = 10.0 ** rng.uniform(-4.0, -1.0)
        A, Q = se.axis_model(dt, 10.0 ** rng.uniform(-6, 2), 10.0 ** rng.uniform(-6, 4), 1)
        r_pos, r_rate = 10.0 ** rng.uniform(-14, -2), 10.0 ** rng.uniform(-12, 0)
        fast = se._dare_doubling3(A, Q, r_pos, r_rate, 1e-13, 200)
        ref = se._dare_doubling(A, Q, r_pos, r_rate, 1e-13, 200)
        assert [v.hex() for r in fast for v in r] == [v.hex() for r in ref for v in r]
    singular = 0
    for _ in range(20000):
        a = [rng.choice((0.0, 1.0, -1.0, 2.0, rng.uniform(-3.0, 3.0), rng.uniform(-1e-8, 1e-8)))
             for _ in range(9)]
        try:
            ref = [v.hex() for r in se._inv([a[0:3], a[3:6], a[6:9]]) for v in r]
        except ZeroDivisionError:
            singular += 1
            with pytest.raises(ZeroDivisionError):
                se._inv3(tuple(a))
            continue
        assert [v.hex() for v in se._inv3(tuple(a))] == ref
    assert singular > 100      # the singular branch was exercised


def _estimator_run(sigma, t_end=3.0, seed=3, case=1):
    """The plant under a fixed torque profile (no controller), the default preset's estimator
    fed with the measured state and the applied torque; returns t, x, x_hat, d (acting), d_hat."""
    v = cc.preset_values("IBTSMC", "tuned")
    p = pm.PlantParams()
    est = se.StateEstimator(p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
                            (v["est_q2"], v["est_q4"], v["est_q6"]),
                            order=2 if v["est_ramp"] else 1, adaptive=v["est_adaptive"],
                            window=v["est_noise_window"])
    rng = np.random.default_rng(seed)
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    est.reset([0.0] * 6)            # a wrong prior: the first correction takes the measurement
    T, X, XH, D, DH = [], [], [], [], []
    for k in range(int(round(t_end / H))):
        t = k * H
        y = list(np.asarray(x) + np.asarray(sigma) * rng.standard_normal(6))
        post = est.correct(y)
        tau = 2.0 + 1.5 * math.sin(3.0 * t)
        d = pm.uncertainties(t, x, case)
        T.append(t); X.append(list(x)); XH.append(post[0]); D.append([d[0] + d[3], d[1] + d[4], d[2] + d[5]])
        DH.append(post[1])
        est.predict(post, tau, H, y=y)
        x = pm.advance(t, x, tau, H, p, case)
    return (np.array(T), np.array(X), np.array(XH), np.array(D), np.array(DH))


def test_estimator_passes_noise_free_measurements_through():
    """Noise-free sensors: the noise monitor falls to ~0 and the adaptive gains pass the
    measurement through (the fixed-gain filter lagged: positions 3.5e-5, rates 5.9e-3, d 10 %)."""
    t, x, xh, d, dh = _estimator_run([0.0] * 6)
    m = t >= 1.5
    err = np.max(np.abs(xh[m] - x[m]), axis=0)
    assert np.all(err[0::2] < 1e-8)     # positions (measured <= 1.1e-9)
    assert np.all(err[1::2] < 1e-5)     # rates (measured <= 2.1e-6)
    # the disturbances (Case 1: d2 = sin(t/2) + 1 + ..., d6 = 3 sin 2t + 3 + ...) within 1 %
    # of their size (measured 3.0e-4, 5.3e-4, 5.0e-3 against 2.0, 2.5, 3.4)
    assert np.all(np.max(np.abs(dh[m] - d[m]), axis=0) < 0.01 * np.max(np.abs(d[m]), axis=0))


def test_estimator_attenuates_the_issue_noise():
    sig = np.array(rh.ISSUE_SIGMA)
    t, x, xh, d, dh = _estimator_run(sig, t_end=4.0)
    m = t >= 1.0
    var = np.var(xh[m] - x[m], axis=0)
    # every channel: variance of the estimate's error << sigma^2 (measured 0.011, 0.027,
    # 0.0076, 0.043, 0.013 and 0.37 sigma^2; x6 holds the random walk's lag behind d6' = 6 cos 2t
    # rad/s^3 at the disturbance bandwidth q = 0.05)
    assert np.all(var[:5] < 0.06 * sig[:5] ** 2) and var[5] < 0.5 * sig[5] ** 2
    assert np.std(dh[m, 0] - d[m, 0]) < 0.1    # m/s^2 (0.030); lambda2 * noise of x2 = 1


def _monitor_run(sigma, t_end=3.0, seed=4):
    """_estimator_run's loop, returning the estimator (its noise monitor) at t_end and the
    measured levels averaged over [1, t_end] s."""
    v = cc.preset_values("IBTSMC", "tuned")
    p = pm.PlantParams()
    est = se.StateEstimator(p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
                            (v["est_q2"], v["est_q4"], v["est_q6"]), adaptive=True,
                            window=v["est_noise_window"])
    rng = np.random.default_rng(seed)
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    est.reset(x)
    levels = []
    for k in range(int(round(t_end / H))):
        t = k * H
        y = list(np.asarray(x) + np.asarray(sigma) * rng.standard_normal(6))
        post = est.correct(y)
        tau = 2.0 + 150.0 * math.sin(30.0 * t)   # a fast torque: the winch rate's own motion
        est.predict(post, tau, H, y=y)
        x = pm.advance(t, x, tau, H, p, 1)
        if t >= 1.0:
            levels.append(est.noise_sigma())
    return est, np.mean(levels, axis=0), np.array(levels)


def test_noise_monitor_measures_white_noise():
    """The model-compensated second differences: the level of white noise within 6 % on
    average over 5 s (measured within 2.5 %) and every estimate (100 ms window) within 35 %
    (measured 24 %)
    on every channel, with the plant moving under a fast torque."""
    sig = np.array([2e-3, 3e-2, 5e-4, 5e-3, 1e-3, 2e-2])
    est, mean, levels = _monitor_run(sig, t_end=6.0)
    assert np.all(np.abs(mean / sig - 1.0) < 0.06)
    assert np.all(np.abs(levels / sig - 1.0) < 0.35)


def test_noise_monitor_is_near_zero_on_a_smooth_signal():
    """Noise-free: what the model does not predict (Case 1's disturbances, the cable coupling
    over one sample) leaves < 1e-4 of the design level (measured 3e-7, the start value's decay
    e^(-t / window); a 150 N.m torque at
    30 rad/s moves the winch rate by 0.15 rad/s per ms, which the uncompensated second
    difference would read as 0.06 rad/s of noise)."""
    est, mean, levels = _monitor_run([0.0] * 6)
    v = cc.preset_values("IBTSMC", "tuned")
    design = np.array([v["est_sigma_pos"], v["est_sigma_rate"]] * 3)
    assert np.all(levels[-1] < 1e-4 * design)


def test_adaptive_gain_table_interpolates_and_schedules():
    """At a grid node the table's gain is the Riccati gain; between nodes bilinear in log
    sigma; more noise, lower gains (a slower filter); clamped outside the grid."""
    q = 0.05
    tab = se.gain_table(H, 0.0, q)
    K = se.interpolated_gain(tab, 1e-6, 1e-4)       # sigma 1e-3, 1e-2: a node
    ref = se.kalman_gain(H, 1e-3, 1e-2, 0.0, q)
    assert np.max(np.abs(np.array(K) - np.array(ref))) < 1e-12 * np.max(np.abs(ref))
    lo = np.array(se.interpolated_gain(tab, 1e-14, 1e-12))
    hi = np.array(se.interpolated_gain(tab, 1e-4, 1e-2))
    assert np.all(np.abs(hi) <= np.abs(np.array(ref)) + 1e-15)
    assert lo[1, 1] > 0.5 > np.array(ref)[1, 1] > hi[1, 1]     # the rate's own gain
    assert se.interpolated_gain(tab, 0.0, 0.0) == se.interpolated_gain(tab, 1e-40, 1e-40)
    mid = np.array(se.interpolated_gain(tab, 1e-6, (10 ** -1.75) ** 2))
    a = np.array(se.kalman_gain(H, 1e-3, 10 ** -2.0, 0.0, q))
    b = np.array(se.kalman_gain(H, 1e-3, 10 ** -1.5, 0.0, q))
    assert np.max(np.abs(mid - 0.5 * (a + b))) < 1e-12


def test_radius_scale_is_estimated():
    """A winch and wheel radius 15 % below nominal (controller nominal): the angle scale rho
    converges to R_true / R (0.85 +- 2 % by 12 s; measured 0.860, rho(8 s) = 0.894) and the
    loop tracks (without est_radius the model's cable deformations are wrong by metres: 28 m
    error in Case 1)."""
    from dataclasses import replace
    p = replace(pm.PlantParams(), R=0.85)
    c = cc.make_controller("IBTSMC", "tuned", 1)
    x = [0.0] * 6
    c.reset(0.0, x)
    for k in range(12000):
        t = k * H
        u = c.output(t, x)["u"]
        x = pm.advance(t, x, u, H, p, 1)
        c.advance(t, H)
    assert abs(c.rho - 0.85) < 0.017
    assert abs(x[0] - cc.reference(12.0, 1)[0]) < 2e-3


def test_observer_rate_weight_follows_the_noise():
    """est_do_rate: the observers' rate from the estimator counts fully without noise and
    ~1 % at the issue's noise (weight 1 / (1 + (sigma_x2 / est_rate_sigma)^2)), after 1 s
    (noise-free the monitor's start value decays with the 0.1 s window: weight 0.9955 at 1 s)."""
    for sigma, lo, hi in ((None, 0.99, 1.0), (rh.ISSUE_SIGMA, 0.005, 0.02)):
        c = cc.make_controller("IBTSMC", "tuned", 1)
        meas = (lambda v: v) if sigma is None else rh.white_noise(sigma, 3)
        x = [0.0] * 6
        c.reset(0.0, meas(x))
        for k in range(1000):
            t = k * H
            u = c.output(t, meas(x))["u"]
            x = pm.advance(t, x, u, H, pm.PlantParams(), 1)
            c.advance(t, H)
        s2 = c.est.noise_sigma()[1]
        w = 1.0 / (1.0 + (s2 / c.vals["est_rate_sigma"]) ** 2)
        assert lo <= w <= hi


def test_estimator_gains_are_validated():
    with pytest.raises(ValueError, match="est_sigma_pos"):
        cc.make_controller("IBTSMC", "tuned", est_sigma_pos=0.0)
    with pytest.raises(ValueError, match="est_q2"):
        cc.make_controller("IBTSMC", "tuned", est_q2=-1.0)
    with pytest.raises(ValueError, match="est_q_acc"):
        cc.make_controller("IBC", "tuned", est_q_acc=float("nan"))
    with pytest.raises(ValueError, match="est_noise_window"):
        cc.make_controller("IBTSMC", "tuned", est_noise_window=0.0)
    with pytest.raises(ValueError, match="est_rate_sigma"):
        cc.make_controller("IBTSMC", "tuned", est_rate_sigma=-1.0)
    with pytest.raises(ValueError, match="est_radius_rate"):
        cc.make_controller("IBTSMC", "tuned", est_radius_rate=-0.1)
    with pytest.raises(ValueError, match="est_do_rate"):
        cc.make_controller("IBTSMC", "tuned", sampled_do_rate=True)


def test_default_preset_has_the_robust_design():
    for kind in cc.KINDS:
        v = cc.preset_values(kind, "tuned")
        assert v["state_estimator"] and not v["estimator_do"]
        assert not v["sampled_do_rate"]
        assert v["est_adaptive"] and v["est_do_rate"] and v["est_radius"] and v["est_jump"]
        p = cc.preset_values(kind, "paper")
        assert not p["state_estimator"]


def test_output_stays_pure_with_the_estimator():
    c = cc.make_controller("IBTSMC", "tuned", 1)
    x = [0.1, 0.2, 0.0, 0.1, 0.05, 0.3]
    c.reset(0.0, x)
    c.output(0.0, x)
    c.advance(0.0, H)
    y = [0.1002, 0.21, 0.0, 0.1, 0.0503, 0.3]
    a = c.output(H, y)
    b = c.output(H, y)
    assert a == b


@pytest.fixture(scope="module")
def short_runs(closed_loop):
    """Case 1 over 8 s: ideal (the first 8 s of the session's tuned run, = rh.run(..., t_end=8)),
    behind the issue's noise, and behind it on a mismatched plant."""
    jobs = [("IBTSMC", 1, dict(t_end=8.0, window=(7.0, 8.0), sigma=rh.ISSUE_SIGMA, seed=7)),
            ("IBTSMC", 1, dict(t_end=8.0, window=(7.0, 8.0), sigma=rh.ISSUE_SIGMA, seed=8,
                               params=rh.mismatch_params(1, seed=5)[0]))]
    return [rh.metrics(closed_loop("IBTSMC", 1, 8.0), 7.0, 8.0)] + rh.run_many(jobs, 2)


def test_ideal_case2_switch_meets_the_issue_bound(closed_loop):
    """Ideal sensors, Case 2 over [14, 16] s (the t = 15 s switch is the window's maximum):
    <= 1 cm (measured 0.922 cm; the fixed-gain estimator 1.227 cm)."""
    m = rh.metrics(closed_loop("IBTSMC", 2, 16.0), 14.0, 16.0)
    assert not m["diverged"] and m["max_err"] < 0.0095


def test_ideal_case_is_not_degraded_on_a_short_horizon(short_runs):
    m = short_runs[0]
    # over [7, 8] s, after the prescribed transient (shaping_T = 0.5 s) (measured 0.063 cm:
    # rho still converging; over [10, 20] s 0.030 cm)
    assert not m["diverged"] and m["max_err"] < 1e-3


def test_noise_row_on_a_short_horizon(short_runs):
    """The issue's noise (1 mm, 1 cm/s, 1 mrad, 10 mrad/s every 1 ms): bounded true error and
    RMS torque (the pre-issue-9 preset diverged here)."""
    m = short_runs[1]
    assert not m["diverged"]
    assert m["max_err"] < 0.01
    assert m["rms_tau"] < 100.0


def test_mismatch_with_noise_on_a_short_horizon(short_runs):
    m = short_runs[2]
    assert not m["diverged"] and m["max_err"] < 0.05


def test_harness_metrics_use_the_true_state():
    res = {"t": np.array([0.0, 1.0, 2.0]), "x": np.zeros((3, 6)),
           "ref": np.array([[1.0, 0, 0], [0.02, 0, 0], [-0.03, 0, 0]]),
           "tau_s": np.array([0.0, 3.0, 4.0]), "u": np.array([0.0, 3.0, 4.0]),
           "failed_at": np.asarray(math.nan), "message": np.asarray(""),
           # the rest of a closed loop's arrays (loop.simulate_closed_loop), not looked at here
           "d": np.zeros((3, 6)), **{f"z{i}": np.zeros(3) for i in range(1, 7)},
           **{f"d{i}_hat": np.zeros(3) for i in (2, 4, 6)}}
    m = rh.metrics(res, 1.0, 2.0)
    assert m["max_err"] == pytest.approx(0.03)
    assert m["rms_tau"] == pytest.approx(math.sqrt(12.5))
    assert not m["diverged"]
    p = rh.mismatch_params(3, seed=2)
    assert p == rh.mismatch_params(3, seed=2)
    for prm in p:
        for k, v in prm.items():
            assert 0.8 <= v / getattr(pm.PlantParams(), k) <= 1.2


def _latency_run(declared: bool, lags=(1, 50, 1, 6, 1, 6), t_end=2.0):
    """The plant under a fixed torque, noise-free sensors that deliver each channel `lags`
    steps late (a 50 ms DVL, 6 ms encoder speeds); the estimator told the latencies or not.
    Returns the max |x_hat - x| per channel over [1, t_end] s (x the current true state)."""
    v = cc.preset_values("IBTSMC", "tuned")
    p = pm.PlantParams()
    est = se.StateEstimator(p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
                            (v["est_q2"], v["est_q4"], v["est_q6"]), adaptive=True,
                            window=v["est_noise_window"],
                            delays=[n * H if declared else 0.0 for n in lags])
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    hist = [list(x)]
    est.reset(x)
    err = np.zeros(6)
    for k in range(int(round(t_end / H))):
        t = k * H
        y = [hist[max(0, len(hist) - 1 - n)][c] for c, n in enumerate(lags)]
        post = est.correct(y)
        if t >= 1.0:
            err = np.maximum(err, np.abs(np.asarray(post[0]) - x))
        tau = 2.0 + 1.5 * math.sin(3.0 * t)
        est.predict(post, tau, H, y=y)
        x = pm.advance(t, x, tau, H, p, 1)
        hist.append(list(x))
    return err


def test_estimator_compensates_declared_sensor_latency():
    """est_delay1..6: each delayed measurement is compared with the estimate of its instant.
    Told the latencies, the estimate is the current state (measured: <= 1.3e-4 in every
    channel); not told, it is the delayed state (the rate of the 50 ms channel off by
    0.8 m/s: the noise-free gains pass the old value through)."""
    told, not_told = _latency_run(True), _latency_run(False)
    assert np.all(told[0::2] < 1e-5) and np.all(told[1::2] < 2e-3)
    assert not_told[1] > 0.1 and not_told[3] > 0.02
    assert np.all(told[1:4] < 0.05 * not_told[1:4])


def _identification_run(lag: int, noise: float, t_end: float, declared=(0.0,) * 6, seed=1):
    """The plant under a torque with steps (30 N.m at 7 rad/s plus a 20 N.m square wave), every
    channel `lag` steps late and `noise` times the row-2 noise, the tuned estimator with latency
    identification (est_delay_id) and the latencies `declared`; returns the estimator at
    t_end and the time its identified lag last changed (None: never)."""
    v = cc.preset_values("IBTSMC", "tuned")
    p = pm.PlantParams()
    est = se.StateEstimator(p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
                            (v["est_q2"], v["est_q4"], v["est_q6"]), adaptive=True,
                            window=v["est_noise_window"], delays=declared, identify_delay=True)
    rng = np.random.default_rng(seed)
    sig = noise * np.array(rh.ISSUE_SIGMA)
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    hist = [list(x)]
    est.reset(x)
    changed, last = None, 0
    for k in range(int(round(t_end / H))):
        t = k * H
        y = list(np.asarray(hist[max(0, len(hist) - 1 - lag)]) + sig * rng.standard_normal(6))
        post = est.correct(y)
        tau = 2.0 + 30.0 * math.sin(7.0 * t) + 20.0 * math.copysign(1.0, math.sin(23.0 * t))
        est.predict(post, tau, H, y=y)
        if est.delay_steps != last:
            changed, last = t, est.delay_steps
        x = pm.advance(t, x, tau, H, p, 1)
        hist.append(list(x))
    return est, changed


@pytest.mark.parametrize("lag,noise", [(3, 0.0), (5, 0.0), (5, 0.1), (12, 0.0)])
def test_an_undeclared_latency_is_identified(lag, noise):
    """est_delay_id: every channel `lag` ms late, not declared: the winch rate's increments
    name the lag within 0.3 s (measured: 0.22-0.23 s, exact and behind a tenth of the row-2
    noise) and the winch's channels then count as that late, as if declared (the other
    axes' sensors may be other sensors: they stay timely)."""
    est, changed = _identification_run(lag, noise, 0.6)
    assert est.delay_steps == lag and changed is not None and changed < 0.3
    assert est.delays == (0.0,) * 4 + (lag * H,) * 2 and est.identifying   # (settles later)


def test_reset_forgets_an_identified_latency():
    """After reset the estimator is as constructed: the declared latencies (none), lag 0, the
    identification running again (before, the identified 5 ms stayed in `delays` while the
    lag restarted at 0)."""
    est, _ = _identification_run(5, 0.0, 0.6)
    assert est.delays[4:] == (5 * H, 5 * H)
    est.reset([0.0] * 6)
    assert est.delay_steps == 0 and est.delays == (0.0,) * 6 and est.identifying


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_no_latency_is_found_where_there_is_none(noise):
    """Timely channels, exact or behind the row-2 noise: the lag stays 0 (no delay declared,
    the estimator as without identification)."""
    est, changed = _identification_run(0, noise, 3.0)
    assert est.delay_steps == 0 and changed is None and est.delays == (0.0,) * 6
    if noise == 0.0:   # settled: the identification has ended (measured at 1.2 s)
        assert not est.identifying


def test_a_declared_latency_turns_the_identification_off():
    """A user who declares any channel's latency knows the sensors: nothing is identified
    (the channels 5 ms late, 1 ms declared on x1 only, stay as declared)."""
    declared = (1e-3, 0.0, 0.0, 0.0, 0.0, 0.0)
    est, changed = _identification_run(5, 0.0, 0.6, declared=declared)
    assert changed is None and est.delays == declared


def test_case2_survives_the_switch_behind_late_sensors_that_are_not_declared():
    """Case 2 behind exact sensors 2 ms late, the latency not declared: the loop diverged at
    the switch at 15 s (150 m over [10, 20] s; docs/robustness.md, latency) until the
    controller identified the latency itself (est_delay_id; 1.12 cm). Run to 17 s."""
    from cdvsim.master import run_cmd
    sets = []
    for i in range(1, 7):
        sets += [f"sensors.sigma{i}=0", f"sensors.delay{i}=0.002"]
    prep = run_cmd.prepare("case2_sensors", None, None, sets)
    res = run_cmd.execute(run_cmd.shorten(prep, 17.0), "monolithic")
    summ = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok" and summ["errors"]["x1_true"]["max_abs"] < 0.02


def test_realistic_case2_with_its_latencies_undeclared_tracks_through_the_switch():
    """The realistic suite (encoders 1 ms, their speeds 6 ms, a 10 Hz DVL 50 ms late, the
    hydraulic winch), its latencies NOT declared (est_delay1..6 = 0): the winch's 6 ms is
    identified (at 14.4 s) and given to the winch's channels only. Given to every channel,
    the 1 ms position and the DVL too, the run diverged after the switch (22 m); so it
    tracks (4.2 cm, as without the identification). Run to 16.5 s."""
    from cdvsim.master import run_cmd
    prep = run_cmd.prepare("case2_realistic", None, None,
                           [f"controller.est_delay{i}=0" for i in range(1, 7)])
    res = run_cmd.execute(run_cmd.shorten(prep, 16.5), "monolithic")
    summ = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok" and summ["errors"]["x1_true"]["max_abs"] < 0.06


def test_latency_floor_limits_the_bandwidth_of_a_delayed_channel():
    """A channel D old gets no gain of a bandwidth above 1 / (LATENCY_MARGIN D): the variance
    floor (0 without latency) against the bandwidth rule of latency_floor."""
    v = cc.preset_values("IBTSMC", "tuned")
    est = se.StateEstimator(pm.PlantParams(), 1e-3, 1e-2, 0.0, (0.01, 0.05, 0.05),
                            delays=(0.0, 0.05, 0.0, 0.0, 0.0, 0.0))
    vp, vv = est.latency_floor(0, H)
    assert vp == 0.0
    w = (0.01 / (vv * H)) ** 0.25        # the d-bandwidth from the rate at the floor, 1/s
    assert w * se.LATENCY_MARGIN * 0.05 == pytest.approx(1.0, rel=1e-12)
    assert est.latency_floor(1, H) == (0.0, 0.0)
    with pytest.raises(ValueError, match="est_delay4"):
        cc.make_controller("IBTSMC", "tuned", est_delay4=-1e-3)
    assert v["est_delay2"] == 0.0        # the default: no latency


def test_rate_sigma_counts_slow_and_late_rate_channels_as_the_gains_do():
    """The observers' rate weight (est_do_rate) takes the rate channel's noise as the filter
    counts it: the measured level itself when every channel is fresh and timely (the noise
    rows: bit for bit noise_sigma's), inflated for a channel held between samples, at least
    the latency floor for a late one."""
    p = pm.PlantParams()
    v = cc.preset_values("IBTSMC", "tuned")
    args = (p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
            (v["est_q2"], v["est_q4"], v["est_q6"]))
    est = se.StateEstimator(*args, adaptive=True, window=0.1)
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    est.reset(x)
    rng = np.random.default_rng(5)
    for k in range(300):
        y = list(np.asarray(x) + np.asarray(rh.ISSUE_SIGMA) * rng.standard_normal(6))
        est.predict(est.correct(y), 2.0, H, y=y)
    assert [est.rate_sigma(j) for j in range(3)] == est.noise_sigma()[1::2]
    # the x2 channel held for 10 steps beside a fresh x1: its weight counts a 10 x larger sigma
    held = se.StateEstimator(*args, adaptive=True, window=0.1)
    held.reset(x)
    last = x[1]
    for k in range(600):
        y = list(np.asarray(x) + np.asarray(rh.ISSUE_SIGMA) * rng.standard_normal(6))
        if k % 10:
            y[1] = last
        last = y[1]
        held.predict(held.correct(y), 2.0, H, y=y)
    ratio = held.rate_sigma(0) / held.noise_sigma()[1]
    assert 8.0 < ratio < 12.0        # N_v / N_p = 10, the hold fraction a running mean
    late = se.StateEstimator(*args, adaptive=True, window=0.1,
                             delays=(0.0, 0.05, 0.0, 0.0, 0.0, 0.0))
    late.reset(x)
    for k in range(100):
        late.predict(late.correct(x), 2.0, H, y=x)
    assert late.rate_sigma(0) == pytest.approx(math.sqrt(late.latency_floor(0, H)[1]))


def test_latency_sums_equal_the_direct_sums_and_cost_no_more_for_long_latencies():
    """`lag` (prefix sums in a ring) against the direct sum of the last n_c model increments,
    to 1e-12 of the distance moved; a latency up to MAX_DELAY is accepted, beyond it named."""
    p = pm.PlantParams()
    lags = (0, 3, 50, 7, 1, 2000)
    est = se.StateEstimator(p, 1e-3, 1e-2, 0.0, (0.01, 0.05, 0.05), adaptive=True,
                            delays=[n * H for n in lags])
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    est.reset(x)
    incs = []
    for k in range(2500):
        post = est.correct(x)
        est.predict(post, 2.0 + math.sin(3e-3 * k), H, y=x)
        incs.append([b - a for a, b in zip(post[0], est.x)])
        x = pm.advance(k * H, x, 2.0, H, p, 1)
        if k in (10, 60, 2100, 2499):
            for c, n in enumerate(lags):
                direct = math.fsum(v[c] for v in incs[len(incs) - n:]) if n else 0.0
                moved = math.fsum(abs(v[c]) for v in incs)
                assert abs(est.lag[c] - direct) <= 1e-12 * max(1.0, moved)
    se.StateEstimator(p, 1e-3, 1e-2, 0.0, (0.01,) * 3, delays=(se.MAX_DELAY,) + (0.0,) * 5)
    with pytest.raises(ValueError, match="est_delay3"):
        se.StateEstimator(p, 1e-3, 1e-2, 0.0, (0.01,) * 3, delays=(0.0, 0.0, 11.0, 0.0, 0.0, 0.0))


def _jump_run(jump_q, sigma_pos=1e-4, t_end=1.0, t_step=0.5, step=2.8, seed=5, sigma_rate=None,
              lag=0, h=H, period=1):
    """The plant's known model moving from x = (0, 0.5, 0, 0.5, 0, 0.5) (measurements that
    change at every sample) with no torque, d2 stepping by `step`
    m/s^2 at t_step, measured at 1 kHz with white noise sigma_pos (the realistic suite's draw
    wire), the rates with 1 cm/s or 1 mrad/s (or sigma_rate), every channel `lag` samples late
    and the filter told so (est_delay); the default preset's estimator (with jump_q).
    Returns t, d2_hat, the vehicle's jump weight. The body follows the filter's own model
    exactly (its prediction function with the true d2), so d2 is all the filter has to find.
    `h`: the filter's (the host's) step, s; `period`: the sensors sample every `period` steps
    and hold the sample in between (a 1 kHz sensor read every 0.5 ms: h = 5e-4, period = 2)."""
    v = cc.preset_values("IBTSMC", "tuned")
    p = pm.PlantParams()
    est = se.StateEstimator(p, v["est_sigma_pos"], v["est_sigma_rate"], v["est_q_acc"],
                            (v["est_q2"], v["est_q4"], v["est_q6"]), adaptive=True,
                            window=v["est_noise_window"], jump_q=jump_q,
                            jump_level=v["est_jump_level"], jump_window=v["est_jump_window"],
                            jump_hold=v["est_jump_hold"], delays=(lag * h * period,) * 6)
    fn = se.prediction_function(p)
    rng = np.random.default_rng(seed)
    x = [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]
    est.reset(x)
    sr = [1e-2, 1e-3, 1e-3] if sigma_rate is None else [sigma_rate] * 3
    sig = [sigma_pos, sr[0], 1e-4, sr[1], 1e-4, sr[2]]
    past = [list(x)] * (lag + 1)     # the states of the last lag + 1 samples
    T, DH, M = [], [], []
    y = None
    for k in range(int(round(t_end / h))):
        t = k * h
        if k % period == 0:
            past = past[1:] + [list(x)]
            y = list(np.asarray(past[0]) + np.asarray(sig) * rng.standard_normal(6))
        post = est.correct(y)
        T.append(t); DH.append(post[1][0]); M.append(est.jump[0])
        est.predict(post, 0.0, h, y=y)
        d2 = step if t >= t_step else 0.0
        x = list(fn((*x, 0.0, d2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5 * h, h, h)))
    return np.array(T), np.array(DH), np.array(M)


def test_jump_detection_follows_a_disturbance_step_and_stays_quiet_without_one():
    """est_jump: a 2.8 m/s^2 step of d2 (Case 2's switch) behind 0.1 mm position noise. With
    the detector, d2_hat is within 30 % of the step 60 ms after it (measured: 0.28 m/s^2 off);
    without, 1.54 m/s^2 off then (the noise rows' disturbance bandwidth). Before the step the
    detector stays off (white innovations: their running mean has a standard deviation of 0.16
    against the level 0.8), and it fires within 30 ms of the step (measured 24 ms)."""
    t, dh_on, m_on = _jump_run(100.0)
    _, dh_off, m_off = _jump_run(1.0)
    assert not m_off.any()                       # jump_q = 1: no detection
    before = (t >= 0.1) & (t < 0.5)
    assert np.mean(m_on[before] > 0.0) < 0.01    # false alarms (measured: none)
    first = t[(t >= 0.5) & (m_on == 1.0)][0]
    assert first - 0.5 < 0.03
    k = np.searchsorted(t, 0.56)
    assert abs(dh_on[k] - 2.8) < 0.3 * 2.8
    assert abs(dh_off[k] - 2.8) > 0.3 * 2.8      # the detector does the work
    late = t >= 0.9                              # both settled on the step
    assert np.all(np.abs(dh_on[late] - 2.8) < 0.5)


def test_jump_detection_counts_a_held_position_in_time_not_in_steps():
    """est_jump leaves a position channel alone whose sample period is over 1.33 ms (a hold
    fraction of 0.25 at the 1 ms step the rule was made at): a 500 Hz position read at 1 ms
    (hold 0.5) gets no detection. A host stepping at 0.5 ms sees a 1 kHz sensor hold every
    other sample, the same hold of 0.5; counted in steps that too lost the detector, and
    A-BTSMC's realistic Case 2 diverged after the 15 s switch (docs/robustness.md,
    "Communication step"). Now it fires within 30 ms of the step there and stays quiet before,
    as at 1 ms; a 100 Hz sensor read at 0.5 ms (hold 0.95) is still left alone."""
    t, dh, m = _jump_run(100.0, h=5e-4, period=2)
    assert np.mean(m[(t >= 0.1) & (t < 0.5)] > 0.0) < 0.01
    first = t[(t >= 0.5) & (m == 1.0)][0]
    assert first - 0.5 < 0.03
    _, _, m_slow = _jump_run(100.0, h=5e-4, period=20)
    assert not m_slow.any()
    _, _, m_500 = _jump_run(100.0, h=1e-3, period=2)
    assert not m_500.any()


def test_jump_detection_is_off_on_noise_free_measurements():
    """Below JUMP_MIN_SIGMA the gains already pass the measurement through: no detection
    (the innovations there are the model's one-step error, and the fast gains would only
    cost time). The noise monitor starts at the design noise, 1 mm, and falls with its 0.1 s
    window: below 1e-6 m after about 1.4 s; the step at 2 s."""
    t, dh, m = _jump_run(100.0, sigma_pos=0.0, t_end=2.5, t_step=2.0)
    assert not m[t >= 1.6].any()


def test_jump_detection_is_off_behind_a_late_but_exact_sensor():
    """A declared latency (est_delay) floors the noise level the gains count, so that a late
    channel's bandwidth stays below 1 / (4 D); it does not make a noise-free measurement noisy:
    the detection (and D10's fast observer with it, six times the vehicle observer's
    bandwidth, which made Case 2 diverge behind an exact sensor 2 ms late: 137 m) stays off,
    as without the latency. Behind 0.1 mm of noise, 2 ms late, it still fires on the step."""
    t, dh, m = _jump_run(100.0, sigma_pos=0.0, sigma_rate=0.0, t_end=2.5, t_step=2.0, lag=2)
    assert not m[t >= 1.6].any()
    t, dh, m = _jump_run(100.0, t_end=1.0, t_step=0.5, lag=2)
    assert (m[(t >= 0.5) & (t < 0.6)] == 1.0).any()


def test_the_fast_observer_waits_for_a_timely_vehicle_position():
    """D10's fast vehicle observer (lambda2 * est_jump_lambda = 600 1/s) only while the declared
    latency of the vehicle's position times that bandwidth is at most JUMP_LAMBDA_LATENCY:
    on behind the realistic suite's 1 ms (0.6), off from 2 ms (1.2)."""
    on = cc.make_controller("IBTSMC", "tuned", 2, est_delay1=0.001)
    off = cc.make_controller("IBTSMC", "tuned", 2, est_delay1=0.002)
    assert on._jump_lambda and not off._jump_lambda
    assert on.core._switching and not off.core._switching
    assert cc.make_controller("IBTSMC", "tuned", 2, est_delay2=0.05)._jump_lambda   # a late DVL


def test_case2_survives_the_switch_behind_late_sensors_that_are_declared():
    """Case 2 behind 0.1 mm / 1 mm/s noise (a tenth of row 2), every channel 3 ms late and the
    latency declared (est_delay1..6): with D10's fast observer on, the switch at 15 s made the
    run diverge (147 m over [10, 20] s, at 3 ms as at 5 ms); off (lambda2 * 6 * 3 ms = 1.8 >
    JUMP_LAMBDA_LATENCY) it tracks (1.47 cm; docs/robustness.md, latency). Run to 17 s: the
    switch and 2 s after it."""
    from cdvsim.master import run_cmd
    sets = []
    for i, s in enumerate((1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3), 1):
        sets += [f"sensors.sigma{i}={s}", f"sensors.delay{i}=0.003",
                 f"controller.est_delay{i}=0.003"]
    prep = run_cmd.prepare("case2_sensors", None, None, sets)
    res = run_cmd.execute(run_cmd.shorten(prep, 17.0), "monolithic")
    summ = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok" and summ["errors"]["x1_true"]["max_abs"] < 0.02


def _quantized_case2(t_end):
    """Case 2 behind the row-2 noise with the vehicle position from a 1 mm encoder without
    noise (sensors.sigma1 = 0, quantum1 = 1 mm), monolithic: (status, max |x1 - x1d| and RMS
    tau_s over the window, the second half of the run)."""
    from cdvsim.master import run_cmd
    prep = run_cmd.prepare("case2_sensors", None, None,
                           ["sensors.sigma1=0", "sensors.quantum1=1e-3"])
    res = run_cmd.execute(run_cmd.shorten(prep, t_end), "monolithic")
    s = run_cmd.summary(prep, res, "monolithic")
    return res.status, s["errors"]["x1_true"]["max_abs"], s["tau_s_rms"]


def test_a_coarse_encoder_is_counted_with_its_resolution(monkeypatch):
    """A noise-free 1 mm encoder on the vehicle: its rounding is correlated, not white, and the
    second-difference monitor alone counts it as about 0.3 mm of noise, for which the gains
    are too fast: 1.99 cm at 238 N.m RMS over [10, 20] s (Case 1: 323 N.m). Counted with at
    least one resolution of noise (RESOLUTION_FLOOR, the smallest change seen): 1.74 cm at
    64 N.m, within the noise rows' 100 N.m (Case 1: 0.127 cm, 50 N.m). Without the floor
    the jump detector also reads the rounding as a step and the run fails (with detection on
    the vehicle's axis only; the floor replaced an earlier guard of the detector that gave
    the 238 N.m). Run to 8 s, the window the second half (measured 1.40 cm at 52 N.m over
    [4, 8] s; without the floor the run fails before 8 s)."""
    st, err, tau = _quantized_case2(8.0)
    assert st == "ok" and err < 0.02 and tau < 100.0
    monkeypatch.setattr(se, "RESOLUTION_FLOOR", 0.0)
    st, err, tau = _quantized_case2(8.0)
    assert st != "ok" or tau > 150.0      # the floor does the work


def test_the_resolution_is_found_on_quantized_channels_only():
    """StateEstimator.resolution: a position rounded to 1 mm moving at 0.3 m/s (changes of 0
    and 1 mm at 1 kHz) and a rate rounded to 0.01 rad/s held for 10 ms between samples: their
    quanta (to 1e-9). Continuous channels, noise-free and moving steadily (changes of 0.2 mm
    per sample, which a smallest-change rule took for a 0.2 mm quantum; or at constant
    acceleration, whose second differences are all 2e-7 m) or noisy: none (inf).
    The counted position variance is then at least (1 mm)^2."""
    p = pm.PlantParams()
    est = se.StateEstimator(p, 1e-3, 1e-2, 0.0, (0.01, 0.05, 0.05), adaptive=True)
    est.reset([0.0] * 6)
    rng = np.random.default_rng(3)
    held = 0.0
    for k in range(2000):
        t = k * H
        if k % 10 == 0:
            held = round((0.3 + 0.05 * math.sin(3.0 * t)) / 0.01) * 0.01
        y = [round(0.3 * t / 1e-3) * 1e-3, 0.2 + 1e-3 * rng.standard_normal(),
             0.2 * t, held, 0.1 * t * t, 0.2 * t + 1e-4 * rng.standard_normal()]
        post = est.correct(y)
        est.predict(post, 0.0, H, y=y)
    res = est.resolution
    assert res[0] == pytest.approx(1e-3, rel=1e-9) and res[3] == pytest.approx(1e-2, rel=1e-9)
    assert res[1] == res[4] == res[5] == math.inf
    assert res[2] == math.inf or res[2] < 1e-15   # constant speed: the floats' own rounding
    vp, _, _ = est.counted_variances(0, H)
    assert vp >= (1e-3) ** 2 * (1.0 - 1e-12)


def test_jump_parameters_are_validated():
    for name, val in (("est_jump_q", 0.5), ("est_jump_level", 0.0), ("est_jump_window", -1.0),
                      ("est_jump_hold", float("nan"))):
        with pytest.raises(ValueError, match=name):
            cc.make_controller("IBTSMC", "tuned", **{name: val})


def test_case2_behind_sensors_finer_than_row_2_stays_bounded():
    """The noise curve's low end, Case 2 through the 15 s switch behind 3 % of the row-2 noise
    (30 um, 0.3 mm/s, ...): the gains pass more of the measurement through, and a faster
    chain observer that met every table row (lambda2 = 250) diverged here from 15.46 s on
    (200 m). Default: bounded, 1.19 cm over [10, 20] s in `cdvsim robustness`."""
    from cdvsim.master import run_cmd
    sets = [f"sensors.sigma{i + 1}={0.03 * s}" for i, s in enumerate(rh.ISSUE_SIGMA)]
    prep = run_cmd.shorten(run_cmd.prepare("case2_sensors", None, None, sets), 16.0)
    res = run_cmd.execute(prep, "monolithic")
    col = res.columns.index("plant.x1")
    err = max(abs(r[col] - cc.reference(t, 2)[0]) for t, r in zip(res.times, res.rows)
              if t >= 14.5)
    assert res.status == "ok" and err < 0.03


def _case2_noise_scaled(scale, t_end=18.0, extra=()):
    """Case 2 behind the row-2 noise times `scale`, monolithic, shortened to t_end, with the
    `extra` sets: (status, max |x1 - x1d| from 14.5 s on)."""
    from cdvsim.master import run_cmd
    sets = [f"sensors.sigma{i + 1}={scale * s}" for i, s in enumerate(rh.ISSUE_SIGMA)] + list(extra)
    prep = run_cmd.shorten(run_cmd.prepare("case2_sensors", None, None, sets), t_end)
    res = run_cmd.execute(prep, "monolithic")
    col = res.columns.index("plant.x1")
    err = max((abs(r[col] - cc.reference(t, 2)[0]) for t, r in zip(res.times, res.rows)
               if t >= 14.5), default=math.inf)
    return res.status, err


def test_jump_boost_falls_behind_noisier_sensors(monkeypatch):
    """Behind ten times the row-2 noise (1 cm, 10 cm/s, ...) a 100-fold q2 after the 15 s switch
    made Case 2 diverge (97 m over the full run); the boost falls with the square of the noise
    above the design level (1 mm), so there it is 1 (5.3 cm over [10, 20] s, as without the
    detector; 6.33 cm over [14.5, 16] s, as over [14.5, 18] s). Uncapped, the run now fails at
    the 5 s switch (the plant's state non-finite at 5.017 s; it left the reference between 16
    and 18 s before the detector's later changes). With est_jump_q = 100 set (the default
    until 2026-12-23, now 10 for I-BTSMC and I-BC): the fall matters most for a large factor.
    Run to 16 s: the switch and 1 s after it."""
    q100 = ("controller.est_jump_q=100",)
    st, err = _case2_noise_scaled(10.0, t_end=16.0, extra=q100)
    assert st == "ok" and err < 0.1
    monkeypatch.setattr(se.StateEstimator, "jump_boost", lambda self: self.jump_q)
    st, err = _case2_noise_scaled(10.0, t_end=16.0, extra=q100)
    assert st != "ok" or err > 0.5     # the fall of the boost does the work


def _station_keeping(steps, seed=1):
    """I-BTSMC holding x1d = 0 (an external reference at rest) from x = 0 behind the row-2
    noise, the plant under Case 1's disturbances (d2 = sin(t/2) + 1: a current): the controller
    and the true state after `steps` steps of 1 ms."""
    import random
    p = pm.PlantParams()
    c = cc.make_controller("IBTSMC", "tuned", 0)
    x = [0.0] * 6
    c.reset(0.0, x)
    rng = random.Random(seed)
    sig = (1e-3, 1e-2, 1e-3, 1e-2, 1e-3, 1e-2)
    c.fast_seen = c.jump_seen = False    # D10: the fast observer on / a detection, at any step
    for k in range(steps):
        y = [a + s * rng.gauss(0.0, 1.0) for a, s in zip(x, sig)]
        out = c.output(k * H, y, ref=(0.0, 0.0, 0.0))
        c.fast_seen = c.fast_seen or c.core.fast
        c.jump_seen = c.jump_seen or c.est.jump[0] == 1.0
        c.advance(k * H, H)
        x = pm.advance(k * H, x, out["tau_s_used"], H, p, 1)
    return c, x


def test_the_radius_scale_waits_for_the_vehicle_to_travel(monkeypatch):
    """est_radius adapts only while the reference moves (TRAVEL_MIN_SPEED): standing still, a
    radius error and a disturbance are confounded. The gate is now the second guard: ungated,
    the joint (rho, b) filter itself explains the current by b (rho within 1 %; the gradient
    law before it took rho from 1 to 0.76 within 1 s of station keeping behind noise against a
    current, and the loop diverged: 348 m over [10, 20] s)."""
    c, x = _station_keeping(1000)
    assert c.rho == 1.0 and abs(x[0]) < 0.01
    monkeypatch.setattr(cc, "TRAVEL_MIN_SPEED", 0.0)
    c, x = _station_keeping(1000)
    assert c.rho != 1.0 and abs(c.rho - 1.0) < 0.01 and abs(x[0]) < 0.01


@pytest.mark.parametrize("scenario, bound", [("station_keeping_sensors", 0.01),
                                             ("point_to_point_sensors", 0.01),
                                             ("sine_sensors", 0.01),
                                             ("reverse_ramp_sensors", 0.01)])
def test_station_keeping_and_point_to_point_behind_noise(scenario, bound):
    """The bundled scenarios beyond the paper's cases: the default I-BTSMC holds x1d = 0,
    moves 2 m and stops, follows a zero-mean sine 0.5 sin t and backs along x1d = -0.5 t,
    against Case 1's disturbances behind the row-2 noise (before the radius scale waited for
    the vehicle to travel, the first two diverged: 348 m and 417 m over their 20 s windows;
    with the gradient law of the radius scale the last two diverged within 3.5 s). Run to 8 s
    (the move is over at 6 s; the sine's and the ramp's start transient at 4 s), the window
    the run's second half."""
    from cdvsim.master import run_cmd
    prep = run_cmd.prepare(scenario, None, None, None)
    res = run_cmd.execute(run_cmd.shorten(prep, 8.0), "monolithic")
    summ = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok" and summ["errors"]["x1_true"]["max_abs"] < bound


def test_the_fast_observer_waits_for_the_vehicle_to_travel(monkeypatch):
    """D10's fast observer acts only while the reference moves (TRAVEL_MIN_SPEED): standing
    still, the detector answers the start's d2 (the estimate starts at 0), and the fast
    observer's kick set off a 7.8 Hz limit cycle of the winch behind the realistic suite
    (station keeping: 365 N.m RMS in 7 of 9 sensor seeds; 12.5-13.5 N.m in 8 of 9 with the
    gate, docs/robustness.md). The detection itself (the filter's fast gains) still runs."""
    c, _ = _station_keeping(300)
    assert c.jump_seen and not c.fast_seen
    monkeypatch.setattr(cc, "TRAVEL_MIN_SPEED", 0.0)
    c, _ = _station_keeping(300)
    assert c.jump_seen and c.fast_seen          # the gate does the work


def _follow(kind, ref_of, steps, t_from=0.0, **overrides):
    """kind's tuned controller on an external reference ref_of(t) = (x1d, x1d', x1d'')
    (trajectory_case 0) from x = 0, ideal sensors, the plant under Case 1's disturbances,
    `steps` steps of 1 ms: (controller, true state, max |x1 - x1d(t_k)| after each step from
    t_from on)."""
    p = pm.PlantParams()
    c = cc.make_controller(kind, "tuned", 0, **overrides)
    x = [0.0] * 6
    c.reset(0.0, x)
    worst = 0.0
    for k in range(steps):
        t = k * H
        ref = ref_of(t)
        out = c.output(t, x, ref=ref)
        c.advance(t, H)
        x = pm.advance(t, x, out["tau_s_used"], H, p, 1)
        if t >= t_from:
            worst = max(worst, abs(x[0] - ref[0]))
    return c, x, worst


@pytest.mark.parametrize("kind, bound", [("IBTSMC", 0.01), ("ABTSMC", 0.03)])
def test_a_set_point_step_is_shaped_again(kind, bound, monkeypatch):
    """A reference given as set points (x1d steps from 0 to 1 m at t = 1 s, its rates left at
    0): the step is found (the rates left at 0 are estimated, ref_rates, and the position
    moves faster than REF_SPEED; with rates given, beyond their integral by more than
    REF_JUMP) and the prescribed transient starts again from the shaped reference's course,
    so the 1 m step is taken along it (|e| below the controller's own Case 1 level
    5.5 s later: 1 cm, A-BTSMC 3 cm (its ideal Case 1 is 1.4 cm); bounded throughout)
    instead of as a 1 m backstepping error (u = 2.5e4 N.m into the 500 N.m limit: I-BTSMC
    and A-BTSMC diverged, 347 m / 315 m; I-BC held). Ideal sensors, Case 1's disturbances."""
    def run(**overrides):
        c, x, worst = _follow(kind, lambda t: (0.0 if t < 1.0 else 1.0, 0.0, 0.0), 6500,
                              **overrides)
        return x, worst
    x, worst = run()
    assert abs(x[0] - 1.0) < bound and worst < 1.1
    if kind == "IBTSMC":      # the step not found: the old behaviour (once: the same lever)
        monkeypatch.setattr(cc, "REF_JUMP", math.inf)
        x, worst = run(ref_rates=False)
        assert not (abs(x[0] - 1.0) < bound and worst < 1.1)


def test_a_path_given_without_rates_is_tracked():
    """trajectory_case 0 with x1d_dot and x1d_ddot left at 0 (an importer that connects the
    position only): the rates are estimated from x1d (ref_rates), so a sine x1d = 0.5 sin t is
    tracked within 1.5 cm over [4, 8] s (measured 0.80 cm over [5, 20] s behind the row-2
    noise, `docs/robustness.md`); without the estimate the chain's derivatives see a reference
    at rest, 12.9 cm. Ideal sensors, Case 1's disturbances; the estimate equals the true rate
    within 5 %."""
    def run(**overrides):
        c, _, worst = _follow("IBTSMC", lambda t: (0.5 * math.sin(t), 0.0, 0.0), 8000,
                              t_from=4.0, **overrides)
        return c, worst
    c, worst = run()
    assert worst < 0.015 and not c._ref_given
    assert abs(c._ref_obs[1] - 0.5 * math.cos(8.0)) < 0.05 * 0.5
    _, worst_without = run(ref_rates=False)
    assert worst_without > 0.05
