"""FMI plumbing shared by every FMU of the project, written once.

A model's slave class declares its variables with `parameter`, `input`, `output` (each with a
description that gives meaning and unit, and for outputs the inputs they depend on), checks its
parameters in `validate()` and advances in `step()`. This base class

- writes a correct ModelStructure (output dependencies and InitialUnknowns), which pythonfmu
  0.7.0 does not (PythonFMU #193, #258);
- fails initialization with a logged reason when `validate()` raises (pythonfmu 0.7.0 turns
  every Python exception into fmi2Fatal: there is no way to return fmi2Error from Python; after
  fmi2Fatal an importer must not call the instance again, not even fmi2FreeInstance);
- fails a step with a logged reason (naming the time) when `step()` raises: doStep returns
  fmi2Discard, the state stays at the last good communication point and every later doStep
  is refused, so an FMU never hands back a non-finite value as if it were a result and the
  importer can still read the last good values and free the instance;
- gets, sets and serializes the complete FMU state (fmi2GetFMUstate, fmi2SetFMUstate,
  fmi2SerializeFMUstate, ...; capability flags true), see "FMU state" below.

FMU state. pythonfmu 0.7.0's C++ wrapper keeps the Python object that `_get_fmu_state()`
returns as the fmi2FMUstate (fmi2FreeFMUstate drops the reference), passes it back to
`_set_fmu_state(state)`, and serializes it with the class's static `_fmu_state_to_bytes` /
`_fmu_state_from_bytes`. Its default captures the registered variables only (so restoring
changed none of the internal state). Here each slave class lists the attributes that make up
its internal state in `FMU_STATE`; the state is plain data only (None, bool, int, float, str,
bytes, and lists, tuples, dicts, sets, deques of them; objects as their attribute dicts,
callables left out), built by `capture`:

    {"format": STATE_FORMAT, "model": class name, "initialized": bool, "time": float,
     "failure": str | None, "inputs_fresh": bool, "parameters": {name: value as set},
     "inputs": {name: value held}, "attributes": {name in FMU_STATE: capture(attribute)}}

`_set_fmu_state` writes the parameters and inputs, the attributes that hold no callables,
then, if the saved instance was initialized, rebuilds the model objects from the parameters
(`validate()` and `initialize()`: this re-creates what cannot be plain data, such as the
controllers' closures), and finally restores every attribute in place (`restore`: existing
dicts, lists, deques and objects are updated, not replaced, so that closures holding them
see the restored values). Serialization is pickle (protocol 4) of that plain data, read back
by an unpickler that refuses every global: no code can run from a state's bytes. An object
may define `get_state()` / `set_state(data)` (plain data) to take over its own part;
`random.Random` is captured with its `getstate()` / `setstate()`; an object of a class
implemented in C without such a pair is refused (TypeError naming its path), never skipped.

The version-independent part (units, FMU state, declarations, errors) is in cdv_fmi_common.py,
shared with the FMI 3.0 base cdv_fmi3_base.py; this module adds pythonfmu's classes and the FMI
2.0 modelDescription. The file name is unique to this project (PythonFMU #228): inside an FMU it
is a top-level module.
"""
from __future__ import annotations

from pythonfmu import (Boolean, DefaultExperiment, Fmi2Causality, Fmi2Slave, Fmi2Variability,
                       Integer, Real, String)
from pythonfmu.enums import Fmi2Initial, Fmi2Status

try:  # inside the package
    from . import cdv_fmi_common as common
except ImportError:  # inside the FMU, where the modules are top-level
    import cdv_fmi_common as common

# the names the slave scripts use (fmi.UNITS, fmi.check_positive, fmi.Fmi2Status, ...)
from_common = ("UNITS", "unit_in", "STATE_FORMAT", "capture", "restore", "check_finite",
               "check_positive", "FmiNames")
UNITS, unit_in, STATE_FORMAT, capture, restore, check_finite, check_positive, FmiNames = (
    getattr(common, n) for n in from_common)
#: version-neutral aliases (cdv_fmi3_base defines the same names)
Causality, Variability, Initial, Status = Fmi2Causality, Fmi2Variability, Fmi2Initial, Fmi2Status

