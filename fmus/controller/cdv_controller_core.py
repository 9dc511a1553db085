"""The three controllers of the paper (I-BTSMC, A-BTSMC, I-BC) on the cable-driven vehicle.

The general core (Sec. III for an even order n) is cdv_chain_core.ChainCore; this module binds
it to the plant's known model (cdv_plant_model: f2, f4, f6 of eq. 4 and g = n/J1), holds the two
presets (`paper`: Sec. IV.A as printed; `tuned`: the fewest named deviations that track) and the
binding API:

    make_controller(kind, preset="tuned", trajectory_case=1, **overrides) -> Controller
    Controller.reset(t0, x0); Controller.output(t, x, ref=None, tau_s=None) -> dict;
    Controller.advance(t, dt)
    reference(t, case) -> (x1d, x1d_dot, x1d_ddot)   (cdv_reference.py)

Two chains (the `true_chain` lever):

- paper chain (n = 6): xi = x, the strict-feedback form of eq. (4) with the artificial "+x3 - x3"
  and "+x5 - x5"; steps 1..6 as printed.
- true chain (n = 4, tuned): the plant's real relative degree from u to x1 is 4
  (u -> x6 -> x5 -> F1 -> x2 -> x1). Coordinates xi = (x1, x2, a2(x), x6) with a2 the known
  vehicle acceleration (F1 - F2 - Fd)/(M + dM): xi2' = xi3 + Df2 + d2 exactly (f2 = 0 in these
  coordinates, and z3 = a2 - a2d is the paper's own z3 = x3 - x3d, since x3 cancels), xi3' =
  b3 x6 + f3 with b3 = (K11 + 3 K12 delta1^2) R/(M + dM) (cable 1 drives the vehicle) and f3 the
  rest of da2/dt (x2' estimated as a2 + W2'Phi2 + eps2 + d2_hat), xi4' = g (u + Du) + f6 + Df6 +
  d6. The guide wheel (x3, x4) is internal dynamics whose known forces enter a2 and f3; its
  disturbance d4 is still estimated by a monitoring observer (40) (d4_hat, IE4 = d4_hat). Outputs
  z4 = z5 = 0 there (no such steps).

Pure Python floats; unique file name across the project's FMUs (PythonFMU #228).
"""
from __future__ import annotations

import math
import operator
from typing import Optional, Sequence

try:  # inside the package
    from .cdv_chain_core import ChainCore, ChainOptions, ChainSpec
    from .cdv_reference import acceleration_steps, preview_correction, reference
    from .cdv_rrbfnn import RRBFNN, default_centres
    from .cdv_state_estimator import StateEstimator
    from ..plant import cdv_plant_model as plant
except ImportError:  # inside an FMU, where the modules are top-level
    from cdv_chain_core import ChainCore, ChainOptions, ChainSpec
    from cdv_reference import acceleration_steps, preview_correction, reference
    from cdv_rrbfnn import RRBFNN, default_centres
    from cdv_state_estimator import StateEstimator
    import cdv_plant_model as plant

KINDS = ("IBTSMC", "ABTSMC", "IBC")
PRESETS = ("paper", "tuned")
OUTPUT_NAMES = ("u", "z1", "z2", "z3", "z4", "z5", "z6", "s", "d2_hat", "d4_hat", "d6_hat",
                "IE2", "IE4", "IE6", "w")

# ---------------------------------------------------------------------------------------------
# Gains. Sec. IV.A for the printed ones; the values the paper leaves open are marked "open".
PAPER_GAINS: dict[str, float] = {
    "k1": 12.0, "k2": 2.5, "k3": 2.0, "k4": 0.5, "k5": 0.9,
    "lambda": 15.0, "tau": 5.0, "sigma": 5.0, "r": 0.8, "Psi": 0.1,
    "r21": 0.1, "r41": 1.2, "r61": 0.5, "v": 1.0,
    "lambda2": 15.0, "lambda4": 15.0, "lambda6": 15.0,
    "r23": 0.01, "r24": 0.01, "r43": 0.01, "r44": 0.01, "r62": 0.01, "r64": 0.01,
    "c2": 1.0, "c4": 1.0, "c6": 1.0, "a2": 0.1, "a4": 0.1, "a6": 0.1,
    "alpha3": 0.1, "alpha4": 0.1, "alpha5": 0.1, "alpha6": 0.1,
    "beta3": 0.1, "beta4": 0.1, "beta5": 0.1, "beta6": 0.1,
    "zeta3": 1.0, "zeta4": 1.0, "zeta5": 1.0, "zeta6": 1.0,
    "tau_m": 500.0,
    "k6": 25.0,                               # I-BC
    "r_i": 0.02, "tau_i": 1.0, "n_i": 0.15,   # A-BTSMC
    # open: RBF basis (5 nodes as printed), anti-windup k and mu
    "rbf_width": 0.5, "rbf_c1": 0.0, "rbf_c2": 0.25, "rbf_c3": 0.5, "rbf_c4": 0.75, "rbf_c5": 1.0,
    "rbf_pos_scale": 20.0, "rbf_rate_scale": 2.0, "rbf_rate_level": 0.5, "rbf_y_scale": 10.0,
    "k_aw": 1.0, "mu_aw": 0.01,
    # levers (paper = off)
    "leakage": 0.0, "shaping_T": 0.0,
    # state estimator (lever state_estimator; issue 9): design noise and process intensities
    "est_sigma_pos": 1e-3, "est_sigma_rate": 1e-2, "est_q_acc": 0.0,
    "est_q2": 1.0, "est_q4": 1.0, "est_q6": 1.0,
    # noise-adaptive estimator (lever est_adaptive): window of the noise-level monitor, s
    "est_noise_window": 0.1,
    # est_do_rate: the observers' rate weighted by 1 / (1 + (sigma_hat / est_rate_sigma)^2),
    # sigma_hat the measured noise of the rate channel, m/s or rad/s
    "est_rate_sigma": 1e-3,
    # lever est_radius: adaptation rate of the angle scale rho = R_true / R (1/s)
    "est_radius_rate": 0.5,
    # the sensors' latency per channel x1..x6, s (the time from sampling to the controller's
    # input; 0 = current): the estimator compares each measurement with its estimate of then
    **{f"est_delay{_i}": 0.0 for _i in range(1, 7)},
    # the actuator known to the controller (issue 9): the closed-loop -3 dB bandwidth of the
    # winch drive's torque response, Hz (0 = the paper's ideal torque source sat(u), eq. 2)
    "act_bw": 0.0,
    # jump detection (lever est_jump; issue 9): while the running mean (over est_jump_window,
    # s) of the vehicle's normalised position innovation, less its baseline, exceeds
    # est_jump_level standard deviations, est_q2 is multiplied by est_jump_q (the weight then
    # decays with est_jump_hold, s), and the chain's vehicle observer runs at lambda2 times
    # est_jump_lambda
    # est_jump_q 10 since 2026-12-23 (100 before, and still A-BTSMC's: behind the row-2 noise,
    # 4 of the 100 Case 2 plants of the mismatch row, whose guide wheel stays bounded under
    # perfect tracking, diverged with I-BTSMC after the 15 s switch with the 100-fold boost
    # and track with 10)
    "est_jump_q": 10.0, "est_jump_level": 5.0, "est_jump_window": 0.02, "est_jump_hold": 0.2,
    "est_jump_lambda": 6.0,
    # D13 (lever sample_rule): the controller's sample period declared, s (0 = the
    # communication step, known from the first doStep on)
    "sample_period": 0.0,
    # D14 (lever): the preview of a built-in reference, the kernel's half-width w, s (0 = the
    # printed x1d, whose acceleration steps)
    "ref_preview": 0.0,
}
PAPER_LEVERS: dict[str, bool] = {"true_chain": False, "exact_derivatives": False,
                                 "sampled_do_rate": False, "clamp_integral": False, "aw_start": False,
                                 "anti_windup": True, "state_estimator": False,
                                 "estimator_do": False, "est_ramp": False,
                                 "est_adaptive": False, "est_do_rate": False,
                                 "est_radius": False, "est_jump": False,
                                 "est_delay_id": False,
                                 # the paper's blocks, each on as printed (for ablations)
                                 **{name: True for name in (
                                     "use_rbf", "use_robust_term", "use_observer",
                                     "use_terminal_term", "use_integral")},
                                 # (new levers after the others: the FMU's value references
                                 # of the earlier ones stay)
                                 "ref_rates": False, "sample_rule": False, "limit_rule": False,
                                 "read_ahead": False, "limit_id": False}

