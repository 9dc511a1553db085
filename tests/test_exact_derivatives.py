"""The controllers' exact derivatives (cdv_autodiff: forward mode compiled to straight-line
code) against an independent reference: the same generic arithmetic evaluated in mpmath at 60
digits, each derivative a nested central difference (step 1e-10: truncation ~1e-20, rounding
~1e-60 / 1e-40 at four nested levels), at states of both cases' transients and of Case 2's
middle piece. Tolerance: 1e-9 relative to max(|value|, 1)."""
from __future__ import annotations

import math

import mpmath
import pytest

from cdvsim.fmus import cdv_autodiff as ad
from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.fmus.plant import cdv_plant_model as pm

mpmath.mp.dps = 60
ad.EXP_BY_TYPE[mpmath.mpf] = mpmath.exp
TOL = 1e-9


def _states(kind, preset, case, times, **overrides):
    """(t, x, shaped reference, controller core snapshot) at `times` of a closed loop."""
    p = pm.PlantParams()
    ctrl = cc.make_controller(kind, preset, case, **overrides)
    x = [0.0] * 6
    ctrl.reset(0.0, x)
    h = 1e-3
    out = []
    want = sorted(int(round(t / h)) for t in times)
    for k in range(want[-1] + 1):
        t = k * h
        u = ctrl.output(t, x)["u"]
        if k in want:
            core = ctrl.core
            ref = cc.reference(t, case)
            if ctrl.vals["shaping_T"] > 0:
                ref = ctrl._shaped(t, x, ref, ctrl.vals["shaping_T"])
            out.append((ctrl, t, list(x), tuple(ref) + (0.0,) * (core.n + 1 - len(ref)),
                        list(core.S), core._tau_prev, dict(core._dhat_rate), dict(core.aux)))
        x = pm.advance(t, x, u, h, p, case)
        ctrl.advance(t, h)
    return out


def _compare(snap):
    ctrl, t, x, ref, S, tau_prev, dhat_rate, aux = snap
    core = ctrl.core
    # the held signals of that instant (the controller has moved on since)
    core._tau_prev, core._dhat_rate, core.aux = tau_prev, dict(dhat_rate), dict(aux)
    got = core.evaluate(t, x, ref, S)
    mp = mpmath.mpf
    want = core.reference_chain(mp(t), [mp(v) for v in x], [mp(v) for v in ref],
                                [mp(v) for v in S], mp(tau_prev),
                                {i: mp(v) for i, v in dhat_rate.items()},
                                {a: mp(v) for a, v in aux.items()}, h=mp("1e-10"))
    pairs = [("u", got["u"], want["u_free"]), ("s", got["s"], want["s"])]
    pairs += [(f"alpha{i}", got["alpha"][i], want["alpha"][i]) for i in range(1, core.n)]
    pairs += [(f"rate{j}", got["rates"][j], want["rates"][j]) for j in range(core.size)
              if j not in (core.idx["I"], core.idx["w"])
              and not (core.opt.estimator == "IE" and j == core.idx[f"phi{core.n}"])]
    worst = 0.0
    for name, a, b in pairs:
        err = abs(a - float(b)) / max(abs(float(b)), 1.0)
        assert err <= TOL, f"{name} at t = {t}: compiled {a!r}, reference {float(b)!r}"
        worst = max(worst, err)
    return worst


CASES = [("IBTSMC", "tuned", {}), ("ABTSMC", "tuned", {}), ("IBC", "tuned", {}),
         ("IBTSMC", "tuned", {"sampled_do_rate": False}),
         # the printed 6-step chain with exact derivatives (the 'without D1' ablation): four
         # nested derivatives of alpha_2
         ("IBTSMC", "paper", {"exact_derivatives": True, "sampled_do_rate": True})]


@pytest.mark.parametrize("kind,preset,ov", CASES,
                         ids=[f"{k}-{p}-{'-'.join(o) or 'default'}" for k, p, o in CASES])
@pytest.mark.parametrize("case", [1, 2])
def test_compiled_derivatives_equal_high_precision_reference(kind, preset, ov, case):
    times = (0.002, 0.05, 0.3) if preset == "paper" else (0.002, 0.3, 1.0)
    for snap in _states(kind, preset, case, times, **ov):
        _compare(snap)


