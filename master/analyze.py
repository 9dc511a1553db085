"""`cdvsim analyze`: each controller's closed loop with the plant, linearised about the
tracking equilibrium, for each preset.

The loop is the sampled-data loop of the master (h = 1 ms, u read without delay, plant RK4 with
u held, controller states advanced with the inputs held), written as a map y_k -> y_k+1 in the
frame that moves with the Case-1 reference x1d = 1 + t (positions minus x1d: the plant is
invariant under a common shift of x1, R q1, R q2, so the map is time-invariant). No
disturbance; adaptation frozen (RRBFNN weights, eps_hat, delta_hat, p_hat, phi_hat at 0; the
anti-windup state w at 0, where the printed (68) keeps it); transient shaping off (it has died
out on the equilibrium). The states of the map: plant x1..x6 (shifted), the observer states,
the integral of z_n (I-BTSMC, A-BTSMC), and for the tuned presets the two sampled memories (previous d2_hat,
previous applied torque). The equilibrium y* is the fixed point (Newton), its Jacobian J by
central differences, and the continuous-time eigenvalues s = ln(mu)/h of the eigenvalues mu of
J (|mu| < 1e-9: a one-sample memory, reported as such). The slowest mode is the eigenvalue with
the largest real part; |Re s| < 1e-3 1/s is reported as marginal (on the tuned true chain that
is the guide wheel's undamped zero dynamics, sqrt(3 K R^2 / J2) = 2.74 rad/s for the linear
cable, which no controller that tracks x1 exactly can damp).
"""
from __future__ import annotations

import cmath
import json
import math
from pathlib import Path

from . import loop
from .errors import UsageError

H = 1e-3
MARGIN = 1e-3  # 1/s: |Re s| below it is reported as marginal (an undamped mode)
T_EQ = 10.0   # the time the map is evaluated at (any: the map is invariant)


def _ctrl_module():
    from ..fmus.controller import cdv_controller_core as cc
    from ..fmus.plant import cdv_plant_model as pm
    return cc, pm


