"""Valve-controlled hydraulic motor driving the winch: the actuator between controller and plant.

The paper (eq. 2) treats the hydraulic winch as an ideal torque source, tau_s = sat(u), and
names as open problems the time-varying hydraulic parameters, the input delay, the input
dead-zone and "the actual response capability of the hydraulic winch" (Sec. V). This module
models that actuator as the classic valve-controlled motor (Merritt, "Hydraulic Control
Systems", 1967; Jelali & Kroll, "Hydraulic Servo-systems", 2nd ed. 2003) with a
pressure-feedback (torque) control loop, so that the static gain from u to tau_s is 1 within
the limit:

    torque reference   tau_ref = sat(u(t - T_d), tau_max)                         N.m
    normalised error   e = (tau_ref - D_m p_L) / tau_max                          1
    PI torque loop     x_c = K_P (e + z) + x_ff,   z' = e / T_I  (conditional
                       integration: z is frozen while |x_c| >= 1 and e pushes further out)
    flow feedforward   x_ff = k_ff * (the opening that passes D_m n (omega + T_v omega')
                       at p_L; omega' is known only with the load observer, else 0)   1
    spool (1st order)  T_v x_v' = sat(x_c, 1) - x_v                                1
    spool dead-zone    x_e = sign(x_v) max(|x_v| - x_dz, 0) / (1 - x_dz)           1
    load flow          Q_L = K_v x_e sqrt(p_s - sign(x_e) p_L),  K_v = Q_n / sqrt(dp_n)
    pressure           (V_t / (4 beta_e)) p_L' = Q_L - D_m omega_m - C_tm p_L
    motor speed        omega_m = n omega   (omega: drum speed, the plant's x6 = q1')
    relief valves      |p_L| <= p_max = tau_max / D_m   (ideal cross-port relief)
    delivered torque   tau_s = D_m p_L                                             N.m

State x = [x_v, p_L, z] (spool position as a fraction of its stroke, load pressure Pa, PI
integrator state). tau_s is the motor-side torque: the plant applies n * tau_s to the drum.
With `ideal = True` the model is bypassed and tau_s = sat(u, tau_max) exactly (paper eq. 2).

The drum speed omega is an input held over each communication step (J_load = 0), or, with
the load observer (J_load > 0, the plant's J1), the start value of a drum speed integrated
inside the step with the motor's own torque,
    J_load omega' = n D_m p_L + tau_rest,
    tau_rest = J_load (omega_k - omega_k-1) / h - n tau_s,k-1   (held over the step),
which resolves the stiff hydraulic-spring/winch-inertia loop inside the FMU (see README).

This module is pure (no FMI). Its file name is unique across the project's FMUs (PythonFMU
#228): inside the FMU it is imported as a top-level module.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Sequence

State = Sequence[float]

#: state indices
XV, PL, Z = 0, 1, 2


def _p(default, unit: str, doc: str, source: str, check: str = "positive"):
    """A parameter with its unit, meaning, source of the default and validity check
    ('positive', 'nonnegative', 'fraction' (0 <= v < 1) or '' for none)."""
    return field(default=default, metadata={"unit": unit, "doc": doc, "source": source,
                                            "check": check})


@dataclass(frozen=True)
class HydraulicParams:
    """Parameters of the valve-controlled winch motor (SI units)."""

    ideal: bool = _p(False, "", "bypass the hydraulics: tau_s = sat(u, tau_max) exactly "
                     "(the paper's eq. 2)", "paper eq. (2)", check="")
    tau_max: float = _p(500.0, "N.m", "motor torque limit tau_m; sets the relief pressure "
                        "p_max = tau_max / D_m", "paper Sec. IV.A, tau_m = 500")
    n: float = _p(200.0, "1", "reduction ratio between motor and drum (omega_m = n * omega)",
                  "paper Table 1")
    D_m: float = _p(200e-6 / (2.0 * math.pi), "m3/rad", "motor displacement (200 cm3/rev)",
                    "engineering choice: a 200 cm3/rev axial-piston motor size, so that "
                    "p_max = 15.7 MPa = 0.75 p_s")
    p_s: float = _p(21e6, "Pa", "supply pressure (tank pressure 0)",
                    "common industrial 210 bar supply; Merritt 1967: maximum power transfer at "
                    "p_L = 2/3 p_s, so the limit sits near 2/3..3/4 p_s")
    Q_n: float = _p(400.0 / 60000.0, "m3/s", "valve rated flow (400 L/min) at the rated "
                    "pressure drop dp_n", "engineering choice: covers the motor flow "
                    "D_m * n * 1 rad/s = 382 L/min of the paper's 1 m/s tracking at p_L = 0")
    dp_n: float = _p(7e6, "Pa", "total valve pressure drop at which Q_n is rated (70 bar, "
                     "35 bar per metering edge)", "proportional/servo valve data-sheet "
                     "convention (as in Hopsan's valve models: q_nom at 70 bar); Jelali & Kroll 2003")
    T_v: float = _p(5e-3, "s", "spool time constant (first-order lag, corner 32 Hz)",
                    "engineering choice for a two-stage valve of this flow size "
                    "(0-90 % step in 11.5 ms)")
    beta_e: float = _p(1.4e9, "Pa", "effective bulk modulus of the oil",
                       "mineral oil HLP, 1.4e9..1.6e9 Pa (Jelali & Kroll 2003); "
                       "markedly lower (~0.7e9 Pa) with entrained air and hoses (Merritt 1967)")
    V_t: float = _p(3e-3, "m3", "total oil volume of both motor chambers and lines (3 L)",
                    "engineering choice: motor volumes plus 2 x 2 m of DN25 hose")
    C_tm: float = _p(1e-11, "m3/(s.Pa)", "total motor leakage coefficient (internal + "
                     "external/2); 9.4 L/min at p_max, 2.5 % of the full-speed flow",
                     "volumetric efficiency ~97 % of piston motors (order of magnitude; Merritt 1967)",
                     check="nonnegative")
    K_P: float = _p(0.08, "1", "torque-loop proportional gain: spool fraction per unit "
                    "normalised torque error (tau_ref - tau_s) / tau_max",
                    "designed here for the locked shaft: crossover 15.7 Hz, phase margin 63 deg, "
                    "closed-loop -3 dB bandwidth 24.8 Hz")
    T_I: float = _p(0.05, "s", "torque-loop integral time (static gain 1, rejects the "
                    "motor-speed flow D_m omega_m)", "designed here (PI zero at 3.2 Hz)")
    k_ff: float = _p(1.0, "1", "motor-flow feedforward gain: the spool command adds "
                     "k_ff D_m n (omega + T_v omega') / (K_v sqrt(p_s - sign(omega) p_L)) "
                     "(0 off, 1 full; omega' only with the load observer)",
                     "standard flow/velocity compensation of hydraulic torque and force "
                     "loops (Jelali & Kroll 2003)", check="nonnegative")
    J_load: float = _p(0.0, "kg.m2", "drum-side inertia the motor drives, for the load "
                       "observer that integrates the drum speed inside a communication step "
                       "(0 = off: omega held; set the plant's J1 = 200 when omega is connected)",
                       "paper Table 1 (J1 = 200) when used; default off", check="nonnegative")
    output_mean: bool = _p(True, "", "tau_s is the mean delivered torque over the "
                           "communication step that starts now, computed ahead with the inputs "
                           "just set (true), or D_m p_L at the communication point (false)",
                           "co-simulation: a plant holding the mean receives the exact impulse",
                           check="")
    x_dz: float = _p(0.0, "1", "spool overlap dead-zone as a fraction of the stroke "
                     "(0 = critically centred)", "Jelali & Kroll 2003 (overlapped spools); "
                     "default off", check="fraction")
    T_d: float = _p(0.0, "s", "transport (input) delay of the torque command",
                    "paper Sec. V (input delay); default off", check="nonnegative")
    h_comm: float = _p(1e-3, "s", "communication step assumed by the output_mean lookahead "
                       "before the first doStep (afterwards the last step size is used)",
                       "the project's default step (master scenario files)")
    h_internal: float = _p(1e-4, "s", "longest internal RK4 step (shortened automatically to "
                           "1/lambda_bound for stiff settings)", "numerics")

    # --- derived quantities ---------------------------------------------------------------
    @property
    def p_max(self) -> float:
        """Relief (load-pressure) limit tau_max / D_m, Pa."""
        return self.tau_max / self.D_m

    @property
    def K_v(self) -> float:
        """Valve flow coefficient Q_n / sqrt(dp_n), m3/(s.Pa^0.5)."""
        return self.Q_n / math.sqrt(self.dp_n)

    @property
    def C_h(self) -> float:
        """Hydraulic capacitance V_t / (4 beta_e), m3/Pa."""
        return self.V_t / (4.0 * self.beta_e)

    @property
    def K_q0(self) -> float:
        """Flow gain at null, p_L = 0: K_v sqrt(p_s), m3/s per unit spool fraction."""
        return self.K_v * math.sqrt(self.p_s)

    @property
    def loop_gain(self) -> float:
        """K_P K_q0 / (p_max C_h), 1/s: the torque loop's crossover (rad/s) without spool lag."""
        return self.K_P * self.K_q0 / (self.p_max * self.C_h)

    @property
    def hydraulic_stiffness(self) -> float:
        """4 beta_e D_m^2 / V_t, N.m/rad (motor side): sets the resonance with the load."""
        return self.D_m ** 2 / self.C_h

    def lambda_bound(self) -> float:
        """An estimate (1/s) from above of the spectral radius of the Jacobian of `rhs` over
        the reachable states (|x_v| <= 1, |p_L| <= p_max): the largest absolute row sum with
        the pressure scaled by p_max (Gershgorin; the feedforward's weak dependence on p_L is
        left out). The internal step is kept below 1/lambda_bound, well inside RK4's
        stability region (2.78 on the real axis)."""
        kc_max = self.K_v / (2.0 * math.sqrt(self.p_s - self.p_max))  # dQ/dp_L, fully open
        kq_max = self.K_v * math.sqrt(self.p_s + self.p_max) / (1.0 - self.x_dz)  # dQ/dx_v
        spool = (1.0 + 2.0 * self.K_P) / self.T_v
        pressure = kq_max / (self.p_max * self.C_h) + (kc_max + self.C_tm) / self.C_h
        if self.J_load > 0.0:  # drum speed as a 4th state, scaled so that both couplings
            w_h = self.n * self.D_m / math.sqrt(self.C_h * self.J_load)  # are omega_h
            pressure += w_h
            # the feedforward's T_v * accel term: d x_ff / d(p_L / p_max), divided by T_v
            spool += (self.k_ff * self.n ** 2 * self.D_m * self.tau_max
                      / (self.J_load * self.K_v * math.sqrt(self.p_s - self.p_max)))
            return max(spool, pressure, 1.0 / self.T_I, w_h)
        return max(spool, pressure, 1.0 / self.T_I)

    def step_length(self, dt: float) -> tuple[int, float]:
        """(m, h): m equal internal steps of length h <= min(h_internal, 1/lambda_bound)."""
        h_max = min(self.h_internal, 1.0 / self.lambda_bound())
        m = max(1, math.ceil(dt / h_max - 1e-9))
        return m, dt / m

    def validate(self) -> None:
        """Raise ValueError naming the first invalid parameter."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"parameter {f.name} = {v} is not finite")
            check = f.metadata["check"]
            if check == "positive" and v <= 0.0:
                raise ValueError(f"parameter {f.name} = {v} must be > 0")
            if check == "nonnegative" and v < 0.0:
                raise ValueError(f"parameter {f.name} = {v} must be >= 0")
            if check == "fraction" and not 0.0 <= v < 1.0:
                raise ValueError(f"parameter {f.name} = {v} must be in [0, 1)")
        if self.p_max >= self.p_s:
            raise ValueError(f"parameter tau_max = {self.tau_max} N.m needs the load pressure "
                             f"tau_max / D_m = {self.p_max:.6g} Pa, not below the supply "
                             f"p_s = {self.p_s:.6g} Pa: raise D_m or p_s")


def saturate(u: float, limit: float) -> float:
    """sat(u) of the paper's eq. (2)."""
    return limit if u >= limit else (-limit if u <= -limit else u)