def test_case2_middle_piece():
    for snap in _states("IBTSMC", "tuned", 2, (6.0,)):
        _compare(snap)


def test_no_difference_step_in_the_controller():
    """No FD_EPS or finite-difference step remains in the controller's run-time code."""
    from pathlib import Path
    src = Path(cc.__file__).parent
    for f in src.glob("cdv_*.py"):
        text = f.read_text()
        assert "FD_EPS" not in text, f.name
        assert "1e-6" not in text and "1e-4 s" not in text, f.name


def test_tape_rules_against_closed_forms():
    """Each operation's tangent, compiled, against its closed-form derivative."""
    tape = ad.Tape()
    a = tape.leaf("a")
    b = tape.leaf("b")
    exprs = {
        "mul": (a * b, lambda x, y: y * 2.0 + x * 3.0),
        "div": (a / b, lambda x, y: 2.0 / y - x * 3.0 / y ** 2),
        "exp": (ad.exp(a * b), lambda x, y: math.exp(x * y) * (2.0 * y + 3.0 * x)),
        "abs": (abs(a - b), lambda x, y: math.copysign(1.0, x - y) * (2.0 - 3.0)),
        "sat": (ad.sat(a), lambda x, y: (2.0 if abs(x) < 1 else 0.0)),
        "pow": (abs(a) ** 0.8, lambda x, y: 0.8 * abs(x) ** -0.2 * math.copysign(1.0, x) * 2.0),
    }
    two, three = ad.const_node(tape, 2.0), ad.const_node(tape, 3.0)
    outs = []
    for e, _ in exprs.values():
        outs.append(ad.Node(tape, ad.jvp(tape, e.k, {a.k: two.k, b.k: three.k})))
    f = ad.compile_function(tape, [a, b], outs)
    for x, y in ((0.3, -1.7), (-2.5, 0.4), (1.5, 2.0)):
        for got, (name, (_, d)) in zip(f([x, y]), exprs.items()):
            assert got == pytest.approx(d(x, y), rel=1e-14, abs=1e-14), name


def test_fast_observer_set_equals_reference_and_switches_bumplessly():
    """D10's fast observer (lambda2 * est_jump_lambda, `ChainCore.set_fast`): the chain compiled
    for that set equals the high-precision reference of the same set, and a switch keeps
    d2_hat at the state it is made at (phi2 moves by (lambda_old - lambda_new) xi2) while the
    observer's rate takes the new bandwidth."""
    snap = _states("IBTSMC", "tuned", 2, (6.0,))[0]
    ctrl, t, x, ref, S = snap[:5]
    core = ctrl.core
    assert core._lams[True][2] == pytest.approx(6.0 * core._lams[False][2])
    core.set_states(list(S))   # (the nominal set, committed: set_fast switches from it)
    core._tau_prev, core._dhat_rate, core.aux = snap[5], dict(snap[6]), dict(snap[7])
    slow = core.evaluate(t, x, ref)
    core.set_fast(True, x)
    fast = core.evaluate(t, x, ref)
    assert fast.value("dhat", 2) == pytest.approx(slow.value("dhat", 2), rel=1e-12, abs=1e-12)
    j = core.idx["phi2"]
    assert abs(fast.rates[j]) > 2.0 * abs(slow.rates[j])     # the faster observer
    _compare((ctrl, t, x, ref, list(core.S)) + tuple(snap[5:]))
    core.set_fast(False, x)
    assert core.S[j] == pytest.approx(S[j], rel=1e-12)


def test_fast_gains_are_validated():
    with pytest.raises(ValueError, match="est_jump_lambda"):
        cc.make_controller("IBTSMC", "tuned", est_jump_lambda=0.5)
    with pytest.raises(ValueError, match="est_jump_lambda"):
        cc.make_controller("IBTSMC", "tuned", est_jump_lambda=math.inf)
    core = cc.make_controller("IBTSMC", "tuned").core
    with pytest.raises(ValueError, match="lambda4"):   # the last step's observer does not switch
        type(core)(core.spec, core.G, core.opt, core.rbfs, fast_gains={"lambda4": 10.0})
    # A-BTSMC has no chain observer: nothing to switch
    assert not cc.make_controller("ABTSMC", "tuned").core._switching