class LoopMap:
    """One communication step of the closed loop in the moving frame, taken by the FMU slave
    classes in process (the master's calls and order) from a loaded state vector."""

    def __init__(self, kind: str, preset: str):
        from .slaves import InProcessSlave
        cc, pm = _ctrl_module()
        self.cc, self.pm = cc, pm
        self.p = pm.PlantParams()
        # The loop's one step is the master's (slaves.InProcessSlave: the FMU classes in this
        # process, the same calls in the Gauss-Seidel order of the scenarios); the map loads
        # the state vector into them before each step. The chain's loop with the state fed
        # back directly: the state estimator (issue 9, lever state_estimator) is left out of
        # the linearisation (its error dynamics are the Kalman filter's own).
        self.plant = InProcessSlave("CableDrivenVehicle", "plant")
        self.controller = InProcessSlave(kind, "controller")
        for s, start in ((self.plant, {"uncertainty_case": 0}),
                         (self.controller, {"trajectory_case": 1, "preset": preset,
                                            "shaping_T": 0.0, "state_estimator": False})):
            s.setup_experiment(T_EQ)
            s.set_start_values(start)
            s.enter_initialization_mode()
            s.exit_initialization_mode()
        pv, cv = self.plant.variables, self.controller.variables
        self._vr_px = [pv[f"x{i}"].vr for i in range(1, 7)]
        self._vr_cx = [cv[f"x{i}"].vr for i in range(1, 7)]
        self._vr_u, self._vr_tau = cv["u"].vr, pv["tau"].vr
        self.ctrl = self.controller.slave.ctrl     # the Controller inside the FMU class
        self.core = self.ctrl.core
        core = self.core
        self.dyn = []          # (name, index in core.S) of the dynamic controller states
        for name, j in sorted(core.idx.items(), key=lambda kv: kv[1]):
            # the integral of z_n feeds back only through s (not in I-BC's law, where it
            # would be a bare integrator of the output, not a mode of the loop)
            if name.startswith("phi") or (name == "I" and core.opt.method == "ITSMC"):
                self.dyn.append((name, j))
        self.frozen = [j for name, j in core.idx.items() if (name, j) not in self.dyn]
        self.sampled = bool(core.opt.sampled_do_rate) and core.opt.estimator == "IE"
        self.do_steps = [i for i in range(2, core.n, 2)] if self.sampled else []
        self.names = ([f"x{i}" for i in range(1, 7)] + [n for n, _ in self.dyn]
                      + [f"d{i}_hat_prev" for i in self.do_steps]
                      + (["tau_prev"] if core.opt.derivative == "exact" else []))
        self.size = len(self.names)

    def _unpack(self, y, t):
        R = self.p.R
        x1d = 1.0 + t
        x = [y[0] + x1d, y[1], y[2] + x1d / R, y[3], y[4] + x1d / R, y[5]]
        return x

    def _pack(self, x, t):
        R = self.p.R
        x1d = 1.0 + t
        return [x[0] - x1d, x[1], x[2] - x1d / R, x[3], x[4] - x1d / R, x[5]]

    def _load(self, y, t):
        core = self.core
        S = [0.0] * core.size
        k = 6
        for _, j in self.dyn:
            S[j] = y[k]
            k += 1
        core.S = S
        if self.sampled:
            core._dhat_prev = (t - H, {i: y[k + n] for n, i in enumerate(self.do_steps)})
            k += len(self.do_steps)
        else:
            core._dhat_prev = None
        core._dhat_rate = {}
        if core.opt.derivative == "exact":
            core._tau_prev = y[k]
        self.ctrl.mon["phi4"] = -self.ctrl.vals["lambda4"]
        self.ctrl._e0 = None

    def step(self, y):
        """y_k -> y_{k+1}; also returns the controller output at t_k."""
        t = T_EQ
        x = self._unpack(y, t)
        self._load(y, t)
        ps, cs = self.plant.slave, self.controller.slave
        ps.x, ps._derived, ps.time = list(x), None, t
        cs.time, cs._stepped, cs._cache_key, cs.dirty = t, True, None, True
        self.controller.set("Real", self._vr_cx, x)
        (u,) = self.controller.get("Real", [self._vr_u])
        out = dict(cs._cache)
        self.plant.set("Real", [self._vr_tau], [u])
        self.plant.do_step(t, H)
        self.controller.do_step(t, H)
        x_new = self.plant.get("Real", self._vr_px)
        core = self.core
        for j in self.frozen:
            core.S[j] = 0.0
        y_new = self._pack(x_new, t + H)
        y_new += [core.S[j] for _, j in self.dyn]
        if self.sampled:
            y_new += [core._dhat_prev[1][i] for i in self.do_steps]
        if core.opt.derivative == "exact":
            y_new.append(core._tau_prev)
        return y_new, out

    def guess(self):
        """The on-trajectory steady state: velocity 1 m/s everywhere, drag balanced by the
        cables (d2 = d3 = delta, d1 = -2 delta), observers at d_hat = 0, integral 0."""
        p, pm = self.p, self.pm
        fd = pm.drag(1.0, p)

        def F(k1, k2, d):
            return k1 * d + k2 * d ** 3
        lo, hi = -5.0, 0.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if F(p.K11, p.K12, -2 * mid) - F(p.K21, p.K22, mid) < fd:   # F1 - F2 = Fd
                hi = mid
            else:
                lo = mid
        dl = 0.5 * (lo + hi)
        # delta2 = x1 - R q2, delta1 = R q1 - x1 (positions relative to x1d at z1 = 0)
        y = [0.0, 1.0, -dl / p.R, 1.0 / p.R, (-2 * dl) / p.R, 1.0 / p.R]
        xi = self.core._coords(self._unpack(y, T_EQ))
        for name, _ in self.dyn:
            if name.startswith("phi"):
                i = int(name[3:])
                y.append(-self.core.G[f"lambda{i}"] * xi[i - 1])
            else:
                y.append(0.0)
        y += [0.0] * len(self.do_steps)
        if self.core.opt.derivative == "exact":
            y.append((F(p.K11, p.K12, -2 * dl) + F(p.K31, p.K32, dl)) * p.R / p.n)
        return y


