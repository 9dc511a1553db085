"""FMI slave shared by the three controller FMUs (IBTSMC, ABTSMC, IBC): one interface.

Inputs x1..x6 (measured plant state), x1d, x1d_dot, x1d_ddot (external reference, used when
trajectory_case = 0), tau_s (measured applied torque, used when use_tau_s is true). Parameters:
trajectory_case, preset ("tuned" default, or "paper"), use_tau_s and every gain and lever of
cdv_controller_core under its name. A gain's start value is its value in the tuned preset; a
gain that is not set explicitly takes the value of the chosen preset. Outputs u (unconstrained
command, N.m), z1..z6, s, d2_hat, d4_hat, d6_hat, IE2, IE4, IE6, w, computed from the inputs
at the current communication point (direct feedthrough, declared in ModelStructure); the
internal states advance over [t, t+h] in doStep with those inputs held. After doStep and
before any input is set, the outputs hold the values of the last sampling instant (sample and
hold; see _compute).

The slave script of each FMU (IBTSMC.py, ...) imports this module as a module and subclasses
ControllerSlave, so its namespace holds exactly one slave class. Unique file name (PythonFMU #228).
"""
from __future__ import annotations


import operator

try:  # inside the package
    from .. import cdv_fmi_base as fmi
    from . import cdv_controller_core as core
except ImportError:  # inside the FMU
    import cdv_fmi_base as fmi
    import cdv_controller_core as core

# pythonfmu's classes through the FMI layer (cdv_fmi_base, or cdv_fmi3_base in an FMI 3.0 build)
Boolean, Real, Fmi2Causality, Fmi2Variability, Fmi2Status = (
    fmi.Boolean, fmi.Real, fmi.Fmi2Causality, fmi.Fmi2Variability, fmi.Fmi2Status)

STATE_DOC = (
    ("x1", "measured vehicle position x, m"), ("x2", "measured vehicle velocity, m/s"),
    ("x3", "measured guide-wheel angle q2, rad"), ("x4", "measured guide-wheel rate, rad/s"),
    ("x5", "measured winch angle q1, rad"), ("x6", "measured winch rate, rad/s"),
)
REF_DOC = (
    ("x1d", "external reference x1d, m (used when trajectory_case = 0)"),
    ("x1d_dot", "external reference rate x1d', m/s (used when trajectory_case = 0)"),
    ("x1d_ddot", "external reference acceleration x1d'', m/s2 (used when trajectory_case = 0)"),
)
OUT_DOC = {
    "u": "unconstrained torque command u, N.m (eq. 69; the plant saturates it)",
    "z1": "tracking error z1 = x1 - x1d of the controller's state estimate, m", "z2": "step-2 error z2 = x2 - x2d, m/s",
    "z3": "step-3 error z3 = x3 - x3d (= vehicle acceleration error), m/s2",
    "z4": "step-4 error z4 = x4 - x4d (paper chain; 0 on the true chain)",
    "z5": "step-5 error z5 = x5 - x5d (paper chain; 0 on the true chain)",
    "z6": "last-step error z6 = x6 - x6d, rad/s", "s": "integral sliding surface s (53)",
    "d2_hat": "disturbance observer estimate d2_hat (23), m/s2",
    "d4_hat": "disturbance observer estimate d4_hat (40), rad/s2",
    "d6_hat": "disturbance observer estimate d6_hat (70), rad/s2",
    "IE2": "integrated estimate IE2 (22), m/s2", "IE4": "integrated estimate IE4 (39), rad/s2",
    "IE6": "integrated estimate IE6 (55), rad/s2", "w": "anti-windup state w (68)",
}
#: units (modelDescription) that the descriptions above and the gains' do not state; the
#: other gains without a stated unit are declared "1" (the paper gives them as numbers)
UNITS_NOT_IN_DOC = {"z4": "rad/s", "z5": "rad", "s": "rad/s", "w": "rad/s2",
                    "k_aw": "1/s", "mu_aw": "rad/s2",
                    "alpha3": "1/s", "alpha4": "1/s", "alpha5": "1/s", "alpha6": "1/s"}