#: tuned = paper + these named deviations (docs/reproduction.md "## Controllers" measures each):
#: D1 true_chain, D2 exact_derivatives, D4 shaping_T, D5 gains, D6 state estimator (issue 9;
#: D3 sampled_do_rate was dropped then), D7 its noise-adaptive gains, the observers' rate from
#: the estimator and the radius scale (issue 9).
_TUNED_COMMON = {
    "true_chain": True,          # D1: backstepping on the real relative degree 4
    "exact_derivatives": True,   # D2: x_id' from the known model, no p_hat terms
    # D3 sampled_do_rate (d_hat' by differencing d_hat over one sample) is off since issue 9:
    # it differentiates measurement noise (the loop diverges with noisy sensors)
    "shaping_T": 0.5,            # D4: prescribed smooth transient from x(0) = 0
    # D5: gains of the tuned chain (linearised loop: poles -k1, -k2, -k3, -tau, -lambda)
    "k1": 15.0, "k2": 8.0, "k3": 15.0, "tau": 15.0, "lambda": 30.0, "lambda2": 100.0,
    # D6 (issue 9): the chain (and its own observers) see the extended-state Kalman filter's
    # estimate of x; d_i a random walk of intensity 0.1 (error poles -10, -21.9 +- 23j 1/s for
    # the design noise 1 mm, 1 cm/s at 1 ms). estimator_do (the chain's observers replaced by
    # the filter's d_hat) meets the noise rows better but diverges under +-20 % plant mismatch
    # even with ideal sensors: off (docs/reproduction.md "## Robust design (issue 9)")
    "state_estimator": True, "estimator_do": False, "est_ramp": False,
    # D7 (issue 9, noise-adaptive): the filter measures the noise of each channel online and
    # interpolates its gains on it (noise-free: pass-through, the chain sees the raw state);
    # the derivatives take the observer's d2_hat' from the filter's d2_hat, weighted by
    # 1 / (1 + (sigma_x2 / 1e-3 m/s)^2) (on without noise, ~1 % at the noise); the
    # disturbance bandwidth at the noise lowered to q = 0.05 (RMS torque <= 100 N.m);
    # the angles scaled by an online estimate of R_true / R (a radius off by 20 % made the
    # known model's cable deformations wrong by metres: divergence under mismatch)
    "est_adaptive": True, "est_do_rate": True, "est_radius": True,
    # D10 (issue 9, jump detection): Case 2's disturbance step (d2 by 2.8 m/s^2 at t = 15 s)
    # met the filter's low disturbance bandwidth (q2 = 0.01, chosen for the noise rows'
    # torque): q2 times est_jump_q = 10 while the vehicle's innovations show a step
    "est_jump": True,
    # D11 (latency identification): the winch sensors' latency, when the user declares none
    "est_delay_id": True,
    # trajectory_case 0 with the rates of the reference left at 0 (the position only): the
    # rates estimated from x1d (a sampled path without them was tracked at 12.9 cm)
    "ref_rates": True,
    # D13: gains made for the communication step (a longer step than the tuning's 1.67 ms
    # slows the inner loops and caps the observers; at the scenarios' 1 ms nothing changes)
    "sample_rule": True,
    # D15 (2026-12-23): a winch weaker than the 500 N.m the gains were made for, told by
    # tau_m: the integral surface's lambda times (tau_m / 500)^2 (at 300 N.m told, Case 2
    # diverged; 1.29 cm, 2.10 behind the row-2 noise); at 500 N.m and above nothing changes
    "limit_rule": True,
    # D16 (2026-12-23): outputs read before the inputs of their instant are set (a Jacobi
    # host: libcosim) are evaluated at the estimator's one-step prediction, with the torque
    # the host read booked as applied; held at the last sample instead, Case 2 under a
    # Jacobi host diverged at 5 and 10 ms (1.22 and 2.02 cm with it). A Gauss-Seidel host
    # never reads there: every bundled run is byte-identical
    "read_ahead": True,
    # D17 (2026-12-23): a winch weaker than the tau_m told, found from the delivered torque
    # (the input tau_s) resting on a plateau below tau_m while the command goes beyond it:
    # D15's rule then made for that limit (not told, 300 N.m: Case 2 diverged; 1.29 cm with
    # it, as told). Nothing changes where no such plateau shows: every bundled run is
    # byte-identical
    "limit_id": True,
    # D14 (2026-12-23): the built-in reference previewed, its acceleration steps (Case 2 at 5
    # and 15 s) smoothed over +-1 s (x1r within 0.08 cm of x1d): the jerk's impulse, which no
    # 4th-order chain follows, becomes a bump of 0.4 m/s^3; the realistic Case 2 4.11 -> 3.63 cm
    "ref_preview": 1.0,
    # q2 = 0.01 on the vehicle's axis (0.05 before): sensors slower than the controller
    # leave the vehicle's axis to fewer or older samples, and 0.05 made the torque noise
    # 141 / 149 N.m RMS behind a 100 Hz suite with the row-2 noise (0.01: 97 / 120 N.m) and
    # 280-340 N.m in realistic Case 1 before the estimator handled slow channels; the price:
    # the Case 2 noise row 1.74 cm instead of 1.34 (docs/reproduction.md, "Second round")
    "est_q2": 0.01, "est_q4": 0.05, "est_q6": 0.05,
}
TUNED_DEVIATIONS: dict[str, dict] = {
    "IBTSMC": dict(_TUNED_COMMON),
    # A-BTSMC has no chain observer (estimator_do acts on the d4 monitor only); its own
    # gains: r_i = 1, tau_i = 10; and D10's 100-fold boost (with 10 its realistic Case 2 went
    # 6.06 -> 8.56 cm and its noise row 2.72 -> 2.89 cm: without a chain observer the filter's
    # speed through the step is all it has)
    "ABTSMC": dict(_TUNED_COMMON, r_i=1.0, tau_i=10.0, est_jump_q=100.0),
    # I-BC: its own last-step gain k6 = tau + lambda of the tuned sliding surface
    "IBC": dict(_TUNED_COMMON, k6=45.0),
}

BOOL_NAMES = tuple(PAPER_LEVERS)
GAIN_NAMES = tuple(PAPER_GAINS)

#: (name, rule, description) for validation and the FMU descriptions
_POSITIVE = {"k1", "k2", "k3", "k4", "k5", "k6", "lambda", "tau", "sigma", "Psi", "r21", "r41",
             "r61", "lambda2", "lambda4", "lambda6", "r23", "r24", "r43", "r44", "r62", "r64",
             "c2", "c4", "c6", "a2", "a4", "a6", "alpha3", "alpha4", "alpha5", "alpha6", "beta3",
             "beta4", "beta5", "beta6", "zeta3", "zeta4", "zeta5", "zeta6", "tau_m", "r_i",
             "tau_i", "n_i", "rbf_width", "rbf_pos_scale", "rbf_rate_scale", "rbf_y_scale", "k_aw",
             "mu_aw", "est_sigma_pos", "est_sigma_rate", "est_noise_window", "est_rate_sigma",
             "est_jump_level", "est_jump_window", "est_jump_hold"}
#: gains that must be >= 0
_NONNEGATIVE = ("leakage", "shaping_T", "act_bw", "est_q_acc", "est_q2", "est_q4", "est_q6",
                "est_radius_rate", "sample_period", "ref_preview",
                *(f"est_delay{_i}" for _i in range(1, 7)))

GAIN_DOC = {
    "k1": "step-1 gain k1 of (17), 1/s", "k2": "step-2 gain k2 of (26), 1/s",
    "k3": "step-3 gain k3 of (34), 1/s", "k4": "step-4 gain k4 of (41), 1/s",
    "k5": "step-5 gain k5 of (48), 1/s", "k6": "I-BC last-step gain k6, 1/s",
    "lambda": "integral sliding surface lambda of (53), 1/s",
    "tau": "reaching law tau of (57), 1/s", "sigma": "reaching law sigma of (57)",
    "r": "reaching law exponent r of (57), 0 < r < 1",
    "Psi": "boundary layer Psi of (76)",
    "v": "RRBFNN recurrent connection weight v of (8)",
    "tau_m": "saturation limit tau_m of (2) known to the controller, N.m",
    "r_i": "A-BTSMC adaptive gain r_i of phi_hat' = r_i |z_i|",
    "tau_i": "A-BTSMC tau_i of phi^2 z/(phi |z| + tau_i e^{-n_i t})",
    "n_i": "A-BTSMC decay n_i, 1/s",
    "rbf_width": "RRBFNN width eta_j (all nodes), in scaled input units (open in the paper)",
    "rbf_pos_scale": "RRBFNN input scale of the positions x1, x3, x5 (open), m or rad",
    "rbf_rate_scale": "RRBFNN input scale of the rates x2, x4, x6 (open), m/s or rad/s",
    "rbf_rate_level": "RRBFNN centre coordinate on the scaled rates (open)",
    "rbf_y_scale": "RRBFNN scale of the recurrent input v*y(t-1) (open), m/s2 or rad/s2",
    "k_aw": "anti-windup gain k of (68) (open in the paper)",
    "mu_aw": "anti-windup dead zone mu of (68) (open in the paper)",
    "leakage": "sigma-modification of every adaptive law, 1/s (lever; 0 = paper)",
    "shaping_T": "transient shaping time constant T, s: the controller tracks x1d + e(t), "
                 "e = (A + B s + C s^2) e^-s, s = t/T, matching the initial position, velocity "
                 "and acceleration errors (lever; 0 = off = paper)",
}
for _j in range(1, 6):
    GAIN_DOC[f"rbf_c{_j}"] = f"RRBFNN centre {_j}: scaled position coordinate (open)"
for _i in (2, 4, 6):
    GAIN_DOC[f"lambda{_i}"] = f"disturbance observer gain lambda{_i}, 1/s"
    GAIN_DOC[f"r{_i}1"] = f"RRBFNN weight update gain r{_i}1"
    GAIN_DOC[f"c{_i}"] = f"adaptive robust term c{_i}"
    GAIN_DOC[f"a{_i}"] = f"adaptive robust term decay a{_i}, 1/s"
for _n in ("r23", "r43"):
    GAIN_DOC[_n] = f"epsilon_hat update gain {_n}"
GAIN_DOC["r62"] = "epsilon_hat update gain r62 of (59)"
for _n in ("r24", "r44", "r64"):
    GAIN_DOC[_n] = f"delta_hat update gain {_n}"
for _i in (3, 4, 5, 6):
    GAIN_DOC[f"alpha{_i}"] = f"p_hat{_i} decay alpha{_i}"
    GAIN_DOC[f"beta{_i}"] = f"p_hat{_i} gain beta{_i}"
    GAIN_DOC[f"zeta{_i}"] = f"p_hat{_i} term zeta{_i} (printed varsigma)"