_RHS: dict = {}


def rhs_function(p: HydraulicParams):
    """The equations of the module docstring for the parameters p, written once, here:
    f(x_v, p_L, z, omega, accel, tau_ref) -> (x_v', p_L', z') with tau_ref = sat(u, tau_max)
    already applied (u held over a step: the integrator saturates it once). The derived
    parameters (p_max, K_v, C_h) are the properties' values, taken once per parameter set
    (cached by identity, the object held): this is the integrator's inner loop, four calls
    per RK4 step, ten steps per 1 ms communication step."""
    entry = _RHS.get(id(p))
    if entry is not None and entry[0] is p:
        return entry[1]
    sqrt, copysign = math.sqrt, math.copysign
    D_m, p_s, p_max, K_v, C_h, C_tm = p.D_m, p.p_s, p.p_max, p.K_v, p.C_h, p.C_tm
    tau_max, K_P, T_I, T_v, k_ff, x_dz = p.tau_max, p.K_P, p.T_I, p.T_v, p.k_ff, p.x_dz
    Dn = D_m * p.n              # motor displacement times gear ratio: D_m omega_m = Dn omega
    p_floor = p_s - p_max       # the feedforward's smallest valve pressure drop
    stroke = 1.0 - x_dz         # the open part of the spool's stroke
    neg_p_max = -p_max

    def f(x_v, p_L, z, omega, accel, tau_ref):
        e = (tau_ref - D_m * p_L) / tau_max          # normalised torque error
        # flow feedforward: the opening that passes D_m n (omega + T_v accel) at p_L (valve
        # model inverted, dead-zone included), times k_ff
        w = omega + T_v * accel
        if k_ff == 0.0 or w == 0.0:
            x_ff = 0.0
        else:
            q = Dn * w
            dp = p_s - p_L if q > 0.0 else p_s + p_L
            dp = p_floor if p_floor > dp else dp       # max(dp, p_floor), as max() picks
            x_e = q / (K_v * sqrt(dp))
            x_ff = k_ff * copysign(abs(x_e) * stroke + x_dz, x_e)
        x_c = K_P * (e + z) + x_ff                     # PI torque loop, unsaturated command
        # conditional integration: z frozen while the command is saturated and e pushes on
        dz = 0.0 if (abs(x_c) >= 1.0 and e * x_c > 0.0) else e / T_I
        dxv = ((1.0 if x_c >= 1.0 else (-1.0 if x_c <= -1.0 else x_c)) - x_v) / T_v
        # spool dead-zone, then the load flow Q_L = K_v x_e sqrt(p_s - sign(x_e) p_L) (the
        # square root's argument kept >= 0; Merritt 1967)
        a = abs(x_v) - x_dz
        if a <= 0.0:
            q = 0.0
        else:
            x_e = copysign(a / stroke, x_v)
            dp = p_s - p_L if x_e > 0.0 else p_s + p_L
            q = K_v * x_e * sqrt(dp if dp > 0.0 else 0.0)
        dpl = (q - Dn * omega - C_tm * p_L) / C_h
        # ideal relief: at the limit the pressure derivative pointing outwards is 0
        if (p_L >= p_max and dpl > 0.0) or (p_L <= neg_p_max and dpl < 0.0):
            dpl = 0.0
        return dxv, dpl, dz

    if len(_RHS) > 64:
        _RHS.clear()
    _RHS[id(p)] = (p, f)
    return f