FMI2 = common.FmiNames(types={float: Real, int: Integer, bool: Boolean, str: String}, Real=Real,
                       Causality=Fmi2Causality, Variability=Fmi2Variability, Initial=Fmi2Initial,
                       Status=Fmi2Status, get_state="fmi2GetFMUstate", set_state="fmi2SetFMUstate")


class CdvSlave(common.CdvSlaveCore, Fmi2Slave):
    """Base of the project's FMI 2.0 co-simulation slaves."""

    FMI = FMI2
    #: DefaultExperiment of every FMU: the paper's 20 s at the 1 ms communication step
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=20.0, step_size=0.001)

    # fmi2GetReal / fmi2SetReal: pythonfmu's get_real and set_real look each variable up and
    # test its class per value; here the getters and setters of the Real variables are
    # gathered once (on the first call: every variable is registered in __init__). A value
    # reference that is not a Real goes to pythonfmu's method, which raises its TypeError.
    _real_getters = None
    _real_setters = None
    _set_batches = None

    def get_real(self, vrs):
        g = self._real_getters
        if g is None:
            g = self._real_getters = {vr: v.getter for vr, v in self.vars.items()
                                      if isinstance(v, Real)}
        try:
            return [float(g[vr]()) for vr in vrs]
        except KeyError:
            return super().get_real(vrs)

    def batch_plan(self, attr: str, vrs, build):
        """The plan of a batch of value references (what a get or set of exactly these
        references does), built by build(key) on the batch's first call and kept in the
        instance's dict `attr` (at most 64 batches: a master uses a few)."""
        key = tuple(vrs)
        batches = getattr(self, attr)
        if batches is None:
            batches = {}
            setattr(self, attr, batches)
        plan = batches.get(key)
        if plan is None:
            plan = build(key)
            if len(batches) < 64:
                batches[key] = plan
        return plan

    def _set_plan(self, key):
        """The names of the inputs of a set batch, () when one is not an input."""
        st = self._real_setters
        names = [getattr(st.get(vr), "cdv_input", None) for vr in key]
        return () if None in names else tuple(names)

    def set_real(self, vrs, values):
        st = self._real_setters
        if st is None:
            st = self._real_setters = {vr: v.setter for vr, v in self.vars.items()
                                       if isinstance(v, Real)}
        names = self.batch_plan("_set_batches", vrs, self._set_plan)
        if names:
            # inputs only (declared with `input`): what each one's setter does, at once
            for name, value in zip(names, values):
                setattr(self, name, value)
            if len(values):
                self.inputs_fresh = True
                self.dirty = True
            return
        for vr, value in zip(vrs, values):
            f = st.get(vr)
            if f is None:
                super().set_real([vr], [value])
            else:
                f(value)

    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        cosim = root.find("CoSimulation")
        cosim.set("canGetAndSetFMUstate", "true")
        cosim.set("canSerializeFMUstate", "true")
        self._write_units(root, cosim, lambda sv: sv.find("Real"))
        index = {v.name: vr + 1 for vr, v in self.vars.items()}  # ModelVariables index, 1-based
        structure = root.find("ModelStructure")
        for child in list(structure):
            structure.remove(child)
        outputs = structure.makeelement("Outputs", {})
        initial = structure.makeelement("InitialUnknowns", {})
        structure.append(outputs)
        for name, deps, init in self._structure():
            idx = sorted(index[d] for d in deps)
            attrib = {"index": str(index[name]), "dependencies": " ".join(map(str, idx))}
            if idx:
                attrib["dependenciesKind"] = " ".join("dependent" for _ in idx)
            outputs.append(outputs.makeelement("Unknown", attrib))
            # At initialization the knowns are the inputs and the (exact) parameters.
            init_idx = sorted(index[d] for d in init)
            initial.append(initial.makeelement("Unknown", {
                "index": str(index[name]), "dependencies": " ".join(map(str, init_idx)),
                "dependenciesKind": " ".join("dependent" for _ in init_idx)}))
        structure.append(initial)
        return root
