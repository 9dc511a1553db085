"""CableDrivenVehicle FMU: registers the plant's variables and steps cdv_plant_model.advance.

The equations live in cdv_plant_model.py (paper eq. 1, 2, 4; Table 1); this class holds no
model logic.
"""
from __future__ import annotations

from dataclasses import fields

try:  # inside the package
    from .. import cdv_fmi_base as fmi
    from . import cdv_plant_model as model
except ImportError:  # inside the FMU, where the modules are top-level
    import cdv_fmi_base as fmi
    import cdv_plant_model as model

STATE_DOC = (
    ("x1", "vehicle position x, m"),
    ("x2", "vehicle velocity x_dot, m/s"),
    ("x3", "guide-wheel angle q2, rad"),
    ("x4", "guide-wheel rate q2_dot, rad/s"),
    ("x5", "winch angle q1, rad"),
    ("x6", "winch rate q1_dot, rad/s"),
)
UNCERTAINTY_DOC = (
    ("d2", "external disturbance d2 acting now, m/s2"),
    ("d4", "external disturbance d4 acting now, rad/s2"),
    ("d6", "external disturbance d6 acting now, rad/s2"),
    ("df2", "modelling error Delta f2 acting now, m/s2"),
    ("df4", "modelling error Delta f4 acting now, rad/s2"),
    ("df6", "modelling error Delta f6 acting now, rad/s2"),
)


class CableDrivenVehicle(fmi.CdvSlave):
    """Cable-driven underwater vehicle with winch torque input (paper eq. 1-4)."""

    description = ("Cable-driven underwater vehicle on a tension leg platform, 6th order, "
                   "cubic cable stiffness, saturated winch torque (paper eq. 1-4, Table 1)")
    #: FMU state (cdv_fmi_base): the six states; the held torque tau is an input (saved by the
    #: base), PlantParams are rebuilt from the parameters
    FMU_STATE = ("x", "_initialized", "_derived")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for f in fields(model.PlantParams):
            unit = f" ({f.metadata['unit']})" if f.metadata["unit"] else ""
            self.parameter(f.name, f.default, f"{f.metadata['doc']}{unit}",
                           unit=f.metadata["unit"] or None)
        self.parameter("uncertainty_case", 0, "uncertainties acting: 0 none, 1 the paper's "
                       "Case 1 (Sec. IV.B), 2 Case 2 (Sec. IV.C)")
        self.parameter("h_internal", 1e-3, "internal fixed step of the RK4 integrator, s")
        for name, doc in STATE_DOC:
            self.parameter(f"{name}_0", 0.0, f"initial {doc}")
        self.input("tau", 0.0, "winch torque command u, N.m (held over each communication step, "
                   "saturated at tau_max)")
        self.x = [0.0] * 6
        self.p = model.PlantParams()
        self._initialized = False
        for i, (name, doc) in enumerate(STATE_DOC):
            # before exitInitializationMode the state is the initial state being set
            self.output(name, (lambda i=i, n=name: self.x[i] if self._initialized
                               else getattr(self, f"{n}_0")), doc)
        self.output("tau_s", lambda: model.saturate(self.tau, self.p.tau_max),
                    "applied winch torque sat(tau), N.m (eq. 2)", depends_on=("tau",))
        # F1..F3 and the uncertainties: computed once per communication point, when first read
        # (Reference-FMUs' calculateValues behind a dirty flag), not once per read
        self._derived = None
        for i, name in enumerate(("F1", "F2", "F3")):
            self.output(name, (lambda i=i: (self._derived or self._values())[i]),
                        f"tension of cable {i + 1}, N")
        for i, (name, doc) in enumerate(UNCERTAINTY_DOC):
            self.output(name, (lambda i=i: (self._derived or self._values())[3 + i]), doc)

    def _values(self) -> tuple:
        """(F1, F2, F3, d2, d4, d6, df2, df4, df6) at the current time and state."""
        v = self._derived
        if v is None:
            v = self._derived = (model.tensions(self.x, self.p)
                                 + model.uncertainties(self.time, self.x, self.case, None,
                                                       self.p.disturbance_scale))
        return v

    #: fmi2GetReal batches: value references -> (((0, i) state x_i+1 | (1, j) derived value
    #: j of _values()) per reference, whether one is derived), () when one is another variable
    _batches = None

    def _get_plan(self, key):
        """The plan of a get batch: ((0, i) state x_i+1 | (1, j) derived value j of _values()
        per reference, whether any is derived); () when one is another variable."""
        where = {name: (0, i) for i, (name, _) in enumerate(STATE_DOC)}
        where.update({name: (1, j) for j, name in enumerate(
            ("F1", "F2", "F3") + tuple(n for n, _ in UNCERTAINTY_DOC))})
        names = {vr: v.name for vr, v in self.vars.items()}
        if not (key and all(names.get(vr) in where for vr in key)):
            return ()
        pairs = tuple(where[names[vr]] for vr in key)
        return pairs, any(k for k, _ in pairs)

    def get_real(self, vrs):
        """fmi2GetReal: states and derived outputs (tensions, uncertainties) read in one pass,
        the derived ones computed once per communication point (_values); other variables
        (tau_s, parameters) as cdv_fmi_base reads them."""
        plan = self.batch_plan("_batches", vrs, self._get_plan)
        if not plan or not self._initialized:
            return super().get_real(vrs)
        pairs, derived = plan
        x = self.x
        d = (self._derived or self._values()) if derived else None
        return [float(x[i]) if k == 0 else float(d[i]) for k, i in pairs]

    @property
    def case(self) -> int:
        return int(self.uncertainty_case)

    def validate(self) -> None:
        p = model.PlantParams(**{f.name: getattr(self, f.name) for f in fields(model.PlantParams)})
        p.validate()
        if self.case not in (model.CASE_NONE, model.CASE_1, model.CASE_2):
            raise ValueError(f"parameter uncertainty_case = {self.case} is not 0, 1 or 2")
        fmi.check_positive("h_internal", self.h_internal)
        for name, _ in STATE_DOC:
            fmi.check_finite(f"{name}_0", getattr(self, f"{name}_0"))
        self.p = p

    def initialize(self) -> None:
        self.x = [float(getattr(self, f"{name}_0")) for name, _ in STATE_DOC]
        self._initialized = True
        self._derived = None

    def step(self, t: float, dt: float) -> None:
        self.x = model.advance(t, self.x, self.tau, dt, self.p, self.case, self.h_internal)
        self._derived = None
