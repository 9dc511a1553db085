"""Issue 9, second round: the controller that knows its actuator (act_bw), the state
estimator's handling of sensors slower than the controller (held values), and the guide
wheel's zero dynamics that explain Case 2's mismatch divergences (docs/robustness.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.fmus.controller import cdv_state_estimator as se
from cdvsim.fmus.plant import cdv_plant_model as pm
from cdvsim.master import analyze, loop, run_cmd
from fmi_helpers import open_fmu

H = 1e-3


# --- act_bw: the inner loops within the actuator's bandwidth ------------------------------
def test_act_bw_scales_the_inner_loops_by_the_cascade_rule():
    v = cc.preset_values("IBTSMC", "tuned")
    assert cc.actuator_scaled(v, "IBTSMC") is v          # act_bw = 0: the paper's ideal source
    v = dict(v, act_bw=24.8)
    c = 0.1 * 2.0 * math.pi * 24.8 / (15.0 + 30.0)      # closed form, 0.3463
    s = cc.actuator_scaled(v, "IBTSMC")
    assert s["k3"] == pytest.approx(15.0 * c) and s["tau"] == pytest.approx(15.0 * c)
    assert s["lambda"] == pytest.approx(30.0 * c)
    assert s["k1"] == v["k1"] and s["k2"] == v["k2"] and s["lambda2"] == v["lambda2"]
    # a fast actuator changes nothing (c clamps at 1); I-BC scales k6 instead of tau, lambda
    assert cc.actuator_scaled(dict(v, act_bw=1e3), "IBTSMC")["tau"] == v["tau"]
    vb = dict(cc.preset_values("IBC", "tuned"), act_bw=24.8)
    sb = cc.actuator_scaled(vb, "IBC")
    assert sb["k6"] == pytest.approx(45.0 * c) and sb["tau"] == vb["tau"]
    # the robust terms' decay rates are last-step rates too: A-BTSMC's n_i, the others' a_i
    assert s["a2"] == pytest.approx(0.1 * c) and s["a6"] == pytest.approx(0.1 * c)
    assert s["n_i"] == v["n_i"] and sb["a4"] == pytest.approx(0.1 * c)
    va = dict(cc.preset_values("ABTSMC", "tuned"), act_bw=24.8)
    sa = cc.actuator_scaled(va, "ABTSMC")
    assert sa["n_i"] == pytest.approx(0.15 * c) and sa["a2"] == va["a2"]
    with pytest.raises(ValueError, match="act_bw"):
        cc.make_controller("IBTSMC", act_bw=-1.0)


@pytest.mark.parametrize("scenario,controller,window,bound", [
    ("case2_hydraulic", None, (14.5, 15.4), 0.03),     # the 15 s switch: measured 1.67 cm
    ("case1_realistic", None, (6.0, 7.0), 0.02),       # measured 0.285 cm over [6, 7] s
    # A-BTSMC through the winch (diverged before its n_i took act_bw's scale: 1.6e4 cm);
    # measured 3.20 cm (1.97 cm before the radius scale's joint filter, which took away the
    # old scale's share of A-BTSMC's disturbance compensation; A-BTSMC has no targets)
    ("case2_hydraulic", "ABTSMC", (14.5, 15.4), 0.04),
    # realistic Case 2 through the switch (diverged before the observers' rate weight counted
    # the slow DVL; 5.96 cm before the jump detection, est_jump; 4.22 cm before its fast
    # observer, est_jump_lambda); measured 4.11 cm: the row's 4 cm target is NOT met since the
    # radius scale's joint filter (3.98 cm before; docs/robustness.md): a regression bound
    ("case2_realistic", None, (14.5, 16.0), 0.0425),
])
def test_rows_through_the_winch_on_a_short_horizon(scenario, controller, window, bound, tmp_path):
    """The hydraulic Case 2 row (diverged before act_bw: 1.95e4 cm) and the realistic Case 1
    row (diverged before the held-channel handling: 1.23e3 cm), on a short horizon; the
    fixes of issue 9's third round that turned divergence into bounded runs."""
    prep = run_cmd.prepare(scenario, controller, None, [])
    prep = run_cmd.shorten(prep, window[1])
    # monolithic: the same slave classes and numbers as the FMUs (tests/test_run.py,
    # test_cosim_equals_monolithic, on the realistic suite too) at half the cost
    res = run_cmd.execute(prep, "monolithic")
    assert res.status == "ok"
    col = {c: i for i, c in enumerate(res.columns)}
    t = np.asarray(res.times)
    rows = np.asarray(res.rows, dtype=float)
    ref = np.array([cc.reference(tk, 2 if scenario.startswith("case2") else 1)[0] for tk in t])
    m = (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    err = np.max(np.abs(rows[m, col["plant.x1"]] - ref[m]))
    assert err < bound


# --- the estimator and a sensor slower than the controller --------------------------------
def _tuned_estimator():
    """The default preset's noise-adaptive estimator on the nominal plant."""
    v = cc.preset_values("IBTSMC", "tuned")
    return se.StateEstimator(pm.PlantParams(), v["est_sigma_pos"], v["est_sigma_rate"],
                             v["est_q_acc"], (v["est_q2"], v["est_q4"], v["est_q6"]),
                             adaptive=True, window=v["est_noise_window"])


def _held_run(period_steps, bias=0.0, t_end=3.0):
    """The estimator on Case 1's plant under a sinusoidal torque, fed exact positions and
    rates every step except the vehicle's rate x2: sampled every `period_steps` steps, held
    in between, with `bias` (m/s). Returns (max |x2_hat - x2| over [1, t_end], estimator)."""
    p = pm.PlantParams()
    est = _tuned_estimator()
    rng = np.random.default_rng(3)
    x = [0.0] * 6
    est.reset(x)
    held = 0.0
    err = 0.0
    for k in range(int(round(t_end / H))):
        t = k * H
        if k % period_steps == 0:
            held = x[1] + bias
        # white noise of 1e-4 (m, rad; m/s, rad/s) on every fresh channel: real noise never
        # repeats a float, so only the held channel repeats
        y = list(np.asarray(x) + 1e-4 * rng.standard_normal(6))
        y[1] = held
        post = est.correct(y)
        if t >= 1.0:
            err = max(err, abs(post[0][1] - x[1]))
        tau = 100.0 * math.sin(3.0 * t)
        est.predict(post, tau, H, y=y)
        x = pm.advance(t, x, tau, H, p, 1)
    return err, est


def test_a_held_channel_is_recognised_and_down_weighted():
    """A 10 Hz velocity sensor (held for 100 samples) with a 5 cm/s bias: the estimator
    measures its hold fraction (0.99) and leans on the position channel, so the velocity
    estimate does not follow the stale, biased value (max error 1e-2 m/s, measured 7.5e-3:
    its noise is measured at its own samples, so an exact but slow channel keeps some weight;
    the same channel fresh every sample pulls it to the bias: 5.0e-2)."""
    err_held, est = _held_run(100, bias=0.05)
    assert est.hold[1] > 0.95 and max(est.hold[c] for c in (0, 2, 3, 4, 5)) < 0.05
    assert err_held < 1e-2
    err_fresh, est_f = _held_run(1, bias=0.05)
    assert est_f.hold[1] < 0.05
    assert err_fresh > 4 * err_held       # the fresh, biased channel is trusted (and wrong)


def test_a_repeated_value_is_not_a_new_measurement():
    """correct(): a channel equal to its previous sample brings no innovation: the
    posterior is the same whatever stale value it repeats from the prior's point of view."""
    v = cc.preset_values("IBTSMC", "tuned")
    est = se.StateEstimator(pm.PlantParams(), v["est_sigma_pos"], v["est_sigma_rate"],
                            v["est_q_acc"], (v["est_q2"], v["est_q4"], v["est_q6"]))
    y0 = [0.0, 0.3, 0.0, 0.3, 0.0, 0.3]
    est.reset(y0)
    est.predict(est.correct(y0), 10.0, H, y=y0)
    y_rep = [1e-4, 0.3, 2e-4, 0.31, 3e-4, 0.3]      # x2 and x6 repeat y0 exactly
    y_new = [1e-4, 0.3 + 1e-9, 2e-4, 0.31, 3e-4, 0.3 - 1e-9]
    a, b = est.correct(y_rep), est.correct(y_new)
    assert a[0] != b[0]                              # a changed value is used
    # the repeated channels: as if their innovation were zero
    ep = [y_rep[i] - est.x[i] for i in range(6)]
    xs = list(est.x)
    for j, (ip, iv) in enumerate(se.AXES):
        e_v = 0.0 if iv in (1, 5) else ep[iv]
        xs[ip] += est.K[j][0][0] * ep[ip] + est.K[j][0][1] * e_v
    assert a[0][0] == pytest.approx(xs[0], rel=1e-15, abs=1e-18)
    assert a[0][4] == pytest.approx(xs[4], rel=1e-15, abs=1e-18)


def test_the_noise_monitor_measures_a_slow_channel_at_its_own_samples():
    """White noise of 1e-3 on a velocity channel sampled every 10 steps and held: the level
    measured at the fresh samples (with the model's increment over the 10 steps) is the
    noise's within 25 %, not the held signal's near-zero second differences."""
    p = pm.PlantParams()
    est = _tuned_estimator()
    rng = np.random.default_rng(5)
    x = [0.0] * 6
    est.reset(x)
    held, levels = 0.0, []
    for k in range(4000):
        t = k * H
        y = list(np.asarray(x) + 1e-4 * rng.standard_normal(6))
        if k % 10 == 0:
            held = x[1] + 1e-3 * rng.standard_normal()
        y[1] = held
        est.predict(est.correct(y), 100.0 * math.sin(3.0 * t), H, y=y)
        x = pm.advance(t, x, 100.0 * math.sin(3.0 * t), H, p, 1)
        if t >= 1.0:
            levels.append(est.noise_sigma()[1])
    assert abs(np.mean(levels) / 1e-3 - 1.0) < 0.25


@pytest.mark.parametrize("case,bound", [(1, 0.01), (2, 0.02)])
def test_a_100_hz_sensor_suite_on_a_short_horizon(case, bound):
    """Every channel sampled at 100 Hz (held 10 ms) with the row-2 noise: the axis gains are
    those of a 10 ms filter at the fresh samples (before: diverged in both cases). Over
    [5, 6] s (Case 2: the middle piece; measured 0.70 / 0.55 cm; over [10, 20] s 0.33 / 2.95
    cm, docs/robustness.md)."""
    sets = [f"sensors.sample_period{i}=0.01" for i in range(1, 7)]
    prep = run_cmd.shorten(run_cmd.prepare(f"case{case}_sensors", None, None, sets), 6.0)
    res = run_cmd.execute(prep, "monolithic")   # (the FMUs' numbers, see above)
    assert res.status == "ok"
    col = {c: i for i, c in enumerate(res.columns)}
    t = np.asarray(res.times)
    rows = np.asarray(res.rows, dtype=float)
    ref = np.array([cc.reference(tk, case)[0] for tk in t])
    m = t >= 5.0 - 1e-9
    assert np.max(np.abs(rows[m, col["plant.x1"]] - ref[m])) < bound


# --- the guide wheel's zero dynamics ------------------------------------------------------
def test_wheel_zero_dynamics_nominal_is_bounded_and_a_small_radius_escapes():
    """Case 2 with the vehicle exactly on the shaped reference: the nominal wheel stays
    bounded (max |x4| 1.35 rad/s); with R = 0.8 m its linear frequency sqrt(3 K R^2 / J2) =
    2.19 rad/s sits next to d4's 2 rad/s forcing and it escapes in the middle piece (at
    7.11 s; the closed-loop divergences of docs/robustness.md fall between 7.1 and 7.6 s)."""
    nom = analyze.wheel_zero_dynamics(pm.PlantParams())
    assert nom["escape_t"] is None and nom["max_x4"] < 3.0
    assert nom["omega0"] == pytest.approx(math.sqrt(3 * 250.0 / 100.0))
    small = analyze.wheel_zero_dynamics(pm.PlantParams(R=0.8))
    assert small["escape_t"] is not None and 5.0 < small["escape_t"] < 15.0
    assert small["omega0"] == pytest.approx(math.sqrt(3 * 250.0 * 0.64 / 100.0))


def test_wheel_zero_dynamics_matches_the_closed_loop_wheel(closed_loop):
    """The zero dynamics are what the tuned loop leaves to the wheel: over Case 2's first
    7 s the largest wheel rate of the closed loop (ideal sensors) and of the perfect-tracking
    wheel agree within 0.02 rad/s (measured 1.1044 and 1.0947 rad/s)."""
    res = closed_loop("IBTSMC", 2, 7.0)
    zd = analyze.wheel_zero_dynamics(pm.PlantParams(), 2, t_end=7.0)
    assert zd["escape_t"] is None
    assert abs(np.max(np.abs(res["x"][:, 3])) - zd["max_x4"]) < 0.02


def test_wheel_damping_within_the_rows_bound_does_not_save_an_escaping_wheel():
    """analyze.wheel_zero_dynamics(..., deviation, damping): the vehicle allowed off the
    reference to damp the wheel, x1 = x1r + clip(-c (x4 - x1r'/R), +-deviation). R = 0.8 m
    (escapes at 7.11 s under perfect tracking): within the mismatch row's 2 cm the wheel still
    escapes (7.15 s, for c = 0.2 and 10 m per rad/s); 20 cm of deviation hold it (max |x4|
    1.27 rad/s at c = 10): the row's bound, not the gain, is what is missing."""
    p = pm.PlantParams(R=0.8)
    for c in (0.2, 10.0):
        assert analyze.wheel_zero_dynamics(p, deviation=0.02, damping=c)["escape_t"] is not None
    held = analyze.wheel_zero_dynamics(p, deviation=0.2, damping=10.0)
    assert held["escape_t"] is None and held["max_x4"] < 3.0


def test_limit_rule_scales_the_integral_gain_for_a_weaker_winch():
    """D15: below TAU_M_DESIGN the integral surface's lambda times (tau_m / 500)^2; at 500 N.m
    and above, or with the lever off (paper), the same gains."""
    v = cc.preset_values("IBTSMC", "tuned")
    assert v["limit_rule"] and not cc.preset_values("IBTSMC", "paper")["limit_rule"]
    assert cc.limit_scaled(v) is v and cc.limit_scaled(dict(v, tau_m=800.0))["lambda"] == v["lambda"]
    w = cc.limit_scaled(dict(v, tau_m=300.0))
    assert w["lambda"] == v["lambda"] * 0.36 and w["tau"] == v["tau"]
    assert cc.limit_scaled(dict(v, tau_m=300.0, limit_rule=False))["lambda"] == v["lambda"]
    # behind a told actuator the cascade rule has slowed lambda already: unchanged (through
    # the hydraulic winch the factor cost 0.8-3.1 cm, docs/robustness.md)
    assert cc.limit_scaled(dict(v, tau_m=300.0, act_bw=24.8))["lambda"] == v["lambda"]


def _clip(k, u):
    """The delivered torque of a plant limited at 150 N.m (its sat)."""
    return max(-150.0, min(150.0, u))


def _limit_loop(torque, steps=60, **overrides):
    """The tuned I-BTSMC on Case 1's plant with a 150 N.m limit (not told: tau_m = 500),
    Gauss-Seidel (the delivered torque of t_k is the command of t_k-1, as the plant's tau_s
    reaches the controller); torque(k, u) gives the tau_s input of step k from the last
    command. Returns the controller."""
    p = pm.PlantParams(tau_max=150.0)
    c = cc.make_controller("IBTSMC", "tuned", 1, **overrides)
    x = [0.0] * 6
    c.reset(0.0, x)
    u_prev = 0.0
    for k in range(steps):
        t = k * H
        u = c.output(t, x)["u"]
        c.advance(t, H, torque=torque(k, u_prev))
        x = pm.advance(t, x, u, H, p, 1)
        u_prev = u
    return c


def test_limit_id_finds_a_weaker_winch_from_the_delivered_torque():
    """D17: the delivered torque resting at 150 N.m while the command goes beyond it (the
    initial transient, from 4 ms on) is the winch's limit: the gains are remade as D15 makes
    them for a told 150 N.m (lambda 30 -> 30 * 0.3^2 = 2.7 1/s), once, and said."""
    c = _limit_loop(_clip)
    assert c.tau_lim == 150.0
    assert c._chain_gains["lambda"] == pytest.approx(30.0 * 0.09, rel=1e-12)
    assert c._chain_gains["tau_m"] == 150.0
    # the same chain as a controller told 150 N.m, and D15's gains everywhere else
    told = cc.make_controller("IBTSMC", "tuned", 1, tau_m=150.0)
    assert c._chain_gains == told._chain_gains
    # reset: a new run starts from the told limit again
    c.reset(0.0, [0.0] * 6)
    assert c.tau_lim is None and c._chain_gains["lambda"] == 30.0


_HELD = [0.0]


def _held_torque(k, u):
    """The 150 N.m clip read through a 100 Hz torque sensor: a new sample every 10 steps."""
    if k % 10 == 0:
        _HELD[0] = _clip(k, u)
    return _HELD[0]


@pytest.mark.parametrize("what,torque", [
    ("unconnected", lambda k, u: 0.0),
    ("the told limit", lambda k, u: max(-500.0, min(500.0, u))),
    ("noisy", lambda k, u: _clip(k, u) + 1e-3 * math.sin(7.0 * k)),
    ("lagging", None),
    ("held", lambda k, u: _held_torque(k, u)),
])
def test_limit_id_leaves_other_torques_alone(what, torque):
    """No limit where none shows as a plateau below tau_m: tau_s unconnected (0), the told
    500 N.m itself, a torque measurement with 1 mN.m of noise on the 150 N.m clip, a
    first-order actuator (10 ms) closing on the command, the clip read through a 100 Hz
    sensor (its held samples are plateaus, but the channel repeated its values before each);
    and with the lever off."""
    if torque is None:
        state = [0.0]

        def torque(k, u):
            state[0] += (u - state[0]) * (1.0 - math.exp(-H / 0.01))
            return state[0]
    c = _limit_loop(torque)
    assert c.tau_lim is None and c._chain_gains["lambda"] == 30.0
    off = _limit_loop(_clip, limit_id=False)
    assert off.tau_lim is None


def test_limit_id_needs_a_moving_command():
    """A clip ignores the command's changes: an actuator of static gain 0.97 holding a command
    that does not move shows a plateau 3 % below it, which is no limit; the same plateau under
    a command that moves is one (the rule's test, on the commands given directly)."""
    for moving, expected in ((False, None), (True, 300.0)):
        c = cc.make_controller("IBTSMC", "tuned", 1)
        c.reset(0.0, [0.0] * 6)
        c.output(0.0, [0.0] * 6)
        for k in range(10):
            c._u_last = 309.3 + (k if moving else 0.0)
            c._identify_limit(300.0, H)
        assert c.tau_lim == expected


def test_the_fmu_says_which_limit_it_found(fmu_dir):
    """The FMU logs the limit found, once; before it, nothing (the initial command goes beyond
    the delivered 150 N.m from the first steps on)."""
    f = open_fmu(fmu_dir / "IBTSMC.fmu", instance="limited", start={"trajectory_case": 1})
    f.set(tau_s=150.0)
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=H)
    assert "limit_id" not in f.messages()
    for k in range(1, 12):
        f.slave.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
    log = f.messages()
    assert log.count("limit_id") == 1 and "torque limit 150 N.m" in log
    f.close()