LEVER_DOC = {
    "use_rbf": "the RRBFNN term W'Phi of (22) and its weight updates (false: removed; ablation)",
    "use_robust_term": "the adaptive robust term delta^2 z/(|delta z| + c e^-at) of (22) "
                       "(false: removed; ablation)",
    "use_observer": "the disturbance observers (23), (40), (70) (false: d_hat = 0; ablation)",
    "use_terminal_term": "the terminal reaching term sigma |s|^r sat(s/Psi) of (57) (false: "
                         "removed; ablation)",
    "use_integral": "the integral of the sliding surface (53), s = z_n + lambda I (false: "
                    "s = z_n, no lambda terms; ablation)",
    "true_chain": "backstepping on the true relative-degree-4 chain (x1, x2, a2, x6) instead of "
                  "the artificial 6-step form (lever; paper = false)",
    "exact_derivatives": "x_id' from the known model instead of the p_hat terms (lever)",
    "sampled_do_rate": "with exact derivatives, take d_i_hat' from the last two samples "
                       "instead of the observer's model (lever)",
    "clamp_integral": "stop the integral of the sliding surface (53) while u is saturated "
                      "(conditional integration; lever)",
    "aw_start": "anti-windup state may leave w = 0 (printed (68) keeps w = 0; lever)",
    "anti_windup": "use the anti-windup compensator w in u (false: compensator off)",
    "estimator_do": "with state_estimator: the chain's disturbance observers (23), (70) and the "
                    "d4 monitor take the estimator's d_hat (minus the RRBFNN's W'Phi) instead of "
                    "filtering x_hat a second time (lever)",
    "est_ramp": "state estimator: model each d_i as an integrated random walk (d_i and d_i' "
                "estimated; est_q_i drives d_i'') instead of a random walk (lever)",
    "est_adaptive": "state estimator: measure each channel's white-noise level online (mean "
                    "square of the model-compensated second differences over est_noise_window) "
                    "and interpolate the Kalman gains on it from a table over a log grid of "
                    "noise levels (noise-free measurements: the gains pass the measurement "
                    "through) (lever)",
    "est_do_rate": "with state_estimator and exact derivatives: the derivatives take the chain "
                   "observers' rate d_i_hat' = lambda_i (d_i_est - W_i'Phi_i - d_i_hat), d_i_est "
                   "the estimator's d_hat, instead of the observer's model d_i_hat' = 0 (lever; "
                   "exclusive with sampled_do_rate)",
    "est_radius": "with state_estimator: scale the measured angles x3..x6 by rho, an online "
                  "estimate of R_true / R (a two-state Kalman filter of rho and a slow "
                  "disturbance on the estimator's d2_hat, the regressor the travel (k1 + k2) "
                  "x1 / (M + dM)), so that the known model's cable deformations hold for a "
                  "winch and wheel radius off the nominal (lever)",
    "est_jump": "with state_estimator: detect steps of the vehicle's disturbance d2 (the "
                "running mean of its normalised position innovation over est_jump_window, "
                "less its baseline, above est_jump_level) and raise the vehicle axis' "
                "disturbance intensity est_q2 by est_jump_q while one lasts (lever)",
    "ref_rates": "trajectory_case 0 with x1d_dot and x1d_ddot left at 0 (the position only): "
                 "estimate them from x1d by a third-order observer (a triple pole at "
                 "-REF_RATE_BW = -10 1/s); a step of x1d (a set point) resets it (lever)",
    "sample_rule": "make the gains for the communication step h (from the first doStep "
                   "longer than the tuning allows, 1.67 ms for the tuned I-BTSMC): the inner "
                   "loops scaled so that (tau + lambda) h <= 0.225 (k6 h for I-BC; with an "
                   "actuator its lag shares that budget), every observer bandwidth times h "
                   "<= 1, and the robust terms' slope at z = 0 at most the inner loop's "
                   "bandwidth (their layer no thinner; lever)",
    "limit_rule": "a torque limit tau_m below TAU_M_DESIGN = 500 N.m (the paper's, which "
                  "the tuned gains are made for): the integral sliding surface's lambda "
                  "scaled by (tau_m / 500)^2, so that the integral winds up less while a "
                  "weaker winch saturates (lever)",
    "limit_id": "the winch's own torque limit, when lower than tau_m, found from the "
                "delivered torque tau_s (the input, whether or not use_tau_s): a plateau "
                "below tau_m (the same value to 1e-9 for 5 ms, at least 2 steps, above 10 % "
                "of tau_m: a limiter's clip, not a noisy measurement nor a slower sensor's "
                "held sample) while the command goes beyond it by 2 % in the same direction "
                "and moves; the gains are then made for that limit as limit_rule makes them "
                "for tau_m (remade if the winch later delivers more; lever)",
    "read_ahead": "with state_estimator: outputs read after doStep and before the inputs of "
                  "the new instant are set (a Jacobi host such as libcosim) are evaluated at "
                  "the estimator's one-step prediction of the state, and the u read there is "
                  "booked as the applied torque; the measurement set after it corrects the "
                  "estimator only (false: the outputs of the last sample, held; lever)",
    "est_delay_id": "with state_estimator and no est_delay declared: identify the winch "
                    "channels' latency online (up to 12 ms) from the measured winch rate's "
                    "increments against the model's of the steps before, and fuse x5, x6 as "
                    "if it were declared (lever)",
    "state_estimator": "filter the measured x1..x6 by the extended-state Kalman filter on the "
                       "known model (cdv_state_estimator) before the chain (lever; paper = false)",
}
GAIN_DOC.update({
    "act_bw": "closed-loop -3 dB bandwidth of the actuator's torque response, Hz (0 = ideal "
              "torque source, eq. 2): with act_bw > 0 the inner loops (k3 and the last step's "
              "tau, lambda, or k6 for I-BC; the robust terms' decay rates a_i, n_i) are scaled down "
              "so that their bandwidth stays at most ACT_SEPARATION = 1/10 of the actuator's",
    "sample_period": "with sample_rule: the period at which the host steps the controller, s "
                     "(its communication step): the gains are made for it from the start, "
                     "the first command included; 0 = from the first doStep on (the command "
                     "held over the first step is made with the preset's gains)",
    "ref_preview": "preview of the built-in reference (trajectory_case 1, 2), s: the half-width "
                   "w of a smooth kernel that the chain's reference x1d is convolved with "
                   "(cubics unchanged), so that Case 2's acceleration steps become transitions "
                   "over [t_j - w, t_j + w] (x1r within 0.004 * 0.2 * w^2 m of x1d; the outputs "
                   "z1 and the metrics stay against x1d); 0 = off = paper; no effect on an "
                   "external reference (trajectory_case 0), whose future is unknown",
    "est_sigma_pos": "state estimator: design noise (per sample) of the measured positions "
                     "x1 (m), x3, x5 (rad)",
    "est_sigma_rate": "state estimator: design noise (per sample) of the measured rates "
                      "x2 (m/s), x4, x6 (rad/s)",
    "est_q_acc": "state estimator: intensity of white noise on the rate equations, "
                 "(m/s2)^2 s (0: the model is trusted, the d_i states take the model error)",
    "est_noise_window": "state estimator with est_adaptive: time constant of the running mean "
                        "square that measures the noise level, s",
    "est_radius_rate": "with est_radius: adaptation gain gamma of the angle scale rho: the "
                       "joint filter takes the residual d2_hat's noise density as "
                       "RADIUS_NOISE / gamma = 0.05 / gamma (m/s2)^2 s (larger gamma, faster rho)",
    "est_rate_sigma": "with est_do_rate: the observers' rate from the estimator is weighted by "
                      "1 / (1 + (sigma_hat / est_rate_sigma)^2), sigma_hat the measured noise "
                      "of the rate channel (x2; x4 for the printed chain's step 4), m/s or rad/s",
})
for _i in (2, 4, 6):
    GAIN_DOC[f"est_q{_i}"] = (f"state estimator: intensity of d{_i}' (random walk of the "
                              f"uncertainty of x{_i}'), (m/s3)^2 s or (rad/s3)^2 s: sets the "
                              f"disturbance bandwidth (q / (sigma_rate^2 dt))^(1/4)")
GAIN_DOC.update({
    "est_jump_q": "with est_jump: factor (>= 1) of the vehicle axis' disturbance intensity "
                  "est_q2 while a step of d2 is detected (faster d_hat through steps, the design "
                  "bandwidth, and so the torque noise, in between)",
    "est_jump_level": "with est_jump: the detection threshold, in standard deviations of the "
                      "running mean of white innovations (sqrt(g / (2 - g)), g = dt / "
                      "est_jump_window), on the vehicle's normalised position innovation's "
                      "running mean minus its 0.2 s baseline",
    "est_jump_window": "with est_jump: time constant of that running mean, s",
    "est_jump_hold": "with est_jump: the fast gains' weight decays with this time constant "
                     "after the last detection, s",
    "est_jump_lambda": "with est_jump: factor (>= 1) of the vehicle observer's bandwidth "
                       "lambda2 while the estimator's fast gains are on at full strength (a "
                       "step of d2 detected, the measured position noise within sqrt(2) of "
                       "the design level): the observer's lag after the filter's (1 = off)",
})
for _i in range(1, 7):
    GAIN_DOC[f"est_delay{_i}"] = (f"state estimator: latency of the measured x{_i}, s (sampling to "
                                  f"this input; the sensor's datasheet): the measurement is "
                                  f"compared with the estimate of that instant (0 = current; "
                                  f"at most 10 s)")


