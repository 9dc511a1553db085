"""The pure controller core of the paper's Sec. III for a general even order n.

A chain of order n (n even) in coordinates xi_1..xi_n,

    xi_i'  = b_i(x) xi_{i+1} + f_i(x)                  odd i   (paper: b_i = 1, f_i = 0)
    xi_i'  = xi_{i+1} + f_i(x) + Delta f_i + d_i         even i < n
    xi_n'  = g (u + Delta u) + f_n(x) + Delta f_n + d_n

is controlled by backstepping (Sec. III.C) with

- step 1: z1 = xi_1 - x1d, alpha_1 = x1d' - k1 z1 (17), its derivative exact (Step 2 text);
- even steps i < n: integrated estimation IE_i = W_i^T Phi_i + eps_i + d_i_hat +
  delta_i^2 z_i / (|delta_i z_i| + c_i e^{-a_i t})  (22), (39); the disturbance observer
  d_i_hat = phi_i + lambda_i xi_i, phi_i' = -lambda_i (xi_{i+1} + f_i + W_i^T Phi_i + d_i_hat)
  (23), (40); the updates W' = r_i1 z Phi, eps' = r_i3 z, delta' = r_i4 z (25), (42);
  alpha_i = -f_i - IE_i - k_i z_i + D_i (26), (41);
- odd steps i >= 3: alpha_i = (-k_i z_i - f_i + D_i) / b_i (34), (48);
- the term D_i stands for the derivative of the previous virtual command alpha_{i-1}:
  derivative = "adaptive" (the paper): D_i = -p_i z_i / (2 zeta_i^2) with
  p_i' = beta_i z_i^2 / (2 zeta_i^2) - alpha_i p_i (34)-(35), (41)-(42), (48)-(49);
  derivative = "exact": D_i = d alpha_{i-1}/dt along the known model with the estimated
  uncertainties: the Lie derivative of the known function alpha_{i-1}(t, x, states, x1d..)
  along the estimated flow, computed exactly by forward-mode automatic differentiation
  compiled to straight-line code (cdv_autodiff; nested for alpha_{i-1} that contain earlier
  derivatives); step 2 always uses the exact
  alpha_1' = x1d'' - k1 (xi_2 - x1d') of the paper;
- last step, method "ITSMC": s = z_n + lambda I, I' = z_n (53), IE_n (55), observer (56)/(70)
  driven by g tau_s, u = (1/g)[-tau s + w - sigma |s|^r sat(s/Psi) - f_n - IE_n + D_n - lambda z_n]
  (69) with D_n = -p_n s / (2 zeta_n^2) (adaptive) or alpha_{n-1}' (exact), updates with s (59),
  sat the boundary layer of (76) (s/Psi inside |s| <= Psi, sign(s) outside);
  method "BC" (I-BC): u = (1/g)[-k_n z_n + w - f_n - IE_n + D_n], updates with z_n;
- anti-windup (68): w' = -k w - (|g s Du| + Du^2/2) w/|w|^2 + Du for |w| >= mu, 0 otherwise,
  Du = tau_s - u, advanced semi-implicitly (stable across |w| = mu); option aw_start lets w
  leave w = 0 (w' = -k w + Du inside |w| < mu) instead of the printed w' = 0;
- estimator "ADAPTIVE" (A-BTSMC): IE_i = phi_i_hat^2 z_i / (phi_i_hat |z_i| + tau_i e^{-n_i t}),
  phi_i_hat' = r_i |z_i| replaces RRBFNN + DO (Sec. IV.A);
- leakage >= 0: sigma-modification -leakage*theta added to every adaptive law (0 = paper);
- clamp_integral: the integral of the sliding surface (53) stops while the input is
  saturated (conditional integration; the paper's (68) cannot do this, see README).

The arithmetic of every step is written once, generically (`ChainCore._chain`): traced on
cdv_autodiff nodes it becomes the compiled float function that `evaluate` calls (one per
chain, gains and options; built at construction); run on high-precision numbers with nested
central differences in place of the derivatives it is the independent reference of the tests.

Sampled-data semantics: `evaluate` is a pure function of (t, x, reference, states); `advance`
moves the states over [t, t+h] with the inputs of the last evaluation held: observer states
exactly (they are linear in themselves), w semi-implicitly, the others by Euler.

Pure Python floats; unique file name across the project's FMUs (PythonFMU #228).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

try:
    from .cdv_rrbfnn import RRBFNN
    from .. import cdv_autodiff as ad
except ImportError:  # inside an FMU
    from cdv_rrbfnn import RRBFNN
    import cdv_autodiff as ad


def sat_boundary(s: float, psi: float) -> float:
    """Boundary-layer saturation replacing sign(s), eq. (76) read as the standard form:
    s/Psi inside |s| <= Psi, sign(s) outside."""
    return ad.sat(s / psi)


@dataclass
class ChainSpec:
    """The known model of a chain of even order n (the functions f_i and g are arguments).

    f_even(x) -> {i: f_i} for even i = 2..n; g: input gain; coords(x) -> xi (default x[:n]);
    b_odd(x) -> {i: b_i} for odd i >= 3 (default 1); f_odd(x, est) -> {i: f_i} (default 0),
    est = {even i: estimate of Delta f_i + d_i: W_i^T Phi_i + d_i_hat, the observer's model (23)};
    flow(t, x, est, tau_s, aux) -> estimated dx/dt of the measured state (needed only for
    exact derivatives; default: the chain itself), aux = {name: value} of the held signals
    named in `aux_names` (e.g. a monitoring observer's estimate);
    rbf_input(i, x): the input vector of step i's network (default x).
    Every function must be arithmetic on its arguments (+, -, *, /, abs, ad.exp, ad.sat):
    the core traces them to compile the derivatives.
    """
    n: int
    f_even: Callable[[Sequence[float]], dict]
    g: float
    coords: Optional[Callable] = None
    b_odd: Optional[Callable] = None
    f_odd: Optional[Callable] = None
    flow: Optional[Callable] = None
    rbf_input: Optional[Callable] = None
    aux_names: tuple = ()
    n_states: int = 0           # length of the measured state x (0: n, the chain's own)

    def __post_init__(self):
        if self.n < 2 or self.n % 2:
            raise ValueError(f"chain order n = {self.n} must be even and >= 2")
        if not (math.isfinite(self.g) and self.g != 0.0):
            raise ValueError(f"input gain g = {self.g} must be finite and non-zero")
        if not self.n_states:
            self.n_states = self.n


@dataclass
class ChainOptions:
    method: str = "ITSMC"          # "ITSMC" (terminal sliding last step) or "BC" (I-BC)
    estimator: str = "IE"          # "IE" (RRBFNN + DO + robust) or "ADAPTIVE" (A-BTSMC)
    derivative: str = "adaptive"   # "adaptive" (p_hat terms, paper) or "exact"
    leakage: float = 0.0           # sigma-modification of the adaptive laws (0 = paper)
    aw_start: bool = False         # anti-windup may leave w = 0 (False = as printed, eq. 68)
    anti_windup: bool = True       # use the compensator state w in u (False: w = 0)
    sampled_do_rate: bool = False  # exact derivatives take d_i_hat' from the last two samples
    clamp_integral: bool = False   # I' = 0 while the input is saturated (conditional integration)
    # the paper's blocks, each on as printed (off: ablations)
    use_rbf: bool = True           # W'Phi of (22) and its updates
    use_robust_term: bool = True   # delta^2 z/(|delta z| + c e^-at) of (22)
    use_observer: bool = True      # d_hat of (23), (40), (70)
    use_terminal_term: bool = True  # sigma |s|^r sat(s/Psi) of (57)
    use_integral: bool = True      # s = z_n + lambda I (53)
    # exact derivatives take the held d_i_hat' = lambda_i (Delta_i - W_i'Phi_i - d_i_hat) (the
    # observer's law (23) with xi_i' = its known model + Delta_i), Delta_i an external estimate
    # of the uncertainty of xi_i' passed to output(..., uncertainty={i: Delta_i}) (e.g. a state
    # estimator's d_hat); exclusive with sampled_do_rate
    uncertainty_input: bool = False


class _Trace:
    """Backend of `_chain` that records a tape: derivatives are forward-mode tangents."""

    def __init__(self, core: "ChainCore"):
        n = core.n
        self.tape = tape = ad.Tape()
        self.t = tape.leaf("t")
        self.x = [tape.leaf(f"x{i + 1}") for i in range(core.spec.n_states)]
        self.ref = [tape.leaf(f"r{k}") for k in range(n + 1)]
        self.S = [tape.leaf(f"S{j}") for j in range(core.size)]
        self.tau_prev = tape.leaf("tau_prev")
        self.aux = {a: tape.leaf(f"aux_{a}") for a in core.spec.aux_names}
        self.dhat_rate = {i: tape.leaf(f"dhat_rate{i}") for i in range(2, n, 2)}
        self.leaves = ([self.t] + self.x + self.ref + self.S + [self.tau_prev]
                       + list(self.aux.values()) + list(self.dhat_rate.values()))

    def lie(self, base, direction, at=None):
        """d base/dt when (t, x, S, ref) move with `direction` = (dt, xdot, Sdot, refdot)."""
        tape = self.tape
        dt, xdot, sdot, rdot = direction
        tangents = {}

        def put(leaf, v):
            if isinstance(v, ad.Node):
                tangents[leaf.k] = v.k
            elif v != 0.0:
                tangents[leaf.k] = tape.const(v)
        put(self.t, dt)
        for leaf, v in zip(self.x, xdot):
            put(leaf, v)
        for leaf, v in zip(self.S, sdot):
            put(leaf, v)
        for leaf, v in zip(self.ref, rdot):
            put(leaf, v)
        b = ad.const_node(tape, base)
        return ad.Node(tape, ad.jvp(tape, b.k, tangents))


class _FiniteDifference:
    """Backend of `_chain` for the tests' independent reference: the same arithmetic on
    high-precision numbers (mpmath), each derivative a central difference of the re-evaluated
    function (nested where the function contains derivatives). Not used at run time."""

    def __init__(self, h):
        self.h = h

    def lie(self, base, direction, at):
        h = self.h
        return (at(h) - at(-h)) / (2 * h)


#: the compiled functions of a trace_key (ChainCore), per process: (chains, observer models)
_TRACES: dict = {}
TRACE_CACHE_SIZE = 8


class ChainResult:
    """One evaluation of the chain: the compiled function's outputs `o` and the values that
    depend on the applied torque. Read as res.u, res.s, res.tau_s, res.du, res.aw_c, res.rates,
    res.value(kind, i) (kind z, alpha, IE, dhat, est, y, xi; i the step number), or as a
    mapping: res["z"][i], res["dhat"][i], res["u"], ... (lists and dicts made on demand)."""

    # plain attributes (no reference back to the core): an FMU state captures it as data
    def __init__(self, n, off, o, u, s, tau_s, du, aw_c, rates):
        self.n, self.off, self.o, self.u, self.s = n, off, o, u, s
        self.tau_s, self.du, self.aw_c, self.rates = tau_s, du, aw_c, rates

    def value(self, kind: str, i: int) -> float:
        """z_i, alpha_i, xi_i (i = 1..n) or IE_i, dhat_i, est_i, y_i (even i)."""
        off = self.off[kind]
        return self.o[off + (i - 1 if kind in ("z", "alpha", "xi") else i // 2 - 1)]

    def __getitem__(self, key: str):
        if key in ("u", "s", "tau_s", "du", "aw_c", "rates"):
            return getattr(self, key)
        n = self.n
        if key == "z":
            return [0.0] + [self.value("z", i) for i in range(1, n + 1)]
        if key == "alpha":
            return [0.0] + [self.value("alpha", i) for i in range(1, n)] + [0.0]
        if key == "xi":
            return [self.value("xi", i) for i in range(1, n + 1)]
        if key in ("IE", "dhat", "est", "y"):
            return {i: self.value(key, i) for i in range(2, n + 1, 2)}
        raise KeyError(key)


class ChainCore:
    """The controller of Sec. III on a ChainSpec, with gains keyed by the chain's step numbers:
    k1..k{n-1} (k{n} for BC), lambda, tau, sigma, r, Psi, lambda{i}, r{i}1, r{i}3 (r{n}2 for the
    last step), r{i}4, c{i}, a{i} (even i), alpha{i}, beta{i}, zeta{i} (i >= 3), r_i, tau_i, n_i
    (ADAPTIVE), k_aw, mu_aw, tau_m."""

    def __init__(self, spec: ChainSpec, gains: dict, options: ChainOptions,
                 rbfs: Optional[dict] = None, fast_gains: Optional[dict] = None,
                 trace_key=None):
        """fast_gains: other bandwidths lambda_i of inner observers ({"lambda2": 600.0}), the
        chain compiled for them as well; `set_fast` switches between the two sets.
        trace_key: a hashable value that determines every argument (the caller's parameters,
        e.g. the controller kind, its gains and the known model): the instances of one key in
        a process share the compiled functions (pure functions of their inputs), traced by
        the first of them (about 20 ms per instance otherwise: a sweep's every run)."""
        self.spec = spec
        self.n = spec.n
        self.G = dict(gains)
        self.opt = options
        self.rbfs = rbfs or {}
        n = self.n
        fast_gains = dict(fast_gains or {})
        inner = {f"lambda{i}" for i in range(2, n, 2)}
        for k, v in fast_gains.items():
            if k not in inner or options.estimator != "IE" or not options.use_observer:
                raise ValueError(f"fast gain {k}: only the bandwidths of inner observers "
                                 f"({', '.join(sorted(inner))}) of the IE estimator switch")
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"fast gain {k} = {v} must be finite and > 0")
        #: which set of observer bandwidths the chain uses (False: `gains`, True: with
        #: fast_gains); lambda_i of each set by even step i (plain data: an FMU state)
        self.fast = False
        self._lams = {f: {i: float((fast_gains if f else {}).get(f"lambda{i}", self.G[f"lambda{i}"]))
                          for i in range(2, n + 1, 2) if f"lambda{i}" in self.G}
                      for f in (False, True)}
        self._switching = bool(fast_gains)
        if options.estimator == "IE":
            for i in range(2, n + 1, 2):
                if i not in self.rbfs:
                    raise ValueError(f"an RRBFNN is required for step {i}")
        # state layout
        idx = {}
        k = 0

        def alloc(name, size=1):
            nonlocal k
            idx[name] = k
            k += size
        for i in range(2, n + 1, 2):
            if options.estimator == "IE":
                alloc(f"W{i}", self.rbfs[i].m)
                alloc(f"eps{i}")
                alloc(f"delta{i}")
                alloc(f"phi{i}")
                alloc(f"y{i}")
            else:
                alloc(f"phat{i}")
        for i in range(3, n + 1):
            alloc(f"p{i}")
        alloc("I")
        alloc("w")
        self.idx = idx
        self.size = k
        self.S = [0.0] * k
        self._committed = (False, self.S)   # (fast, S) as reset() or advance() left them
        self.aux = {a: 0.0 for a in spec.aux_names}
        self._last = None      # the result of the last output()
        self._tau_prev = 0.0
        self._dhat_prev = None  # (t, {i: d_i_hat}) at the previous communication point
        self._dhat_rate = {}
        self._compiled = {}     # (fast, sampled) -> the compiled chain
        # advance(): the observer states (exact update), their recurrent inputs, w
        self._phi = ([(idx[f"phi{i}"], idx[f"y{i}"], i)
                      for i in range(2, n + 1, 2)] if options.estimator == "IE" else [])
        self._phi_gain = (None, None, [])   # (dt, fast, [(1 - e^(-lambda dt)) / lambda]) cached
        self._sampled = (options.sampled_do_rate and options.estimator == "IE"
                         and options.use_observer)
        if options.sampled_do_rate and options.uncertainty_input:
            raise ValueError("sampled_do_rate and uncertainty_input are exclusive")
        # uncertainty_input: the held rates of the derivatives from an external estimate
        self._ext_uncertainty = (options.uncertainty_input and options.estimator == "IE"
                                 and options.derivative == "exact")
        self._even_inner = tuple(range(2, n, 2))
        if self._sampled:
            self._dhat_terms = [(i, idx[f"phi{i}"]) for i in range(2, n, 2)]
            tape = ad.Tape()
            xs = [tape.leaf(f"x{i}") for i in range(spec.n_states)]
            self._coords_fn = ad.compile_function(tape, xs, self._coords(xs), fname="coords")
        # the float function of the chain; with sampled d_hat rates a second one, used once
        # two samples exist
        m = n // 2
        self._off = {"z": 0, "alpha": n, "IE": 2 * n - 1, "dhat": 2 * n - 1 + m,
                     "est": 2 * n - 1 + 2 * m, "y": 2 * n - 1 + 3 * m, "xi": 2 * n - 1 + 4 * m,
                     "f_n": 3 * n - 1 + 4 * m, "s": 3 * n + 4 * m, "u": 3 * n + 4 * m + 1,
                     "rates": 3 * n + 4 * m + 2}
        # _torque_terms' positions and gains (none of them an inner observer's bandwidth,
        # the only gains set_fast switches)
        off, G = self._off, self.G
        observer_n = options.estimator == "IE" and options.use_observer
        self._tt = (off["s"], off["u"], off["rates"], idx[f"phi{n}"] if observer_n else None,
                    G[f"lambda{n}"] if observer_n else None, off["f_n"], off["y"] + m - 1,
                    off["dhat"] + m - 1, idx["I"], options.clamp_integral, idx["w"],
                    options.anti_windup, options.aw_start, G.get("tau_m"), G.get("mu_aw"), G.get("k_aw"))
        self._est_fn = {}       # fast -> the compiled observer model (uncertainty_input)
        if self._ext_uncertainty:
            self._phi_pos = {i: k for k, (_, _, i) in enumerate(self._phi)}
        self._two = ((options.sampled_do_rate or options.uncertainty_input)
                     and options.estimator == "IE" and options.derivative == "exact")
        self.trace_key = trace_key
        self._trace()

    def _trace(self) -> None:
        """The compiled functions of the chain for its gains and options: shared by the
        instances of one trace_key in a process, traced by the first of them."""
        key, fast = self.trace_key, self.fast
        shared = _TRACES.pop(key, None) if key is not None else None
        if shared is not None:
            self._compiled, self._est_fn = shared
        else:
            self._compiled, self._est_fn = {}, {}
            base = self.G
            for f in ((False, True) if self._switching else (False,)):
                # each set's functions traced with its bandwidths (the tape folds the gains)
                self.G = self._gains_of(base, f)
                self.fast = f
                if self._ext_uncertainty:
                    self._est_fn[f] = self._observer_model()
                self._function(False)
                if self._two:
                    self._function(True)
            self.G, self.fast = base, fast
        if key is not None:   # least recently used out
            if shared is None and len(_TRACES) >= TRACE_CACHE_SIZE:
                del _TRACES[next(iter(_TRACES))]
            _TRACES[key] = (self._compiled, self._est_fn)
        # which gains the functions fold, as code: an FMU state's restore keeps it (and the
        # functions) while it writes the saved gains and trace_key (see after_restore)
        self._traced_for = lambda: key

    def after_restore(self) -> None:
        """Called by an FMU state's restore (cdv_fmi_common.restore) once the saved state is
        written into this instance: the restore keeps the compiled functions of the chain
        the FMU built from its parameters, which fold other gains than the saved ones when
        the saved chain was remade since (D13's longer step, D17's torque limit): then
        they are made again for the saved gains."""
        if self.trace_key is None or self._traced_for() != self.trace_key:
            self._trace()

    def _observer_model(self):
        """The observers' drive q_i = xi_{i+1} + f_i and own model est_i = W_i'Phi_i +
        d_i_hat of the inner even steps, compiled on (x, S) with the gains of self.G."""
        spec, idx = self.spec, self.idx
        tape = ad.Tape()
        xs = [tape.leaf(f"x{i}") for i in range(spec.n_states)]
        Ss = [tape.leaf(f"S{j}") for j in range(self.size)]
        xi_t = self._coords(xs)
        fe_t = spec.f_even(xs)
        outs = []
        for i in self._even_inner:
            net = self.rbfs[i]
            jW = idx[f"W{i}"]
            inp = spec.rbf_input(i, xs) if spec.rbf_input else xs
            yW = RRBFNN.output(Ss[jW:jW + net.m], net.activations(inp, Ss[idx[f"y{i}"]], ad.exp))
            outs.append(xi_t[i] + fe_t[i])
            outs.append(yW + Ss[idx[f"phi{i}"]] + self.G[f"lambda{i}"] * xi_t[i - 1])
        return ad.compile_function(tape, xs + Ss, outs, fname="observer_model")

    def _gains_of(self, base: dict, fast: bool) -> dict:
        """`base` with the observer bandwidths of the set `fast`."""
        return dict(base, **{f"lambda{i}": v for i, v in self._lams[fast].items()})

    def _phi_gains(self, dt: float) -> list:
        """[(1 - e^(-lambda_i dt)) / lambda_i] of the observers (the exact update of phi_i for
        held inputs) in the set in use, cached per (dt, set)."""
        if self._phi_gain[0] != dt or self._phi_gain[1] != self.fast:
            lams = self._lams[self.fast]
            self._phi_gain = (dt, self.fast, [(1.0 - math.exp(-lams[i] * dt)) / lams[i]
                                              for _, _, i in self._phi])
        return self._phi_gain[2]

    def lam(self, i: int) -> float:
        """The bandwidth lambda_i (1/s) of step i's observer in the set in use."""
        return self._lams[self.fast][i]

    def set_fast(self, on: bool, x: Sequence[float]) -> None:
        """Use the fast observer bandwidths (on) or the nominal ones, for the next output() at
        the state x, bumplessly: each switched d_i_hat = phi_i + lambda_i xi_i keeps its value
        at x (phi_i moves by (lambda_old - lambda_new) xi_i). The switch is made from the
        states advance() committed and is committed by the next advance(), so that another
        output() of the same instant (a host that reads before it sets the inputs, then
        again) switches from the same states: output() stays a function of its inputs."""
        on = bool(on) and self._switching
        fast0, S0 = self._committed
        if on == fast0:
            if self.fast != fast0:   # an earlier output() of this instant switched
                self.fast, self.S = fast0, S0
            return
        xi = self._coords(x)
        old, new = self._lams[fast0], self._lams[on]
        S, idx = list(S0), self.idx
        for i in self._even_inner:
            if new[i] != old[i]:
                S[idx[f"phi{i}"]] += (old[i] - new[i]) * xi[i - 1]
        self.fast, self.S = on, S

    def set_states(self, S: list) -> None:
        """The states S (with the nominal bandwidths), committed as advance() commits them."""
        self.fast = False
        self.S = S
        self._committed = (False, S)

    # ------------------------------------------------------------------------------------
    def reset(self, t0: float, x0: Sequence[float]) -> None:
        """Initial states: adaptive terms 0, I = 0, w = 0 and the observers at
        phi_i(0) = -lambda_i xi_i(0), so that d_i_hat(0) = 0."""
        self.S = [0.0] * self.size
        self.fast = False
        self._committed = (False, self.S)
        if self.opt.estimator == "IE":
            xi = self._coords(x0)
            for i in range(2, self.n + 1, 2):
                self.S[self.idx[f"phi{i}"]] = -self.G[f"lambda{i}"] * xi[i - 1]
        self._last = None
        self._tau_prev = 0.0
        self._dhat_prev = None
        self._dhat_rate = {}

    def _coords(self, x):
        return list(self.spec.coords(x)) if self.spec.coords else list(x[:self.n])

    def _default_flow(self, t, x, est, tau_s, aux):
        """dx/dt of the chain itself (coords = identity)."""
        n = self.n
        fe = self.spec.f_even(x)
        b = self.spec.b_odd(x) if self.spec.b_odd else {}
        fo = self.spec.f_odd(x, est) if self.spec.f_odd else {}
        d = []
        for i in range(1, n + 1):
            if i == n:
                d.append(self.spec.g * tau_s + fe[n] + est.get(n, 0.0))
            elif i % 2 == 0:
                d.append(x[i] + fe[i] + est.get(i, 0.0))
            else:
                d.append(b.get(i, 1.0) * x[i] + fo.get(i, 0.0))
        return d

    # --- the arithmetic, written once ----------------------------------------------------
    def _chain(self, B, t, x, ref, S, tau_prev, aux, dhat_rate, upto: int) -> dict:
        """z_1..z_upto, alpha_1..alpha_{upto-1}, the estimates and the rates of the states of
        steps <= upto; with upto = n also s, u before saturation (`u_free`) and f_n. `B` is
        the backend that takes the derivatives (B.lie); ref = (x1d, x1d', ..., x1d^(n)) and
        its derivatives, the last one held. The rates of phi_n, I and w depend on the applied
        torque and are left to `evaluate`."""
        G, opt, spec, n, idx = self.G, self.opt, self.spec, self.n, self.idx
        xi = self._coords(x)
        z = [0.0] * (n + 1)
        al = [0.0] * (n + 1)
        IE, dhat, est, ynet = {}, {}, {}, {}
        rates = [0.0] * self.size
        fe = spec.f_even(x)
        z[1] = xi[0] - ref[0]
        al[1] = ref[1] - G["k1"] * z[1]
        al1_dot = ref[2] - G["k1"] * (xi[1] - ref[1])
        res = {"z": z, "alpha": al, "IE": IE, "dhat": dhat, "est": est, "rates": rates,
               "xi": xi, "y": ynet}
        ctx = (B, t, x, ref, S, tau_prev, aux, dhat_rate)
        for i in range(2, upto + 1):
            z[i] = xi[i - 1] - al[i - 1]
            if i == n:
                break
            if i % 2 == 0:
                self._estimate(B, i, t, z[i], z[i], xi, x, S, rates, IE, dhat, est, ynet)
                if opt.estimator == "IE" and opt.use_observer:   # DO (23), (40)
                    rates[idx[f"phi{i}"]] = -G[f"lambda{i}"] * (xi[i] + fe[i] + ynet[i] + dhat[i])
                D = al1_dot if i == 2 else self._D(ctx, i, rates, est, z[i], al[i - 1])
                al[i] = -fe[i] - IE[i] - G[f"k{i}"] * z[i] + D
            else:
                b = spec.b_odd(x).get(i, 1.0) if spec.b_odd else 1.0
                fo = spec.f_odd(x, est).get(i, 0.0) if spec.f_odd else 0.0
                D = self._D(ctx, i, rates, est, z[i], al[i - 1])
                al[i] = (-G[f"k{i}"] * z[i] - fo + D) / b
        if upto < n:
            return res
        # ---- last step -----------------------------------------------------------------
        zn = z[n]
        lam = G["lambda"] if opt.use_integral else 0.0
        s = zn + lam * S[idx["I"]]
        zu = s if opt.method == "ITSMC" else zn      # signal of the adaptive laws (59)
        self._estimate(B, n, t, zn, zu, xi, x, S, rates, IE, dhat, est, ynet)
        D = self._D(ctx, n, rates, est, zu, al[n - 1])
        w = S[idx["w"]] if opt.anti_windup else 0.0
        if opt.method == "ITSMC":
            term = (G["sigma"] * abs(s) ** G["r"] * sat_boundary(s, G["Psi"])
                    if opt.use_terminal_term else 0.0)
            u = (-G["tau"] * s + w - term - fe[n] - IE[n] + D - lam * zn) / spec.g
        else:
            u = (-G[f"k{n}"] * zn + w - fe[n] - IE[n] + D) / spec.g
        res.update(s=s, u_free=u, f_n=fe[n])
        return res

    def _estimate(self, B, i, t, z, zu, xi, x, S, rates, IE, dhat, est, ynet):
        G, idx, leak = self.G, self.idx, self.opt.leakage
        if self.opt.estimator == "IE":
            net = self.rbfs[i]
            jW = idx[f"W{i}"]
            W = S[jW:jW + net.m]
            inp = self.spec.rbf_input(i, x) if self.spec.rbf_input else x
            opt = self.opt
            phi = net.activations(inp, S[idx[f"y{i}"]], ad.exp) if opt.use_rbf else []
            yW = RRBFNN.output(W, phi) if opt.use_rbf else 0.0
            ynet[i] = yW
            eps = S[idx[f"eps{i}"]]
            dl = S[idx[f"delta{i}"]]
            dh = S[idx[f"phi{i}"]] + G[f"lambda{i}"] * xi[i - 1] if opt.use_observer else 0.0
            dhat[i] = dh
            robust = (dl * dl * z / (abs(dl * z) + self._layer(G[f"c{i}"] * ad.exp(-G[f"a{i}"] * t), dl))
                      if opt.use_robust_term else 0.0)
            IE[i] = yW + eps + dh + robust
            est[i] = yW + dh   # the observer's own model of Delta f_i + d_i, (23)
            r1 = G[f"r{i}1"]
            for k, p in enumerate(phi):
                rates[jW + k] = r1 * zu * p - leak * W[k]
            r3 = G[f"r{i}2"] if i == self.n else G[f"r{i}3"]
            rates[idx[f"eps{i}"]] = r3 * zu - leak * eps
            if opt.use_robust_term:
                rates[idx[f"delta{i}"]] = G[f"r{i}4"] * zu - leak * dl
        else:
            j = idx[f"phat{i}"]
            ph = S[j]
            IE[i] = ph * ph * z / (ph * abs(z) + self._layer(G["tau_i"] * ad.exp(-G["n_i"] * t), ph))
            est[i] = IE[i]
            dhat[i] = IE[i]
            ynet[i] = 0.0
            rates[j] = G["r_i"] * abs(z) - leak * ph

    def _layer(self, layer, gain):
        """The boundary layer of a robust term gain^2 z / (|gain z| + layer): the decaying
        layer as printed, and with the gain "slope_max" (D13, 1/s) at least gain^2 /
        slope_max, so that the term's slope at z = 0, gain^2 / layer, stays within what the
        sampled loop realises (as the layer vanishes the term becomes gain sign(z): A-BTSMC's
        slope grew as e^{n_i t}, passed ~600 1/s at 40 s of Case 1 and the loop diverged)."""
        kmax = self.G.get("slope_max")
        if kmax is None:
            return layer
        return layer + ad.pos(gain * gain / kmax - layer)

    def _D(self, ctx, i, rates, est, zu, alpha_prev):
        """The term standing for alpha_{i-1}' in step i (i >= 3)."""
        G = self.G
        if self.opt.derivative == "adaptive":
            S = ctx[4]
            j = self.idx[f"p{i}"]
            zeta2 = 2.0 * G[f"zeta{i}"] ** 2
            rates[j] = G[f"beta{i}"] * zu * zu / zeta2 - G[f"alpha{i}"] * S[j]
            return -S[j] * zu / zeta2
        return self._dalpha(ctx, i - 1, rates, est, alpha_prev)

    def _dalpha(self, ctx, j, rates, est, alpha_j):
        """d alpha_j/dt along the estimated flow of x, of the controller states (their own
        laws; with sampled_do_rate, d_i_hat' from the last two samples) and of the reference."""
        B, t, x, ref, S, tau_prev, aux, dhat_rate = ctx
        flow = self.spec.flow or self._default_flow
        xdot = flow(t, x, est, tau_prev, aux)
        sdot = list(rates)
        n = self.n
        zeros_S = [0.0] * self.size
        zeros_r = [0.0] * (n + 1)
        if dhat_rate and self.opt.estimator == "IE":
            # d_i_hat' from the samples instead of the observer's model (which predicts ~0
            # and so misses d_i'): the rate of phi_i = d_i_hat - lambda_i xi_i along the flow
            for i, r in dhat_rate.items():
                if i <= j:
                    def xi_at(e, i=i):
                        return self._coords([a + e * b for a, b in zip(x, xdot)])[i - 1]
                    xi_i = self._coords(x)[i - 1]
                    xi_dot = B.lie(xi_i, (0.0, xdot, zeros_S, zeros_r), xi_at)
                    sdot[self.idx[f"phi{i}"]] = r - self.G[f"lambda{i}"] * xi_dot
        rdot = list(ref[1:]) + [0.0]

        def at(e):
            xp = [a + e * b for a, b in zip(x, xdot)]
            Sp = [a + e * b for a, b in zip(S, sdot)]
            rp = [a + e * b for a, b in zip(ref, rdot)]
            return self._chain(B, t + e, xp, rp, Sp, tau_prev, aux, dhat_rate, j)["alpha"][j]
        return B.lie(alpha_j, (1.0, xdot, sdot, rdot), at)

    # --- compiled float function --------------------------------------------------------
    def _function(self, sampled: bool):
        """The compiled chain (see _chain) for the current gains and options; `sampled`:
        with the sampled d_hat rates in the derivatives."""
        fn = self._compiled.get((self.fast, sampled))
        if fn is not None:
            return fn
        tr = _Trace(self)
        n = self.n
        res = self._chain(tr, tr.t, tr.x, tr.ref, tr.S, tr.tau_prev, tr.aux,
                          tr.dhat_rate if sampled else {}, n)
        evens = list(range(2, n + 1, 2))
        outs = (res["z"][1:] + res["alpha"][1:n] + [res["IE"][i] for i in evens]
                + [res["dhat"][i] for i in evens] + [res["est"][i] for i in evens]
                + [res["y"][i] for i in evens] + res["xi"] + [res["f_n"], res["s"], res["u_free"]]
                + res["rates"])
        fn = ad.compile_function(tr.tape, tr.leaves, outs, fname="chain")
        self._compiled[(self.fast, sampled)] = fn
        return fn

    def reference_chain(self, t, x, ref, S, tau_prev=0.0, dhat_rate=None, aux=None,
                        h=None) -> dict:
        """`_chain` on the numbers given (e.g. mpmath's mpf at high precision) with every
        derivative a nested central difference of step h: the tests' independent reference
        of the compiled function. ref = (x1d, x1d', ..., x1d^(n))."""
        B = _FiniteDifference(h)
        base = self.G
        self.G = self._gains_of(base, self.fast)
        try:
            return self._chain(B, t, list(x), list(ref), list(S), tau_prev,
                               dict(self.aux if aux is None else aux), dict(dhat_rate or {}),
                               self.n)
        finally:
            self.G = base

    # ------------------------------------------------------------------------------------
    def evaluate(self, t: float, x: Sequence[float], ref, S: Optional[list] = None,
                 tau_meas: Optional[float] = None, tau_m: Optional[float] = None) -> "ChainResult":
        """z_1..z_n, alpha_1..alpha_{n-1}, estimates, the rates of the states, u, s, tau_s, Du
        (a ChainResult: res["z"][i], res["dhat"][i], res["u"], ...). ref = (x1d, x1d', x1d'',
        ...): missing higher derivatives are 0. Pure in its arguments."""
        n = self.n
        S = self.S if S is None else S
        if len(x) != self.spec.n_states:
            raise ValueError(f"the state has {len(x)} entries, the chain {self.spec.n_states}")
        r = list(ref[:n + 1])
        if len(r) < n + 1:
            r += [0.0] * (n + 1 - len(r))
        dr = self._dhat_rate
        fn = self._compiled[(self.fast, bool(dr) and self._two)]
        aux = self.aux
        inputs = [t, *x, *r, *S, self._tau_prev, *[aux[a] for a in self.spec.aux_names],
                  *[dr.get(i, 0.0) for i in self._even_inner]]
        return self._torque_terms(fn(inputs), S, tau_meas, tau_m)

    def _torque_terms(self, o, S, tau_meas, tau_m) -> "ChainResult":
        """The ChainResult of the compiled function's outputs o: the applied torque tau_s
        (sat(u) or the measured tau_meas) and what depends on it (Du, the observer of the
        last step, the integral, the anti-windup state's rate). u, s and every other chain
        value do not depend on the applied torque (it enters through the states only)."""
        (j_s, j_u, j_r, j_phi, lam_n, j_fn, j_yn, j_dn, j_I, clamp, j_w, aw, aw_start, tm0,
         mu_aw, k_aw) = self._tt
        s, u = o[j_s], o[j_u]
        rates = list(o[j_r:])
        tm = tm0 if tau_m is None else tau_m
        if tau_meas is None:
            tau_s = tm if u >= tm else (-tm if u <= -tm else u)
        else:
            tau_s = tau_meas
        du = tau_s - u
        g = self.spec.g
        if j_phi is not None:   # DO (70): g u + g Du = g tau_s
            rates[j_phi] = -lam_n * (g * tau_s + o[j_fn] + o[j_yn] + o[j_dn])
        rates[j_I] = 0.0 if (clamp and du != 0.0) else o[self.n - 1]
        # anti-windup (68): c = |g s Du| + Du^2/2 kept for the semi-implicit update
        aw_c = abs(g * s * du) + 0.5 * du * du
        wv = S[j_w]
        if not aw:
            rates[j_w] = 0.0
        elif abs(wv) >= mu_aw:
            rates[j_w] = -k_aw * wv - aw_c * wv / (wv * wv) + du
        elif aw_start:
            rates[j_w] = -k_aw * wv + du
        else:
            rates[j_w] = 0.0
        return ChainResult(self.n, self._off, o, u, s, tau_s, du, aw_c, rates)

    # ------------------------------------------------------------------------------------
    def output(self, t, x, ref, tau_meas=None, uncertainty: Optional[dict] = None,
               rate_weight: Optional[dict] = None):
        """`evaluate` at the current states, kept for `advance`. uncertainty = {even i < n:
        Delta_i} (option uncertainty_input): the external estimate of the uncertainty of
        xi_i' that gives the derivatives the observer's rate d_i_hat' (held for this sample;
        without it the observer's model d_i_hat' = 0), scaled by rate_weight[i] (default 1)."""
        if self._ext_uncertainty:
            if uncertainty is None:
                self._dhat_rate = {}
            else:
                # the rate of the observer as `advance` moves it: d_i_hat = phi_i + lambda_i
                # xi_i with phi_i advanced exactly for held inputs (gain (1 - e^{-lambda h})/
                # lambda = rho h) and xi_i moving at q_i + Delta_i: lambda_i [(q_i + Delta_i)
                # - rho_i (q_i + est_i)] (rho_i = 1 before the first step)
                o = self._est_fn[self.fast]([*x, *self.S])
                dt = self._phi_gain[0]     # the step of the last advance
                cs = None if dt is None else self._phi_gains(dt)
                lams = self._lams[self.fast]
                rate = {}
                for k, i in enumerate(self._even_inner):
                    lam = lams[i]
                    q, e = o[2 * k], o[2 * k + 1]
                    rho = 1.0 if cs is None else cs[self._phi_pos[i]] / dt
                    r = lam * ((q + uncertainty[i]) - rho * (q + e))
                    rate[i] = r if rate_weight is None else rate_weight[i] * r
                self._dhat_rate = rate
        if self._sampled:
            # d_i_hat now (it depends on the observer state and xi_i only) against the last sample
            xi = self._coords_fn(x)
            S = self.S
            lams = self._lams[self.fast]
            now = {i: S[j] + lams[i] * xi[i - 1] for i, j in self._dhat_terms}
            if self._dhat_prev is not None and t > self._dhat_prev[0]:
                tp, prev = self._dhat_prev
                self._dhat_rate = {i: (now[i] - prev[i]) / (t - tp) for i in now}
            self._dhat_pending = (t, now)
        res = self.evaluate(t, x, ref, tau_meas=tau_meas)
        self._last = res
        return res

    def retorque(self, tau_meas: Optional[float]) -> "ChainResult":
        """The last output() again with another measured torque (a master that sets tau_s
        after reading u: every actuator scenario): only the torque-dependent terms are
        recomputed, the chain itself is not (the same values as output() with the same
        t, x, ref and this tau_meas)."""
        last = self._last
        if last is None:
            raise RuntimeError("retorque() before output()")
        res = self._torque_terms(last.o, self.S, tau_meas, None)
        self._last = res
        return res

    def advance(self, t: float, dt: float) -> None:
        """States from t to t + dt with the inputs of the last output() held: the observer
        states exactly (linear in themselves), w semi-implicitly, the others by Euler."""
        res = self._last
        if res is None:
            raise RuntimeError("advance() before output()")
        rates = res.rates
        S0 = self.S
        S = [a + dt * r for a, r in zip(S0, rates)]
        if self._phi:
            o, y0 = res.o, self._off["y"]
            for (j, jy, i), c in zip(self._phi, self._phi_gains(dt)):
                # phi' = -lam q with q affine in phi, slope 1: exact for held inputs
                S[j] = S0[j] + c * rates[j]
                S[jy] = o[y0 + i // 2 - 1]      # recurrent input: previous sample's output
        # anti-windup, semi-implicit in the stiff part
        G = self.G
        jw = self.idx["w"]
        wv = S0[jw]
        S[jw] = wv
        if self.opt.anti_windup:
            du = res.du
            if abs(wv) >= G["mu_aw"]:
                S[jw] = (wv + dt * du) / (1.0 + dt * (G["k_aw"] + res.aw_c / (wv * wv)))
            elif self.opt.aw_start:
                S[jw] = (wv + dt * du) / (1.0 + dt * G["k_aw"])
        if not math.isfinite(sum(S)):   # one check: inf and nan propagate through the sum
            j = next(j for j, v in enumerate(S) if not math.isfinite(v))
            name = next(k for k, jj in sorted(self.idx.items(), key=lambda kv: -kv[1]) if jj <= j)
            raise FloatingPointError(
                f"controller state {name} turned non-finite at t = {t + dt:.9g} s")
        self.S = S
        self._committed = (self.fast, S)
        self._tau_prev = res.tau_s
        if self._sampled:
            self._dhat_prev = self._dhat_pending