def _jacobian(f, y, eps):
    import numpy as np
    n = len(y)
    J = np.zeros((n, n))
    for j in range(n):
        e = eps * max(1.0, abs(y[j]))
        yp = list(y)
        ym = list(y)
        yp[j] += e
        ym[j] -= e
        J[:, j] = (np.asarray(f(yp)) - np.asarray(f(ym))) / (2 * e)
    return J


def analyse(kind: str, preset: str) -> dict:
    """Equilibrium, eigenvalues (continuous-time equivalents) and the slowest mode."""
    import numpy as np
    m = LoopMap(kind, preset)
    f = lambda y: m.step(y)[0]  # noqa: E731
    y = m.guess()
    for _ in range(30):
        r = np.asarray(f(y)) - np.asarray(y)
        if np.max(np.abs(r)) < 1e-12:
            break
        J = _jacobian(f, y, 1e-7) - np.eye(len(y))
        dy = np.linalg.lstsq(J, -r, rcond=None)[0]
        y = list(np.asarray(y) + dy)
    resid = float(np.max(np.abs(np.asarray(f(y)) - np.asarray(y))))
    J = _jacobian(f, y, 1e-7)
    mus = np.linalg.eigvals(J)
    modes, memory = [], 0
    for mu in mus:
        if abs(mu) < 1e-9:
            memory += 1
            continue
        s = cmath.log(complex(mu)) / H
        modes.append(s)
    modes.sort(key=lambda s: (-s.real, -abs(s.imag)))
    out = m.step(y)[1]
    slow = modes[0]
    return {
        "kind": kind, "preset": preset, "states": m.names, "residual": resid,
        "equilibrium": {"z1": out["z1"], "z3": out["z3"], "z4": out["z4"], "z5": out["z5"],
                        "z6": out["z6"], "u": out["u"]},
        "eigenvalues": [[s.real, s.imag] for s in modes], "memory_modes": memory,
        "slowest": {"real": slow.real, "imag": slow.imag,
                    "frequency_hz": abs(slow.imag) / (2 * math.pi),
                    "time_constant_s": (-1.0 / slow.real) if slow.real < 0 else math.inf},
        "slowest_damped": next(([s.real, s.imag] for s in modes if s.real < -MARGIN), None),
        "verdict": ("unstable" if slow.real > MARGIN else
                    "marginal" if slow.real > -MARGIN else "stable"),
        "max_abs_mu": float(max(abs(mu) for mu in mus)),
    }


def _fmt(res: dict) -> str:
    lines = [f"{res['kind']} / {res['preset']}: {res['verdict']} (max |mu| = "
             f"{res['max_abs_mu']:.9f}, fixed-point residual {res['residual']:.1e})"]
    eq = res["equilibrium"]
    lines.append(f"  equilibrium: z1 = {eq['z1']:.6g} m, z3 = {eq['z3']:.6g}, z4 = {eq['z4']:.6g},"
                 f" z5 = {eq['z5']:.6g}, z6 = {eq['z6']:.6g}, u = {eq['u']:.6g} N.m")
    sl = res["slowest"]
    lines.append(f"  slowest mode: {sl['real']:.6g} {'+-' if sl['imag'] else '+'} "
                 f"{abs(sl['imag']):.6g}j 1/s ({sl['frequency_hz']:.4g} Hz, time constant "
                 f"{sl['time_constant_s']:.4g} s)")
    if res["verdict"] == "marginal" and res["slowest_damped"]:
        r, i = res["slowest_damped"]
        lines.append(f"  slowest damped mode: {r:.6g} +- {abs(i):.6g}j 1/s")
    ev = ", ".join(f"{r:.4g}{'+' if i >= 0 else '-'}{abs(i):.4g}j" if abs(i) > 1e-9 else f"{r:.4g}"
                   for r, i in res["eigenvalues"] if i >= -1e-9)
    lines.append(f"  eigenvalues (one of each conjugate pair): {ev}")
    if res["memory_modes"]:
        lines.append(f"  + {res['memory_modes']} one-sample memory mode(s) (mu = 0)")
    return "\n".join(lines)