#: act_bw: the inner loops' bandwidth (tau + lambda, or k6) at most this fraction of the
#: actuator's 2 pi act_bw (the cascade rule: an inner loop well inside the actuator's bandwidth)
ACT_SEPARATION = 0.1
#: D15 limit_rule: the torque limit (N.m) the tuned gains are made for (the paper's tau_m)
TAU_M_DESIGN = 500.0
#: D17 limit_id: the delivered torque counts as resting on the winch's own limit after
#: LIMIT_CONFIRM_S seconds (at least LIMIT_CONFIRM_MIN steps: at 5 ms, 5 steps found Case 2's
#: 300 N.m 25 ms into its saturation at the 15 s switch, too late: diverged; 2 steps, 1.52
#: cm, as told) in which it kept its value to round-off (LIMIT_FLAT, relative: a
#: limiter's clip, as the plant's sat and the winch's relief valve give it) while the
#: command, now and the step before, went beyond it by LIMIT_MARGIN in the same direction and
#: moved (by more than LIMIT_FLAT: a clip ignores the command's changes; an actuator of static
#: gain 0.97 holding a constant command would otherwise show a plateau 3 % below it).
#: (With 1e-3 the hydraulic winch behind a 2.5 ms delay, its pressure building slowly at
#: full spool opening, counted 466 N.m as its limit.) A measured torque with noise never
#: shows such a plateau: then the limit must be told (tau_m). Only a plateau from LIMIT_MIN
#: to LIMIT_TOP of tau_m counts (an unconnected tau_s stays 0; the told limit itself is
#: within 2 % of tau_m). The gains are remade when the limit found moves by more than
#: LIMIT_REBUILD (relative). A torque channel that repeats its values (a sensor sampled slower
#: than the controller holds them) shows plateaus that are no clip: a plateau counts only if
#: the channel's value changed at each of the LIMIT_FRESH steps before it (at the start of a
#: run, at each step since the first: a winch saturated from its first command is found).
LIMIT_FLAT = 1e-9
LIMIT_MARGIN = 0.02
LIMIT_CONFIRM_S = 0.005
LIMIT_CONFIRM_MIN = 2
LIMIT_FRESH = 3
LIMIT_MIN = 0.1
LIMIT_TOP = 0.98
LIMIT_REBUILD = 0.05
#: est_jump_lambda acts while the estimator's fast-gain weight on the vehicle's axis exceeds
#: this (it is 1 at a detection and decays with est_jump_hold: for 0.6 s after the last one)
JUMP_LAMBDA_WEIGHT = 0.05
#: est_jump_lambda only while the declared latency of the vehicle's position (est_delay1)
#: times the fast bandwidth (lambda2 * est_jump_lambda) is at most this (rad: the phase lag of
#: the latency at that bandwidth). Measured, Case 2 behind 0.1 mm / 1 mm/s noise, every
#: channel late and declared: 1 ms (0.6, the realistic suite) it helps; 2 ms (1.2) it raised
#: the RMS torque from 58 to 100 N.m; 3 and 4 ms (1.8, 2.4) diverged (1.47, 1.49 cm without)
JUMP_LAMBDA_LATENCY = 1.0
#: D13 sample_rule: the inner loops' bandwidth w_inner (1/s) times the sample period h (s) at
#: most this (the rule of thumb for a sampled loop with a held command, w h = 0.15-0.5: the
#: hold's delay h/2 costs w h / 2 rad of phase at the loop's bandwidth; through an actuator
#: its lag 1 / (2 pi act_bw) is added to h/2 within the same w h / 2); 0.225 keeps the tuned
#: 45 1/s up to h = 5 ms, and through the 24.8 Hz winch the scaled 15.6 1/s up to 1.6 ms.
#: Measured (Case 2, I-BTSMC): 10 ms with w h = 0.45 diverged, with 0.225 1.66 cm
SAMPLE_SEPARATION = 0.225
#: D13: every observer bandwidth lambda_i (1/s) times h at most this (the observers are
#: advanced exactly for held inputs; their estimate feeds the next command): Case 2 at 5 ms
#: diverged with the jump's lambda2 = 600 (3.0), tracked at 200 (1.0, 0.99 cm); at 50 ms
#: lambda2 = 100 (5.0) diverged, 20 (1.0) tracked
SAMPLE_OBSERVER = 1.0
#: est_radius's joint (rho, b) filter (Controller._adapt_radius): the prior deviation of rho
#: (the +-20 % a radius may be off), of the disturbance b (m/s^2), b's bandwidth (rad/s: it
#: follows Case 1's current d2 = sin(t/2) + 1), rho's drift intensity (1/s) and the
#: residual's noise density at est_radius_rate = 1 ((m/s^2)^2 s; the density is RADIUS_NOISE /
#: est_radius_rate, 0.1 at the default 0.5). Chosen over b's bandwidth 0.3 and 3 rad/s, the
#: density x10 and the deformation-carrying regressor on q (docs/robustness.md, "Reversing
#: and zero-mean references")
RADIUS_SIGMA = 0.2
RADIUS_BIAS_SIGMA = 3.0
RADIUS_BIAS_BW = 1.0
RADIUS_DRIFT = 1e-4
RADIUS_NOISE = 0.05
#: with shaping_T: a reference whose position moves more than this (m) between two instants
#: beyond its rate's trapezoidal integral has stepped (a set point): the prescribed transient
#: starts again from the current state (a consistent reference sampled at 1 ms never comes
#: near it: x1d'' = 1e5 m/s^2 would be needed; a ramp of 1 m/s given without its rate moves 1 mm)
REF_JUMP = 0.05
#: trajectory_case 0 without rates: the bandwidth (rad/s) of the observer that estimates x1d',
#: x1d'' from x1d (Controller._reference_rates)
REF_RATE_BW = 10.0
#: ref_rates: a reference given without rates that moves faster than this (m/s) between two
#: instants has stepped (a set point; the vehicle's paths move at ~1 m/s, a 1 m step of a table
#: interpolated over its 5 ms sample at 200 m/s; at 5 m/s a 2 cm step interpolated so went
#: through the observer as a 4 m/s ramp, and A-BTSMC diverged on the rate's spike)
REF_SPEED = 3.0
#: the reference's speed (m/s) from which the vehicle travels: below it est_radius does not
#: adapt and D10's fast observer does not act.
#: est_radius: a radius error shows as a cable-deformation error that grows with the travel,
#: a disturbance does not; while the vehicle stands the two are confounded, and the gradient
#: drove rho to whatever explained the disturbance (station keeping at x1d = 0 behind the row-2
#: noise under Case 1's disturbances: rho 1 -> 0.76 in 1 s, then the loop diverged, 348 m;
#: 0.128 cm gated).
#: The fast observer answers a disturbance step during travel (Case 2's switch); standing
#: still its kick at the start (the detector answering the start's d2) set off a 7.8 Hz limit
#: cycle of the winch behind the realistic suite (station keeping: 365 N.m RMS in 7 of 9 sensor
#: seeds; gated 12.5-13.5 N.m in 8 of 9)
TRAVEL_MIN_SPEED = 0.1


def _inner_loop(vals: dict, kind: str) -> tuple:
    """(the gains of the inner loops, their bandwidth w_inner in 1/s): k3 and the last step
    (tau and lambda, w_inner = tau + lambda; k6 for I-BC), with the robust terms' decay
    rates (A-BTSMC's n_i, the others' a_i)."""
    names = ("k3", "k6") if kind == "IBC" else ("k3", "tau", "lambda")
    names += ("n_i",) if kind == "ABTSMC" else ("a2", "a4", "a6")
    return names, (vals["k6"] if kind == "IBC" else vals["tau"] + vals["lambda"])


def _scale_inner(vals: dict, kind: str, c: float) -> dict:
    names, _ = _inner_loop(vals, kind)
    out = dict(vals)
    for name in names:
        out[name] = vals[name] * c
    return out


def actuator_scaled(vals: dict, kind: str) -> dict:
    """The gains with the inner loops (k3 and the last step: tau and lambda, k6 for I-BC)
    scaled by c = min(1, ACT_SEPARATION * 2 pi act_bw / w_inner), w_inner = tau + lambda
    (k6 for I-BC), so that the loop that the actuator closes stays within its bandwidth;
    act_bw = 0 (ideal actuator): unchanged. Measured in docs/robustness.md: the tuned inner
    loops (45 1/s) through the 24.8 Hz HydraulicWinch diverge in Case 2 at a scale >= 0.55
    and track at <= 0.45. The robust terms' decay rates (A-BTSMC's n_i of tau_i e^{-n_i t},
    the others' a_i of c_i e^{-a_i t}, 1/s) are rates of the last step too and take the same
    scale: the boundary layer shrinks, and the term stiffens towards a switch, no faster than
    the slowed loop (A-BTSMC's layer vanishing at the paper's rate chattered through the
    winch at Case 2's 15 s switch and diverged)."""
    bw = vals["act_bw"]
    if bw <= 0.0:
        return vals
    _, w_inner = _inner_loop(vals, kind)
    return _scale_inner(vals, kind, min(1.0, ACT_SEPARATION * 2.0 * math.pi * bw / w_inner))


def limit_scaled(vals: dict) -> dict:
    """D15 (lever limit_rule): the gains for a torque limit tau_m below TAU_M_DESIGN, with
    the integral sliding surface's lambda (1/s) times (tau_m / TAU_M_DESIGN)^2; `vals` as
    `actuator_scaled` returns them. The integral of s = z + lambda I winds up while the
    command is saturated, and a weaker winch saturates longer at Case 2's 15 s switch: at
    300 N.m told, the tuned I-BTSMC diverged (lambda = 10..15 tracked, 18 and 22 diverged;
    the rule's 10.8: 1.29 cm, 2.10 cm behind the row-2 noise). I-BC has no integral surface.
    At TAU_M_DESIGN and above, or behind an actuator whose bandwidth is told (act_bw > 0):
    unchanged (the same dict). There the cascade rule has slowed lambda already (30 -> 10.4
    1/s at 24.8 Hz), and the rule's further factor cost 0.8-3.1 cm through the hydraulic
    winch at 300 and 200 N.m, Case 2 and realistic Case 2 (docs/robustness.md, a weaker
    winch)."""
    tm = vals["tau_m"]
    if not vals["limit_rule"] or tm >= TAU_M_DESIGN or vals["act_bw"] > 0.0:
        return vals
    return dict(vals, **{"lambda": vals["lambda"] * (tm / TAU_M_DESIGN) ** 2})


def _sample_lag(vals: dict, h: float) -> float:
    """The lag (s) that D13 budgets: the hold's h/2 plus the actuator's time constant
    1 / (2 pi act_bw) (0 for the ideal torque source)."""
    bw = vals["act_bw"]
    return 0.5 * h + (1.0 / (2.0 * math.pi * bw) if bw > 0.0 else 0.0)