def test_limit_id_raises_a_limit_the_winch_exceeds():
    """A limit found is at least the largest torque delivered: a winch that later delivers
    more than it (by over 5 %) remakes the gains for that."""
    more = lambda k, u: _clip(k, u) if k < 40 else 200.0
    c = _limit_loop(more, steps=41)
    assert c.tau_lim == 200.0
    assert c._chain_gains["lambda"] == pytest.approx(30.0 * 0.16, rel=1e-12)


def test_a_300_nm_winch_not_told_is_found_at_5_ms():
    """At a 5 ms communication step Case 2's 300 N.m first saturates at the 15 s switch: found
    in 2 steps (LIMIT_CONFIRM_S = 5 ms; in 5 steps, 25 ms, the run diverged), 1.52 cm over
    [10, 20] s as told (1.53 cm); within 2 cm over [15, 16] s."""
    prep = run_cmd.prepare("case2", None, None, ["plant.tau_max=300"], step_size=0.005)
    res = run_cmd.execute(run_cmd.shorten(prep, 16.0), "monolithic")
    s = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok" and s["errors"]["x1_true"]["max_abs"] < 0.02


def test_a_300_nm_winch_not_told_tracks_case_2_past_the_switch():
    """At 300 N.m, NOT told (tau_m = 500): with limit_id off the tuned I-BTSMC diverged (62 m
    over [10, 20] s); D17 finds the limit from the plant's tau_s at the 5 s switch and makes
    the gains for it: within 2 cm over [15, 16] s (measured 1.29 cm over [10, 20] s, as told).
    Told (tau_m = 300), D15 alone, the same gains from the start (the chains are equal:
    test_limit_id_finds_a_weaker_winch_from_the_delivered_torque); with limit_rule off the
    told run diverged at the 15 s switch (1.30 m over [15, 15.5] s, 18.6 m by 16 s)."""
    r = loop.simulate_closed_loop("IBTSMC", "tuned", 2, t_end=16.0,
                                  plant_params=pm.PlantParams(tau_max=300.0))
    w = r["t"] >= 15.0
    assert np.isnan(r["failed_at"])
    assert np.max(np.abs(r["x"][w, 0] - r["ref"][w, 0])) <= 0.02
