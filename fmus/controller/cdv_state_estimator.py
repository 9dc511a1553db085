"""State estimator of the controllers (issue 9): a Kalman filter on the plant's known model.

The controller FMU reads x1..x6 from whatever sensors the user connects. Fed to the
backstepping chain directly, white measurement noise is amplified by the chain's gains and by
its observers (lambda2 * x2 enters d2_hat one to one) until the loop diverges. This module
filters the measured state before the chain, on the known model of cdv_plant_model, with the
three acceleration uncertainties as extra states (extended-state Kalman filter):

    state  (x1..x6, d2, d4, d6)            d_i: everything the known model misses in x_i'
    model  x1' = x2,  x2' = a2(x, tau_s) + d2,  x3' = x4,  x4' = a4(x) + d4,
           x5' = x6,  x6' = a6(x, tau_s) + d6,  d_i' = white noise (random walk)
    (a2, a4, a6 = nominal_accelerations of the plant model, tau_s the applied torque)

- predict (`predict`, over the controller's step dt with tau_s held): the nonlinear model,
  classical RK4 with steps <= 1 ms, d held;
- correct (`correct`, at each sample, pure): x_hat+ = x_hat- + K (y - H x_hat-), axis by axis,
  where an axis is (position, rate, d) of the vehicle (x1, x2, d2), the wheel (x3, x4, d4) or
  the winch (x5, x6, d6), y = the measured (position, rate).

K is the steady-state Kalman gain of the per-axis discrete model (position, rate, d) with
sample time dt: A = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]], H = [[1, 0, 0], [0, 1, 0]],
R = diag(sigma_pos^2, sigma_rate^2) (white noise per sample), Q = the exact discretisation of
continuous white noise of intensity q_acc on the rate equation and q_dist on d'. The a-priori
covariance P solves the discrete algebraic Riccati equation, computed by the structure-
preserving doubling algorithm (pure Python 3x3 arithmetic, quadratic convergence, cached per
(dt, gains)). The cable coupling between the axes (stiffness/inertia about 2-8 1/s^2) is in
the prediction but not in the gain: it is small against the filter bandwidths (tens of 1/s).

Noise-adaptive gains (`adaptive`, issue 9): the user's sensors are of unknown noise level, so
the filter measures it from the measurements themselves and schedules K on it:

- noise level, per measured channel c (model-compensated second difference): with the model's
  predicted increment m_k = x_prior(k+1)[c] - x_post(k)[c] (which carries the known torque
  and cable forces, e.g. the winch rate's response g tau_s to a chattering torque),
  e1_k = y_k - y_{k-1} - m_{k-1} and e_k = e1_k - e1_{k-1}; for white measurement noise of
  standard deviation sigma, e_k = n_k - 2 n_{k-1} + n_{k-2} + (a change of the model error over
  one sample, ~dt^2 of its rate), so E[e^2] = 6 sigma^2; the running mean square
  ms_c += (dt / window) (e_k^2 - ms_c) (time constant `window`), started at the design noise
  6 sigma_design^2; sigma_hat_c = sqrt(ms_c / 6);
- gains: a table of the steady-state gains over a log grid of (sigma_pos, sigma_rate)
  (half decades, GRID_POS, GRID_RATE; the doubling solver, cached per process) built at the
  first prediction for the step dt; at run time K of each axis is interpolated bilinearly in
  (log sigma_pos_hat, log sigma_rate_hat), clamped to the grid (no Riccati per step). As the
  noise goes to 0 the gains approach the measurement itself (x_hat -> y, d_hat a difference
  quotient of the rate), so the chain sees the raw state as before the filter.

Sensor latency (`delays`, per channel, s): a measurement that arrives D_c = n_c steps after it
was taken (a DVL's ensemble, an encoder speed over a window) is compared with the estimate of
that time, not of now: the innovation is y_c - (x_hat_c - sum of the filter's model increments
over the last n_c steps), the model's own motion over the latency moved out of the comparison
(the same shift for the noise monitor's increments). The correction then acts on the current
estimate with the steady-state gain (the approximation of Alonso et al. for delayed
measurements: exact for the position of a constant-velocity motion, and it leaves the past
estimates alone, so a correction is not applied twice). A 50 ms-old DVL velocity compared with
the current estimate instead reads the vehicle's acceleration over 50 ms (up to 0.13 m/s in
Case 2) as a velocity error, and the loop diverged.

Latency identification (`identify_delay`, the controllers' lever est_delay_id): with no
latency declared, the winch channels' latency is found from the winch rate, whose increments
the torque moves at once: a sample n steps late changes by the model's increment of n steps
before (`_identify_delay`); the winch's channels are then fused as declared (`_set_lag`), the
vehicle's and the wheel's stay timely (their sensors may be others, and a wrong latency on
the vehicle's position destabilises).

Resolution (`resolution`, RESOLUTION_FLOOR): a quantized channel (an encoder without noise)
rounds the signal to multiples of its quantum q; the rounding error is correlated from sample
to sample, and the second-difference monitor counts a noise-free 1 mm encoder as about 0.3 mm
of white noise, for which the gains are too fast (238-323 N.m RMS torque noise). The quantum
is found from the samples (`_find_resolution`: the second differences of a quantized signal
are multiples of q) and a channel's counted noise level is at least q.

Jump detection (`jump_q` > 1, the controllers' lever est_jump): the disturbance intensities
are set for steady noise, so a step of a disturbance (Case 2's switch) is followed only in
0.1-0.2 s. On the vehicle's axis (JUMP_AXES) the running mean of the normalised position
innovation, less its baseline, shows such a step within a few samples; while it exceeds
`jump_level` standard deviations of white innovations the axis is corrected with the gains of
q * `jump_boost()`, the weight decaying with `jump_hold` afterwards (`_detect_jump`).

Pure Python floats, no numpy (it runs inside an FMU); unique file name across the project's
FMUs (PythonFMU #228).
"""
from __future__ import annotations

import math
from operator import add, sub
from typing import Optional, Sequence

try:  # inside the package
    from ..plant import cdv_plant_model as plant
except ImportError:  # inside an FMU, where the modules are top-level
    import cdv_plant_model as plant

Mat = list  # 3x3 as a list of 3 rows

#: axis j: (position index, rate index) in x; d_j is the uncertainty of x[rate]'
AXES = ((0, 1), (2, 3), (4, 5))


# --- small dense linear algebra (pure Python) ------------------------------------------------
def _dot(a, b) -> float:
    """Left to right (not sum(): compensated for floats since CPython 3.12)."""
    s = 0.0
    for x, y in zip(a, b):
        s += x * y
    return s


def _mm(a: Mat, b: Mat) -> Mat:
    """a b on lists (the 3 x 3 products of the Riccati solver's hot loop are _mm3's)."""
    cols = list(zip(*b))
    return [[_dot(row, col) for col in cols] for row in a]


def _tr(a: Mat) -> Mat:
    return [list(r) for r in zip(*a)]