def sample_scaled(vals: dict, kind: str, h: float) -> dict:
    """D13 (lever sample_rule): the gains for a controller sampled every h seconds (its
    communication step; the command held in between); `vals` as `actuator_scaled` returns
    them. The inner loops (as `actuator_scaled` names them) scaled by c = min(1, w_max /
    w_inner), w_max = (SAMPLE_SEPARATION / 2) / (h/2 + 1 / (2 pi act_bw)): the phase that the
    hold's delay h/2 and the actuator's lag cost at the loop's bandwidth kept within
    SAMPLE_SEPARATION / 2 rad (for the ideal actuator w_inner h <= SAMPLE_SEPARATION); every
    observer bandwidth lambda_i capped at SAMPLE_OBSERVER / h (the vehicle observer's jump
    factor est_jump_lambda with it: lambda2 est_jump_lambda h <= SAMPLE_OBSERVER). A loop
    much faster than its sampling sees the hold as a delay and the hold of a saturated
    command as a late reversal: the tuned gains diverged in Case 2 from h = 5 ms (the jump's
    600 1/s observer) and 10 ms (the 45 1/s inner loop), in Case 1 from 20 ms, through the
    24.8 Hz winch in Case 2 at 10 ms (docs/robustness.md, "Communication step"). For h up
    to `sample_free(vals)` (1.67 ms for the tuned I-BTSMC, whose jump observer is the
    fastest rate; 1.6 ms through the winch): unchanged."""
    _, w_inner = _inner_loop(vals, kind)
    c = 0.5 * SAMPLE_SEPARATION / (_sample_lag(vals, h) * w_inner)
    out = _scale_inner(vals, kind, c) if c < 1.0 else dict(vals)
    cap = SAMPLE_OBSERVER / h
    for name in ("lambda2", "lambda4", "lambda6"):
        if out[name] > cap:
            out[name] = cap
    if out["lambda2"] * out["est_jump_lambda"] > cap:
        out["est_jump_lambda"] = max(1.0, cap / out["lambda2"])
    return out


def sample_free(vals: dict, kind: str) -> float:
    """The longest sample period (s) for which `sample_scaled` leaves vals (as
    `actuator_scaled` returns them) unchanged."""
    _, w_inner = _inner_loop(vals, kind)
    lam = max(vals["lambda2"] * max(1.0, vals["est_jump_lambda"]), vals["lambda4"],
              vals["lambda6"])
    h_inner = 2.0 * (0.5 * SAMPLE_SEPARATION / w_inner - _sample_lag(vals, 0.0))
    return max(0.0, min(h_inner, SAMPLE_OBSERVER / lam))


def preset_values(kind: str, preset: str) -> dict:
    """All gains and levers of a preset for controller `kind`."""
    if kind not in KINDS:
        raise ValueError(f"controller kind '{kind}' is not one of {', '.join(KINDS)}")
    if preset not in PRESETS:
        raise ValueError(f"parameter preset = '{preset}' is not one of {', '.join(PRESETS)}")
    vals = dict(PAPER_GAINS)
    vals.update(PAPER_LEVERS)
    if preset == "tuned":
        vals.update(TUNED_DEVIATIONS[kind])
    return vals


def validate_values(vals: dict) -> None:
    """Raise ValueError naming the first parameter outside the paper's stated range."""
    for name in GAIN_NAMES:
        v = vals[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"parameter {name} = {v!r} is not a number")
        if not math.isfinite(v):
            raise ValueError(f"parameter {name} = {v} is not finite")
        if name in _POSITIVE and v <= 0.0:
            raise ValueError(f"parameter {name} = {v} must be > 0")
    if not 0.0 < vals["r"] < 1.0:
        raise ValueError(f"parameter r = {vals['r']} must lie in (0, 1)")
    for name in _NONNEGATIVE:
        if vals[name] < 0.0:
            raise ValueError(f"parameter {name} = {vals[name]} must be >= 0")
    for name in BOOL_NAMES:
        if not isinstance(vals[name], bool):
            raise ValueError(f"parameter {name} = {vals[name]!r} is not a boolean")
    for name in ("est_jump_q", "est_jump_lambda"):
        if not (vals[name] >= 1.0 and math.isfinite(vals[name])):
            raise ValueError(f"parameter {name} = {vals[name]} must be finite and >= 1")
    if vals["est_do_rate"] and vals["sampled_do_rate"]:
        raise ValueError("parameter est_do_rate = true needs sampled_do_rate = false "
                         "(two sources of the observers' rate)")


# ---------------------------------------------------------------------------------------------
def _paper_spec(p: plant.PlantParams) -> ChainSpec:
    def f_even(x):
        f2, f4, f6 = plant.known_f(x, p)
        return {2: f2, 4: f4, 6: f6}
    return ChainSpec(n=6, f_even=f_even, g=p.g)


def _true_spec(p: plant.PlantParams) -> ChainSpec:
    m, R = p.mass, p.R
    cda = p.Cd * p.rho * p.A

    def coords(x):
        return (x[0], x[1], plant.nominal_accelerations(x, 0.0, p)[0], x[5])

    def f_even(x):
        return {2: 0.0, 4: plant.known_f(x, p)[2]}

    def b_odd(x):
        d1 = R * x[4] - x[0]
        return {3: (p.K11 + 3.0 * p.K12 * d1 * d1) * R / m}

    def f_odd(x, est):
        d1 = R * x[4] - x[0]
        d2 = x[0] - R * x[2]
        k1 = p.K11 + 3.0 * p.K12 * d1 * d1
        k2 = p.K21 + 3.0 * p.K22 * d2 * d2
        a2 = plant.nominal_accelerations(x, 0.0, p)[0]
        x2dot = a2 + est.get(2, 0.0)
        return {3: (-k1 * x[1] - k2 * (x[1] - R * x[3]) - cda * abs(x[1]) * x2dot) / m}

    def flow(t, x, est, tau_s, aux):
        a2, a4, a6 = plant.nominal_accelerations(x, tau_s, p)
        return (x[1], a2 + est.get(2, 0.0), x[3], a4 + aux["d4_hat"],
                x[5], a6 + est.get(4, 0.0))

    def rbf_input(i, x):
        # step 2 sees the vehicle's own states x1, x2 (x-bar_2 of backstepping): a dependence
        # of alpha_2 on x5 or x6 would put x6' (and so u) into x6d' (lever rbf_inputs)
        return (x[0], x[1]) if i == 2 else x

    return ChainSpec(n=4, f_even=f_even, g=p.g, coords=coords, b_odd=b_odd, f_odd=f_odd,
                     flow=flow, rbf_input=rbf_input, aux_names=("d4_hat",), n_states=6)


def _core_gains(vals: dict, true_chain: bool) -> dict:
    """Gains keyed by the chain's step numbers (the true chain's step 4 is the plant's step 6)."""
    g = dict(vals)
    if true_chain:
        for a, b in (("lambda4", "lambda6"), ("r41", "r61"), ("r42", "r62"), ("r44", "r64"),
                     ("c4", "c6"), ("a4", "a6"), ("alpha4", "alpha6"), ("beta4", "beta6"),
                     ("zeta4", "zeta6"), ("k4", "k6")):
            g[a] = vals[b]
    else:
        g["r62"] = vals["r62"]
    return g


def _rbf(vals: dict, n_inputs: int) -> RRBFNN:
    """5 nodes (Sec. IV.A) on inputs (x1, x2, ...) up to n_inputs, positions scaled by
    rbf_pos_scale and rates by rbf_rate_scale, centres on the diagonal of the tracking motion."""
    m = 5
    pos = tuple(range(0, n_inputs, 2))
    centres = default_centres(m, n_inputs, pos, vals["rbf_rate_level"])
    for j in range(m):
        for i in pos:
            centres[j][i] = vals[f"rbf_c{j + 1}"]
    scale = [vals["rbf_pos_scale"] if i % 2 == 0 else vals["rbf_rate_scale"] for i in range(n_inputs)]
    return RRBFNN(centres, [vals["rbf_width"]] * m, scale, vals["v"], vals["rbf_y_scale"])


def _rbfs(vals: dict, true_chain: bool) -> dict:
    if true_chain:
        return {2: _rbf(vals, 2), 4: _rbf(vals, 6)}
    return {i: _rbf(vals, 6) for i in (2, 4, 6)}


