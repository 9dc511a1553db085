"""D14 `ref_preview`: the controller tracks the built-in reference convolved with a smooth
kernel near Case 2's acceleration steps (fmus/controller/cdv_reference.py).

The independent reference is the convolution itself, x1r(t) = int x1d(t - u) k(u) du, computed
by scipy's adaptive quadrature on the printed reference (each piece integrated on its own
interval, so the quadrature never straddles a kink); the derivatives are checked against
Richardson-extrapolated central differences of the closed form."""
from __future__ import annotations

import math

import pytest

from cdvsim.fmus.controller import cdv_controller_core as cc
from cdvsim.fmus.controller import cdv_reference as ref

integrate = pytest.importorskip("scipy.integrate")

W = 1.0   # the tuned preset's half-width


def kappa(s: float) -> float:
    """The kernel from its definition (moments 1, 0, 0 computed here by quadrature)."""
    bump = lambda u: (1.0 - u * u) ** 4   # noqa: E731
    m0 = integrate.quad(bump, -1, 1, epsabs=1e-15)[0]
    m2 = integrate.quad(lambda u: u * u * bump(u), -1, 1, epsabs=1e-15)[0]
    m4 = integrate.quad(lambda u: u ** 4 * bump(u), -1, 1, epsabs=1e-15)[0]
    a, b = m4 / (m0 * m4 - m2 * m2), -m2 / (m0 * m4 - m2 * m2)
    return (a + b * s * s) * bump(s) if -1.0 < s < 1.0 else 0.0


def convolved(t: float, w: float) -> float:
    """x1r(t) by quadrature: int x1d(t - w s) kappa(s) ds over the pieces of x1d."""
    cuts = sorted({-1.0, 1.0, *[(t - tj) / w for tj in ref.CASE2_SWITCHES if -1 < (t - tj) / w < 1]})
    total = 0.0
    for a, b in zip(cuts, cuts[1:]):
        total += integrate.quad(lambda s: ref.reference(t - w * s, 2)[0] * kappa(s), a, b,
                                epsabs=1e-12, epsrel=0.0, limit=200)[0]
    return total


def corrected(t: float, w: float = W, order: int = 6) -> list[float]:
    c = ref.preview_correction(t, 2, w, order) or [0.0] * (order + 1)
    r = list(ref.reference(t, 2)) + [0.0] * (order - 2)
    return [a + b for a, b in zip(r, c)]


def test_the_steps_are_pure_acceleration_steps():
    """The correction assumes x1d and x1d' continuous at each switch, x1d'' stepping by da."""
    assert ref.acceleration_steps(1) == ()
    steps = ref.acceleration_steps(2)
    assert [tj for tj, _ in steps] == list(ref.CASE2_SWITCHES)
    for tj, da in steps:
        left, right = ref.reference(tj, 2), ref.reference(math.nextafter(tj, math.inf), 2)
        assert right[0] == pytest.approx(left[0], abs=1e-12)
        assert right[1] == pytest.approx(left[1], abs=1e-12)
        assert da == pytest.approx(right[2] - left[2], abs=1e-15) and da == pytest.approx(-0.2)


@pytest.mark.parametrize("t", [4.1, 4.7, 5.0, 5.3, 5.95, 14.05, 14.6, 15.0, 15.2, 15.9])
def test_the_closed_form_is_the_convolution(t):
    """x1r = x1d * k to 1e-11 m (quadrature of the printed reference and of the kernel as
    defined)."""
    assert corrected(t)[0] == pytest.approx(convolved(t, W), abs=1e-11)


@pytest.mark.parametrize("t", [4.3, 5.0, 5.6, 14.2, 14.9, 15.0, 15.45, 15.8])
def test_each_derivative_is_the_rate_of_the_one_before(t):
    """d/dt of the k-th entry = the (k+1)-th, k = 0..5, against a Richardson-extrapolated
    central difference (steps 1e-3 and 5e-4 s) of the closed form, to 1e-7 relative (the
    entries at t_j itself are one-sided: x1d'' steps there, the differences straddle it)."""
    def d(k, h):
        return (corrected(t + h)[k] - corrected(t - h)[k]) / (2 * h)
    for k in range(6):
        if t in ref.CASE2_SWITCHES and k <= 2:
            continue   # the printed x1d'' steps at t_j; the correction's own steps cancel it
        rich = (4 * d(k, 5e-4) - d(k, 1e-3)) / 3
        want = corrected(t)[k + 1]
        assert rich == pytest.approx(want, rel=1e-7, abs=1e-9 * (1 + abs(want))), k


def test_the_preview_is_local_and_small():
    """x1r = x1d farther than w from every switch (None: nothing to add); the deviation at most
    0.0040 |da| w^2 (0.08 cm at w = 1 s); continuous across the window's edges, every order."""
    for t in (0.0, 3.99, 6.01, 10.0, 13.99, 16.01, 20.0):
        assert ref.preview_correction(t, 2, W, 4) is None
    assert ref.preview_correction(15.0, 1, W, 4) is None
    dev = max(abs(ref.preview_correction(14.0 + k * 1e-3, 2, W, 0)[0]) for k in range(1, 2000))
    assert 0.0039 * 0.2 * W * W < dev <= 0.0040 * 0.2 * W * W
    for tj in ref.CASE2_SWITCHES:
        for edge in (tj - W, tj + W):
            inside = ref.preview_correction(edge + (1e-9 if edge < tj else -1e-9), 2, W, 6)
            assert max(abs(v) for v in inside) < 1e-6


def test_the_outputs_stay_against_the_printed_reference():
    """With the preview the chain tracks x1r, but z1 (and the master's true error) is x1 - x1d;
    Case 1 (no switch) and the paper preset are untouched."""
    c = cc.make_controller("IBTSMC", "tuned", 2)
    assert c.vals["ref_preview"] == W
    assert cc.preset_values("IBTSMC", "paper")["ref_preview"] == 0.0
    x = [14.2, 1.0, 0.0, 0.0, 0.0, 0.0]
    c.reset(0.0, x)
    o = c.output(15.0, x)
    assert o["z1"] == x[0] - ref.reference(15.0, 2)[0]
    assert c._shaped_out[1] != ref.reference(15.0, 2)[0]   # the chain's x1r is the previewed one

    def open_loop(**kw):
        k = cc.make_controller("IBTSMC", "tuned", 1, **kw)
        k.reset(0.0, [0.0] * 6)
        us = []
        for i in range(300):
            us.append(k.output(i * 1e-3, [0.0] * 6)["u"])
            k.advance(i * 1e-3, 1e-3)
        return us
    assert open_loop() == open_loop(ref_preview=0.0)


def test_bad_half_width_is_refused():
    with pytest.raises(ValueError, match="ref_preview"):
        cc.make_controller("IBTSMC", "tuned", 2, ref_preview=-1.0)


def test_an_external_reference_is_not_previewed():
    """trajectory_case 0: the importer's x1d is used as given (its future is unknown), with or
    without the lever: the same commands, bit for bit, across Case 2's 15 s step."""
    def run(w):
        k = cc.make_controller("IBTSMC", "tuned", 0, ref_preview=w)
        x = [13.4, 1.0, 0.0, 0.0, 0.0, 0.0]
        k.reset(14.9, x)
        us = []
        for i in range(200):
            t = 14.9 + i * 1e-3
            us.append(k.output(t, x, ref.reference(t, 2))["u"])
            k.advance(t, 1e-3)
        return us
    assert run(1.0) == run(0.0)