def rhs(t: float, x: State, u: float, omega: float, p: HydraulicParams,
        accel: float = 0.0) -> list[float]:
    """x' = [x_v', p_L', z'] for the (already delayed) torque command u (N.m), the drum
    speed omega (rad/s) and its acceleration accel (rad/s2, used by the feedforward only).
    At the relief limit the pressure derivative pointing outwards is 0 (ideal relief)."""
    return list(rhs_function(p)(x[XV], x[PL], x[Z], omega, accel, saturate(u, p.tau_max)))


def rk4_steps(x: State, u: float, omega: float, h: float, m: int, p: HydraulicParams,
              tau_rest: float | None = None) -> list[float]:
    """m classical RK4 steps of length h of `rhs` with u and omega held, or, when tau_rest is
    given, of `rhs` with the load observer: x then carries the drum speed w as a 4th entry,
    integrated with the motor's own torque, J_load w' = n D_m p_L + tau_rest (tau_rest, N.m
    on the drum: cables, disturbances, held), w' also the feedforward's acceleration. A last
    extra entry of x, if present, integrates the delivered torque D_m p_L (the impulse).
    After each step the pressure is clipped to the relief limit."""
    f = rhs_function(p)
    tau_ref = saturate(u, p.tau_max)
    D_m, p_max = p.D_m, p.p_max
    neg_p_max = -p_max
    observed = tau_rest is not None
    base = 4 if observed else 3
    quad = len(x) > base
    xv, pl, z = x[XV], x[PL], x[Z]
    w = x[3] if observed else omega
    imp = x[base] if quad else 0.0
    hh, h6 = 0.5 * h, h / 6.0
    if observed:
        nD, J = p.n * p.D_m, p.J_load
    for _ in range(m):
        # the stages j = 1..4: (vj, pj, zj) = (x_v', p_L', z'), aj = w' (observed), ij = the
        # impulse's rate D_m sat(p_L) (sat written out as `saturate` is: this is the winch's
        # inner loop, five clips per step)
        if observed:
            a1 = (nD * pl + tau_rest) / J
            v1, p1, z1 = f(xv, pl, z, w, a1, tau_ref)
            i1 = D_m * (p_max if pl >= p_max else (neg_p_max if pl <= neg_p_max else pl))
            q = pl + hh * p1
            ww = w + hh * a1
            a2 = (nD * q + tau_rest) / J
            v2, p2, z2 = f(xv + hh * v1, q, z + hh * z1, ww, a2, tau_ref)
            i2 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
            q = pl + hh * p2
            ww = w + hh * a2
            a3 = (nD * q + tau_rest) / J
            v3, p3, z3 = f(xv + hh * v2, q, z + hh * z2, ww, a3, tau_ref)
            i3 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
            q = pl + h * p3
            ww = w + h * a3
            a4 = (nD * q + tau_rest) / J
            v4, p4, z4 = f(xv + h * v3, q, z + h * z3, ww, a4, tau_ref)
            i4 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
            w = w + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        else:
            v1, p1, z1 = f(xv, pl, z, omega, 0.0, tau_ref)
            i1 = D_m * (p_max if pl >= p_max else (neg_p_max if pl <= neg_p_max else pl))
            q = pl + hh * p1
            v2, p2, z2 = f(xv + hh * v1, q, z + hh * z1, omega, 0.0, tau_ref)
            i2 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
            q = pl + hh * p2
            v3, p3, z3 = f(xv + hh * v2, q, z + hh * z2, omega, 0.0, tau_ref)
            i3 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
            q = pl + h * p3
            v4, p4, z4 = f(xv + h * v3, q, z + h * z3, omega, 0.0, tau_ref)
            i4 = D_m * (p_max if q >= p_max else (neg_p_max if q <= neg_p_max else q))
        xv = xv + h6 * (v1 + 2.0 * v2 + 2.0 * v3 + v4)
        pl = pl + h6 * (p1 + 2.0 * p2 + 2.0 * p3 + p4)
        pl = p_max if pl >= p_max else (neg_p_max if pl <= neg_p_max else pl)
        z = z + h6 * (z1 + 2.0 * z2 + 2.0 * z3 + z4)
        if quad:
            imp = imp + h6 * (i1 + 2.0 * i2 + 2.0 * i3 + i4)
    out = [xv, pl, z]
    if observed:
        out.append(w)
    if quad:
        out.append(imp)
    return out