class Controller:
    """One controller instance (see the module docstring for the API)."""

    def __init__(self, kind: str, vals: dict, trajectory_case: int = 1,
                 params: Optional[plant.PlantParams] = None):
        validate_values(vals)
        if trajectory_case not in (0, 1, 2):
            raise ValueError(f"parameter trajectory_case = {trajectory_case} is not 0, 1 or 2")
        self.kind = kind
        self.vals = dict(vals)
        self.case = trajectory_case
        # D14: the half-width of the preview, where the built-in reference has steps to smooth
        self._preview = (float(vals["ref_preview"]) if vals["ref_preview"] > 0.0
                         and acceleration_steps(trajectory_case) else 0.0)
        self.p = params or plant.PlantParams()
        self.true_chain = bool(vals["true_chain"])
        self.mon = {"phi4": 0.0, "d4_hat": 0.0}
        self._mon_gain = (None, 0.0)   # (dt, (1 - e^(-lambda4 dt)) / lambda4)
        opt = ChainOptions(method="BC" if kind == "IBC" else "ITSMC",
                           estimator="ADAPTIVE" if kind == "ABTSMC" else "IE",
                           derivative="exact" if vals["exact_derivatives"] else "adaptive",
                           leakage=float(vals["leakage"]), aw_start=bool(vals["aw_start"]),
                           anti_windup=bool(vals["anti_windup"]),
                           sampled_do_rate=bool(vals["sampled_do_rate"]),
                           clamp_integral=bool(vals["clamp_integral"]),
                           use_rbf=bool(vals["use_rbf"]),
                           use_robust_term=bool(vals["use_robust_term"]),
                           use_observer=bool(vals["use_observer"]),
                           use_terminal_term=bool(vals["use_terminal_term"]),
                           use_integral=bool(vals["use_integral"]),
                           uncertainty_input=bool(vals["est_do_rate"] and vals["state_estimator"]))
        self._spec = _true_spec(self.p) if self.true_chain else _paper_spec(self.p)
        self._opt = opt
        self._rbfs = _rbfs(vals, self.true_chain) if opt.estimator == "IE" else None
        # D13: the gains for the sample period; until a step longer than h_design arrives, the
        # preset's (advance() rebuilds the chain for a longer one)
        self._sample_rule = bool(vals["sample_rule"])
        # D17: the torque limit found (None: tau_m's), the largest torque delivered, and the
        # plateau test's [plateau steps, last |tau_s|, last u, steps tau_s changed in a row,
        # whether it had before this plateau, steps seen]
        self._limit_id = bool(vals["limit_id"])
        self.tau_lim = None
        self._tau_peak = 0.0
        self._lim_test = [0, 0.0, 0.0, 0, False, 0]
        self._u_last = 0.0
        self.h_design = sample_free(limit_scaled(actuator_scaled(vals, kind)), kind)
        self.sample_note = None   # what the last rebuild for a longer step changed (logged)
        h0 = vals["sample_period"]
        if self._sample_rule and h0 > self.h_design:   # declared: the gains for it at once
            self.core = self._make_core(h0)
            self.h_design = h0
        else:
            self.core = self._make_core(None)
        self.est = None
        if vals["state_estimator"]:
            self.est = StateEstimator(self.p, vals["est_sigma_pos"], vals["est_sigma_rate"],
                                      vals["est_q_acc"],
                                      (vals["est_q2"], vals["est_q4"], vals["est_q6"]),
                                      order=2 if vals["est_ramp"] else 1,
                                      adaptive=bool(vals["est_adaptive"]),
                                      window=vals["est_noise_window"],
                                      delays=[vals[f"est_delay{i}"] for i in range(1, 7)],
                                      jump_q=vals["est_jump_q"] if vals["est_jump"] else 1.0,
                                      jump_level=vals["est_jump_level"],
                                      jump_window=vals["est_jump_window"],
                                      jump_hold=vals["est_jump_hold"],
                                      identify_delay=bool(vals["est_delay_id"]))
        self._do_rate = bool(vals["est_do_rate"]) and self.est is not None
        self._read_ahead = bool(vals["read_ahead"]) and self.est is not None
        self._radius = bool(vals["est_radius"]) and self.est is not None
        self._ref_rates = bool(vals["ref_rates"]) and self.case == 0
        self.rho = 1.0          # est_radius: the angle scale R_true / R
        self._rho_kf = None     # est_radius: (b, P_rr, P_rb, P_bb) of the joint (rho, b) filter
        self._y = None          # the last raw measurement (the estimator's noise monitor)
        self._last = None
        self._again = None      # ((t, x, ref), chain state x, x1d..) of the last output()
        self._ref_rate = 0.0    # x1d' of the last output() (est_radius adapts while it moves)
        # the outputs taken from the chain's compiled results, by position
        off, n = self.core._off, self.core.n
        if self.true_chain:   # z4, z5, d4_hat, IE4 are not chain values here
            names = {"z2": ("z", 2), "z3": ("z", 3), "z6": ("z", 4), "d2_hat": ("dhat", 2),
                     "d6_hat": ("dhat", 4), "IE2": ("IE", 2), "IE6": ("IE", 4)}
        else:
            names = {**{f"z{i}": ("z", i) for i in range(2, n + 1)},
                     **{f"d{i}_hat": ("dhat", i) for i in (2, 4, 6)},
                     **{f"IE{i}": ("IE", i) for i in (2, 4, 6)}}
        pos = [off[kind] + (i - 1 if kind == "z" else i // 2 - 1) for kind, i in names.values()]
        self._out_names = tuple(names)
        self._pick = operator.itemgetter(*pos)
        self._jw = self.core.idx["w"]

    def _gains_for(self, h: Optional[float]) -> tuple:
        """(the chain's gains, the jump observer's fast gains or None) of the parameters (the
        actuator's scaling, D8) and, for a sample period h (D13; None: the parameters' own),
        sample_scaled."""
        vals, kind, opt = self.vals, self.kind, self._opt
        if self.tau_lim is not None:   # D17: the winch's own limit, found below tau_m
            vals = dict(vals, tau_m=self.tau_lim)
        g = limit_scaled(actuator_scaled(vals, kind))
        if h is not None:
            g = sample_scaled(g, kind, h)
        gains = _core_gains(g, self.true_chain)
        if self._sample_rule:   # D13: a robust term's slope at z = 0 at most the inner loop's
            gains["slope_max"] = _inner_loop(g, kind)[1]   # bandwidth (as scaled for h, D8)
        # D10: the vehicle observer's bandwidth raised while a jump of d2 shows (est_jump_lambda),
        # not behind a vehicle position later than that bandwidth's time constant
        jump = (vals["state_estimator"] and vals["est_jump"]
                and g["est_jump_lambda"] > 1.0 and opt.estimator == "IE" and opt.use_observer
                and (gains["lambda2"] * g["est_jump_lambda"] * vals["est_delay1"]
                     <= JUMP_LAMBDA_LATENCY))
        del gains["est_jump_lambda"]   # the chain has it as its fast gains, or not at all
        return gains, ({"lambda2": gains["lambda2"] * g["est_jump_lambda"]} if jump else None)

    def _make_core(self, h: Optional[float], gains_fast: Optional[tuple] = None) -> ChainCore:
        """The chain with `_gains_for(h)` (or the gains_fast given); sets the jump observer's
        switch (D10) for those gains."""
        vals, kind = self.vals, self.kind
        gains, fast = self._gains_for(h) if gains_fast is None else gains_fast
        self._jump_lambda = fast is not None
        self._core_h = h
        try:   # what determines the chain: the kind, every parameter, the known model, h
            key = ((kind, tuple(sorted(vals.items())), self.p) + (() if h is None else (h,))
                   + (() if self.tau_lim is None else ("tau_lim", self.tau_lim)))
            hash(key)
        except TypeError:
            key = None
        self._chain_gains, self._fast_gains = gains, fast
        return ChainCore(self._spec, gains, self._opt, self._rbfs, fast_gains=fast,
                         trace_key=key)

    def _resample(self, h: float) -> None:
        """D13: the chain rebuilt for the sample period h (longer than the gains were made
        for), its states carried over bumplessly: each observer's d_i_hat = phi_i + lambda_i
        xi_i and the sliding surface's lambda I keep their values at the last output's state;
        then the last output() again with the new gains (the command already held over this
        step was made with the old ones). Gains that the longer step leaves as they were (a
        controller without the jump observer up to 5 ms): nothing is rebuilt."""
        self.h_design = h
        old_gains = self._chain_gains
        if not self._remake_chain(h, self._gains_for(h)):
            return
        c = self._chain_gains["k3"] / old_gains["k3"]
        new = self.core
        self.sample_note = (f"communication step {h:.6g} s: gains made for it (sample_rule, "
                            f"D13): inner loops x {c:.3g} of before, vehicle observer lambda2 "
                            f"{self._chain_gains['lambda2']:.4g} 1/s"
                            + (f" (jump {new._lams[True][2]:.4g} 1/s)" if new._switching
                               else ", no jump observer"))

    def _remake_chain(self, h: Optional[float], gf: tuple) -> bool:
        """The chain rebuilt with the gains gf (for the sample period h, None: the
        parameters' own), its states carried over bumplessly (see `_resample`), and the last
        output() redone with it; False, and nothing done, when gf are its gains already."""
        if gf == (self._chain_gains, self._fast_gains):
            return False
        old, old_gains = self.core, self._chain_gains
        new = self._make_core(h, gf)
        S = list(old.S)
        t, x = self._last
        xi = old._coords(x)
        for i in range(2, new.n + 1, 2):
            j = new.idx.get(f"phi{i}")
            if j is not None:
                S[j] += (old.lam(i) - new.lam(i)) * xi[i - 1]
        la, lb = old_gains["lambda"], self._chain_gains["lambda"]
        if la != lb and lb > 0.0:
            S[new.idx["I"]] *= la / lb
        new.set_states(S)
        new.aux = dict(old.aux)
        new._tau_prev = old._tau_prev
        new._dhat_prev, new._dhat_rate = old._dhat_prev, dict(old._dhat_rate)
        self.core = new
        self._again = None
        self.output(*self._last_call)
        return True

    def _identify_limit(self, tau_meas: float, dt: float) -> None:
        """D17 (lever limit_id): the winch's own torque limit from the delivered torque
        tau_meas (N.m, the input tau_s of this instant) against the commands u of this instant
        and the one before (the delivered torque of t_k is the command of t_k-1 under a
        Gauss-Seidel host, of t_k under others): a plateau below tau_m (LIMIT_* above) is a
        limit; the limit is at least the largest torque delivered so far (a winch that later
        delivers more than the limit found remakes the gains for that). The gains are remade
        as `limit_scaled` makes them for a told tau_m, the chain's states carried over
        bumplessly, and the last output() redone with them (the command held over this step
        was made with the old ones), as D13 does."""
        a = abs(tau_meas)
        if a > self._tau_peak:
            self._tau_peak = a
        u = self._u_last
        n, a_prev, u_prev, changed, fresh, seen = self._lim_test
        tm = self.vals["tau_m"]
        beyond = a * (1.0 + LIMIT_MARGIN)
        if (LIMIT_MIN * tm <= a < LIMIT_TOP * tm and u * tau_meas > 0.0
                and u_prev * tau_meas > 0.0 and abs(u) > beyond and abs(u_prev) > beyond
                and abs(a - a_prev) <= LIMIT_FLAT * a and abs(u - u_prev) > LIMIT_FLAT * abs(u)):
            if n == 0:   # a fresh channel until now, or one that holds its samples
                fresh = changed >= (LIMIT_FRESH if seen > LIMIT_FRESH else seen - 1)
            n += 1
        else:
            n = 0
        self._lim_test = [n, a, u, 0 if a == a_prev else changed + 1, fresh, seen + 1]
        lim = self.tau_lim
        if n >= LIMIT_CONFIRM_MIN and fresh and n >= round(LIMIT_CONFIRM_S / dt):
            found = a if a > self._tau_peak else self._tau_peak
        elif lim is not None and self._tau_peak > lim * (1.0 + LIMIT_REBUILD):
            found = self._tau_peak   # delivered more than the limit found: it is higher
        else:
            return
        if found >= LIMIT_TOP * tm:
            found = None             # the told limit after all
        if found == lim or (found is not None and lim is not None
                            and abs(found - lim) <= LIMIT_REBUILD * lim):
            return
        la = self._chain_gains.get("lambda")
        self.tau_lim = found
        if not self._remake_chain(self._core_h, self._gains_for(self._core_h)):
            return   # the same gains for this limit (behind a told actuator: limit_scaled)
        lb = self._chain_gains.get("lambda")
        self.sample_note = (f"torque limit {tm if found is None else found:.6g} N.m found from the "
                            f"delivered torque (limit_id, D17; tau_m = {tm:.6g} N.m): gains made "
                            f"for it" + ("" if la is None or la == lb else
                                         f", integral surface lambda {la:.4g} -> {lb:.4g} 1/s"))

    # -- API ---------------------------------------------------------------------------------
    def reset(self, t0: float, x0: Sequence[float]) -> None:
        if self.tau_lim is not None:   # D17: a new run starts from the told limit
            self.tau_lim = None
            self.core = self._make_core(self._core_h)
        self._tau_peak = 0.0
        self._lim_test = [0, 0.0, 0.0, 0, False, 0]
        self.core.reset(t0, x0)
        if self.est is not None:
            self.est.reset(x0)
        self._est_post = None
        self.rho = 1.0
        self._rho_kf = None
        self.mon["phi4"] = -self.vals["lambda4"] * x0[3]
        self.mon["d4_hat"] = 0.0
        self._last = None
        self._again = None
        self._t0 = float(t0)
        self._e0 = None     # initial tracking error, fixed at the first output()
        self._ref_out = None    # (t, x1d, x1d') of the last output()
        self._ref_prev = None   # the same of the last instant advance() committed
        self._shaped_out = None   # (t, x1r, x1r', x1r'') the chain tracked at the last
        self._shaped_last = None  # output(), and at the last committed instant
        self._e0_from = None      # a restart's (x1r, x1r', x1r'') to shape from, else the state
        self._ref_given = False   # trajectory_case 0: the importer has given x1d' or x1d''
        self._ref_obs = None      # [x1d, x1d', x1d''] estimated while they are not given

    def output(self, t: float, x: Sequence[float],
               ref: Optional[tuple[float, float, float]] = None,
               tau_s: Optional[float] = None, measured: bool = True) -> dict:
        builtin = ref is None
        if builtin:
            if self.case == 0:
                raise ValueError("trajectory_case = 0 needs an external reference")
            ref = reference(t, self.case)
        if not math.isfinite(sum(x) + sum(ref) + (0.0 if tau_s is None else tau_s)):
            _raise_non_finite(t, (*x, *ref, 0.0 if tau_s is None else tau_s))
        x = list(map(float, x))
        self._last_call = (t, x, ref, tau_s, measured)
        # (read ahead, the state is the prediction's: the inputs x do not enter)
        key = (t, x, ref) if measured else (t, None, ref)
        again = self._again
        if again is not None and again[0] == key:
            # the same instant and inputs, another measured torque (a master that sets tau_s
            # after reading u): everything before the torque terms is a function of (t, x,
            # ref) and of states that only advance() moves, so only those terms are redone
            return self._outputs(self.core.retorque(tau_s), again[1], again[2], t)
        if self._ref_rates and not self._ref_given:
            ref = self._reference_rates(ref)
        unc = wts = None
        if self.est is not None:   # the chain sees the estimate, not the raw measurement
            if measured:
                self._correct(x)
            else:                      # read ahead of the measurement: the prior
                e = self.est
                self._est_post = (list(e.x), list(e.d), list(e.dd))
            x, dh = self._est_post[0], self._est_post[1]
            if self._do_rate:      # the estimator's uncertainties give the observers' rate
                # the rate channels' noise as the filter counts it (a slow or late channel
                # leaves the rate, and d_hat, to the position: its weight falls with it)
                s0 = self.vals["est_rate_sigma"]
                w2 = 1.0 / (1.0 + (self.est.rate_sigma(0) / s0) ** 2)
                if self.true_chain:
                    unc, wts = {2: dh[0]}, {2: w2}
                else:
                    w4 = 1.0 / (1.0 + (self.est.rate_sigma(1) / s0) ** 2)
                    unc, wts = {2: dh[0], 4: dh[1]}, {2: w2, 4: w4}
        ref = self._reference_step(t, ref)
        ref_d = ref
        if builtin and self._preview:   # D14: x1d convolved near its switches
            c = preview_correction(t, self.case, self._preview, self.core.n)
            if c is not None:
                ref = (ref[0] + c[0], ref[1] + c[1], ref[2] + c[2], *c[3:])
        T = self.vals["shaping_T"]
        if T > 0.0:
            ref = self._shaped(t, x, ref, T)
            self._shaped_out = (t, ref[0], ref[1], ref[2])
        if self.true_chain:
            self.mon["d4_hat"] = self.mon["phi4"] + self.vals["lambda4"] * x[3]
        if self._jump_lambda:      # D10: the fast observer while the filter's fast gains act
            est = self.est
            self.core.set_fast(est.jump[0] > JUMP_LAMBDA_WEIGHT
                               and est.jump_boost() >= 0.5 * est.jump_q
                               and abs(ref_d[1]) >= TRAVEL_MIN_SPEED, x)
        if self.est is not None and self.vals["estimator_do"]:
            self._inject_dhat(x, dh)
        if self.true_chain:   # the monitor's estimate enters the flow of the derivatives
            self.core.aux["d4_hat"] = self.mon["d4_hat"]
        res = self.core.output(t, x, ref, tau_meas=tau_s, uncertainty=unc, rate_weight=wts)
        self._again = (key, x, ref_d)
        self._ref_rate = ref_d[1]
        return self._outputs(res, x, ref_d, t)

    def can_read_ahead(self) -> bool:
        """Lever read_ahead (D16): whether output(..., measured=False) is used, and has a
        prediction to evaluate at (the estimator, once it has predicted)."""
        return self._read_ahead and self.est.started

    def _correct(self, y_raw: list) -> None:
        """The estimator's posterior for the measured x1..x6 y_raw, kept for advance() (the
        angles as the nominal radius sees the cables, est_radius); y_raw is the noise
        monitor's input, the measurement itself."""
        self._y = y_raw
        x = y_raw
        if self._radius:
            r = self.rho
            x = [x[0], x[1], r * x[2], r * x[3], r * x[4], r * x[5]]
        self._est_post = self.est.correct(x, y_raw)

    def _outputs(self, res, x, ref_d, t) -> dict:
        """The outputs of the chain's result res at the state x the chain used and the
        reference ref_d (z1 = x1 - x1d)."""
        o = res.o
        # the output z1 is the tracking error x1 - x1d itself
        out = {"u": res.u, "z1": x[0] - ref_d[0], "s": res.s, "w": self.core.S[self._jw]}
        out.update(zip(self._out_names, self._pick(o)))
        if self.true_chain:
            d4 = self.mon["d4_hat"]
            out.update(z4=0.0, z5=0.0, d4_hat=d4, IE4=d4)
        out["tau_s_used"] = res.tau_s
        self._tau_used = res.tau_s   # the applied torque (sat(u) or the measured tau_s)
        self._u_last = res.u         # the command (D17's plateau test)
        if not math.isfinite(sum(out.values())):   # one check; then name the output
            for k in OUTPUT_NAMES:
                if not math.isfinite(out[k]):
                    raise FloatingPointError(f"controller output {k} is not finite at t = {t:.9g} s")
        self._last = (t, x)
        return out

    def _reference_step(self, t, ref):
        """A step of the reference (a set point, not its rate's integral: x1d moving more
        than REF_JUMP beyond the trapezoid of its rates since the last instant, or, its rates
        estimated, faster than REF_SPEED): D4's transient is prescribed again from here,
        starting where the shaped reference of the last instant was heading (its value, rate
        and acceleration carried on), so the chain's commands do not jump; estimated rates are
        set to rest. Records (t, x1d, x1d') for the next instant's test and the rate observer.
        A function of the inputs and of what advance() committed: output() stays pure."""
        prev = self._ref_prev
        estimated = self._ref_rates and not self._ref_given
        if prev is not None and t > prev[0]:
            if estimated:   # a step moves faster than any path the vehicle follows
                jump = abs(ref[0] - prev[1]) > REF_SPEED * (t - prev[0])
            else:
                jump = abs(ref[0] - prev[1] - 0.5 * (t - prev[0]) * (prev[2] + ref[1])) > REF_JUMP
            if jump:
                sp = self._shaped_last
                if sp is not None:
                    h = t - sp[0]
                    self._e0_from = (sp[1] + h * (sp[2] + 0.5 * h * sp[3]), sp[2] + h * sp[3],
                                     sp[3])
                self._t0, self._e0 = t, None
                if estimated:   # a set point is at rest
                    self._ref_obs = [ref[0], 0.0, 0.0]
                    ref = (ref[0], 0.0, 0.0)
        self._ref_out = (t, ref[0], ref[1])
        return ref

    def _reference_rates(self, ref):
        """trajectory_case 0 with x1d' and x1d'' left at 0 (an importer that connects the
        position only: a sampled path, set points): the chain's exact derivatives need the
        rates, so they are estimated from x1d by a third-order observer with a triple pole at
        -REF_RATE_BW (zero lag for ramps and parabolas; `_advance_reference_rates`). Once the
        importer gives a rate that is not 0, the given rates are used from then on."""
        if ref[1] != 0.0 or ref[2] != 0.0:
            self._ref_given = True
            return ref
        ob = self._ref_obs
        return ref if ob is None else (ref[0], ob[1], ob[2])

    def _advance_reference_rates(self, x1d: float, dt: float) -> None:
        """The observer of x1d', x1d'' over one step (forward Euler, REF_RATE_BW dt << 1):
        p' = v + 3 w e, v' = a + 3 w^2 e, a' = w^3 e, e = x1d - p."""
        ob = self._ref_obs
        if ob is None:
            ob = self._ref_obs = [x1d, 0.0, 0.0]
        w = REF_RATE_BW
        e = x1d - ob[0]
        ob[0] += dt * (ob[1] + 3.0 * w * e)
        ob[1] += dt * (ob[2] + 3.0 * w * w * e)
        ob[2] += dt * (w * w * w * e)

    def _adapt_radius(self, dt: float) -> None:
        """Lever est_radius: the angle scale rho = R_true / R and the vehicle's slowly varying
        disturbance b estimated together from the estimator's acceleration residual d2_hat.
        Angles off by rho / rho_hat make the model's cable deformations R q - x err by
        (rho - rho_hat) R q, which during travel is (rho - rho_hat) x1 on both cables, so the
        model's vehicle force errs by phi (rho - rho_hat), phi = (k1 + k2) x1_hat / (M + dM)
        (k_i the local stiffnesses K_i1 + 3 K_i2 delta_i^2): y = d2_hat + phi rho_hat = phi rho
        + b. A two-state Kalman filter on that regression (rho a near-constant of prior
        deviation RADIUS_SIGMA, b a random walk of bandwidth RADIUS_BIAS_BW) gives rho only the
        part of the residual that follows the travel; a residual that stays while x1 moves is
        a disturbance. (The normalised gradient before it, rho' = gamma phi d2_hat / (1 +
        phi^2) on the angles q, took every residual for a radius error: behind the row-2
        noise rho_hat 1 -> 0.78 within 2 s of a reverse ramp x1d = -0.5 t against Case 1's
        current, 0.5 on x1d = 0.5 sin t, and both diverged; docs/robustness.md.) The regressor
        is the travel, not q: q also carries the deformation that the disturbance's force
        itself sets, which would make phi follow the disturbance. rho is kept in [0.5, 2]."""
        gamma = self.vals["est_radius_rate"]
        if gamma <= 0.0:    # gamma = 0: the scale held at the nominal radius
            return
        p = self.p
        xh, dh = self._est_post[0], self._est_post[1]
        e1 = p.R * xh[4] - xh[0]
        e2 = xh[0] - p.R * xh[2]
        k1 = p.K11 + 3.0 * p.K12 * e1 * e1
        k2 = p.K21 + 3.0 * p.K22 * e2 * e2
        phi = (k1 + k2) * xh[0] / p.mass
        kf = self._rho_kf
        if kf is None:      # b starts at the first residual: the disturbance until phi moves
            kf = [dh[0], RADIUS_SIGMA ** 2, 0.0, RADIUS_BIAS_SIGMA ** 2]
            self._rho_kf = kf
        b, prr, prb, pbb = kf
        rc = RADIUS_NOISE / gamma
        prr += RADIUS_DRIFT * dt
        pbb += RADIUS_BIAS_BW * RADIUS_BIAS_BW * rc * dt
        a = prr * phi + prb
        c = prb * phi + pbb
        si = 1.0 / (phi * a + c + rc / dt)
        nu = dh[0] - b
        r = self.rho + a * si * nu
        b += c * si * nu
        kf[0], kf[1], kf[2], kf[3] = b, prr - a * a * si, prb - a * c * si, pbb - c * c * si
        r = 0.5 if r < 0.5 else (2.0 if r > 2.0 else r)
        # the filter's prior (angles, their rates and accelerations) into the new scale, so
        # that the next innovation does not see the change of scale as a jump of the angles
        f = r / self.rho
        if f != 1.0:
            est = self.est
            for i in (2, 3, 4, 5):
                est.x[i] *= f
            for j in (1, 2):
                est.d[j] *= f
                est.dd[j] *= f
        self.rho = r

    def _inject_dhat(self, x, dh):
        """Lever estimator_do: set each chain observer's state phi_i so that its estimate
        d_i_hat = phi_i + lambda_i xi_i equals the estimator's d_hat of that channel minus the
        network's W_i'Phi_i (the paper's IE_i = W'Phi + eps + d_hat + robust then holds the
        estimator's total uncertainty once). Idempotent in the inputs: output() stays pure.
        (A ChainCore input for external d_hat would replace this; see the README.)"""
        core = self.core
        S, idx = core.S, core.idx
        if core.opt.estimator != "IE":
            if self.true_chain:
                self.mon["d4_hat"] = dh[1]
            return
        xi = core._coords(x)
        chan = {2: dh[0], 4: dh[2]} if self.true_chain else {2: dh[0], 4: dh[1], 6: dh[2]}
        for i, d in chan.items():
            net = core.rbfs[i]
            inp = core.spec.rbf_input(i, x) if core.spec.rbf_input else x
            jW = idx[f"W{i}"]
            yW = RRBFNN.output(S[jW:jW + net.m], net.activations(inp, S[idx[f"y{i}"]]))
            S[idx[f"phi{i}"]] = d - yW - core.lam(i) * xi[i - 1]
        if self.true_chain:
            self.mon["d4_hat"] = dh[1]
            self.mon["phi4"] = dh[1] - self.vals["lambda4"] * x[3]

    def _shaped(self, t, x, ref, T):
        """Transient shaping (lever): the controller tracks x1r = x1d + e(t) with
        e = (A + B s + C s^2) e^{-s}, s = (t - t0)/T, whose value, rate and acceleration at t0
        equal the initial errors of position, velocity and (known) acceleration, so that the
        backstepping errors start at zero and the 1 m initial error is removed along a smooth,
        prescribed transient instead of by a step (e < 1e-5 m for t - t0 > 17 T)."""
        if self._e0 is None:
            if self._e0_from is not None:   # a restart: from the shaped reference's course
                p0, v0r, a0r = self._e0_from
                A, v0, a0 = p0 - ref[0], v0r - ref[1], a0r - ref[2]
            else:                           # the start: from the state (at rest at x(0) = 0)
                A = x[0] - ref[0]
                v0 = x[1] - ref[1]
                a0 = plant.nominal_accelerations(x, 0.0, self.p)[0] - ref[2]
            B = A + v0 * T
            C = 0.5 * (a0 * T * T + 2.0 * B - A)
            self._e0 = (A, B, C)
        A, B, C = self._e0
        sc = max(0.0, t - self._t0) / T
        if sc > 700.0:
            return ref
        ex = math.exp(-sc)
        # d^k/dt^k [P(s) e^-s] = T^-k sum_j C(k, j) P^(j)(s) (-1)^(k-j) e^-s, P quadratic:
        # every derivative the chain's exact derivatives need (x1d up to order n)
        P0, P1, P2 = A + (B + C * sc) * sc, B + 2.0 * C * sc, 2.0 * C
        out = list(ref) + [0.0] * (self.core.n + 1 - len(ref))
        for k, (c0, c1, c2, Tk) in enumerate(self._shape_coef(T)):
            out[k] += (c0 * P0 + c1 * P1 + c2 * P2) * ex * Tk
        return tuple(out)

    def _shape_coef(self, T):
        """(C(k,0) (-1)^k, C(k,1) (-1)^(k-1), C(k,2) (-1)^(k-2), T^-k) for k = 0..n."""
        if getattr(self, "_coef", (None,))[0] != T:
            sg = [1.0, -1.0]
            self._coef = (T, [(sg[k % 2] * math.comb(k, 0), sg[(k - 1) % 2] * math.comb(k, 1),
                               sg[k % 2] * math.comb(k, 2), 1.0 / T ** k)
                              for k in range(self.core.n + 1)])
        return self._coef[1]

    def advance(self, t: float, dt: float, measurement: Optional[Sequence[float]] = None,
                torque: Optional[float] = None) -> None:
        """From t to t + dt, from the last output(). `measurement`: the measured x1..x6 of t
        when that output was read ahead of it (measured = False). `torque`: the delivered
        torque of t (N.m, the input tau_s), for D17's limit (lever limit_id)."""
        if self._last is None:
            raise RuntimeError("advance() before output()")
        if self._sample_rule and dt > self.h_design:
            self._resample(dt)
        if self._limit_id and torque is not None and dt > 0.0 and math.isfinite(torque):
            self._identify_limit(torque, dt)
        if measurement is not None:   # (the outputs of t were read ahead of it: D16)
            if not math.isfinite(sum(measurement)):
                _raise_non_finite(t, measurement)
            self._correct(list(map(float, measurement)))
        self._again = None
        self._ref_prev = self._ref_out
        self._shaped_last = self._shaped_out
        if self._ref_rates and not self._ref_given and self._ref_out is not None:
            self._advance_reference_rates(self._ref_out[1], dt)
        self.core.advance(t, dt)
        if self.est is not None:   # the estimate's prior at t + dt, with the torque applied
            if self._radius:       # the scale of this sample's correction (rho moves below)
                r = self.rho
                self.est.scale = [1.0, 1.0, r, r, r, r]
            self.est.predict(self._est_post, self._tau_used, dt, y=self._y)
            if self._radius and abs(self._ref_rate) >= TRAVEL_MIN_SPEED:
                self._adapt_radius(dt)
        if self.true_chain:   # monitoring observer (40) of d4: exact for held inputs
            x = self._last[1]
            lam = self.vals["lambda4"]
            a4 = plant.accelerations_function(self.p)([*x, 0.0])[1]
            rate = -lam * (a4 + self.mon["d4_hat"])
            if self._mon_gain[0] != dt:
                self._mon_gain = (dt, (1.0 - math.exp(-lam * dt)) / lam)
            self.mon["phi4"] += self._mon_gain[1] * rate
            if not math.isfinite(self.mon["phi4"]):
                raise FloatingPointError(f"controller state phi4 turned non-finite at t = {t + dt:.9g} s")


def _raise_non_finite(t: float, values) -> None:
    """ValueError naming the first input of (x1..x6, x1d, x1d_dot, x1d_ddot, tau_s) in values
    that is not finite."""
    for name, v in zip(("x1", "x2", "x3", "x4", "x5", "x6", "x1d", "x1d_dot", "x1d_ddot",
                        "tau_s"), values):
        if not math.isfinite(v):
            raise ValueError(f"input {name} = {v} is not finite at t = {t:.9g} s")


def make_controller(kind: str, preset: str = "tuned", trajectory_case: int = 1,
                    **overrides) -> Controller:
    """A controller of `kind` (IBTSMC, ABTSMC, IBC) with the gains of `preset` and the named
    overrides (the FMU's parameter names); raises ValueError naming a bad gain."""
    vals = preset_values(kind, preset)
    for name, v in overrides.items():
        if name not in vals:
            raise ValueError(f"unknown parameter '{name}'")
        if name in BOOL_NAMES:
            v = bool(v)
        vals[name] = v
    return Controller(kind, vals, trajectory_case)
