"""The paper's reference trajectories x1d(t) (Sec. IV.B, IV.C): the one definition, used by the
controllers (trajectory_case 1, 2) and by the master's true tracking error. A module of its
own, standard library only, so that the master measures against it without importing the
controller. Its file name is unique across the project's FMUs (PythonFMU #228).

`preview_correction` is the controller's preview of these known trajectories (lever D14,
`ref_preview`): Case 2's pieces meet with a step of the acceleration (x1d'' 0.2 -> 0 at 5 s,
0 -> -0.2 m/s^2 at 15 s), so its jerk is an impulse that no 4th-order chain can follow; the
controller tracks instead the reference convolved with a smooth kernel of half-width w, which
differs from x1d only within w of each switch."""
from __future__ import annotations

#: the instants at which Case 2's pieces meet (s): t <= 5 the first piece, t > 15 the last
CASE2_SWITCHES = (5.0, 15.0)


def reference(t: float, case: int) -> tuple[float, float, float]:
    """x1d, x1d', x1d'' (m, m/s, m/s^2) of Case 1 (Sec. IV.B) or Case 2 (Sec. IV.C); t <= 5
    belongs to the first piece of Case 2, t > 15 to the last."""
    if case == 1:
        return (1.0 + t, 1.0, 0.0)
    if case == 2:
        if t <= CASE2_SWITCHES[0]:
            return (1.0 + 0.1 * t * t, 0.2 * t, 0.2)
        if t <= CASE2_SWITCHES[1]:
            return (t - 1.5, 1.0, 0.0)
        return (-0.1 * t * t + 4.0 * t - 24.0, -0.2 * t + 4.0, -0.2)
    raise ValueError(f"trajectory_case = {case} has no built-in reference (1 or 2)")


# --- the preview (D14) ---------------------------------------------------------------------
#
# x1d of Case 2 is one quadratic plus da_j (t - t_j)_+^2 / 2 at each switch t_j (value and rate
# are continuous there, the acceleration steps by da_j). The kernel k(tau) = kappa(tau / w) / w,
# kappa(s) = (alpha + beta s^2) (1 - s^2)^4 on [-1, 1], has moments 1, 0, 0, 0 (alpha, beta from
# the 0th and 2nd), so the convolution x1d * k leaves every cubic unchanged, and
#     x1r = x1d * k = x1d + sum_j da_j w^2 c((t - t_j) / w),
# c(s) = int int (K - H), K the kernel's integral, H the unit step: zero outside (-1, 1) (the
# moments), and its derivatives up to the 6th continuous (kappa is C^3): the printed 6-step
# chain's order. Polynomials as coefficient lists, lowest power first, exact until the float.

def _mul(a, b):
    r = [0 * a[0]] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            r[i + j] += x * y
    return r


def _at(a, s):
    """The polynomial's value at s by Horner's rule, in the coefficients' type (exact for
    Fractions; no builtin sum in the FMUs)."""
    v = 0 * a[0]
    for c in reversed(a):
        v = v * s + c
    return v


def _integral(a):
    """The antiderivative that vanishes at s = -1."""
    r = [0 * a[0]] + [c / (i + 1) for i, c in enumerate(a)]
    r[0] = -_at(r, -1)
    return r


def _kernel_polynomials(order: int = 6):
    """[C, C', C'' + H, kappa, kappa', ...] up to the `order`-th derivative of c, with
    C = c + H s^2 / 2 and C' = c' + H s, as float coefficient lists (computed in exact
    fractions on first use: a run without a preview does not pay for it)."""
    from fractions import Fraction
    bump = [Fraction(1)]
    for _ in range(4):
        bump = _mul(bump, [Fraction(1), Fraction(0), Fraction(-1)])

    def moment(k):
        return _at(_integral(_mul(bump, [Fraction(0)] * k + [Fraction(1)])), 1)

    m0, m2, m4 = moment(0), moment(2), moment(4)
    alpha, beta = m4 / (m0 * m4 - m2 * m2), -m2 / (m0 * m4 - m2 * m2)
    kappa = _mul(bump, [alpha, Fraction(0), beta])
    K = _integral(kappa)
    P2 = _integral(K)
    P3 = _integral(P2)
    assert (_at(K, 1), _at(P2, 1), _at(P3, 1)) == (1, 1, Fraction(1, 2))   # c, c', c'' = 0 at 1
    polys = [P3, P2, K, kappa]
    while len(polys) < order + 1:
        polys.append([c * i for i, c in enumerate(polys[-1])][1:])
    return [[float(c) for c in p] for p in polys]


_KERNEL: list = []


def acceleration_steps(case: int) -> tuple:
    """((t_j, da_j), ...): the instants at which the built-in reference's acceleration steps
    and the steps (m/s^2), from `reference` itself: the next piece's acceleration 1 ms after
    t_j (inside that piece; each piece's acceleration is a constant) less this piece's at t_j.
    (Not math.nextafter: the FMUs run on Python 3.8 too, tests/test_c_host.py.)"""
    if case != 2:
        return ()
    return tuple((tj, reference(tj + 1e-3, case)[2] - reference(tj, case)[2])
                 for tj in CASE2_SWITCHES)


_STEPS = {case: acceleration_steps(case) for case in (1, 2)}


def preview_correction(t: float, case: int, w: float, order: int):
    """x1r - x1d and its derivatives up to `order` (m, m/s, ..., m/s^order) at t, x1r the
    built-in reference of `case` convolved with the kernel of half-width w (s; lever D14,
    `ref_preview`), or None where x1r = x1d (farther than w from every switch). The largest
    deviation is 0.0040 da w^2 (0.08 cm for Case 2 at w = 1 s); the jerk's impulse da at t_j
    becomes the bump da kappa((t - t_j)/w)/w, at most 2.03 da / w."""
    out = None
    for tj, da in _STEPS.get(case, ()):
        s = (t - tj) / w
        if not -1.0 < s < 1.0:
            continue
        if out is None:
            out = [0.0] * (order + 1)
            if not _KERNEL:
                _KERNEL.extend(_kernel_polynomials())
        after = s > 0.0   # t = t_j belongs to the first piece, as in `reference`
        out[0] += da * w * w * (_at(_KERNEL[0], s) - (0.5 * s * s if after else 0.0))
        if order >= 1:
            out[1] += da * w * (_at(_KERNEL[1], s) - (s if after else 0.0))
        if order >= 2:
            out[2] += da * (_at(_KERNEL[2], s) - (1.0 if after else 0.0))
        for k in range(3, min(order, len(_KERNEL) - 1) + 1):
            out[k] += da * _at(_KERNEL[k], s) / w ** (k - 2)
    return out