class DelayLine:
    """Transport delay T_d of a command held piecewise constant on the communication grid.

    `push(t, u)` records that u is held from t on; `segments(t, dt)` gives the delayed
    command u(s - T_d) over [t, t + dt] as exact pieces (t_a, t_b, value), split wherever a
    held value starts to arrive, so any T_d (not only multiples of the step) is exact. Before
    the first command has arrived the delayed command is `u_before` (0: no torque)."""

    def __init__(self, T_d: float, u_before: float = 0.0):
        self.T_d = float(T_d)
        self.hist: deque[tuple[float, float]] = deque([(-math.inf, float(u_before))])

    def copy(self) -> "DelayLine":
        c = DelayLine(self.T_d)
        c.hist = deque(self.hist)
        return c

    def push(self, t: float, u: float) -> None:
        while len(self.hist) > 1 and self.hist[-1][0] >= t:  # a step redone from t
            self.hist.pop()
        self.hist.append((float(t), float(u)))

    def segments(self, t: float, dt: float) -> list[tuple[float, float, float]]:
        tol = max(1e-6 * dt, 8.0 * math.ulp(abs(t) + dt))
        # drop values that stopped arriving before t
        while len(self.hist) > 1 and self.hist[1][0] + self.T_d <= t + tol:
            self.hist.popleft()
        out = []
        a, value = t, self.hist[0][1]
        for t_k, u_k in list(self.hist)[1:]:
            b = t_k + self.T_d
            if b >= t + dt - tol:
                break
            out.append((a, b, value))
            a, value = b, u_k
        out.append((a, t + dt, value))
        return out


