"""D13 (lever sample_rule): the controllers' gains made for the communication step.

A host that steps the loop every 10 ms instead of the scenarios' 1 ms made the tuned I-BTSMC
diverge in Case 2 (the 45 1/s inner loop and the jump's 600 1/s observer against a held
command); the rule slows the inner loops and caps the observers for a longer step and leaves
every step up to `sample_free` (1.67 ms) untouched."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.master import loop
from fmi_helpers import open_fmu


def _tuned(kind="IBTSMC"):
    return cc.preset_values(kind, "tuned")


def test_sample_scaled_is_the_rule():
    v = _tuned()
    assert cc.sample_free(v, "IBTSMC") == pytest.approx(1.0 / 600.0)   # the jump's 600 1/s
    assert cc.sample_scaled(v, "IBTSMC", 1e-3) == v                    # nothing at 1 ms
    g = cc.sample_scaled(v, "IBTSMC", 0.01)
    # inner loop (tau + lambda) h = 0.225, the same scale on k3 and the robust decays
    assert (g["tau"] + g["lambda"]) * 0.01 == pytest.approx(cc.SAMPLE_SEPARATION)
    assert g["k3"] == pytest.approx(7.5) and g["a2"] == pytest.approx(0.05)
    assert (g["k1"], g["k2"]) == (v["k1"], v["k2"])                    # outer loops kept
    assert g["lambda2"] == pytest.approx(100.0) and g["est_jump_lambda"] == 1.0
    g = cc.sample_scaled(v, "IBTSMC", 0.05)
    assert g["lambda2"] == pytest.approx(20.0) and g["lambda6"] == v["lambda6"]
    # at 5 ms the inner loop is within the rule; only the jump observer is capped (200 1/s)
    g = cc.sample_scaled(v, "IBTSMC", 0.005)
    assert g["tau"] == v["tau"] and g["lambda2"] * g["est_jump_lambda"] == pytest.approx(200.0)
    # I-BC: its own last step k6 is the inner loop
    g = cc.sample_scaled(_tuned("IBC"), "IBC", 0.01)
    assert g["k6"] * 0.01 == pytest.approx(cc.SAMPLE_SEPARATION)
    # through an actuator (D8) its lag shares the budget with the hold's: the 24.8 Hz winch's
    # 15.6 1/s inner loop is kept at 1 ms and slowed at 10 ms, (h/2 + 1/(2 pi bw)) w = 0.1125
    w = cc.actuator_scaled(dict(v, act_bw=24.8), "IBTSMC")
    assert cc.sample_scaled(w, "IBTSMC", 1e-3) == w and cc.sample_free(w, "IBTSMC") > 1.5e-3
    g = cc.sample_scaled(w, "IBTSMC", 0.01)
    lag = 0.005 + 1.0 / (2.0 * math.pi * 24.8)
    assert (g["tau"] + g["lambda"]) * lag == pytest.approx(0.5 * cc.SAMPLE_SEPARATION)


def _error(res, t0=10.0):
    """max |x1 - x1d| (the true error) over [t0, end]; inf when the run failed."""
    if not math.isnan(res["failed_at"]):
        return math.inf
    m = res["t"] >= t0 - 1e-9
    return float(np.max(np.abs(res["x"][m, 0] - res["ref"][m, 0])))


@pytest.mark.parametrize("case,h,bound", [(2, 0.01, 0.02), (1, 0.02, 0.002)])
def test_a_longer_communication_step_tracks(case, h, bound):
    """Case 2 at 10 ms (measured 1.66 cm) and Case 1 at 20 ms (0.073 cm) track with the rule
    and diverge without it (the run's error then exceeds 1 m, or the run fails)."""
    with_rule = loop.simulate_closed_loop("IBTSMC", "tuned", case, h=h)
    assert _error(with_rule) <= bound
    without = loop.simulate_closed_loop("IBTSMC", "tuned", case, h=h, sample_rule=False)
    assert _error(without) > 1.0


def test_a_declared_sample_period_makes_the_first_command_too():
    """sample_period = h: the gains for h from the first command on. At 50 ms the command
    held over the first step decides: with the preset's gains it is 710 N.m (saturated for
    50 ms) and Case 1 diverges; declared it is 234 N.m and Case 1 tracks (0.22 cm)."""
    u0 = {}
    for sp in (0.0, 0.05):
        c = cc.make_controller("IBTSMC", "tuned", 1, sample_period=sp)
        c.reset(0.0, [0.0] * 6)
        u0[sp] = c.output(0.0, [0.0] * 6)["u"]
    assert u0[0.0] == pytest.approx(709.6, abs=0.1) and u0[0.05] == pytest.approx(234.4, abs=0.1)
    assert _error(loop.simulate_closed_loop("IBTSMC", "tuned", 1, h=0.05,
                                            sample_period=0.05)) <= 0.005
    with pytest.raises(ValueError, match="sample_period"):
        cc.make_controller("IBTSMC", "tuned", 1, sample_period=-1e-3)


def test_the_rebuild_is_bumpless():
    """At the first 50 ms step after 1 ms steps (lambda2 100 -> 20 1/s, lambda 30 -> 3 1/s):
    the observers' d_i_hat and the sliding surface's lambda I keep their values at the state
    of the last output."""
    c = cc.make_controller("IBTSMC", "tuned", 2)
    x = [0.0] * 6
    c.reset(0.0, x)
    for k in range(300):   # some state in every observer and in the integral
        x = [0.01 * k * 1e-3, 0.01, 0.0, 0.0, 0.001 * k * 1e-3, 0.001]
        c.output(k * 1e-3, x)
        c.advance(k * 1e-3, 1e-3)
    t = 0.3
    c.output(t, x)
    core = c.core
    xi = core._coords(c._last[1])

    def dhat(cr):
        return {i: cr.S[cr.idx[f"phi{i}"]] + cr.lam(i) * xi[i - 1] for i in (2, 4)}
    before, lam_i = dhat(core), c._chain_gains["lambda"] * core.S[core.idx["I"]]
    c._resample(0.05)
    assert c.core is not core and c.h_design == 0.05
    assert c._chain_gains["lambda"] == pytest.approx(3.0) and c.core.lam(2) == pytest.approx(20.0)
    after = dhat(c.core)
    assert after == pytest.approx(before, rel=1e-12, abs=1e-12)
    assert c._chain_gains["lambda"] * c.core.S[c.core.idx["I"]] == pytest.approx(lam_i, rel=1e-12)
    assert "inner loops x 0.1 " in c.sample_note


def test_the_fmu_says_what_it_changed(fmu_dir):
    """The FMU logs the rebuild once, at the first step longer than its gains allow; at 1 ms
    it says nothing."""
    f = open_fmu(fmu_dir / "IBTSMC.fmu", instance="sampled", start={"trajectory_case": 2})
    for k in range(3):
        f.slave.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
    assert "sample_rule" not in f.messages()
    for k in range(3):
        f.slave.doStep(currentCommunicationPoint=3e-3 + k * 0.01, communicationStepSize=0.01)
    log = f.messages()
    assert log.count("sample_rule") == 1 and "communication step 0.01 s" in log
    f.close()


def test_a_robust_terms_slope_stays_within_the_inner_loop():
    """A-BTSMC's IE_i = phi^2 z / (phi |z| + tau_i e^{-n_i t}) turns into phi sign(z) as its
    layer vanishes; its slope at z = 0 grew as e^{n_i t} and Case 1 diverged after 40 s (41 s
    ideal, 28 s behind the row-2 noise). D13 keeps the layer >= phi^2 / w_inner (the slope
    at most the inner loop's 45 1/s): stable over 100 s (0.17 / 0.19 cm over [60, 100] s).
    Here the layer decays ten times faster (n_i = 1.5) so that 10 s show it."""
    c = cc.make_controller("ABTSMC", "tuned", 1)
    assert c.core.G["slope_max"] == pytest.approx(45.0)
    assert c.core._layer(1.0, 3.0) == 1.0 and c.core._layer(1e-3, 3.0) == pytest.approx(0.2)
    assert "slope_max" not in cc.make_controller("ABTSMC", "tuned", 1, sample_rule=False).core.G
    with_cap = loop.simulate_closed_loop("ABTSMC", "tuned", 1, t_end=10.0, n_i=1.5)
    assert _error(with_cap, t0=5.0) <= 0.01            # measured 0.44 cm
    without = loop.simulate_closed_loop("ABTSMC", "tuned", 1, t_end=10.0, n_i=1.5,
                                        sample_rule=False)
    assert _error(without, t0=5.0) > 1.0


def test_prepare_takes_another_step_or_end():
    """run_cmd.prepare(step_size=, stop_time=) (docs/tools' grids): the scenario with another
    communication step or end; a step that does not divide the run is refused by name."""
    from cdvsim.master import run_cmd
    from cdvsim.master.scenario import ScenarioError
    prep = run_cmd.prepare("case1", step_size=0.01, stop_time=30.0)
    assert (prep.scenario.step_size, prep.scenario.stop_time, prep.scenario.n_steps) == (0.01, 30.0, 3000)
    with pytest.raises(ScenarioError, match="step size 0.007 s does not divide"):
        run_cmd.prepare("case1", step_size=0.007)


def test_nothing_is_rebuilt_when_the_gains_stay():
    """A-BTSMC has no jump observer: up to 5 ms its gains are the preset's, and a step of 5 ms
    keeps its chain (no rebuild, nothing logged); I-BTSMC's jump observer is capped there."""
    for kind, rebuilt in (("ABTSMC", False), ("IBTSMC", True)):
        c = cc.make_controller(kind, "tuned", 1)
        c.reset(0.0, [0.0] * 6)
        core = c.core
        c.output(0.0, [0.0] * 6)
        c.advance(0.0, 0.005)
        assert (c.core is not core) == rebuilt and (c.sample_note is not None) == rebuilt
        assert c.h_design == 0.005
