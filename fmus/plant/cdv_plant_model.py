"""Cable-driven underwater vehicle on a tension leg platform: the plant's equations.

Paper: "Adaptive Trajectory Tracking Control of a Cable-Driven Underwater Vehicle on a
Tension Leg Platform", eq. (1), (2), (4), Table 1, and the uncertainties of Sec. IV.B (Case 1)
and Sec. IV.C (Case 2).

State x = [x1..x6] = [x, x_dot, q2, q2_dot, q1, q1_dot]
(vehicle position m, velocity m/s, guide-wheel angle rad, rate rad/s, winch angle rad, rate rad/s).

This module is pure: plain functions of (t, x, tau_s, params, case), no FMI. The FMU
(CableDrivenVehicle.py), the monolithic runner and the controllers' known model all use it.
Its file name is unique across the project's FMUs (PythonFMU #228): inside an FMU it is
imported as a top-level module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

try:  # inside the package
    from .. import cdv_autodiff as ad
except ImportError:  # inside an FMU, where the modules are top-level
    import cdv_autodiff as ad

State = Sequence[float]

#: uncertainty_case values
CASE_NONE, CASE_1, CASE_2 = 0, 1, 2


def _p(default: float, unit: str, doc: str, positive: bool = False):
    return field(default=default, metadata={"unit": unit, "doc": doc, "positive": positive})


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters, Table 1 of the paper (SI units)."""

    M: float = _p(100.0, "kg", "mass of the vehicle", positive=True)
    dM: float = _p(10.0, "kg", "added mass (may be negative as long as M + dM > 0)")
    Cd: float = _p(0.1, "1", "drag force coefficient")
    rho: float = _p(998.2, "kg/m3", "water density")
    A: float = _p(0.5, "m2", "sectional area of the vehicle in the direction of motion")
    K11: float = _p(250.0, "N/m", "cable 1 (winch-vehicle) linear stiffness")
    K12: float = _p(120.0, "N/m3", "cable 1 cubic stiffness")
    K21: float = _p(250.0, "N/m", "cable 2 (vehicle-wheel) linear stiffness")
    K22: float = _p(120.0, "N/m3", "cable 2 cubic stiffness")
    K31: float = _p(250.0, "N/m", "cable 3 (wheel-winch) linear stiffness")
    K32: float = _p(120.0, "N/m3", "cable 3 cubic stiffness")
    R: float = _p(1.0, "m", "radius of winch and guide wheel", positive=True)
    J1: float = _p(200.0, "kg.m2", "moment of inertia of the winch", positive=True)
    J2: float = _p(100.0, "kg.m2", "moment of inertia of the guide wheel", positive=True)
    n: float = _p(200.0, "1", "reduction ratio of the winch", positive=True)
    tau_max: float = _p(500.0, "N.m", "winch torque limit tau_m of eq. (2)", positive=True)
    disturbance_scale: float = _p(1.0, "1", "factor on every uncertainty d_i, df_i of the chosen "
                                  "case (1 = as printed; for robustness studies)")
    #: False: the cable-3 term on the winch with the sign printed in eq. (1) (what the paper
    #: simulated); True: the sign of Newton's third law, for which the cable energy is conserved.
    energy_consistent_cable3: bool = field(
        default=False,
        metadata={"unit": "", "doc": "cable-3 torque on the winch: false = as printed in eq. (1), "
                  "true = energy-consistent (Newton's third law)", "positive": False})
    # Realism options (issue 9, item 4); the defaults are the paper's model, so that the
    # controllers' known model (PlantParams() with its defaults) stays the printed one.
    #: False: the printed tension law, a cable pushes when compressed; True: a cable cannot
    #: push, F_i = max(0, T0 + K_i1 d_i + K_i2 d_i^3).
    slack: bool = field(
        default=False,
        metadata={"unit": "", "doc": "cables go slack: true = a cable cannot push, "
                  "F_i = max(0, T0 + K_i1 d_i + K_i2 d_i^3); false = as printed", "positive": False})
    T0: float = _p(0.0, "N", "cable pretension, the same in all three cables (one closed loop "
                   "over frictionless sheaves carries one static tension): F_i = T0 + "
                   "K_i1 d_i + K_i2 d_i^3, >= 0")
    c_wheel: float = _p(0.0, "N.m.s/rad", "viscous damping of the guide-wheel bearing, torque "
                        "-c_wheel*x4 on the wheel, >= 0")
    c_winch: float = _p(0.0, "N.m.s/rad", "viscous damping of the winch bearing, torque "
                        "-c_winch*x6 on the winch drum, >= 0")

    @property
    def mass(self) -> float:
        """M + dM, kg."""
        return self.M + self.dM

    @property
    def g(self) -> float:
        """Input gain g = n / J1 of eq. (4), 1/(kg.m2)."""
        return self.n / self.J1

    def validate(self) -> None:
        """Raise ValueError naming the first parameter that is not finite or not positive."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not math.isfinite(v):
                raise ValueError(f"parameter {f.name} = {v} is not finite")
            if f.metadata.get("positive") and v <= 0.0:
                raise ValueError(f"parameter {f.name} = {v} must be > 0")
        if self.mass <= 0.0:
            raise ValueError(f"parameters M + dM = {self.mass} must be > 0")
        if self.disturbance_scale < 0.0:
            raise ValueError(f"parameter disturbance_scale = {self.disturbance_scale} must be >= 0")
        for name in ("T0", "c_wheel", "c_winch"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"parameter {name} = {getattr(self, name)} must be >= 0")
        if self.slack:
            # energy() needs the one deformation at which a cable goes slack: F_i(d) must
            # increase strictly, as a cable's does
            for name in ("K11", "K21", "K31"):
                if getattr(self, name) <= 0.0:
                    raise ValueError(f"parameter {name} = {getattr(self, name)} must be > 0 "
                                     "with slack cables")
            for name in ("K12", "K22", "K32"):
                if getattr(self, name) < 0.0:
                    raise ValueError(f"parameter {name} = {getattr(self, name)} must be >= 0 "
                                     "with slack cables")


def deformations(x: State, p: PlantParams) -> tuple[float, float, float]:
    """Cable deformations (m): d1 = R*q1 - x, d2 = x - R*q2, d3 = R*q2 - R*q1 (eq. 1)."""
    return (p.R * x[4] - x[0], x[0] - p.R * x[2], p.R * x[2] - p.R * x[4])


def tensions(x: State, p: PlantParams) -> tuple[float, float, float]:
    """Cable tensions F_i = K_i1*delta_i + K_i2*delta_i^3 + T0 (N), Sec. IV.D, plus the
    pretension T0 (default 0); with `slack` a cable cannot push: F_i = max(0, ...)."""
    e1, e2, e3 = deformations(x, p)
    F = (p.K11 * e1 + p.K12 * e1 * e1 * e1 + p.T0,
         p.K21 * e2 + p.K22 * e2 * e2 * e2 + p.T0,
         p.K31 * e3 + p.K32 * e3 * e3 * e3 + p.T0)
    if p.slack:   # (ad.pos: max(0, F) on floats and on traced values)
        return (ad.pos(F[0]), ad.pos(F[1]), ad.pos(F[2]))
    return F


def drag(x2: float, p: PlantParams) -> float:
    """Water resistance F_d = 0.5*Cd*rho*A*x2*|x2| (N); eq. (1) prints x2^2, which would not
    oppose motion for x2 < 0."""
    return 0.5 * p.Cd * p.rho * p.A * x2 * abs(x2)


def saturate(u: float, tau_max: float) -> float:
    """tau_s = sat(u), eq. (2)."""
    return tau_max if u >= tau_max else (-tau_max if u <= -tau_max else u)


def cable3_winch_sign(p: PlantParams) -> float:
    """Sign of the cable-3 torque K31*R*delta3 on the winch: -1 as printed in eq. (1),
    +1 energy-consistent."""
    return 1.0 if p.energy_consistent_cable3 else -1.0


def nominal_accelerations(x: State, tau_s: float, p: PlantParams) -> tuple[float, float, float]:
    """Known part of (x2', x4', x6') of eq. (1): cable forces, drag, the winch torque and the
    bearings' viscous damping -c_wheel*x4, -c_winch*x6 (0 as printed)."""
    F1, F2, F3 = tensions(x, p)
    a_vehicle = (F1 - F2 - drag(x[1], p)) / p.mass
    a_wheel = (F2 * p.R - F3 * p.R - p.c_wheel * x[3]) / p.J2
    a_winch = (p.n * tau_s - F1 * p.R + cable3_winch_sign(p) * F3 * p.R - p.c_winch * x[5]) / p.J1
    return a_vehicle, a_wheel, a_winch


def known_f(x: State, p: PlantParams) -> tuple[float, float, float]:
    """The known functions f2, f4, f6 of eq. (4), including the artificial "-x3" in f2 and
    "-x5" in f4 that give the strict-feedback form x2' = x3 + f2 + ..., x4' = x5 + f4 + ...;
    f6 excludes the input term g*u."""
    a2, a4, a6 = nominal_accelerations(x, 0.0, p)
    return a2 - x[2], a4 - x[4], a6


def uncertainties(t: float, x: State, case: int, piece_t: float | None = None,
                  scale: float = 1.0) -> tuple[float, float, float, float, float, float]:
    """(d2, d4, d6, df2, df4, df6) acting at time t (s) in state x; accelerations in m/s^2
    (i = 2) and rad/s^2 (i = 4, 6).

    Case 1 (Sec. IV.B): d2 = sin(0.5t)+1, d4 = 1.5 sin t + 1, d6 = 3 sin 2t + 3,
    df_i = 0.01 cos t. Case 2 (Sec. IV.C), piecewise and state-dependent with x_i, i = 2, 4, 6;
    t <= 5 belongs to the first piece, 5 < t <= 15 to the second, t > 15 to the last.
    `piece_t` (default t) selects the piece: an integrator passes a time inside its step, so
    that a step that starts or ends on a switch uses the formula of the interval it covers (the
    value at the switch instant itself has no weight in the solution). `scale` multiplies all six.
    """
    tp = t if piece_t is None else piece_t
    return _uncertainties(t, x, case, case2_piece(tp) if case == CASE_2 else 0, scale,
                          math.sin, math.cos)


def case2_piece(tp: float) -> int:
    """The piece of Case 2 that time tp belongs to: 0 for tp <= 5, 1 for 5 < tp <= 15, 2 after."""
    return 0 if tp <= 5.0 else (1 if tp <= 15.0 else 2)


def _uncertainties(t, x, case: int, piece: int, scale, sin, cos) -> tuple:
    """`uncertainties` in the piece `piece` of Case 2 (case2_piece), with the sine and cosine
    given (math's, or cdv_autodiff's to trace the formulas)."""
    if scale != 1.0:
        return tuple(scale * v for v in _uncertainties(t, x, case, piece, 1.0, sin, cos))
    if case == CASE_NONE:
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if case == CASE_1:
        df = 0.01 * cos(t)
        return (sin(0.5 * t) + 1.0, 1.5 * sin(t) + 1.0, 3.0 * sin(2.0 * t) + 3.0,
                df, df, df)
    if case == CASE_2:
        v2, v4, v6 = x[1], x[3], x[5]
        if piece == 0:
            s, c = sin(t), 0.01 * cos(t)
            return (v2 * s, v4 * s, v6 * s, v2 * c, v4 * c, v6 * c)
        if piece == 1:
            s2, c2 = 1.5 * sin(2.0 * t), 0.01 * cos(2.0 * t)
            return (v2 * v2 * s2 + 0.1, v4 * v4 * s2 + 0.1, v6 * v6 * s2 + 0.1,
                    v2 * v2 * c2 + 0.1, v4 * v4 * c2 + 0.1, v6 * v6 * c2 + 0.1)
        s, c = 2.0 * sin(t), 0.01 * cos(t)
        return (v2 * s, v4 * s, v6 * s, v2 * c, v4 * c, v6 * c)
    raise ValueError(f"uncertainty_case = {case} is not 0, 1 or 2")


def rhs(t: float, x: State, tau_s: float, p: PlantParams, case: int,
        piece_t: float | None = None) -> list[float]:
    """x' of eq. (4) for the applied (already saturated) winch torque tau_s (N.m); `piece_t` as
    in `uncertainties`."""
    tp = t if piece_t is None else piece_t
    piece = case2_piece(tp) if case == CASE_2 else 0
    return list(_plant_f(p, case, piece, tau_s, math.sin, math.cos)(t, x))


def slack_deformation(k1: float, k2: float, T0: float) -> float:
    """The deformation d* <= 0 at which a cable's tension T0 + k1 d + k2 d^3 reaches 0 (m):
    the one real root of the increasing cubic (k1 > 0, k2 >= 0; Cardano's formula)."""
    if k2 == 0.0:
        return -T0 / k1
    q, r = T0 / k2, k1 / k2  # d^3 + r d + q = 0, discriminant > 0: one real root
    w = math.sqrt(q * q / 4.0 + r * r * r / 27.0)
    return _cbrt(-q / 2.0 + w) + _cbrt(-q / 2.0 - w)


def _cbrt(v: float) -> float:
    return math.copysign(abs(v) ** (1.0 / 3.0), v)


def energy(x: State, p: PlantParams) -> float:
    """Kinetic plus cable potential energy (J). A cable's potential is the integral of its
    tension over its deformation from 0 to d_i: G(d) = T0 d + K_i1 d^2/2 + K_i2 d^4/4, and with
    `slack` G(max(d, d*)) (no force, so no energy change, below the slack deformation d*).
    The T0 d_i terms sum to 0 (d1 + d2 + d3 = 0: one closed loop). Conserved with
    energy_consistent_cable3, no torque, drag, damping or uncertainty; with the bearings'
    damping dE/dt = -c_wheel x4^2 - c_winch x6^2."""
    e = deformations(x, p)
    pot = 0.0
    for (k1, k2), d in zip(((p.K11, p.K12), (p.K21, p.K22), (p.K31, p.K32)), e):
        if p.slack:
            d = max(d, slack_deformation(k1, k2, p.T0))
        pot += p.T0 * d + k1 * d * d / 2.0 + k2 * d * d * d * d / 4.0
    return 0.5 * (p.mass * x[1] ** 2 + p.J2 * x[3] ** 2 + p.J1 * x[5] ** 2) + pot


def rk4_step(t: float, x: State, tau_s: float, h: float, p: PlantParams, case: int,
             t_next: float | None = None) -> list[float]:
    """One classical Runge-Kutta step of length h (s); the uncertainties are evaluated at every
    stage, so the state-dependent Case 2 is integrated as a part of the plant. `t_next` is the
    step's end time as the caller computes it (default t + h): the last stage is evaluated
    exactly there, so a step ending on a piece boundary of Case 2 (t = 5, 15 s) stays in the
    piece it belongs to."""
    return _rk4(t, x, tau_s, h, p, case, t_next)


def _rk4(t, x, tau_s, h, p, case, t_next=None):
    """rk4_step: the whole step compiled to straight-line code (`step_function`; this is the
    plant's hot loop), or, where it cannot be traced, `rk4_stages` on floats."""
    t_next = t + h if t_next is None else t_next
    tm = t + 0.5 * h  # every stage uses the Case 2 piece of the step's interior
    piece = case2_piece(tm) if case == CASE_2 else 0
    fn = step_function(p, case, piece)
    if fn is not None:
        x0, x1, x2, x3, x4, x5 = x
        return list(fn((x0, x1, x2, x3, x4, x5, tau_s, t, tm, t_next, h)))
    # not traceable (a branch on the state): the same formulas on floats
    return rk4_stages(_plant_f(p, case, piece, tau_s, math.sin, math.cos), x, h, t, tm, t_next)


def _plant_f(p, case, piece, tau_s, sin, cos):
    """x' = f(t, y) of the plant for `rk4_stages` (eq. 4, with the uncertainties of the case
    in the given piece), on floats or on traced values."""
    scale = p.disturbance_scale

    def f(ts, y):
        a2, a4, a6 = nominal_accelerations(y, tau_s, p)
        d2, d4, d6, df2, df4, df6 = _uncertainties(ts, y, case, piece, scale, sin, cos)
        return (y[1], a2 + df2 + d2, y[3], a4 + df4 + d4, y[5], a6 + df6 + d6)
    return f


def compile_rk4(make_f, extra: Sequence[str], fname: str):
    """`rk4_stages` of x' = f(t, y) compiled to straight-line code by cdv_autodiff (the same
    operations, so the same values bit for bit): make_f(*extra leaves) -> f; the compiled
    function takes (x1..x6, *extra, t0, tm, t1, h) and returns the state after the step.
    Raises TypeError when f cannot be traced (a branch on the state)."""
    tape = ad.Tape()
    xs = [tape.leaf(f"x{i}") for i in range(1, 7)]
    ex = [tape.leaf(name) for name in extra]
    t0, tm, t1, h = (tape.leaf(name) for name in ("t0", "tm", "t1", "h"))
    out = rk4_stages(make_f(*ex), xs, h, t0, tm, t1)
    return ad.compile_function(tape, xs + ex + [t0, tm, t1, h], out, fname=fname)


_STEPS: dict = {}


def step_function(p: PlantParams, case: int, piece: int = 0):
    """The plant's RK4 step (`rk4_stages` of `rhs` in Case 2's piece `piece`) for parameters p,
    compiled (`compile_rk4`, traced once per parameter set, case and piece): fn((x1..x6,
    tau_s, t0, tm, t1, h)) -> x after the step; None where it cannot be traced (a branch on the state)."""
    key = (id(p), case, piece)
    entry = _STEPS.get(key)
    if entry is not None and entry[0] is p:
        return entry[1]
    # an equal parameter set (a new PlantParams() per call) shares the compiled step: it is a
    # function of the values only (tracing again cost ~7 ms per call)
    vkey = (p, case, piece)
    if vkey in _STEPS:
        fn = _STEPS[vkey]
    else:
        try:
            fn = compile_rk4(lambda tau_s: _plant_f(p, case, piece, tau_s, ad.sin, ad.cos),
                             ("tau_s",), "plant_rk4")
        except TypeError:
            fn = None
    if len(_STEPS) > 64:
        _STEPS.clear()
    _STEPS[key] = (p, fn)   # p held: its id is not reused while the entry lives
    _STEPS[vkey] = fn
    return fn


def rk4_stages(f, x, h: float, t0: float, tm: float, t1: float) -> list[float]:
    """One classical RK4 step of a 6-state system x' = f(t, x) (the stages unrolled: the
    plant's and the controllers' state estimator's hot loop); the stages are evaluated at
    t0, tm, tm and t1 (tm = t0 + h/2, t1 = t0 + h as the caller counts time)."""
    x0, x1, x2, x3, x4, x5 = x
    hh = 0.5 * h
    k1 = f(t0, x)
    k2 = f(tm, (x0 + hh * k1[0], x1 + hh * k1[1], x2 + hh * k1[2], x3 + hh * k1[3],
                x4 + hh * k1[4], x5 + hh * k1[5]))
    k3 = f(tm, (x0 + hh * k2[0], x1 + hh * k2[1], x2 + hh * k2[2], x3 + hh * k2[3],
                x4 + hh * k2[4], x5 + hh * k2[5]))
    k4 = f(t1, (x0 + h * k3[0], x1 + h * k3[1], x2 + h * k3[2], x3 + h * k3[3],
                x4 + h * k3[4], x5 + h * k3[5]))
    h6 = h / 6.0
    return [xi + h6 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]


_ACCELERATIONS: dict = {}


def accelerations_function(p: PlantParams):
    """`nominal_accelerations` for the parameters p, compiled to straight-line code (traced
    once per parameter set with cdv_autodiff; bit-identical results): f([x1..x6, tau_s]) ->
    (a_vehicle, a_wheel, a_winch). Falls back to the plain function when it cannot be traced."""
    entry = _ACCELERATIONS.get(id(p))   # by identity: hashing the dataclass costs microseconds
    if entry is not None and entry[0] is p:
        return entry[1]
    try:
        tape = ad.Tape()
        leaves = [tape.leaf(f"x{i}") for i in range(1, 7)] + [tape.leaf("tau_s")]
        acc = nominal_accelerations(leaves[:6], leaves[6], p)
        fn = ad.compile_function(tape, leaves, list(acc), fname="accelerations")
    except TypeError:   # a branch on the state: evaluate the function itself
        def fn(v, p=p):
            return nominal_accelerations(v[:6], v[6], p)
    if len(_ACCELERATIONS) > 64:
        _ACCELERATIONS.clear()
    _ACCELERATIONS[id(p)] = (p, fn)   # p held: its id is not reused while the entry lives
    return fn


def substeps(dt: float, h_internal: float) -> int:
    """Number of equal internal steps that cover dt with steps no longer than h_internal."""
    return max(1, math.ceil(dt / h_internal - 1e-9))


def advance(t: float, x: State, tau: float, dt: float, p: PlantParams, case: int,
            h_internal: float = 1e-3, t_end: float | None = None) -> list[float]:
    """The state at t + dt with the torque command tau (N.m) held over [t, t + dt] and
    saturated at tau_max: the plant's communication step. `t_end`, when given, is the end of
    the step as the master counts time (t0 + (k+1)*h), used for the last stage instead of the
    rounded t + dt. Raises FloatingPointError naming the time if the state turns non-finite."""
    tau_s = saturate(tau, p.tau_max)
    m = substeps(dt, h_internal)
    h = dt / m
    xs = x
    for j in range(m):
        tj = t + j * h
        t_next = (t + dt if t_end is None else t_end) if j == m - 1 else t + (j + 1) * h
        try:
            xs = _rk4(tj, xs, tau_s, h, p, case, t_next)
        except OverflowError:
            xs = [math.inf]
        if not math.isfinite(sum(xs)):   # one check: inf and nan propagate through the sum
            raise FloatingPointError(f"plant state turned non-finite in [{tj:.9g}, {tj + h:.9g}] s")
    return xs
