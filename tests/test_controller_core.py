"""The pure controller core: components, an n = 4 chain, the n = 6 plant in both presets."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.master import loop
from cdvsim.fmus.controller.cdv_chain_core import ChainCore, ChainOptions, ChainSpec, sat_boundary
from cdvsim.fmus.controller.cdv_rrbfnn import RRBFNN
from cdvsim.fmus.plant import cdv_plant_model as pm


# --- components ------------------------------------------------------------------------------

def test_boundary_layer_is_the_standard_saturation():
    assert sat_boundary(0.05, 0.1) == pytest.approx(0.5)
    assert sat_boundary(-0.05, 0.1) == pytest.approx(-0.5)
    assert sat_boundary(0.1, 0.1) == 1.0 and sat_boundary(3.0, 0.1) == 1.0
    assert sat_boundary(-3.0, 0.1) == -1.0
    # continuous at the layer's edge, odd
    assert sat_boundary(0.1 - 1e-12, 0.1) == pytest.approx(1.0)


@pytest.mark.parametrize("true_chain", [False, True])
def test_rbf_activations_neither_vanish_nor_saturate(true_chain):
    vals = cc.preset_values("IBTSMC", "tuned" if true_chain else "paper")
    nets = cc._rbfs(vals, true_chain)
    # the cases' state range: positions 0..21 m (rad), rates 0..2, on and off the diagonal
    for pos in np.linspace(0.0, 21.0, 43):
        for rate in (0.0, 0.5, 1.0, 2.0):
            for off in (-0.5, 0.0, 0.5):
                x = [pos, rate, pos + off, rate, pos - off, rate]
                for net in nets.values():
                    phi = net.activations(x[:len(net.scale)], 0.5)
                    assert max(phi) > 0.1, (pos, rate, off, phi)          # never inert
                    assert max(phi) - min(phi) > 0.1, (pos, rate, off, phi)  # never flat


def test_rbf_recurrent_loop_gain_is_small():
    """y_k+1 = W^T Phi(x, y_k): with weights of the size the runs reach (|w| < 1), the
    recurrent map contracts (no period-2 cycle)."""
    vals = cc.preset_values("IBTSMC", "tuned")
    net = cc._rbfs(vals, True)[4]
    W = [0.8, -0.9, 0.7, -0.6, 0.9]
    x = [5.0, 1.0, 5.0, 1.0, 5.0, 1.0]
    for y in np.linspace(-3, 3, 13):
        d = (RRBFNN.output(W, net.activations(x, y + 1e-6)) - RRBFNN.output(W, net.activations(x, y - 1e-6))) / 2e-6
        assert abs(d) < 0.5


def _chain4(d2=0.2, d4=-0.3, derivative="adaptive", **g):
    """x1' = x2, x2' = x3 - 0.5 x2 + d2, x3' = x4, x4' = 2 u - x1 - x3 + d4: a genuine
    strict-feedback chain of order 4 whose behaviour we can predict."""
    spec = ChainSpec(n=4, f_even=lambda x: {2: -0.5 * x[1], 4: -x[0] - x[2]}, g=2.0)
    # adaptive laws nearly off (1e-6): the loop is then backstepping + observers, whose
    # behaviour is known (exponential convergence, d_hat -> d)
    G = dict(k1=2.0, k2=2.0, k3=2.0, **{"lambda": 5.0}, tau=5.0, sigma=1.0, r=0.8, Psi=0.1,
             lambda2=10.0, lambda4=10.0, r21=1e-6, r41=1e-6, r23=1e-6, r24=1e-6, r42=1e-6,
             r44=1e-6, c2=1.0, c4=1.0, a2=0.1, a4=0.1, alpha3=0.1, alpha4=0.1, beta3=0.1,
             beta4=0.1, zeta3=1.0, zeta4=1.0, k_aw=1.0, mu_aw=0.01, tau_m=1e6)
    G.update(g)
    net = RRBFNN([[c, 0.0, c, 0.0, 0.0] for c in (-1.0, -0.5, 0.0, 0.5, 1.0)], [0.5] * 5,
                 [2.0, 1.0, 2.0, 1.0])
    core = ChainCore(spec, G, ChainOptions(derivative=derivative), {2: net, 4: net})

    def plant(x, u):
        return [x[1], x[2] - 0.5 * x[1] + d2, x[3], 2.0 * u - x[0] - x[2] + d4]
    return core, plant


def _run_chain4(core, plant, ref, t_end, h=1e-3, x0=(0.0, 0.0, 0.0, 0.0)):
    x = list(x0)
    core.reset(0.0, x)
    out = []
    for k in range(int(round(t_end / h))):
        t = k * h
        r = core.output(t, x, ref(t))
        u = r["u"]
        k1 = plant(x, u)
        k2 = plant([a + 0.5 * h * b for a, b in zip(x, k1)], u)
        k3 = plant([a + 0.5 * h * b for a, b in zip(x, k2)], u)
        k4 = plant([a + h * b for a, b in zip(x, k3)], u)
        x = [a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
        core.advance(t, h)
        out.append((t, r["z"][1], r["dhat"][2], r["dhat"][4], r["s"]))
    return np.asarray(out)


@pytest.mark.parametrize("derivative", ["adaptive", "exact"])
def test_chain4_setpoint_with_constant_disturbances(derivative):
    """Setpoint x1d = 1: every x_id' vanishes at rest, so both the paper's p_hat terms and the
    exact derivatives give z1 -> 0 and the observers find d2, d4 (through Delta = d - W'Phi)."""
    core, plant = _chain4(derivative=derivative)
    res = _run_chain4(core, plant, lambda t: (1.0, 0.0, 0.0), 12.0)
    assert abs(res[-1, 1]) < 2e-3
    assert res[-1, 2] == pytest.approx(0.2, abs=0.02)
    assert res[-1, 3] == pytest.approx(-0.3, abs=0.02)


def test_chain4_ramp_exact_derivatives_track_better_than_p_hat():
    ramp = lambda t: (0.5 * t, 0.5, 0.0)   # noqa: E731
    errs = {}
    for derivative in ("adaptive", "exact"):
        core, plant = _chain4(derivative=derivative)
        res = _run_chain4(core, plant, ramp, 12.0)
        errs[derivative] = np.max(np.abs(res[res[:, 0] >= 8.0, 1]))
    assert errs["exact"] < 1e-3
    assert errs["exact"] < 0.2 * errs["adaptive"]


def test_disturbance_observer_converges_at_its_rate():
    """On the chain at rest with the network inert (r21 -> 0), d_hat - d decays as
    exp(-lambda2 t) from d_hat(0) = 0."""
    core, plant = _chain4(d2=0.7, d4=0.0, derivative="exact", r21=1e-9, r23=1e-9, r24=1e-9,
                          k1=1e-6, k2=1e-6, k3=1e-6, tau=1e-6, sigma=1e-9)
    lam = core.G["lambda2"]
    res = _run_chain4(core, plant, lambda t: (0.0, 0.0, 0.0), 0.3)
    for t_chk in (0.05, 0.1, 0.2):
        i = int(round(t_chk / 1e-3))
        assert 0.7 - res[i, 2] == pytest.approx(0.7 * math.exp(-lam * t_chk), rel=0.05)


@pytest.mark.parametrize("w0", [0.01 * (1 + 1e-9), 0.01 * (1 - 1e-9), 0.0, -0.5, 3.0])
@pytest.mark.parametrize("aw_start", [False, True])
def test_anti_windup_state_stays_finite_across_mu(w0, aw_start):
    """Strong saturation (|Du| from 1e3 up): the semi-implicit update of (68) keeps w finite
    and never amplifies it, |w_k+1| <= max(|w_k|, mu) + h |Du_k|, wherever it starts (at,
    just above or just below |w| = mu), while an explicit Euler step at |w| = mu explodes."""
    h = 1e-3
    ctrl = cc.make_controller("IBTSMC", "paper", 1, aw_start=aw_start)
    x = [0.0] * 6
    ctrl.reset(0.0, x)
    core = ctrl.core
    jw = core.idx["w"]
    mu, k = core.G["mu_aw"], core.G["k_aw"]
    core.S[jw] = w0
    for step in range(200):
        ctrl.output(step * h, x, ref=(30.0, 0.0, 0.0))
        res = core._last
        w = core.S[jw]
        ctrl.advance(step * h, h)
        w_new = core.S[jw]
        assert math.isfinite(w_new)
        assert abs(w_new) <= max(abs(w), mu) + h * abs(res["du"]) + 1e-12
        if not aw_start and abs(w) < mu:
            assert w_new == w            # as printed: w' = 0 inside the dead zone
        assert abs(res["du"]) > 1e3
    # explicit Euler from |w| = mu with the same drive: one step multiplies |w| by ~1e5
    c, du = res["aw_c"], res["du"]
    w = mu
    w_euler = w + h * (-k * w - c * w / (w * w) + du)
    assert abs(w_euler) > 1e4 * mu


def test_bad_gains_and_inputs_are_named():
    with pytest.raises(ValueError, match="parameter k1"):
        cc.make_controller("IBTSMC", "paper", k1=0.0)
    with pytest.raises(ValueError, match=r"parameter r = 1.5"):
        cc.make_controller("IBTSMC", "tuned", r=1.5)
    with pytest.raises(ValueError, match="parameter lambda6"):
        cc.make_controller("IBC", "tuned", lambda6=float("nan"))
    with pytest.raises(ValueError, match="unknown parameter"):
        cc.make_controller("IBC", "tuned", kk=1.0)
    with pytest.raises(ValueError, match="preset"):
        cc.make_controller("IBC", "best")
    ctrl = cc.make_controller("ABTSMC")
    ctrl.reset(0.0, [0.0] * 6)
    with pytest.raises(ValueError, match="input x4 = nan"):
        ctrl.output(0.0, [0.0, 0.0, 0.0, float("nan"), 0.0, 0.0])


def test_non_finite_internal_state_fails_naming_the_time():
    ctrl = cc.make_controller("IBTSMC", "tuned", 1)
    ctrl.reset(0.0, [0.0] * 6)
    ctrl.output(0.0, [0.0] * 6)
    ctrl.core.S[ctrl.core.idx["eps2"]] = float("inf")
    with pytest.raises(FloatingPointError, match="t = 0.001"):
        ctrl.advance(0.0, 1e-3)
    ctrl.core.S[ctrl.core.idx["eps2"]] = float("nan")
    with pytest.raises(FloatingPointError, match="not finite at t = 0.002"):
        ctrl.output(0.002, [0.0] * 6)


def test_output_is_pure_in_the_inputs_at_t():
    """Direct feedthrough without hidden state: u follows x at the same t; two calls with the
    same inputs give the same numbers; only advance() moves the states."""
    ctrl = cc.make_controller("IBTSMC", "tuned", 1)
    ctrl.reset(0.0, [0.0] * 6)
    a = ctrl.output(0.0, [0.0] * 6)["u"]
    b = ctrl.output(0.0, [0.01, 0.0, 0.0, 0.0, 0.0, 0.0])["u"]
    c = ctrl.output(0.0, [0.0] * 6)["u"]
    assert b != a and c == a


# --- the plant, n = 6, pure-function closed loop ----------------------------------------------

@pytest.fixture(scope="module")
def runs(closed_loop):
    """The 20 s runs: the tuned ones from the session's cache (conftest.closed_loop)."""
    cache = {}

    def get(kind, preset, case):
        if preset == "tuned":
            return closed_loop(kind, case)
        if (kind, preset, case) not in cache:
            cache[(kind, preset, case)] = loop.simulate_closed_loop(kind, preset, case)
        return cache[(kind, preset, case)]
    return get


def test_a_shorter_run_is_a_prefix_of_the_longer(closed_loop):
    """What the session's cache of the tuned runs relies on (conftest.prefix): a run of 3 s
    equals the first 3 s of the 20 s run bit for bit (nothing depends on the stop time)."""
    from conftest import prefix
    short = loop.simulate_closed_loop("IBTSMC", "tuned", 2, t_end=3.0)
    cut = prefix(closed_loop("IBTSMC", 2), 3.0)
    assert sorted(short) == sorted(cut) and len(short["t"]) == 3001
    for k, v in short.items():
        assert np.array_equal(v, cut[k], equal_nan=v.dtype.kind == "f"), k


#: headline numbers (max |z1| over [10, 20] s, m) of the tuned presets, pinned
#: (est_radius as the joint (rho, b) filter on the travel; with the gradient law before it
#: 3.026e-4, 9.224e-3, 1.045e-2, 1.894e-2, 5.005e-4, 1.210e-2;
#: issue 9 noise-adaptive design, D7 with est_q2 = 0.01; with est_q2 = 0.05 2.998e-4,
#: 9.218e-3, 1.044e-2, 1.892e-2, 4.963e-4, 1.213e-2; with the fixed-gain estimator 5.20e-4,
#: 1.220e-2, 1.26e-2, 2.506e-2, 8.10e-4, 1.443e-2; before any estimator 1.11e-4, 9.60e-3,
#: 1.258e-2, 2.501e-2, 1.54e-4, 1.356e-2)
TUNED_MAX_Z1 = {("IBTSMC", 1): 3.330e-4, ("IBTSMC", 2): 8.118e-3,
                ("ABTSMC", 1): 1.414e-2, ("ABTSMC", 2): 2.014e-2,
                ("IBC", 1): 6.123e-4, ("IBC", 2): 1.133e-2}


@pytest.mark.parametrize("kind,case", sorted(TUNED_MAX_Z1))
def test_tuned_headline_numbers(runs, kind, case):
    m = loop.window_metrics(runs(kind, "tuned", case))
    assert m["complete"]
    assert m["max_abs_z1"] == pytest.approx(TUNED_MAX_Z1[(kind, case)], rel=0.03)


@pytest.mark.parametrize("case", [1, 2])
def test_tuned_ibtsmc_bounds(runs, case):
    """Ideal sensors: the issue's 0.05 cm (Case 1) and 1 cm (Case 2) with the noise-adaptive
    estimator (0.030 / 0.922 cm; the fixed-gain one missed both: 0.052 / 1.22 cm)."""
    m = loop.window_metrics(runs("IBTSMC", "tuned", case))
    assert m["max_abs_x1_true"] <= (5e-4 if case == 1 else 0.01)


@pytest.mark.parametrize("case", [1, 2])
def test_paper_preset_diverges_from_rest(runs, case):
    """The printed design from x(0) = 0, x1d(0) = 1: within 0.3 s the virtual commands and
    u run away (|u| > 1e6 N.m; Case 2's state-dependent disturbances then overflow)."""
    r = runs("IBTSMC", "paper", case)
    t = r["t"]
    m = t <= 0.3
    assert np.max(np.abs(r["u"][m])) > 1e6
    if case == 1:
        assert r["z4"][100] == pytest.approx(-92.5, rel=0.05)   # t = 0.1 s: "z4 is about -90"
        assert loop.window_metrics(r)["max_abs_z1"] > 1.0
    else:
        assert float(r["failed_at"]) < 10.0


def test_paper_preset_tracks_when_started_on_the_trajectory():
    """The early finding's other half: from the on-trajectory steady state (no disturbance)
    the printed design tracks, with a steady offset of centimetres (x_id' dropped) and a
    slowly growing oscillation (analysis: 0.047 +- 2.71j 1/s)."""
    from cdvsim.master.analyze import LoopMap
    m = LoopMap("IBTSMC", "paper")
    y = m.guess()
    x0 = m._unpack(y, 0.0)
    r = loop.simulate_closed_loop("IBTSMC", "paper", 1, t_end=6.0, x0=x0, plant_case=0)
    z1 = r["z1"][r["t"] >= 3.0]
    assert np.max(np.abs(z1)) < 0.1
    # -5.4 cm with p_hat frozen (analysis); the p_hat terms, which grow with z^2, shrink it
    assert -0.06 < np.mean(z1) < -0.02


def test_analyze_pins_the_modes():
    from cdvsim.master.analyze import analyse
    paper = analyse("IBTSMC", "paper")
    assert paper["verdict"] == "unstable"
    assert paper["slowest"]["real"] == pytest.approx(0.0466, abs=0.002)
    assert abs(paper["slowest"]["imag"]) == pytest.approx(2.710, abs=0.01)
    assert paper["equilibrium"]["z1"] == pytest.approx(-0.0537, abs=1e-3)
    tuned = analyse("IBTSMC", "tuned")
    assert tuned["verdict"] == "marginal"   # the wheel's undamped zero dynamics
    assert abs(tuned["slowest"]["imag"]) == pytest.approx(math.sqrt(3 * 250.0 / 100.0), abs=0.01)
    assert abs(tuned["equilibrium"]["z1"]) < 1e-9
    # exact derivatives, without D3 (issue 9); the estimator is not in the linearisation (the
    # nested finite differences gave -2.57 +- 12.3j with D3 at a step of 1e-4 s and an
    # unstable loop at 1e-6 s: an artefact of differencing inside the Jacobian)
    r, i = tuned["slowest_damped"]
    assert r == pytest.approx(-8.245, abs=0.05) and abs(i) < 1e-6
    pair = [e for e in tuned["eigenvalues"] if abs(e[1]) > 1.0 and e[0] < -1.0][0]
    assert pair[0] == pytest.approx(-8.68, abs=0.05) and abs(pair[1]) == pytest.approx(4.51, abs=0.05)


def test_measured_tau_s_option_equals_the_internal_saturation_when_they_agree():
    """With the tau_s input equal to sat(u) the states advance exactly as with the controller's
    own tau_m; with another measured torque the observer (70) follows the measurement."""
    x = [0.1, 0.2, 0.0, 0.1, 0.05, 0.3]
    a = cc.make_controller("IBTSMC", "tuned", 1)
    b = cc.make_controller("IBTSMC", "tuned", 1)
    c = cc.make_controller("IBTSMC", "tuned", 1)
    for ctrl in (a, b, c):
        ctrl.reset(0.0, x)
    u = a.output(0.0, x)["u"]
    b.output(0.0, x, tau_s=pm.saturate(u, 500.0))
    c.output(0.0, x, tau_s=pm.saturate(u, 500.0) + 10.0)
    for ctrl in (a, b, c):
        ctrl.advance(0.0, 1e-3)
    assert a.core.S == b.core.S
    j = a.core.idx["phi4"]
    assert c.core.S[j] != a.core.S[j]


@pytest.mark.parametrize("kind", ["IBTSMC", "ABTSMC", "IBC"])
def test_a_second_output_with_another_torque_equals_a_fresh_one(kind):
    """A master that sets the measured torque after reading u (every actuator scenario) calls
    output() twice per instant: the second call, which recomputes only the torque terms,
    gives what a single call with that torque gives, and the two controllers stay equal."""
    a = cc.make_controller(kind, "tuned", 2)
    b = cc.make_controller(kind, "tuned", 2)
    p = pm.PlantParams()
    x = [0.0] * 6
    a.reset(0.0, x)
    b.reset(0.0, x)
    h = 1e-3
    for k in range(600):
        t = k * h
        first = a.output(t, x, tau_s=0.0)
        tau = pm.saturate(first["u"], p.tau_max) * 0.9   # an actuator that lags
        again = a.output(t, x, tau_s=tau)
        once = b.output(t, x, tau_s=tau)
        assert again == once
        assert first["u"] == once["u"] and first["tau_s_used"] == 0.0 != tau
        a.advance(t, h)
        b.advance(t, h)
        assert a.core.S == b.core.S
        x = pm.advance(t, x, tau, h, p, 2)
    assert abs(x[0] - cc.reference(600 * h, 2)[0]) < 1.0   # a loop that tracks, not a blow-up


@pytest.mark.parametrize("kind", ["IBTSMC", "ABTSMC", "IBC"])
def test_instances_of_one_parameter_set_share_the_traced_chain(kind, monkeypatch):
    """The chain is traced once per parameter set and process: a second controller of the
    same kind, gains and known model reuses the first one's compiled functions and computes
    what a freshly traced one computes, bit for bit; another gain or another known model is
    another trace."""
    from cdvsim.fmus.controller import cdv_chain_core as chc

    def run(c, steps=300):
        p = pm.PlantParams()
        x = [0.0] * 6
        c.reset(0.0, x)
        rows = []
        for k in range(steps):
            out = c.output(k * 1e-3, x)
            c.advance(k * 1e-3, 1e-3)
            x = pm.advance(k * 1e-3, x, out["u"], 1e-3, p, 1)
            rows.append(out)
        return rows

    monkeypatch.setattr(chc, "_TRACES", {})
    first = cc.make_controller(kind, "tuned", 1)
    again = cc.make_controller(kind, "tuned", 1)
    assert again.core._compiled is first.core._compiled and len(chc._TRACES) == 1
    other_gain = cc.make_controller(kind, "tuned", 1, k1=first.vals["k1"] * 1.5)
    other_model = cc.Controller(kind, first.vals, 1, pm.PlantParams(M=120.0))
    assert other_gain.core._compiled is not first.core._compiled
    assert other_model.core._compiled is not first.core._compiled
    assert len(chc._TRACES) == 3
    shared = run(again)
    monkeypatch.setattr(chc, "_TRACES", {})
    fresh = cc.make_controller(kind, "tuned", 1)
    assert fresh.core._compiled is not first.core._compiled
    assert run(fresh) == shared
    assert run(other_gain) != shared