class ControllerSlave(fmi.CdvSlave):
    """Base of the three controller slaves; subclasses set KIND."""

    KIND = "IBTSMC"
    #: FMU state (cdv_fmi_base): the whole Controller object (captured generically), the
    #: outputs' cache and what it holds, and the record of explicitly set gains
    FMU_STATE = ("_explicit", "ctrl", "_cache_key", "_cache", "_stepped", "_cache_kind",
                 "_u_kind", "_ahead_in")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._explicit: set[str] = set()
        self.parameter("trajectory_case", 1, "reference: 0 external inputs x1d.., 1 the paper's "
                       "Case 1 (x1d = 1 + t), 2 Case 2 (piecewise, Sec. IV.C)")
        self.parameter("preset", "tuned", "gain preset: 'tuned' (default, tracks from x(0) = 0) "
                       "or 'paper' (Sec. IV.A as printed); explicitly set gains override it")
        self.parameter("use_tau_s", False, "use the measured input tau_s as the applied torque "
                       "(for an actuator with its own dynamics); false: sat(u) with tau_m")
        tuned = core.preset_values(self.KIND, "tuned")
        for name in core.GAIN_NAMES:
            self._tracked(name, float(tuned[name]), core.GAIN_DOC.get(name, name)
                          + "; start = tuned preset value")
        for name in core.BOOL_NAMES:
            self._tracked(name, bool(tuned[name]), core.LEVER_DOC[name]
                          + "; start = tuned preset value")
        for name, doc in STATE_DOC + REF_DOC:
            self.input(name, 0.0, doc)
        self.input("tau_s", 0.0, "measured applied torque, N.m (used when use_tau_s is true)")
        feed = tuple(n for n, _ in STATE_DOC + REF_DOC)
        for name in core.OUTPUT_NAMES:
            # the cached value unless an input, a step or a restore made it stale
            self.output(name, (lambda name=name: self._value(name) if self.dirty
                               else self._cached(name)), OUT_DOC[name],
                        depends_on=() if name == "w" else feed)
        self._units.update(UNITS_NOT_IN_DOC)
        self.ctrl = None
        self._cache_key = None
        self._cache = {k: 0.0 for k in core.OUTPUT_NAMES}
        self._stepped = False
        # what the cache holds: "sample" (the last doStep's instant), "fresh" (this instant's
        # inputs) or "ahead" (this instant before its inputs came); and what the last u
        # handed out was (the torque the host applies, as far as the controller can see)
        self._cache_kind = "sample"
        self._u_kind = None
        self._ahead_in = None   # the inputs x, ref held at the last read ahead

    def _tracked(self, name, start, description):
        """A parameter whose explicit setting is recorded (so that the preset fills the rest)."""
        setattr(self, name, start)
        cls = Boolean if isinstance(start, bool) else Real

        def setter(v, name=name):
            setattr(self, name, v)
            self._explicit.add(name)
        self.register_variable(cls(name, causality=Fmi2Causality.parameter,
                                   variability=Fmi2Variability.fixed, description=description,
                                   getter=(lambda name=name: getattr(self, name)), setter=setter))
        self._parameters.append(name)

    # -- model hooks ----------------------------------------------------------------------
    def validate(self) -> None:
        case = int(self.trajectory_case)
        if case not in (0, 1, 2):
            raise ValueError(f"parameter trajectory_case = {case} is not 0, 1 or 2")
        preset = str(self.preset)
        if preset not in core.PRESETS:
            raise ValueError(f"parameter preset = '{preset}' is not one of "
                             f"{', '.join(core.PRESETS)}")
        overrides = {n: (bool(getattr(self, n)) if n in core.BOOL_NAMES else float(getattr(self, n)))
                     for n in sorted(self._explicit)}
        self.ctrl = core.make_controller(self.KIND, preset, case, **overrides)

    def initialize(self) -> None:
        self.ctrl.reset(self.time, self._x())
        self._cache_key = None
        self._stepped = False
        self._cache_kind = "sample"
        self._u_kind = None

    _get_x = operator.attrgetter(*(n for n, _ in STATE_DOC))

    def _x(self):
        return list(self._get_x(self))

    def _inputs_now(self):
        x = self._get_x(self)
        ref = None if self.ctrl.case != 0 else (float(self.x1d), float(self.x1d_dot),
                                                 float(self.x1d_ddot))
        tau = float(self.tau_s) if self.use_tau_s else None
        return x, ref, tau

    def _compute(self, sample: bool = False) -> dict:
        """The outputs; `sample` (doStep) evaluates at self.time with the inputs held now."""
        if self._stepped and not self.inputs_fresh and not sample:
            # Read ahead of the measurement: after doStep, until the master sets the inputs of
            # the new communication point. A Gauss-Seidel master sets the inputs first and
            # reads u(t_k, x_k) without delay; a Jacobi master (libcosim) reads first. Then
            # the outputs are those of t_k at the estimator's prediction of x_k from t_k-1
            # with the torque applied (a one-step predictor: the loop keeps the hold's delay
            # only); without an estimator those of the last sampling instant, a clean
            # one-step delay (u at t_k with the stale inputs of t_k-1 would mix two instants,
            # which the loop does not survive). Lever read_ahead (D16).
            if self._cache_kind != "ahead" and self.ctrl.can_read_ahead():
                self._ahead()
            return self._cache
        x, ref, tau = self._inputs_now()
        key = (self.time, x, ref, tau)
        if key != self._cache_key:
            x = list(x)
            if not self._stepped:   # before the first step: start from the current inputs
                self.ctrl.reset(self.time, x)
            out = self.ctrl.output(self.time, x, ref, tau)
            self._cache = out
            self._cache_key = key
            self._cache_kind = "fresh"
        return self._cache

    def _ahead(self, again: bool = False) -> dict:
        """The outputs of this instant before its measurement (Controller.output, measured =
        False): a function of the state that doStep left and of the inputs held then, so
        `again` (with those inputs and the torque tau_s measured now) redoes it bit for bit
        (its torque terms with the new torque)."""
        x, ref, tau = self._inputs_now()
        if again:
            x, ref = self._ahead_in
        else:
            self._ahead_in = (x, ref)
        self._cache = self.ctrl.output(self.time, list(x), ref, tau, measured=False)
        self._cache_key = None
        self._cache_kind = "ahead"
        return self._cache

    def _cached(self, name: str) -> float:
        if name == "u":
            self._u_kind = self._cache_kind
        return self._cache[name]

    def _value(self, name: str) -> float:
        if self.ctrl is None:
            return self._cache[name]
        try:
            value = self._compute()[name]
            self.dirty = False
            if name == "u":
                self._u_kind = self._cache_kind
            return value
        except Exception as err:  # keep the last good value; the next doStep fails with it
            self.log(f"{self.instance_name}: output {name} at t = {self.time:.9g} s not "
                     f"computed: {err}", Fmi2Status.error)
            return self._cache[name]

    #: fmi2GetReal batches (value references -> output names, () when not all outputs)
    _batches = None

    def _get_plan(self, key):
        """The output names of a get batch, () when one is not an output."""
        out = {vr: v.name for vr, v in self.vars.items() if v.name in core.OUTPUT_NAMES}
        return tuple(out[vr] for vr in key) if key and all(vr in out for vr in key) else ()

    def get_real(self, vrs):
        """fmi2GetReal: a batch of the controller's outputs computed once and read from the
        cache, as each output's own getter does (the first read computes; if that fails it
        is logged and every output is read by its getter's rule); other variables as
        cdv_fmi_base reads them."""
        names = self.batch_plan("_batches", vrs, self._get_plan)
        if not names:
            return super().get_real(vrs)
        if self.dirty:
            first = float(self._value(names[0]))
            if self.dirty:
                out = [first] + [float(self._value(n) if self.dirty else self._cache[n])
                                 for n in names[1:]]
            else:
                c = self._cache
                out = [first] + [float(c[n]) for n in names[1:]]
        else:
            c = self._cache
            out = [float(c[n]) for n in names]
        if "u" in names:   # which evaluation the host's torque came from (see step)
            self._u_kind = self._cache_kind
        return out

    def step(self, t: float, dt: float) -> None:
        tau = float(self.tau_s)   # the delivered torque (D17's limit)
        if self._u_kind == "ahead":
            # the host applies the u it read ahead of the measurement: the controller steps
            # from that evaluation (again if another was made since), with the torque measured
            # now when tau_s is used (only the torque terms are redone: u does not depend on
            # it), and the measurement that came after it corrects the estimator only
            if self._cache_kind != "ahead" or self.use_tau_s:
                self._ahead(again=True)
            self.ctrl.advance(t, dt, measurement=self._x(), torque=tau)
        else:
            self._compute(sample=True)
            self.ctrl.advance(t, dt, torque=tau)
        note = self.ctrl.sample_note
        if note is not None:   # D13: the gains were made for a longer step (said once)
            self.ctrl.sample_note = None
            self.log(f"{self.instance_name}: at t = {t:.9g} s, {note}", Fmi2Status.ok)
        self._stepped = True
        self._cache_key = None
        self._cache_kind = "sample"
        self._u_kind = None