def _add(a: Mat, b: Mat) -> Mat:
    return [[x + y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def _inv(a: Mat) -> Mat:
    """Inverse by Gauss-Jordan with partial pivoting (n = 2 or 3)."""
    n = len(a)
    m = [list(map(float, r)) + [1.0 if i == j else 0.0 for j in range(n)] for i, r in enumerate(a)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        if m[p][c] == 0.0:
            raise ZeroDivisionError("singular matrix in the Kalman gain design")
        m[c], m[p] = m[p], m[c]
        piv = m[c][c]
        m[c] = [v / piv for v in m[c]]
        for r in range(n):
            if r != c and m[r][c] != 0.0:
                f = m[r][c]
                m[r] = [vr - f * vc for vr, vc in zip(m[r], m[c])]
    return [r[n:] for r in m]


def _eye(n: int) -> Mat:
    return [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]


def axis_model(dt: float, q_acc: float, q_dist: float, order: int = 1):
    """(A, Q) of one axis over a sample dt. order 1: (position, rate, d), white noise q_dist
    on d' (d a random walk); order 2: (position, rate, d, d'), white noise q_dist on d''
    (d an integrated random walk: ramps and slow sines are followed without lag). q_acc: white
    noise on the rate equation. Q is the exact discretisation (Q_ij = q dt^(a+b+1) /
    ((a+b+1) a! b!), a, b the integrator counts from the noise input to states i, j)."""
    n = 3 + (order - 1)
    A = [[(dt ** (j - i)) / math.factorial(j - i) if j >= i else 0.0 for j in range(n)]
         for i in range(n)]

    def block(q, last):   # noise entering state `last`
        Q = [[0.0] * n for _ in range(n)]
        for i in range(last + 1):
            for j in range(last + 1):
                a, b = last - i, last - j
                Q[i][j] = q * dt ** (a + b + 1) / ((a + b + 1) * math.factorial(a) * math.factorial(b))
        return Q
    return A, _add(block(q_dist, n - 1), block(q_acc, 1))


def _mm3(a: tuple, b: tuple) -> tuple:
    """_mm of two 3 x 3 matrices as row-major 9-tuples: the same sums, from 0.0 left to
    right, so the same floats."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (0.0 + a0 * b0 + a1 * b3 + a2 * b6, 0.0 + a0 * b1 + a1 * b4 + a2 * b7,
            0.0 + a0 * b2 + a1 * b5 + a2 * b8,
            0.0 + a3 * b0 + a4 * b3 + a5 * b6, 0.0 + a3 * b1 + a4 * b4 + a5 * b7,
            0.0 + a3 * b2 + a4 * b5 + a5 * b8,
            0.0 + a6 * b0 + a7 * b3 + a8 * b6, 0.0 + a6 * b1 + a7 * b4 + a8 * b7,
            0.0 + a6 * b2 + a7 * b5 + a8 * b8)


def _tr3(a: tuple) -> tuple:
    return a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]


def _inv3(a: tuple) -> tuple:
    """_inv of a 3 x 3 row-major 9-tuple, unrolled: the same Gauss-Jordan steps (partial
    pivoting, the first of equal pivots, the rows swapped as _inv swaps them, a row with a
    zero in the pivot column left alone) on the columns that still matter (an eliminated
    column is exactly 0 or 1 in _inv and feeds nothing), so the same floats."""
    m = [(a[0], a[1], a[2], 1.0, 0.0, 0.0), (a[3], a[4], a[5], 0.0, 1.0, 0.0),
         (a[6], a[7], a[8], 0.0, 0.0, 1.0)]
    # column 0: pivot, normalise (columns 1-5), eliminate from the other two rows
    p, best = 0, abs(a[0])
    if abs(a[3]) > best:
        p, best = 1, abs(a[3])
    if abs(a[6]) > best:
        p = 2
    m[0], m[p] = m[p], m[0]
    piv, b1, b2, b3, b4, b5 = m[0]
    if piv == 0.0:
        raise ZeroDivisionError("singular matrix in the Kalman gain design")
    b1, b2, b3, b4, b5 = b1 / piv, b2 / piv, b3 / piv, b4 / piv, b5 / piv
    f, c1, c2, c3, c4, c5 = m[1]
    if f != 0.0:
        c1, c2, c3, c4, c5 = c1 - f * b1, c2 - f * b2, c3 - f * b3, c4 - f * b4, c5 - f * b5
    f, d1, d2, d3, d4, d5 = m[2]
    if f != 0.0:
        d1, d2, d3, d4, d5 = d1 - f * b1, d2 - f * b2, d3 - f * b3, d4 - f * b4, d5 - f * b5
    # column 1: rows (b, c, d) from column 1 on; pivot between c and d
    if abs(d1) > abs(c1):
        c1, c2, c3, c4, c5, d1, d2, d3, d4, d5 = d1, d2, d3, d4, d5, c1, c2, c3, c4, c5
    if c1 == 0.0:
        raise ZeroDivisionError("singular matrix in the Kalman gain design")
    c2, c3, c4, c5 = c2 / c1, c3 / c1, c4 / c1, c5 / c1
    if b1 != 0.0:
        b2, b3, b4, b5 = b2 - b1 * c2, b3 - b1 * c3, b4 - b1 * c4, b5 - b1 * c5
    if d1 != 0.0:
        d2, d3, d4, d5 = d2 - d1 * c2, d3 - d1 * c3, d4 - d1 * c4, d5 - d1 * c5
    # column 2: the pivot is d's
    if d2 == 0.0:
        raise ZeroDivisionError("singular matrix in the Kalman gain design")
    d3, d4, d5 = d3 / d2, d4 / d2, d5 / d2
    if b2 != 0.0:
        b3, b4, b5 = b3 - b2 * d3, b4 - b2 * d4, b5 - b2 * d5
    if c2 != 0.0:
        c3, c4, c5 = c3 - c2 * d3, c4 - c2 * d4, c5 - c2 * d5
    return b3, b4, b5, c3, c4, c5, d3, d4, d5


def _dare_doubling3(A: Mat, Q: Mat, r_pos: float, r_rate: float, tol: float,
                    max_iter: int) -> Mat:
    """solve_filter_dare for n = 3 (order 1, every axis of the default filter; the adaptive
    gains solve it at every new cell): the same iteration on 9-tuples, equal bit for bit
    (tests/test_robust_design.py), about three times faster."""
    Ak = _tr3(tuple(v for r in A for v in r))
    Gk = (1.0 / r_pos, 0.0, 0.0, 0.0, 1.0 / r_rate, 0.0, 0.0, 0.0, 0.0)
    Hk = tuple(v for r in Q for v in r)
    for _ in range(max_iter):
        g = _mm3(Gk, Hk)
        Winv = _inv3((1.0 + g[0], 0.0 + g[1], 0.0 + g[2], 0.0 + g[3], 1.0 + g[4], 0.0 + g[5],
                      0.0 + g[6], 0.0 + g[7], 1.0 + g[8]))
        AW = _mm3(Ak, Winv)
        A_next = _mm3(AW, Ak)
        At = _tr3(Ak)
        G_next = tuple(map(add, Gk, _mm3(_mm3(AW, Gk), At)))
        H_next = tuple(map(add, Hk, _mm3(_mm3(At, Hk), _mm3(Winv, Ak))))
        diff = max(map(abs, map(sub, H_next, Hk)))
        scale = max(map(abs, H_next))
        Ak, Gk, Hk = A_next, G_next, H_next
        if diff <= tol * scale:
            break
    else:
        raise ArithmeticError("the Kalman gain design (doubling algorithm) did not converge")
    return [[0.5 * (Hk[3 * i + j] + Hk[3 * j + i]) for j in range(3)] for i in range(3)]


def solve_filter_dare(A: Mat, Q: Mat, r_pos: float, r_rate: float, tol: float = 1e-13,
                      max_iter: int = 200) -> Mat:
    """A-priori steady-state covariance P = A P A' - A P H'(H P H' + R)^-1 H P A' + Q with
    H = [[1,0,...],[0,1,0,...]], R = diag(r_pos, r_rate): the doubling algorithm on the dual
    control DARE (A -> A', B -> H')."""
    if len(A) == 3:
        return _dare_doubling3(A, Q, r_pos, r_rate, tol, max_iter)
    return _dare_doubling(A, Q, r_pos, r_rate, tol, max_iter)


def _dare_doubling(A: Mat, Q: Mat, r_pos: float, r_rate: float, tol: float,
                   max_iter: int) -> Mat:
    """solve_filter_dare on lists, any n (order 2: n = 4)."""
    n = len(A)
    Ak = _tr(A)
    Gk = [[0.0] * n for _ in range(n)]   # H' R^-1 H
    Gk[0][0], Gk[1][1] = 1.0 / r_pos, 1.0 / r_rate
    Hk = [list(r) for r in Q]
    I3 = _eye(n)
    for _ in range(max_iter):
        Winv = _inv(_add(I3, _mm(Gk, Hk)))
        AW = _mm(Ak, Winv)
        A_next = _mm(AW, Ak)
        G_next = _add(Gk, _mm(_mm(AW, Gk), _tr(Ak)))
        H_next = _add(Hk, _mm(_mm(_tr(Ak), Hk), _mm(Winv, Ak)))
        diff = max(abs(a - b) for ra, rb in zip(H_next, Hk) for a, b in zip(ra, rb))
        scale = max(abs(a) for r in H_next for a in r)
        Ak, Gk, Hk = A_next, G_next, H_next
        if diff <= tol * scale:
            break
    else:
        raise ArithmeticError("the Kalman gain design (doubling algorithm) did not converge")
    return [[0.5 * (Hk[i][j] + Hk[j][i]) for j in range(n)] for i in range(n)]


def kalman_gain(dt: float, sigma_pos: float, sigma_rate: float, q_acc: float,
                q_dist: float, order: int = 1) -> Mat:
    """The steady-state gain K (3x2, or 4x2 for order 2) of one axis: x+ = x- + K (y - H x-)."""
    A, Q = axis_model(dt, q_acc, q_dist, order)
    r_pos, r_rate = sigma_pos ** 2, sigma_rate ** 2
    P = solve_filter_dare(A, Q, r_pos, r_rate)
    S = [[P[0][0] + r_pos, P[0][1]], [P[1][0], P[1][1] + r_rate]]
    Si = _inv(S)
    PHt = [[P[i][0], P[i][1]] for i in range(len(P))]
    return _mm(PHt, Si)


_GAIN_CACHE: dict = {}

#: the adaptive gains' grid: log10 of sigma, (first, last, points) in half decades; positions
#: in m (x1) or rad (x3, x5), rates in m/s or rad/s. Noise levels outside are clamped.
GRID_POS = (-7.0, -1.0, 13)
GRID_RATE = (-6.0, 0.0, 13)
_TABLE_CACHE: dict = {}
#: gain tables kept per process (each holds the cells solved so far)
TABLE_CACHE_SIZE = 16
#: the adaptive gains are re-interpolated every GAIN_EVERY samples (the noise level moves on
#: the monitor's window, 100 ms; the interpolation costs ~5 us per axis)
GAIN_EVERY = 8


def _grid(g) -> list:
    lo, hi, m = g
    return [lo + (hi - lo) * i / (m - 1) for i in range(m)]


class GainTable:
    """The steady-state gains of `kalman_gain` on the grid: cell(i, j) = the flattened gain
    (rows of K) at sigma_pos = 10^GRID_POS[i], sigma_rate = 10^GRID_RATE[j], each solved on
    first use and kept (a run visits a few cells of the 13 x 13: solving them all took
    0.2-0.4 s at every start of a process)."""

    def __init__(self, dt: float, q_acc: float, q_dist: float, order: int = 1):
        self.dt, self.q_acc, self.q_dist, self.order = dt, q_acc, q_dist, order
        self.pos, self.rate = _grid(GRID_POS), _grid(GRID_RATE)
        self.cells: dict = {}

    def cell(self, i: int, j: int) -> list:
        c = self.cells.get((i, j))
        if c is None:
            K = kalman_gain(self.dt, 10.0 ** self.pos[i], 10.0 ** self.rate[j], self.q_acc,
                            self.q_dist, self.order)
            c = self.cells[(i, j)] = [v for r in K for v in r]
        return c


def gain_table(dt: float, q_acc: float, q_dist: float, order: int = 1) -> GainTable:
    """The GainTable of (dt, q_acc, q_dist, order), one per process."""
    # the table of the rounded step: steps that differ in their last bits (a host's float
    # time grid) share it, and its gains must not depend on which of them came first in the
    # process (every FMU instance of a process shares this cache)
    dt_key = round(dt, 12)
    key = (dt_key, q_acc, q_dist, order, GRID_POS, GRID_RATE)
    # least recently used out (the fast gains' boost moves with the noise level: a new
    # table at each of their updates, which must not push out the tables in steady use)
    tab = _TABLE_CACHE.pop(key, None)
    if tab is None:
        tab = GainTable(dt_key, q_acc, q_dist, order)
        if len(_TABLE_CACHE) >= TABLE_CACHE_SIZE:
            del _TABLE_CACHE[next(iter(_TABLE_CACHE))]
    _TABLE_CACHE[key] = tab
    return tab


def _cell(log10_sigma: float, g) -> tuple:
    """(index of the grid cell, weight of its upper corner) for log10(sigma), clamped."""
    lo, hi, m = g
    u = (log10_sigma - lo) * (m - 1) / (hi - lo)
    if u <= 0.0:
        return 0, 0.0
    if u >= m - 1:
        return m - 2, 1.0
    i = int(u)
    return i, u - i


_HALF_LOG10 = 0.5 / math.log(10.0)


def interpolated_gain(table: list, sigma2_pos: float, sigma2_rate: float) -> list:
    """K (rows) bilinear in (log sigma_pos, log sigma_rate) from `gain_table`; sigma2: the
    noise variances (a zero variance is clamped to the grid's first point)."""
    lp = _HALF_LOG10 * math.log(sigma2_pos) if sigma2_pos > 0.0 else -1e300
    lr = _HALF_LOG10 * math.log(sigma2_rate) if sigma2_rate > 0.0 else -1e300
    i, a = _cell(lp, GRID_POS)
    j, b = _cell(lr, GRID_RATE)
    cells = table.cells   # (the solved cells read directly; cell() solves a missing one)
    k00 = cells.get((i, j)) or table.cell(i, j)
    k01 = cells.get((i, j + 1)) or table.cell(i, j + 1)
    k10 = cells.get((i + 1, j)) or table.cell(i + 1, j)
    k11 = cells.get((i + 1, j + 1)) or table.cell(i + 1, j + 1)
    c00, c01, c10, c11 = (1.0 - a) * (1.0 - b), (1.0 - a) * b, a * (1.0 - b), a * b
    flat = [c00 * w + c01 * x + c10 * y + c11 * z for w, x, y, z in zip(k00, k01, k10, k11)]
    return [flat[r:r + 2] for r in range(0, len(flat), 2)]


def _model_f(acc, tau_s, d2, d4, d6, r2, r4, r6):
    """The filter's model x' = f(s, y) over a prediction (s: the time since its start):
    the known accelerations acc([y, tau_s]) plus d + s d' (see the module docstring)."""
    def f(s, y):
        a = acc([y[0], y[1], y[2], y[3], y[4], y[5], tau_s])
        return (y[1], a[0] + d2 + s * r2, y[3], a[1] + d4 + s * r4, y[5], a[2] + d6 + s * r6)
    return f


#: jump detection runs only on an axis whose MEASURED position noise level (the monitor's, or
#: the design value without `adaptive`; not raised to the latency floor) is at least this (m or
#: rad): below it the gains pass the measurement through already (the noise-free case, where
#: the innovations are the model's one-step error and not noise). A declared latency floors the
#: gains' level, not this one: behind a late but exact sensor the fast observer of D10 (six
#: times the vehicle observer's bandwidth) made Case 2 diverge at a 2 ms latency.
JUMP_MIN_SIGMA = 1.0e-6
#: jump detection: time constant of the baseline mean of the normalised innovations (what a
#: bias or a slow model error leaves in them), s
JUMP_BASELINE = 0.2
#: a channel's noise level, as the gains count it, is at least this many times its
#: resolution (`StateEstimator.resolution`): a quantizer's rounding error is
#: correlated from sample to sample, not white, and the second-difference monitor counts a
#: noise-free 1 mm encoder as about 0.3 mm of white noise, for which the gains are four times
#: too fast (323 / 238 N.m RMS in Cases 1 / 2; 50 / 63 N.m with the floor). One resolution
#: also keeps the rounding (at most half of it) below the jump detector's threshold (its
#: normalised running mean stays under 0.5, the threshold is 0.8 at 20 ms); half of it fired
#: the detector on the 1 mm encoder and Case 2 diverged
RESOLUTION_FLOOR = 1.0
#: a channel's resolution is taken as found once the smallest non-zero second difference of
#: its samples has recurred this many times (to RESOLUTION_RTOL): a quantized signal's second
#: differences are multiples of its quantum, a continuous signal's take no value twice
RESOLUTION_COUNT = 10
RESOLUTION_RTOL = 1.0e-6   # (a relative tolerance, no difference step)
#: a second difference within this many double-precision epsilons of the value counts as 0
#: (1.156 - 1.155 is 0.0010000000000000009 in floats)
ZERO_ULPS = 64 * 2.0 ** -52
#: a channel whose second differences were this many times no multiple of the smallest one
#: is continuous: its search ends (a quantized channel fails only while its smallest second
#: difference is not yet the quantum, a few times; white noise every other sample)
RESOLUTION_GIVE_UP = 100
#: the axes with jump detection: the vehicle's (d2 enters the tracked x1 through two
#: integrators). The winch axis carries the drive's unmodelled dynamics (behind the hydraulic
#: winch its innovations fired the detector 99.6 % of the time) and, with the wheel, only adds
#: divergence risk (behind a 1 mm-quantized vehicle position, before RESOLUTION_FLOOR, Case 2
#: diverged with detection on every axis)
JUMP_AXES = (0,)
#: jump detection leaves a position channel alone whose hold fraction (the share of samples
#: that repeat the previous one) reaches this at the 1 ms step (JUMP_STEP_REF) it was made at:
#: a sample period over 1 / (1 - 0.25) = 1.33 ms (a 100 Hz suite's fast gains of its 10 ms
#: period made Case 2 diverge). Below that step the bound is that same period in time, so that
#: a host stepping at 0.5 ms, which sees a 1 kHz position sensor repeat every other sample
#: (hold 0.5), keeps the detector: counted in steps, it lost it, and A-BTSMC's realistic Case
#: 2 diverged after the 15 s switch (6.06 cm at 1 ms). At and above 1 ms the bound stays 0.25.
JUMP_HOLD_MAX = 0.25
JUMP_STEP_REF = 1.0e-3

#: latency: the estimate's bandwidth from a channel of latency D at most 1 / (this * D)
LATENCY_MARGIN = 4.0
#: latency identification (`_identify_delay`): the longest latency identified (s), the
#: window of its running means (s), the axis whose rate it reads (the winch's: the torque
#: moves it at once; the vehicle's rate follows the cables smoothly and a lagging
#: disturbance estimate mimics a latency there), and the tests of a candidate lag: a ratio to
#: the current lag's mean square, a distinct minimum against its neighbours, the excitation
#: in noise variances per window sample (the noise at least ID_SIGMA_MIN, rad/s: below it
#: a difference of increments is round-off), held for ID_CONFIRM s
ID_MAX = 0.012
ID_WINDOW = 0.2
ID_AXIS = 2
ID_RATIO = 0.25
ID_SHARP = 0.9
ID_DISTINCT = 0.5
ID_SNR = 16.0
ID_SIGMA_MIN = 1.0e-6
ID_CONFIRM = 0.02
ID_BLEND = 0.2
#: the identification ends once the current lag has been clearly the best (the same tests
#: against the runner-up) for this long in all (s)
ID_SETTLE = 1.0
#: the longest sensor latency accepted, s (a channel this late carries a bandwidth <= 0.025 1/s)
MAX_DELAY = 10.0

_PREDICTIONS: dict = {}   # p (a frozen dataclass: equal parameters, one entry) -> function


def prediction_function(p: plant.PlantParams):
    """One RK4 step of the prediction (`_model_f` through cdv_plant_model.rk4_stages) for the
    known model p, compiled to straight-line code (cdv_plant_model.compile_rk4; the same
    operations as on floats): fn((x1..x6, tau_s, d2, d4, d6, d2', d4', d6', s0, sm, s1, h))
    -> x after the step. Where p cannot be traced (a branch on the state), rk4_stages on floats.
    Kept per process and parameter values (the next run of a sweep reuses it)."""
    fn = _PREDICTIONS.get(p)
    if fn is not None:
        return fn
    try:
        def traced(v):
            return plant.nominal_accelerations(v[:6], v[6], p)
        fn = plant.compile_rk4(lambda *a: _model_f(traced, *a),
                               ("tau_s", "d2", "d4", "d6", "r2", "r4", "r6"), "prediction")
    except TypeError:
        acc = plant.accelerations_function(p)

        def fn(v):
            return plant.rk4_stages(_model_f(acc, *v[6:13]), v[:6], v[16], v[13], v[14], v[15])
    if len(_PREDICTIONS) > 16:
        _PREDICTIONS.clear()
    _PREDICTIONS[p] = fn
    return fn


class StateEstimator:
    """The extended-state Kalman filter on the known model (see the module docstring).

    sigma_pos, sigma_rate: the design measurement noise (per sample) of the positions
    (x1 m; x3, x5 rad) and of the rates (x2 m/s; x4, x6 rad/s) (with `adaptive`: the initial
    noise level, before the measurements have shown theirs); q_acc: intensity of the
    rate-equation noise; q_dist = (q2, q4, q6): intensities of the disturbance model's
    driving noise (the disturbance bandwidth: larger = faster d_hat, more noise); order 1:
    d a random walk, order 2: d an integrated random walk (d' estimated too); adaptive: the
    gains scheduled on the noise level measured online over `window` seconds."""

    def __init__(self, params: plant.PlantParams, sigma_pos: float, sigma_rate: float,
                 q_acc: float, q_dist: Sequence[float], order: int = 1,
                 h_internal: float = 1e-3, adaptive: bool = False, window: float = 0.1,
                 delays: Sequence[float] = (0.0,) * 6, jump_q: float = 1.0,
                 jump_level: float = 5.0, jump_window: float = 0.02, jump_hold: float = 0.2,
                 identify_delay: bool = False):
        for name, v in (("sigma_pos", sigma_pos), ("sigma_rate", sigma_rate),
                        ("window", window)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"parameter {name} = {v} must be finite and > 0")
        for name, v in (("q_acc", q_acc),) + tuple(zip(("q2", "q4", "q6"), q_dist)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"parameter {name} = {v} must be finite and >= 0")
        if order not in (1, 2):
            raise ValueError(f"parameter order = {order} is not 1 or 2")
        if len(delays) != 6:
            raise ValueError(f"delays: {len(delays)} values, expected 6 (x1..x6)")
        for i, v in enumerate(delays, 1):
            if not (math.isfinite(v) and 0.0 <= v <= MAX_DELAY):
                raise ValueError(f"parameter est_delay{i} = {v} must be in [0, {MAX_DELAY}] s")
        if not (math.isfinite(jump_q) and jump_q >= 1.0):
            raise ValueError(f"parameter est_jump_q = {jump_q} must be finite and >= 1")
        for name, v in (("est_jump_level", jump_level), ("est_jump_window", jump_window),
                        ("est_jump_hold", jump_hold)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"parameter {name} = {v} must be finite and > 0")
        self.p = params
        self._predict = prediction_function(params)   # looked up once, not per step
        self.sigma_pos = float(sigma_pos)
        self.sigma_rate = float(sigma_rate)
        self.q_acc = float(q_acc)
        self.q_dist = tuple(float(v) for v in q_dist)
        self.order = int(order)
        self.h_internal = h_internal
        self._pred_steps = None   # (dt, m, h) of the last step size (plain data: FMU state)
        self.adaptive = bool(adaptive)
        self.window = float(window)
        self.delays = tuple(float(v) for v in delays)
        self._has_delay = any(self.delays)
        self._lag_steps: tuple = ()   # n_c = round(delay_c / dt), set at the first prediction
        self._declared = self.delays   # (an identified latency replaces them until reset)
        self.identify_delay = bool(identify_delay)
        self.jump_q = float(jump_q)   # 1: no jump detection
        self.jump_level = float(jump_level)
        self.jump_window = float(jump_window)
        self.jump_hold = float(jump_hold)
        self.reset([0.0] * 6)

    def gains(self, dt: float, boost: float = 1.0) -> list:
        """[K_axis] for sample time dt and the design noise (cached per process), for the
        disturbance intensities q_j * boost."""
        key = (round(dt, 12), self.sigma_pos, self.sigma_rate, self.q_acc, self.q_dist, self.order,
               self.delays, boost)
        K = _GAIN_CACHE.get(key)
        if K is None:   # (the rounded step, as gain_table)
            K = []
            for j, q in enumerate(self.q_dist):
                vp, vv = self.latency_floor(j, key[0], boost)
                sp = math.sqrt(vp) if vp > self.sigma_pos ** 2 else self.sigma_pos
                sv = math.sqrt(vv) if vv > self.sigma_rate ** 2 else self.sigma_rate
                K.append(kalman_gain(key[0], sp, sv, self.q_acc, q * boost, self.order))
            if len(_GAIN_CACHE) > 64:
                _GAIN_CACHE.clear()
            _GAIN_CACHE[key] = K
        if boost == 1.0 and self.jump_q > 1.0:
            for j in JUMP_AXES:
                vp = self.latency_floor(j, key[0])[0]
                self._jump_sigma[j] = math.sqrt(vp) if vp > self.sigma_pos ** 2 else self.sigma_pos
                self._jump_noise[j] = self.sigma_pos
        return K

    def reset(self, x0: Sequence[float]) -> None:
        """Prior x_hat = x0, d_hat = d_hat' = 0; the first correction trusts the measurement;
        the noise level back at the design values."""
        self.x = [float(v) for v in x0]
        self.d = [0.0, 0.0, 0.0]
        self.dd = [0.0, 0.0, 0.0]
        self.started = False
        self.K: Optional[list] = None
        # noise monitor (plain data): mean square of the second differences per channel,
        # the last measurement, first difference and predicted increment
        v_p, v_r = 6.0 * self.sigma_pos ** 2, 6.0 * self.sigma_rate ** 2
        self.ms = [v_p, v_r, v_p, v_r, v_p, v_r]
        self._y_prev: Optional[list] = None   # per channel: the last FRESH measurement
        self._e1_prev: Optional[list] = None  # per channel: e1 at the last fresh sample
        self._m_prev: Optional[list] = None   # the predicted increment of the last step
        self._m_acc = [0.0] * 6               # predicted increment since the last fresh sample
        self._n_since = [0] * 6               # steps since the last fresh sample
        self._n_pred = 0
        self._y_last: Optional[list] = None   # the raw measurement of the last sample
        self.hold = [0.0] * 6   # running fraction of samples that repeat the previous one
        # per channel the resolution found (see RESOLUTION_FLOOR; inf: none, a continuous
        # signal) and its search: the last change, the smallest non-zero second difference
        # so far, how often it recurred and how often the second difference was 0
        self.resolution = [math.inf] * 6
        self._res_dy: list = [None] * 6
        self._res_min = [math.inf] * 6
        self._res_n = [0] * 6
        self._res_zero = [0] * 6
        self._res_fail = [0] * 6   # second differences that were no multiple of the smallest
        self._res_active = list(range(6))   # the channels still searched
        # the factor between the filter's coordinates and the measurement (x = scale * y per
        # channel; the controller's est_radius scales the angles): the monitor works on the
        # measurement itself, so that a moving scale is not read as noise
        self.scale = [1.0] * 6
        self._K_dt = 0.0
        self._jump_step = None   # _detect_jump's (dt, g, g_baseline, decay, hold bound)
        # sensor latency: P_j = the sum of the first j model increments, in a ring of the last
        # R (see _shift_increments; _lag_dt = 0: the ring is laid out at the next prediction)
        self._pre: list = []
        self._n_inc = 0
        self._lag_dt = 0.0
        self.lag = [0.0] * 6
        # jump detection (see _detect_jump): per axis the running mean of the normalised
        # position innovation, the weight of the fast gains, the position noise level the
        # gains count (set with the gains) and the fast gains (made when a jump first shows)
        self.jump_mean = [0.0, 0.0, 0.0]
        self.jump_base = [0.0, 0.0, 0.0]   # the baseline mean (a bias, a slow model error)
        self.jump = [0.0, 0.0, 0.0]
        self._jump_sigma = [0.0, 0.0, 0.0]
        self._jump_noise = [0.0, 0.0, 0.0]   # the measured part of it (no latency floor)
        self._K_fast: Optional[list] = None
        # latency identification (see _identify_delay, plain data): the winch rate's last
        # measurement and measured increment, the model's last increment, the changes of the
        # model's increment (newest first), the running mean squares S_n, the identified lag
        # (steps), the time since the start or the last change, the candidate and how long
        # it has held
        self.delays = self._declared   # an identified latency is forgotten
        self._has_delay = any(self.delays)
        self._id_on = self.identify_delay and not self._has_delay
        self._id_incs: list = []   # (posterior, prior) of the last steps (newest first)
        self.lag_weight = 1.0      # the identified latency's weight (ramps to 1)
        self._id_y: Optional[float] = None
        self._id_dy: Optional[float] = None
        self._id_inc: Optional[float] = None
        self._id_dh: list = []
        self._id_S: list = []
        self.delay_steps = 0
        self._id_t = 0.0
        self._id_b = -1
        self._id_ok = 0.0
        self._id_settle = 0.0

    @property
    def identifying(self) -> bool:
        """Whether the latency identification still runs (est_delay_id, no latency declared,
        not yet settled: see `_identify_delay`)."""
        return self._id_on

    def noise_sigma(self) -> list:
        """The measured noise level (standard deviation per sample) of the measured x1..x6, in
        the measurement's units (the design values until the measurements have shown theirs,
        or without `adaptive`)."""
        if not self.adaptive:
            return [self.sigma_pos, self.sigma_rate] * 3
        return [math.sqrt(v / 6.0) for v in self.ms]

    def rate_sigma(self, j: int) -> float:
        """The noise level (standard deviation per sample, the measurement's units) of axis j's
        rate channel as the gains count it: the measured level (`noise_sigma`), times N_v / N_p
        when it is held between samples longer than the axis's position, at least the latency
        floor (`latency_floor`). With every channel fresh and timely, noise_sigma's value."""
        iv = AXES[j][1]
        dt = self._K_dt or self._lag_dt   # (0 before the first prediction: no floor yet)
        if not self.adaptive:
            vv = self.latency_floor(j, dt)[1] if dt > 0.0 else 0.0
            return math.sqrt(vv) if vv > self.sigma_rate ** 2 else self.sigma_rate
        c = self.scale[iv]
        return math.sqrt(self._counted(j, dt, 1) / (c * c))

    def correct(self, y: Sequence[float], raw: Optional[Sequence[float]] = None) -> tuple:
        """(x_hat, d_hat, d_hat') a posteriori for the measurement y; pure (the prior is not
        moved). `raw`: the measurement as the sensors gave it (y = scale * raw, default y).
        A channel whose raw value repeats the previous sample's exactly brings no new
        measurement (a sensor that samples slower than the controller holds its last value,
        e.g. a 10 Hz DVL): its innovation is not used (the axis is corrected by its other
        channel); real measurement noise never repeats a float exactly."""
        if not self.started or self.K is None:
            return [float(v) for v in y], list(self.d), list(self.dd)
        prior = self.x
        x = list(prior)
        d = list(self.d)
        dd = list(self.dd)
        last = self._y_last
        r = y if raw is None else raw
        lag = self.lag   # the estimate at the instant each channel's sample was taken
        gains, jump, fast, second = self.K, self.jump, self._K_fast, self.order == 2
        for j, (ip, iv) in enumerate(AXES):
            ep = y[ip] - (prior[ip] - lag[ip])
            ev = y[iv] - (prior[iv] - lag[iv])
            if last is not None:
                if r[ip] == last[ip]:
                    ep = 0.0
                if r[iv] == last[iv]:
                    ev = 0.0
            K = gains[j]
            m = jump[j]
            if m > 0.0 and fast is not None:   # a jump: towards the fast gains
                K = [[a + m * (b - a) for a, b in zip(ra, rb)]
                     for ra, rb in zip(K, fast[j])]
            kp, kv, kd = K[0], K[1], K[2]
            x[ip] += kp[0] * ep + kp[1] * ev
            x[iv] += kv[0] * ep + kv[1] * ev
            d[j] += kd[0] * ep + kd[1] * ev
            if second:
                dd[j] += K[3][0] * ep + K[3][1] * ev
        return x, d, dd

    def predict(self, post: tuple, tau_s: float, dt: float,
                y: Optional[Sequence[float]] = None) -> None:
        """The prior at t + dt from the posterior (x, d, d') at t with tau_s held (RK4, steps
        <= 1 ms; d(t + s) = d + s d'); with `adaptive`, y (the measurement of t) updates the
        noise level and the gains for the next correction."""
        x_post, d0, dd = post
        if self.order == 1:
            dd = [0.0, 0.0, 0.0]
        d2, d4, d6 = d0
        r2, r4, r6 = dd
        steps = self._pred_steps
        if steps is None or steps[0] != dt:   # (m, h) of this step size
            m = plant.substeps(dt, self.h_internal)
            steps = self._pred_steps = (dt, m, dt / m)
        _, m, h = steps
        fn = self._predict
        if m == 1:   # (s0 = 0 * h, s0 + 0.5 h, s0 + h: the same floats)
            x = list(fn((*x_post, tau_s, d2, d4, d6, r2, r4, r6, 0.0, 0.5 * h, h, h)))
        else:
            x = list(x_post)
            for k in range(m):
                s0 = k * h
                x = fn((*x, tau_s, d2, d4, d6, r2, r4, r6, s0, s0 + 0.5 * h, s0 + h, h))
            x = list(x)
        x1, x2, x3, x4, x5, x6 = x
        d = [d2 + dt * r2, d4 + dt * r4, d6 + dt * r6]
        if not math.isfinite(x1 + x2 + x3 + x4 + x5 + x6 + d[0] + d[1] + d[2] + r2 + r4 + r6):
            raise FloatingPointError("state estimate turned non-finite")
        fresh = None
        if y is not None:
            y = list(map(float, y))
            last = self._y_last
            if last is not None:   # the channels' hold fractions (see adaptive_gains)
                fresh = [a != b for a, b in zip(y, last)]
                g = dt / self.window
                g = 1.0 if g > 1.0 else g
                self.hold = [h + g * ((0.0 if f else 1.0) - h) for h, f in zip(self.hold, fresh)]
                self._find_resolution(y, last)
            self._y_last = y
        if self._id_on and y is not None:
            self._identify_delay(y, x_post, x, dt, fresh)
        m_now = None
        if self._has_delay:
            m_now = self._shift_increments(x_post, x, dt)
        if self.adaptive and y is not None:
            self._observe_noise(y, x_post, x, dt, fresh, m_now)
        if self.jump_q > 1.0 and y is not None and self.K is not None:
            self._detect_jump(y, dt, fresh)
        self.x = x
        self.d = d
        self.dd = list(dd)
        self.started = True
        if self.adaptive:
            # (a step size that differs in its last bits, as t_k+1 - t_k of a master's float
            # grid, is the same step: the schedule must not depend on the rounding)
            if (self.K is None or self._n_pred % GAIN_EVERY == 0
                    or abs(self._K_dt - dt) > 1e-9 * dt):
                self.K = self.adaptive_gains(dt)
                self._K_fast = None
                self._K_dt = dt
            self._n_pred += 1
        else:
            self.K = self.gains(dt)
            self._K_fast = None
            self._K_dt = dt
        if self.jump_q > 1.0 and self._K_fast is None and max(self.jump) > 0.0:
            boost = self.jump_boost()
            self._K_fast = (self.adaptive_gains(dt, boost, JUMP_AXES) if self.adaptive
                            else self.gains(dt, boost))

    def _identify_delay(self, y, x_post, x_prior, dt, fresh) -> None:
        """Latency identification (lever est_delay_id): a measurement n steps late changes
        by the model's increment of n steps before, not by this step's. On the winch rate
        (the torque moves it at once, g tau_s per step), for each candidate lag n = 0..N
        (N = ID_MAX / dt) the running mean square over ID_WINDOW of

            r_n = (the change of the measured increment) - (the change of the model's
                  increment n steps before)

        (differences of increments: a smooth model error, which an older increment's trend
        can mimic, drops out; white noise adds the same 6 sigma^2 to every S_n). The lag
        moves to the best candidate b when, for ID_CONFIRM s in a row, S_b is a distinct
        minimum (below ID_SHARP times the smaller and ID_DISTINCT times the larger of its
        neighbours: a flat run of S_n, as one outlier leaves it, is no evidence of a lag),
        below ID_RATIO times the current lag's S, and the two differ by more than ID_SNR
        noise variances per window sample (excitation above the noise; at least
        ID_SIGMA_MIN). The winch's channels then count as that late (`delays`): the comparison
        with the estimate of then and the gains' latency floor as for a declared one
        (`_set_lag`).
        Once the current lag has passed the same tests against the runner-up for ID_SETTLE
        s in all, the identification ends (a sensor's latency does not change; timely
        sensors: at about 1.2 s in Cases 1 and 2, exact or behind the row-2 noise)."""
        iv = AXES[ID_AXIS][1]
        N = int(ID_MAX / dt + 0.5)
        inc = x_prior[iv] - x_post[iv]
        incp = self._id_inc
        self._id_inc = inc
        D = self._id_dh
        if len(D) != N + 1:   # the first step (the increment before it taken as 0: the
            if N < 1:          # start's torque step is the best excitation), another dt
                self._id_on = False
                return
            self._id_dh = [inc - (0.0 if incp is None else incp)] + [0.0] * N
            self._id_incs = [(x_post, x_prior)]
            self._id_S = [0.0] * (N + 1)
            self._id_t = 0.0
            self._id_y = self.scale[iv] * y[iv]
            self._id_dy = None
            return
        incs = self._id_incs
        incs.insert(0, (x_post, x_prior))   # (the increments made at a switch only)
        if len(incs) > N + 1:
            incs.pop()
        if fresh is not None and not fresh[iv]:   # a held sample: the chain starts again
            self._id_y = self._id_dy = None
            D.insert(0, inc - incp)
            D.pop()
            return
        yv = self.scale[iv] * y[iv]
        yp, dyp = self._id_y, self._id_dy
        self._id_y = yv
        dy = self._id_dy = None if yp is None else yv - yp
        if dy is None or dyp is None:
            D.insert(0, inc - incp)
            D.pop()
            return
        S = self._id_S
        # r_n against D[n] = the change of the model's increment n steps before the last
        ddy = dy - dyp
        g = dt / ID_WINDOW
        g = 1.0 if g > 1.0 else g
        S = self._id_S = [a + g * ((ddy - h) * (ddy - h) - a) for a, h in zip(S, D)]
        D.insert(0, inc - incp)
        D.pop()
        self._id_t += dt
        if self._id_t < ID_WINDOW:
            return
        m = min(S)
        b = S.index(m)
        n = self.delay_steps
        ok = False
        v = self.ms[iv] / 6.0 * self.scale[iv] ** 2
        v = ID_SNR * g * (v if v > ID_SIGMA_MIN * ID_SIGMA_MIN else ID_SIGMA_MIN * ID_SIGMA_MIN)
        if b == n:   # the current lag the best: settled once clearly so for ID_SETTLE s
            r = sorted(S)[1]
            if m < ID_RATIO * r and r - m > v:
                self._id_settle += dt
                if self._id_settle >= ID_SETTLE:
                    self._id_on = False   # (a sensor's latency does not change)
        elif m < ID_RATIO * S[n]:
            lo = S[b - 1] if b > 0 else math.inf
            hi = S[b + 1] if b < N else math.inf
            if lo > hi:
                lo, hi = hi, lo
            ok = m < ID_SHARP * lo and m < ID_DISTINCT * hi and S[n] - m > v
        if not ok:
            self._id_b, self._id_ok = -1, 0.0
            return
        if self._id_b != b:
            self._id_b, self._id_ok = b, 0.0
        self._id_ok += dt
        if self._id_ok < ID_CONFIRM:
            return
        self.delay_steps = b
        self._id_t, self._id_b, self._id_ok, self._id_settle = 0.0, -1, 0.0, 0.0
        self._set_lag(b, dt)

    def _set_lag(self, n: int, dt: float) -> None:
        """The identified axis's channels (the winch's angle and rate) n steps late from now:
        the ring of `_shift_increments` laid out from the model's increments of the last
        steps (as if the latency had been declared from the start: the comparison with the
        estimate of then, the noise monitor's increments, the gains' latency floor), the
        latency's weight in the comparison ramping from 0 to 1 over ID_BLEND (at once, the
        estimate would jump by the motion over the latency, a kick of the chain's virtual
        commands). The other axes stay timely: their sensors may be other sensors (behind
        the realistic suite, its 6 ms encoder speed given to the 1 ms position and the 50 ms
        DVL as well made Case 2 diverge, 22 m; 4.2 cm so)."""
        d = [0.0] * 6
        for c in AXES[ID_AXIS]:
            d[c] = n * dt
        self.delays = tuple(d)
        self._has_delay = n > 0
        self._lag_steps = tuple(int(v / dt + 0.5) for v in d)
        self._lag_dt = dt
        R = n + 2
        # the n increments before this step's, oldest first (this step's comes with the
        # prediction's _shift_increments)
        past = self._id_incs[1:n + 1][::-1]
        pre = [None] * R
        acc = [0.0] * 6
        pre[0] = list(acc)
        for j, (xa, xb) in enumerate(past, 1):
            acc = [a + (q - p) for a, p, q in zip(acc, xa, xb)]
            pre[j % R] = acc
        self._pre = pre
        self._n_inc = len(past)
        self.lag_weight = 0.0
        if n == 0:
            self.lag = [0.0] * 6

    def _find_resolution(self, y, last) -> None:
        """The channels' resolutions (a converter's quantum q, measurement units). A quantized
        signal changes by multiples of q, so its second differences
        s_k = (y_k - y_k-1) - (y_k-1 - y_k-2) are multiples of q: 0 and +-q recur (a 1 mm
        encoder at 0.3 m/s: changes of 0 and 1 mm; held between samples the same). The
        resolution is q once the smallest non-zero |s| has recurred and s = 0 has occurred
        RESOLUTION_COUNT times each, every |s| since a multiple of it; an |s| that is not one
        starts the search again, and after RESOLUTION_GIVE_UP of those the channel is taken
        as continuous and no longer searched. A continuous signal's second differences are no
        multiples of one value (noise), or never 0 (a smooth motion's a dt^2): no resolution
        (inf). (The smallest change itself is no quantum: a precise signal moving steadily
        changes by its speed times dt at every sample.)"""
        active = self._res_active
        if not active:   # (every channel decided)
            return
        dys, mins, ns, zs, res = (self._res_dy, self._res_min, self._res_n, self._res_zero,
                                  self.resolution)
        tol = RESOLUTION_RTOL
        N = RESOLUTION_COUNT
        for c in active:
            dy = y[c] - last[c]
            dp = dys[c]
            dys[c] = dy
            if dp is None:
                continue
            e = abs(dy - dp)
            m = mins[c]
            if e <= ZERO_ULPS * abs(y[c]):   # 0 but for the floats' rounding of q's multiples
                zs[c] += 1
            elif e < m * (1.0 - tol):     # a new smallest: the search starts on it
                mins[c], ns[c], zs[c], res[c] = e, 1, 0, math.inf
                continue
            else:
                k = e / m
                r = float(round(k))
                if abs(k - r) > tol * r:  # no multiple: not quantized (at m)
                    mins[c], ns[c], zs[c], res[c] = math.inf, 0, 0, math.inf
                    self._res_fail[c] += 1
                    if self._res_fail[c] >= RESOLUTION_GIVE_UP:
                        self._res_active = [a for a in active if a != c]
                    continue
                if r == 1.0:
                    ns[c] += 1
            if ns[c] >= N and zs[c] >= N:
                res[c] = m

    def _shift_increments(self, x_post, x_prior, dt) -> list:
        """Sensor latency: record this step's model increment, update each channel's sum over
        its latency (`lag`, used by `correct`) and return the increment of n_c steps ago per
        channel (the one a latency-n_c measurement's own increment shows now; 0 while the
        record is shorter), in the filter's coordinates. O(1) per step whatever the latency:
        prefix sums P_j of the increments in a ring of max(n) + 2, lag_c = P_k - P_(k - n_c)
        (their rounding is that of P, about ulp(the distance moved), not a running drift)."""
        if abs(dt - self._lag_dt) > 1e-9 * dt:
            self._lag_steps = tuple(int(D / dt + 0.5) for D in self.delays)
            self._lag_dt = dt
            self._pre = [None] * (max(self._lag_steps) + 2)
            self._pre[0] = [0.0] * 6
            self._n_inc = 0
        n = self._lag_steps
        pre, R = self._pre, len(self._pre)
        k = self._n_inc
        last = pre[k % R]
        k += 1
        cur = pre[k % R] = [p + (b - a) for p, a, b in zip(last, x_post, x_prior)]
        self._n_inc = k
        self.lag = [cur[c] - pre[(k - n[c]) % R][c] if n[c] < k else cur[c] for c in range(6)]
        if self.lag_weight < 1.0:   # an identified latency, ramping in (see _set_lag)
            w = self.lag_weight = min(1.0, self.lag_weight + dt / ID_BLEND)
            self.lag = [w * v for v in self.lag]
        out = []
        for c in range(6):
            j = k - n[c]   # the increment number j = P_j - P_(j-1), 0 before the record
            out.append(pre[j % R][c] - pre[(j - 1) % R][c] if j >= 1 else 0.0)
        return out

    def _observe_noise(self, y, x_post, x_prior, dt, fresh=None, m_delayed=None) -> None:
        """One sample of the noise monitor (see the module docstring); y the measurement in
        its own units (x / scale). A channel is measured at its fresh samples only (`fresh`:
        which channels changed since the last step; None: all): e1 = y - y_at_last_fresh -
        the model's increment since then, e the change of e1 between fresh samples, weighted
        by the time between them (for a channel fresh every step this is the per-step
        second difference)."""
        if m_delayed is None:
            m_now = [(b - a) / c for a, b, c in zip(x_post, x_prior, self.scale)]
        else:   # sensor latency: the increment of the step the sample belongs to
            m_now = [a / c for a, c in zip(m_delayed, self.scale)]
        y_prev = self._y_prev
        if y_prev is None:
            self._y_prev = list(y)
            self._m_prev = m_now
            return
        acc, n_since, e1_prev, ms = self._m_acc, self._n_since, self._e1_prev, self.ms
        if (e1_prev is not None and (fresh is None or all(fresh)) and not any(n_since)
                and None not in e1_prev):
            # every channel fresh now and at the last step (sensors at the controller's rate):
            # the per-step second difference, the same arithmetic as the loop below
            e1 = [a - b - c for a, b, c in zip(y, y_prev, self._m_prev)]
            g = dt / self.window
            g = 1.0 if g > 1.0 else g
            ms[:] = [m + g * ((a - b) * (a - b) - m) for m, a, b in zip(ms, e1, e1_prev)]
            self._e1_prev = e1
            self._y_prev = list(y)
            self._m_prev = m_now
            return
        if e1_prev is None:
            e1_prev = self._e1_prev = [None] * 6
        for c in range(6):
            acc[c] += self._m_prev[c]
            n_since[c] += 1
            if fresh is not None and not fresh[c]:
                continue
            e1 = y[c] - y_prev[c] - acc[c]
            if e1_prev[c] is not None:
                g = n_since[c] * dt / self.window
                g = 1.0 if g > 1.0 else g
                e = e1 - e1_prev[c]
                ms[c] += g * (e * e - ms[c])
            e1_prev[c] = e1
            y_prev[c] = y[c]
            acc[c] = 0.0
            n_since[c] = 0
        self._m_prev = m_now

    def _detect_jump(self, y, dt, fresh) -> None:
        """Jump detection (lever est_jump): a step of the vehicle's disturbance d2 (Case 2's
        switch at t = 15 s moves it by 2.8 m/s^2) leaves the filter's position innovations
        nu = y_pos - x_hat_pos (at the sample instant) of one sign, growing as d t^2 / 2, where
        a filter tuned for the noise rows (a low disturbance bandwidth) needs 0.1-0.2 s to
        follow. At each fresh position sample: nu / sigma (sigma the position noise level the
        gains count), its running mean over est_jump_window (g = dt / window) minus its
        baseline mean over JUMP_BASELINE (what a bias or a slow model error leaves in it);
        while that exceeds est_jump_level standard deviations of the mean of white
        innovations, sqrt(g / (2 - g)) (0.16 at 1 ms and 20 ms), the axis is corrected with
        the gains of the intensity q * est_jump_q (weight 1), the weight decaying with
        est_jump_hold afterwards (`correct` blends the gains). Classical maneuver detection of
        target tracking (adaptive process noise, Bar-Shalom), on the signed mean so that a
        step shows within a few samples. Left alone (each measured to raise the torque or
        diverge in the loop otherwise): the axes other than JUMP_AXES, a position below
        JUMP_MIN_SIGMA (noise-free: the gains pass it through already), a position held
        between samples. (A quantized position is counted with at least one resolution of
        noise, RESOLUTION_FLOOR, which keeps its rounding below the threshold.) The fast gains' factor of q falls above the design noise (`jump_boost`). In the
        measurement's units times scale, as `correct`."""
        c = self._jump_step
        if c is None or c[0] != dt:   # what depends on the step only, once per step size
            hold_max = 1.0 - (1.0 - JUMP_HOLD_MAX) * (dt / JUMP_STEP_REF)
            c = self._jump_step = (dt, dt / self.jump_window, dt / JUMP_BASELINE,
                                   math.exp(-dt / self.jump_hold),
                                   hold_max if hold_max > JUMP_HOLD_MAX else JUMP_HOLD_MAX)
        _, g1, gb1, decay, hold_max = c
        lag, xp, sc = self.lag, self.x, self.scale
        L = self.jump_level
        for j in JUMP_AXES:
            ip = AXES[j][0]
            sig = self._jump_sigma[j]
            hit = False
            # (a position held between samples, a period over 1.33 ms, is left alone)
            if (self._jump_noise[j] >= JUMP_MIN_SIGMA and (fresh is None or fresh[ip])
                    and self.hold[ip] < hold_max):
                nu = (sc[ip] * y[ip] - (xp[ip] - lag[ip])) / sig
                g = 1.0 if g1 > 1.0 else g1
                gb = 1.0 if gb1 > 1.0 else gb1
                ms = self.jump_mean[j] = self.jump_mean[j] + g * (nu - self.jump_mean[j])
                mb = self.jump_base[j] = self.jump_base[j] + gb * (nu - self.jump_base[j])
                e = ms - mb
                hit = e * e > L * L * (g / (2.0 - g) if g < 1.0 else 1.0)
            mj = 1.0 if hit else self.jump[j] * decay
            self.jump[j] = mj if mj > 1e-3 else 0.0

    def jump_boost(self) -> float:
        """The factor of q of the fast gains: jump_q at or below the design position noise
        sigma_pos, falling with the square of the measured level above it (the vehicle axis',
        as the gains count it), at least 1. A 100-fold q behind ten times the row-2 noise (1 cm)
        made Case 2 diverge; there the factor is 1."""
        sig = self._jump_sigma[JUMP_AXES[0]]
        if sig <= self.sigma_pos:
            return self.jump_q
        b = self.jump_q * (self.sigma_pos / sig) ** 2
        return b if b > 1.0 else 1.0

    def adaptive_gains(self, dt: float, boost: float = 1.0, axes=None) -> list:
        """[K_axis] interpolated at the measured noise level (table cached per process), for
        the disturbance intensities q_j * boost (est_jump's fast gains: boost = jump_q).
        `axes`: compute only these (the fast gains: only JUMP_AXES blend towards them, and a
        boost that moves with the noise level makes a new table, whose cells are Riccati
        solutions, at every call); the others are the current gains self.K."""
        out = []
        tabs = {}
        for j, q in enumerate(self.q_dist):
            if axes is not None and j not in axes:
                out.append(self.K[j])
                continue
            q = q * boost
            tab = tabs.get(q)
            if tab is None:
                tab = tabs[q] = gain_table(dt, self.q_acc, q, self.order)
            vp, vv, n_eff = self.counted_variances(j, dt, boost)
            if n_eff > 1:
                tab = gain_table(dt * n_eff, self.q_acc, q, self.order)
            out.append(interpolated_gain(tab, vp, vv))
            if boost == 1.0:
                self._jump_sigma[j] = math.sqrt(vp)
                if j in JUMP_AXES:
                    self._jump_noise[j] = math.sqrt(self._counted(j, dt, 0, 1.0, floor=False))
        return out

    def counted_variances(self, j: int, dt: float, boost: float = 1.0) -> tuple:
        """(position variance, rate variance, n_eff) of axis j as the adaptive gains count
        them, in the filter's coordinates: the measured levels (noise monitor), a slower
        channel's inflated, each at least its latency floor; n_eff the faster channel's period
        in steps, whose gain table the axis uses.

        Sensors slower than the controller: a channel fresh in a fraction 1 - h of the samples
        has a period of N = 1 / (1 - h) steps. The axis is corrected at its channels' fresh
        samples, with the steady-state gain of the faster channel's period N_f (a 100 Hz suite
        read at 1 kHz: the gain of a 10 ms filter, applied every 10th step); the slower channel
        counts with its variance * (N / N_f)^2 (a 10 Hz DVL beside a 1 kHz position: 1e4, since
        its value is up to a period old; the axis leans on the faster channel)."""
        Np, Nv = self._period(2 * j), self._period(2 * j + 1)
        return (self._counted(j, dt, 0, boost, periods=(Np, Nv)),
                self._counted(j, dt, 1, boost, periods=(Nv, Np)),
                int(min(Np, Nv) + 0.5))

    def _period(self, ch: int) -> float:
        """Channel ch's sample period in steps, N = 1 / (1 - hold fraction)."""
        u = 1.0 - self.hold[ch]
        return 1.0 / (u if u > 1e-3 else 1e-3)

    def _counted(self, j: int, dt: float, which: int, boost: float = 1.0,
                 floor: bool = True, periods: Optional[tuple] = None) -> float:
        """counted_variances' position (which = 0) or rate (1) variance of axis j; floor=False:
        without the latency floor (the measured part). periods: (N, No) of this channel and
        the axis' other one, if the caller has them."""
        ch = 2 * j + which
        N, No = periods or (self._period(ch), self._period(2 * j + 1 - which))
        f = (N if N < No else No) / N      # N_f / N_c
        c = self.scale[ch]
        v = self.ms[ch] / 6.0
        q = RESOLUTION_FLOOR * self.resolution[ch]   # (inf: no resolution found)
        if q < math.inf and q * q > v:
            v = q * q
        v = c * c * v / (f * f)
        if floor and self._has_delay and dt > 0.0:
            low = self.latency_floor(j, dt, boost)[which]
            v = low if low > v else v
        return v

    def latency_floor(self, j: int, dt: float, boost: float = 1.0) -> tuple:
        """(position, rate) noise variances below which axis j's gains do not go, for its
        channels' latencies: a measurement D old can only carry an estimate of bandwidth well
        below 1 / D (a delayed loop of higher gain oscillates: with the noise-free pass-through
        gains and a 50 ms DVL the estimate diverged). The filter's bandwidth from a channel of
        variance r is about (q / (r dt))^(1/4) through a rate and (q / (r dt))^(1/6) through a
        position (q = the axis' est_q); the floor keeps it <= 1 / (LATENCY_MARGIN D):
        r >= q (LATENCY_MARGIN D)^4 / dt (rate), q (LATENCY_MARGIN D)^6 / dt (position).
        0 without latency. boost: the factor of q (est_jump's fast gains)."""
        q = self.q_dist[j] * boost
        ip, iv = AXES[j]
        Dp, Dv = LATENCY_MARGIN * self.delays[ip], LATENCY_MARGIN * self.delays[iv]
        return q * Dp ** 6 / dt, q * Dv ** 4 / dt