class LoadObserver:
    """The torque on the drum that is not the motor's (cables, friction, disturbances), from
    the communicated drum speed: over the last step the plant turned while holding the torque
    this FMU handed it for that step (tau_held), so
    tau_rest = J_load (omega_k - omega_k-1) / h - n tau_held,k-1. The first step assumes 0."""

    def __init__(self):
        self.last: tuple[float, float, float] | None = None  # (t, omega, tau_held)

    def estimate(self, t: float, omega: float, p: HydraulicParams) -> float:
        if self.last is None or not t > self.last[0]:
            return 0.0
        t0, w0, tau0 = self.last
        return p.J_load * (omega - w0) / (t - t0) - p.n * tau0

    def record(self, t: float, omega: float, tau_held: float) -> None:
        self.last = (t, omega, tau_held)

    def copy(self) -> "LoadObserver":
        c = LoadObserver()
        c.last = self.last
        return c


def step_with_mean(t: float, x: State, u: float, omega: float, dt: float, p: HydraulicParams,
                   line: DelayLine | None = None,
                   load: LoadObserver | None = None) -> tuple[list[float], float]:
    """One communication step: the command u (N.m) and the drum speed omega (rad/s) held over
    [t, t + dt]. Returns the state at t + dt and the mean delivered torque over the step
    (N.m), the torque a plant holding it over the step receives as the same impulse.

    With T_d > 0 the delay line `line` (the model's discrete state) is required; u is pushed
    into it. With J_load > 0 the load observer `load` is required; it records the torque the
    plant holds over this step (the mean if p.output_mean, else D_m p_L at t). Each
    delayed-command piece is covered by equal RK4 steps no longer than
    min(h_internal, 1/lambda_bound). Raises FloatingPointError naming the time if the state
    turns non-finite."""
    if p.ideal:
        return list(x), saturate(u, p.tau_max)
    if p.T_d > 0.0:
        if line is None:
            raise ValueError("parameter T_d > 0 needs a DelayLine")
        line.push(t, u)
        pieces = line.segments(t, dt)
    else:
        pieces = [(t, t + dt, u)]
    xs = list(x)
    tau_rest = None
    if p.J_load > 0.0:
        if load is None:
            raise ValueError("parameter J_load > 0 needs a LoadObserver")
        tau_rest = load.estimate(t, omega, p)
        xs.append(omega)
    xs.append(0.0)  # impulse of the delivered torque
    for a, b, value in pieces:
        m, h = p.step_length(dt if len(pieces) == 1 else b - a)
        xs = rk4_steps(xs, value, omega, h, m, p, tau_rest)
        if not all(math.isfinite(v) for v in xs):
            raise FloatingPointError(f"hydraulic state turned non-finite at t = {b:.9g} s")
    tau_mean = xs[-1] / dt
    if load is not None and p.J_load > 0.0:
        load.record(t, omega, tau_mean if p.output_mean else p.D_m * x[PL])
    return xs[:3], tau_mean


def advance(t: float, x: State, u: float, omega: float, dt: float, p: HydraulicParams,
            line: DelayLine | None = None, load: LoadObserver | None = None) -> list[float]:
    """The state at t + dt (see `step_with_mean`, whose conventions it shares)."""
    return step_with_mean(t, x, u, omega, dt, p, line, load)[0]


def output_torque(x: State, u: float, tau_mean: float, p: HydraulicParams) -> float:
    """The FMU's tau_s: sat(u) in ideal mode, else the step mean (output_mean) or D_m p_L."""
    if p.ideal:
        return saturate(u, p.tau_max)
    return tau_mean if p.output_mean else p.D_m * x[PL]


def delivered_torque(x: State, u: float, p: HydraulicParams) -> float:
    """tau_s, N.m (motor side): sat(u, tau_max) in ideal mode, else D_m p_L."""
    if p.ideal:
        return saturate(u, p.tau_max)
    return p.D_m * x[PL]


def initial_state() -> list[float]:
    """Spool centred, no load pressure, integrator empty."""
    return [0.0, 0.0, 0.0]