def plot_figures(results: list[dict], out_dir: Path) -> list[Path]:
    """docs figures: eigenvalue map of both presets, and the paper preset's divergence."""
    from . import plots
    plt = plots.pyplot()
    import numpy as np
    cc, _ = _ctrl_module()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, preset in zip(axes, ("paper", "tuned")):
        for res, mk in zip([r for r in results if r["preset"] == preset], "o^s"):
            ev = np.asarray(res["eigenvalues"])
            ax.plot(ev[:, 0], ev[:, 1], mk, mfc="none", label=res["kind"])
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("Re s (1/s)")
        ax.set_ylabel("Im s (rad/s)")
        ax.set_title(f"closed loop linearised, preset {preset}")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "controller_eigenvalues.png"
    plots.save(fig, p)
    paths.append(p)
    r = loop.simulate_closed_loop("IBTSMC", "paper", 1, t_end=1.0)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    t = r["t"]
    axes[0].plot(t, r["z1"], label="z1 (m)")
    axes[0].plot(t, r["z3"], label="z3")
    axes[0].legend()
    axes[1].semilogy(t, np.abs(r["z4"]) + 1e-12, label="|z4|")
    axes[1].semilogy(t, np.abs(r["z5"]) + 1e-12, label="|z5|")
    axes[1].semilogy(t, np.abs(r["z6"]) + 1e-12, label="|z6|")
    axes[1].legend()
    axes[2].semilogy(t, np.abs(r["u"]) + 1e-12, label="|u| (N.m)")
    axes[2].axhline(500.0, color="k", lw=0.8, ls="--", label="tau_m")
    axes[2].legend()
    axes[2].set_xlabel("t (s)")
    axes[0].set_title("I-BTSMC, preset paper, Case 1, x(0) = 0: the first second")
    fig.tight_layout()
    p = out_dir / "controller_paper_divergence.png"
    plots.save(fig, p)
    paths.append(p)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for case, ax in zip((1, 2), axes):
        for kind in ("IBTSMC", "ABTSMC", "IBC"):
            r = loop.simulate_closed_loop(kind, "tuned", case)
            m = r["t"] >= 5.0
            ax.plot(r["t"][m], 100 * r["z1"][m], label=kind, lw=0.9)
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.axhline(-1.0, color="k", lw=0.6, ls="--")
        ax.set_ylabel(f"Case {case}: z1 (cm)")
        ax.legend()
    axes[1].set_xlabel("t (s)")
    axes[0].set_title("preset tuned, x(0) = 0, x1d(0) = 1 (from t = 5 s)")
    fig.tight_layout()
    p = out_dir / "controller_tuned_z1.png"
    plots.save(fig, p)
    paths.append(p)
    return paths


