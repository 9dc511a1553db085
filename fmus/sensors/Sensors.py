"""Sensors FMU: registers the sensor suite's variables and steps cdv_sensors_model.

The equations live in cdv_sensors_model.py (per channel: white Gaussian noise, bias,
quantization, own sample rate with zero-order hold, transport delay; a seed; ideal
pass-through); this class holds no model logic. Wiring: plant.x1..x6 -> x1..x6,
y1..y6 -> controller.x1..x6.
"""
from __future__ import annotations

from dataclasses import fields

try:  # inside the package
    from .. import cdv_fmi_base as fmi
    from . import cdv_sensors_model as model
except ImportError:  # inside the FMU, where the modules are top-level
    import cdv_fmi_base as fmi
    import cdv_sensors_model as model


class Sensors(fmi.CdvSlave):
    """Six measurement channels y_i of the plant's states x_i; ideal = true gives y = x."""

    description = ("Sensor suite measuring the plant state x1..x6: per channel white Gaussian "
                   "noise, bias, quantization, own sample period (zero-order hold) and "
                   "transport delay, seeded and repeatable; ideal = true passes x through")

    #: the attributes that hold the instance's internal state between communication points
    #: (for FMU get/set state): `state` is a cdv_sensors_model.SensorState (plain data: the
    #: tick counter, held outputs, delay lines of (tick, value), the next draws and the
    #: channels' random.Random generators), `t0` the start time of the tick grid
    FMU_STATE = ("state", "t0")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for i, (name, unit, d) in enumerate(zip(model.MEASURED, model.UNITS,
                                                model.DEFAULT_CHANNELS), start=1):
            for f in fields(model.Channel):
                u = "s" if f.name in ("sample_period", "delay") else unit
                self.parameter(f"{f.name}{i}", float(getattr(d, f.name)),
                               f"channel {i} ({name}): {model.CHANNEL_DOC[f.name]}; {u}")
        self.parameter("seed", 0, "seed of the noise generators (the same seed gives the same "
                       "noise sequence; channel i uses its own generator)")
        self.parameter("ideal", False, "true: y_i = x_i exactly (every other parameter unused)")
        self.parameter("h_comm", 1e-3, "communication step h, s: every doStep covers a whole "
                       "number of h, and sample periods and delays are whole multiples of it")
        for i, (name, unit) in enumerate(zip(model.MEASURED, model.UNITS), start=1):
            self.input(name, 0.0, f"true state {name} of the plant, {unit}")
        self.p = model.SensorParams()
        self.state = model.initial_state(self.p)
        self.t0 = 0.0
        for i, (name, unit) in enumerate(zip(model.MEASURED, model.UNITS)):
            # declared as depending on x_i: it does when ideal, or with delay_i = 0 at a
            # sample instant; ModelStructure is fixed at build time, so the declaration covers
            # every parameter setting (with delays >= h it is conservative)
            self.output(f"y{i + 1}", (lambda i=i, n=name: model.output(i, getattr(self, n),
                                                                       self.state, self.p)),
                        f"measured {name}, {unit}", depends_on=(name,))

    #: fmi2GetReal batches: value references -> the channel indices of outputs y1..y6, ()
    #: when the batch has another variable
    _batches = None

    def _get_plan(self, key):
        names = {vr: v.name for vr, v in self.vars.items()}
        ys = {f"y{i + 1}": i for i in range(len(model.MEASURED))}
        idx = tuple(ys.get(names.get(vr)) for vr in key)
        return idx if key and None not in idx else ()

    def get_real(self, vrs):
        """fmi2GetReal: a batch of outputs y_i read in one pass (model.outputs); other
        variables as cdv_fmi_base reads them."""
        plan = self.batch_plan("_batches", vrs, self._get_plan)
        if not plan:
            return super().get_real(vrs)
        return model.outputs(plan, [getattr(self, model.MEASURED[i]) for i in plan],
                             self.state, self.p)

    def validate(self) -> None:
        p = model.SensorParams.from_flat({k: getattr(self, k) for k in self._parameters})
        p.validate()
        self.p = p

    def initialize(self) -> None:
        self.t0 = self.time
        self.state = model.initial_state(self.p)

    def step(self, t: float, dt: float) -> None:
        if self.p.ideal:  # nothing to remember: any step size will do
            return
        h = self.p.h_comm
        j = round((t - self.t0) / h)
        if j != self.state.tick or abs(t - (self.t0 + j * h)) > 1e-6 * h:
            raise ValueError(f"doStep at t = {t!r} s is not the current communication point "
                             f"t0 + {self.state.tick} h_comm = {self.t0 + self.state.tick * h!r} s")
        m = round(dt / h)
        if m < 1 or abs(dt - m * h) > 1e-6 * h:
            raise ValueError(f"step size {dt!r} s is not a whole multiple of h_comm = {h!r} s")
        model.advance(self.state, [getattr(self, n) for n in model.MEASURED], m, self.p)