def claim_numbers(kinds=None, presets=None) -> dict:
    """The numbers behind docs/reproduction.md "## Claims": the pure-function closed loop
    (the master's sampled-data semantics, h = 1 ms) of every controller, preset and case from
    x(0) = 0 with x1d(0) = 1; window [10, 20] s."""
    import numpy as np
    cc, pm = _ctrl_module()
    p = pm.PlantParams()
    kinds = kinds or list(cc.KINDS)
    presets = presets or list(cc.PRESETS)
    out = {}

    def stats(r, aw):
        m = loop.window_metrics(r)
        t = r["t"]
        m["failed_at"] = float(r["failed_at"])
        m["t_end"] = float(t[-1]) if len(t) else 0.0
        sat = np.abs(r["u"]) >= p.tau_max
        h = t[1] - t[0] if len(t) > 1 else 1e-3
        first = t <= 2.0
        m["t_saturated_0_2s"] = float(np.sum(sat[first]) * h)
        # chattering at the start: sign changes of u per second over [0, 2] s
        u0 = r["u"][first]
        m["u_sign_changes_0_2s"] = int(np.sum(np.signbit(u0[1:]) != np.signbit(u0[:-1])))
        m["max_abs_u_0_2s"] = float(np.max(np.abs(u0))) if len(u0) else math.nan
        m["max_abs_w"] = float(np.max(np.abs(r["w"]))) if len(r["w"]) else 0.0
        m["max_abs_z1_0_10s"] = float(np.max(np.abs(r["z1"][t <= 10.0]))) if len(t) else math.nan
        if m.get("complete"):
            win = (t >= 10.0) & (t <= 20.0)
            d = r["d"][win]
            for j, i in enumerate((2, 4, 6)):
                e = d[:, j] + d[:, j + 3] - r[f"IE{i}"][win]
                m[f"rms_d{i}_err_IE"] = float(np.sqrt(np.mean(e * e)))
                m[f"rms_d{i}"] = float(np.sqrt(np.mean((d[:, j] + d[:, j + 3]) ** 2)))
                # against d_i alone (what cdvsim run's metrics.json reports)
                e = d[:, j] - r[f"d{i}_hat"][win]
                m[f"rms_d{i}_err_d_only"] = float(np.sqrt(np.mean(e * e)))
            # the dominant frequency of z1 in the window
            z = r["z1"][win] - np.mean(r["z1"][win])
            f = np.fft.rfftfreq(len(z), h)
            a = np.abs(np.fft.rfft(z))
            m["z1_peak_freq_hz"] = float(f[1 + np.argmax(a[1:])])
            m["z1_peak_to_peak"] = float(np.ptp(r["z1"][win]))
        if len(t):
            F = np.asarray([pm.tensions(x, p) for x in r["x"]])
            for k, rng in (("0_2s", t <= 2.0), ("10_20s", (t >= 10.0) & (t <= 20.0))):
                if rng.any():
                    m[f"std_F_{k}"] = [float(np.std(F[rng, i])) for i in range(3)]
            for tj in (5.0, 15.0):
                near = (t > tj - 0.05) & (t <= tj + 0.3)
                before = (t > tj - 1.0) & (t <= tj - 0.05)
                if near.any() and before.any():
                    m[f"F_jump_{int(tj)}s"] = [float(np.ptp(F[near, i])) for i in range(3)]
                    m[f"F_ptp_before_{int(tj)}s"] = [float(np.ptp(F[before, i])) for i in range(3)]
        return m

    for preset in presets:
        for kind in kinds:
            for case in (1, 2):
                r = loop.simulate_closed_loop(kind, preset, case)
                out[f"{kind}/{preset}/case{case}"] = stats(r, True)
                if kind == "IBTSMC":
                    r0 = loop.simulate_closed_loop(kind, preset, case, anti_windup=False)
                    out[f"{kind}/{preset}/case{case}/no_aw"] = stats(r0, False)
                    if preset == "tuned":
                        r1 = loop.simulate_closed_loop(kind, preset, case, aw_start=True)
                        out[f"{kind}/{preset}/case{case}/aw_start"] = stats(r1, True)
    return out


#: one tuned lever taken back at a time (I-BTSMC), for docs/reproduction.md "## Controllers"
ABLATION = {
    "tuned": {},
    "without D1 (paper 6-step chain)": {"true_chain": False},
    "without D2 (p_hat terms instead of exact derivatives)": {"exact_derivatives": False},
    "with D3 (observer rate by differencing; dropped in issue 9)": {"sampled_do_rate": True,
                                                                    "est_do_rate": False,
                                                                    "state_estimator": False},
    "without D6 (no state estimator)": {"state_estimator": False},
    "without D4 (no transient shaping)": {"shaping_T": 0.0},
    "without D5 (paper gains)": {"k1": 12.0, "k2": 2.5, "k3": 2.0, "tau": 5.0, "lambda": 15.0,
                                  "lambda2": 15.0},
    "without D14 (no preview of the reference)": {"ref_preview": 0.0},
}


def ablation() -> dict:
    cc, _ = _ctrl_module()
    out = {}
    for name, ov in ABLATION.items():
        for case in (1, 2):
            r = loop.simulate_closed_loop("IBTSMC", "tuned", case, **ov)
            m = loop.window_metrics(r)
            out[f"{name}/case{case}"] = {
                "complete": m.get("complete", False), "failed_at": float(r["failed_at"]),
                "max_abs_z1": m.get("max_abs_z1"), "mean_abs_z1": m.get("mean_abs_z1"),
                "t_saturated": m.get("t_saturated"), "max_abs_u": m.get("max_abs_u")}
    return out


def _cmd(args) -> int:
    cc, _ = _ctrl_module()
    if args.ablation:
        Path(args.ablation).write_text(json.dumps(ablation(), indent=1))
        print(args.ablation)
        return 0
    if args.claims:
        res = claim_numbers(args.controller, args.preset)
        Path(args.claims).write_text(json.dumps(res, indent=1))
        print(args.claims)
        return 0
    kinds = args.controller or list(cc.KINDS)
    presets = args.preset or list(cc.PRESETS)
    for k in kinds:
        if k not in cc.KINDS:
            raise UsageError(f"unknown controller '{k}' (known: {', '.join(cc.KINDS)})")
    for p in presets:
        if p not in cc.PRESETS:
            raise UsageError(f"unknown preset '{p}' (known: {', '.join(cc.PRESETS)})")
    results = []
    for p in presets:
        for k in kinds:
            res = analyse(k, p)
            results.append(res)
            print(_fmt(res), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        for path in plot_figures(results, Path(args.plot)):
            print(path)
    return 0


def register(subparsers) -> None:
    a = subparsers.add_parser("analyze", help="linearise each controller's closed loop about the "
                              "tracking equilibrium: eigenvalues and the slowest mode")
    a.add_argument("--controller", action="append", help="IBTSMC, ABTSMC or IBC (repeatable; "
                   "default all)")
    a.add_argument("--preset", action="append", help="paper or tuned (repeatable; default both)")
    a.add_argument("--json", help="also write the results to this JSON file")
    a.add_argument("--plot", help="also write the controller figures into this folder")
    a.add_argument("--claims", metavar="JSON", help="instead: run the pure closed loops of every "
                   "controller, preset and case and write the numbers of docs/reproduction.md "
                   "'## Claims' to this JSON file")
    a.add_argument("--ablation", metavar="JSON", help="instead: tuned I-BTSMC with one lever "
                   "taken back at a time, both cases, written to this JSON file")
    a.set_defaults(func=_cmd)


# --- the guide wheel under perfect tracking (issue 9, Case 2 mismatch) ---------------------
#: |x4| beyond which the wheel has escaped (rad/s; Case 2's d4 = 1.5 x4^2 sin 2t then blows up
#: within ~1 / (1.5 |x4|) s)
WHEEL_ESCAPE = 50.0


def wheel_zero_dynamics(params, case: int = 2, t_end: float = 20.0, shaping_T: float = 0.5,
                        rtol: float = 1e-9, deviation: float = 0.0, damping: float = 0.0) -> dict:
    """The guide wheel's zero dynamics: the plant `params` (a PlantParams, the true one) with
    the vehicle on the reference exactly, x1 = x1r(t) (the tuned controllers' shaped reference
    of Case `case` from x(0) = 0, cdv_controller_core's transient shaping), the winch angle
    whatever cable 1 needs for that (F1 = (M + dM)(x1r'' - d2 - df2) + F2 + F_d, solved for
    delta1), and the wheel free under F2, F3, its bearing damping and the case's d4 + df4:

        x3' = x4,  J2 x4' = R (F2 - F3) - c_wheel x4 + J2 (d4 + df4)

    Any controller that tracks x1 exactly leaves the wheel to these dynamics (relative degree 4
    from u to x1; the wheel is the 2-state remainder). With `deviation` > 0 (m) the vehicle
    may leave the reference to damp the wheel: x1 = x1r + clip(-damping (x4 - x1r' / R),
    +-deviation) (damping in m per rad/s; x1r' / R the wheel rate of the reference's motion),
    quasi-static (the deviation's own velocity and acceleration, at most deviation * omega^2,
    left out of F1 and the drag): what a controller allowed that tracking error could do for
    the wheel with the one input. Integrated by solve_ivp (DOP853, rtol `rtol`) piece by piece
    of the case. Returns {"escape_t": the time |x4| passes WHEEL_ESCAPE
    or None, "max_x4": max |x4|, "omega0": sqrt(3 K21 R^2 / J2) of the linear cable (rad/s)}."""
    import numpy as np
    from scipy.integrate import solve_ivp

    cc, pm = _ctrl_module()
    ctrl = cc.make_controller("IBTSMC", "tuned", trajectory_case=case)
    ctrl.reset(0.0, [0.0] * 6)
    ctrl._e0 = None

    def ref(t):
        r = cc.reference(t, case)
        return ctrl._shaped(t, [0.0] * 6, r, shaping_T) if shaping_T > 0.0 else tuple(r) + (0.0,)
    p = params
    m, R = p.mass, p.R

    def delta_for(F, K1, K3):
        """delta with K1 delta + K3 delta^3 + T0 = F (monotone for K1 > 0, K3 >= 0)."""
        c = F - p.T0
        if K3 == 0.0:
            return c / K1
        roots = np.roots([K3, 0.0, K1, -c])
        return float(min(roots, key=lambda z: abs(z.imag)).real)

    def rhs(t, y, piece_t):
        x1, v1, a1 = ref(t)[:3]
        x3, x4 = y
        if deviation > 0.0:
            dl = -damping * (x4 - v1 / R)
            x1 += deviation if dl > deviation else (-deviation if dl < -deviation else dl)
        x = [x1, v1, x3, x4, 0.0, 0.0]
        d2, d4, _, df2, df4, _ = pm.uncertainties(t, x, case, piece_t, p.disturbance_scale)
        e2 = x1 - R * x3
        F2 = p.K21 * e2 + p.K22 * e2 ** 3 + p.T0
        F1 = m * (a1 - d2 - df2) + F2 + pm.drag(v1, p)
        x5 = (delta_for(F1, p.K11, p.K12) + x1) / R
        e3 = R * x3 - R * x5
        F3 = p.K31 * e3 + p.K32 * e3 ** 3 + p.T0
        return [x4, (R * (F2 - F3) - p.c_wheel * x4) / p.J2 + d4 + df4]

    def escaped(t, y, piece_t):
        return abs(y[1]) - WHEEL_ESCAPE
    escaped.terminal = True
    edges = [0.0, 5.0, 15.0, t_end] if case == 2 else [0.0, t_end]
    edges = [e for e in edges if e <= t_end]
    y0, max_x4, esc = [0.0, 0.0], 0.0, None
    for a, b in zip(edges[:-1], edges[1:]):
        mid = 0.5 * (a + b)
        sol = solve_ivp(rhs, (a, b), y0, method="DOP853", rtol=rtol, atol=1e-12,
                        args=(mid,), events=escaped)
        max_x4 = max(max_x4, float(np.max(np.abs(sol.y[1]))))
        if sol.t_events[0].size:
            esc = float(sol.t_events[0][0])
            break
        y0 = list(sol.y[:, -1])
    return {"escape_t": esc, "max_x4": max_x4,
            "omega0": math.sqrt(3.0 * p.K21 * R * R / p.J2)}
