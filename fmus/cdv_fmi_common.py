"""The part of the FMI plumbing that does not depend on the FMI version, written once.

cdv_fmi_base (FMI 2.0, pythonfmu) and cdv_fmi3_base (FMI 3.0, pythonfmu3) each define
`CdvSlave` from `CdvSlaveCore` and their version's pythonfmu slave class; this module holds
everything else: the unit table, the FMU state (capture / restore, the plain-data pickle), the
declarations (parameter, input, output), the error handling of initialization and doStep, and
the model hooks. See cdv_fmi_base's docstring for the behaviour.

The file name is unique to this project (PythonFMU #228): inside an FMU it is a top-level module.
"""
from __future__ import annotations

import io
import math
import operator
import pickle
import re
import sys
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable


@dataclass(frozen=True)
class FmiNames:
    """What differs between pythonfmu and pythonfmu3 in the declarations: the variable
    classes by Python type, the Real/Float64 class, the enumerations, the state functions' names
    (for messages)."""
    types: dict
    Real: type
    Causality: type
    Variability: type
    Initial: type
    Status: type
    get_state: str
    set_state: str


#: lasting references to the slave scripts' module dicts (see CdvSlave.__init__)
_MODULE_DICT_REFS: list = []


#: UnitDefinitions: unit -> (SI base-unit exponents, display units (name, factor) with
#: value_display = factor * value). "1" is dimensionless (ratios, scaled coordinates, and the
#: controller gains the paper gives as pure numbers).
_DEG = 180.0 / math.pi
UNITS: dict[str, tuple[dict[str, int], tuple[tuple[str, float], ...]]] = {
    "1": ({}, ()),
    "s": ({"s": 1}, (("ms", 1e3),)),
    "1/s": ({"s": -1}, ()),
    "m": ({"m": 1}, (("cm", 1e2), ("mm", 1e3))),
    "m/s": ({"m": 1, "s": -1}, (("cm/s", 1e2), ("km/h", 3.6))),
    "m/s2": ({"m": 1, "s": -2}, (("cm/s2", 1e2),)),
    "rad": ({"rad": 1}, (("deg", _DEG),)),
    "rad/s": ({"rad": 1, "s": -1}, (("deg/s", _DEG), ("rpm", 30.0 / math.pi))),
    "rad/s2": ({"rad": 1, "s": -2}, (("deg/s2", _DEG),)),
    "kg": ({"kg": 1}, ()),
    "kg.m2": ({"kg": 1, "m": 2}, ()),
    "kg/m3": ({"kg": 1, "m": -3}, ()),
    "m2": ({"m": 2}, (("cm2", 1e4),)),
    "m3": ({"m": 3}, (("L", 1e3), ("cm3", 1e6))),
    "m3/s": ({"m": 3, "s": -1}, (("L/min", 6e4),)),
    "m3/rad": ({"m": 3, "rad": -1}, (("cm3/rev", 2e6 * math.pi),)),
    "m3/(s.Pa)": ({"kg": -1, "m": 4, "s": 1}, ()),
    "N": ({"kg": 1, "m": 1, "s": -2}, (("kN", 1e-3),)),
    "N/m": ({"kg": 1, "s": -2}, (("kN/m", 1e-3),)),
    "N/m3": ({"kg": 1, "m": -2, "s": -2}, (("kN/m3", 1e-3),)),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, (("kN.m", 1e-3),)),
    "N.m.s/rad": ({"kg": 1, "m": 2, "s": -1, "rad": -1}, ()),
    "Pa": ({"kg": 1, "m": -1, "s": -2}, (("bar", 1e-5), ("MPa", 1e-6))),
}
_UNIT_IN_TEXT = re.compile(r"(?:, |\()(" + "|".join(
    re.escape(u) for u in sorted(UNITS, key=len, reverse=True)) + r")(?=$|[ ;,:)])")


def unit_in(description: str) -> str:
    """The unit a description states (", m/s" or "(N.m)"), "1" when it states none; a
    description that names two ("m or rad") states none."""
    found = _UNIT_IN_TEXT.findall(description)
    if not found or re.search(r"(?:, |\()" + re.escape(found[0]) + r" or ", description):
        return "1"
    return found[0]


#: the `format` entry of every FMU state of this project (bump when the layout changes)
STATE_FORMAT = "cdvsim-fmu-state-1"
_OBJ, _CLS, _DEQ, _KEEP = "__cdv_object__", "__cdv_class__", "__cdv_deque__", "__cdv_keep__"
_SCALARS = (type(None), bool, int, float, complex, str, bytes)
#: (getter, setter) of an object's own plain state, tried in this order
_STATE_HOOKS = (("get_state", "set_state"), ("getstate", "setstate"))
_HEAPTYPE = 1 << 9   # Py_TPFLAGS_HEAPTYPE: a class defined in Python (its state is in __dict__)


def _is_code(value) -> bool:
    """Configuration that is re-created, not restored: functions, methods, classes, modules."""
    return callable(value) or isinstance(value, type(sys))


def capture(value, path: str = "state", _active: frozenset = frozenset()):
    """`value` as plain data (a deep copy): containers rebuilt, objects as
    {_OBJ: attributes, _CLS: "module:qualname"}, callables as {_KEEP: 1} (kept on restore).
    Raises TypeError naming the path of a value that is none of these."""
    t = type(value)
    if t in _SCALARS:
        return value
    if _is_code(value):
        return {_KEEP: 1}
    if id(value) in _active:
        raise TypeError(f"FMU state: {path} refers back to itself")
    active = _active | {id(value)}
    if t is list or t is tuple:
        out = [capture(v, f"{path}[{i}]", active) for i, v in enumerate(value)]
        return out if t is list else tuple(out)
    if t is dict:
        return {k: capture(v, f"{path}[{k!r}]", active) for k, v in value.items()}
    if t is set or t is frozenset:
        return t(capture(v, f"{path}{{}}", active) for v in value)
    if t is deque:
        return {_DEQ: [capture(v, f"{path}[{i}]", active) for i, v in enumerate(value)],
                "maxlen": value.maxlen}
    spec = f"{t.__module__}:{t.__qualname__}"
    for get, set_ in _STATE_HOOKS:   # the object's own plain state (random.Random: getstate)
        if hasattr(value, get) and hasattr(value, set_):
            return {_OBJ: {get: capture(getattr(value, get)(), f"{path}.{get}()", active)},
                    _CLS: spec}
    if hasattr(value, "__dict__") and not hasattr(t, "__slots__") and all(
            c is object or c.__flags__ & _HEAPTYPE for c in t.__mro__):
        return {_OBJ: {k: capture(v, f"{path}.{k}", active) for k, v in vars(value).items()},
                _CLS: spec}
    raise TypeError(f"FMU state: {path} of type {t.__name__} is not plain data (give it "
                    f"get_state() / set_state(data))")


def _holds_code(data) -> bool:
    if isinstance(data, dict):
        return _KEEP in data or any(_holds_code(v) for v in data.values())
    if isinstance(data, (list, tuple)):
        return any(_holds_code(v) for v in data)
    return False


_MISSING = object()


def _new_object(spec: str):
    """An empty instance of an already imported class named 'module:qualname'."""
    module, _, qualname = spec.partition(":")
    cls = sys.modules.get(module)
    for part in qualname.split("."):
        cls = getattr(cls, part, None)
    if not isinstance(cls, type):
        raise TypeError(f"FMU state: class {spec} is not loaded in this FMU")
    return cls.__new__(cls)


def restore(current, data):
    """The value `data` (from `capture`) stands for, written into `current` where it can be:
    dicts, lists, deques and objects of the same kind are updated in place (their identity is
    kept); callables (and entries that `data` keeps) stay as they are. Never aliases `data`."""
    t = type(data)
    if t in _SCALARS:
        return data
    if t is tuple:
        cur = current if type(current) is tuple and len(current) == len(data) else ()
        return tuple(restore(cur[i] if cur else _MISSING, v) for i, v in enumerate(data))
    if t is list:
        if type(current) is list:
            if len(current) == len(data):
                for i, v in enumerate(data):
                    current[i] = restore(current[i], v)
            else:
                current[:] = [restore(_MISSING, v) for v in data]
            return current
        return [restore(_MISSING, v) for v in data]
    if t is set or t is frozenset:
        return t(data)
    if t is not dict:
        raise TypeError(f"FMU state: unexpected {t.__name__} in a state")
    if _KEEP in data:
        if current is _MISSING:
            raise TypeError("FMU state: a callable cannot be re-created from a state")
        return current
    if _DEQ in data:
        items = [restore(_MISSING, v) for v in data[_DEQ]]
        if type(current) is deque and current.maxlen == data["maxlen"]:
            current.clear()
            current.extend(items)
            return current
        return deque(items, data["maxlen"])
    if _OBJ in data:
        obj = current
        if obj is _MISSING or f"{type(obj).__module__}:{type(obj).__qualname__}" != data[_CLS]:
            obj = _new_object(data[_CLS])
        attrs = data[_OBJ]
        for get, set_ in _STATE_HOOKS:
            if get in attrs and len(attrs) == 1 and hasattr(obj, set_):
                getattr(obj, set_)(restore(_MISSING, attrs[get]))
                return obj
        d = vars(obj)  # also for frozen dataclasses: this restores the object's own state
        for k in [k for k, v in d.items() if k not in attrs and not _is_code(v)]:
            del d[k]
        for k, v in attrs.items():
            d[k] = restore(d.get(k, _MISSING), v)
        after = getattr(obj, "after_restore", None)
        if after is not None:   # what the object derives from its restored data (code)
            after()
        return obj
    if type(current) is dict:
        for k in [k for k, v in current.items() if k not in data and not _is_code(v)]:
            del current[k]
        for k, v in data.items():
            current[k] = restore(current.get(k, _MISSING), v)
        return current
    return {k: restore(_MISSING, v) for k, v in data.items()}


class _PlainUnpickler(pickle.Unpickler):
    """Reads plain data only: every global (class, function) is refused."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"FMU state: {module}.{name} is not allowed in a state")


def _hold_module_dict(cls) -> None:
    module = sys.modules.get(cls.__module__)
    if module is not None:
        _MODULE_DICT_REFS.append(module.__dict__)


class CdvSlaveCore:
    """What the project's co-simulation slaves do, whatever the FMI version: the base of
    cdv_fmi_base.CdvSlave (FMI 2.0) and cdv_fmi3_base.CdvSlave (FMI 3.0), which set `FMI`
    (the version's variable classes and enumerations) and write the modelDescription."""

    #: the FMI version's names (FmiNames), set by the version's base class
    FMI: "FmiNames"

    #: attributes that make up the internal state (FMU state); see the module docstring
    FMU_STATE: tuple[str, ...] = ()
    author = "cdvsim contributors"
    license = "MIT"
    version = "0.1.0"

    # pythonfmu 0.7.0's findClass releases the slave script's module dict once per
    # instantiation (Py_DECREF on the borrowed PyModule_GetDict), the first time before the
    # slave's __init__ runs. Hold one lasting reference from the moment the slave class is
    # defined and one more per instantiation, or an instance finds a freed dict ("module has
    # no attribute ''", then a crash).
    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _hold_module_dict(cls)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        _hold_module_dict(type(self))
        self._output_deps: dict[str, tuple[str, ...]] = {}
        self._inputs: list[str] = []
        self._parameters: list[str] = []
        #: unit of each Real declared with unit= (else the unit its description states)
        self._units: dict[str, str] = {}
        self._failure: str | None = None
        #: True when an input was set since the last doStep (the inputs describe self.time)
        self.inputs_fresh = False
        #: True when outputs computed from inputs and state may be stale: set by every input
        #: setter, doStep, initialization and state restore; a slave that caches its outputs
        #: clears it once it has computed them (Reference-FMUs' isDirtyValues)
        self.dirty = True
        self.time = 0.0
        #: True after a successful exitInitializationMode (or a restored initialized state)
        self._fmi_initialized = False
        #: the inputs' values in one call (operator.attrgetter, made at the first doStep)
        self._get_inputs = None
        self._n_got = 0

    # --- declarations -------------------------------------------------------------------
    def _unit(self, name: str, unit: str | None) -> None:
        if unit is not None:
            if unit not in UNITS:
                raise ValueError(f"{name}: unit '{unit}' is not in cdv_fmi_base.UNITS")
            self._units[name] = unit

    def parameter(self, name: str, start, description: str, unit: str | None = None) -> None:
        """A fixed parameter; its start value is `start` (float, int, bool or str)."""
        self._unit(name, unit)
        setattr(self, name, start)
        cls = self.FMI.types[type(start)]
        self.register_variable(cls(name, causality=self.FMI.Causality.parameter,
                                   variability=self.FMI.Variability.fixed, description=description))
        self._parameters.append(name)

    def input(self, name: str, start: float, description: str, unit: str | None = None) -> None:
        self._unit(name, unit)
        setattr(self, name, float(start))

        def setter(v, name=name):
            setattr(self, name, v)
            self.inputs_fresh = True
            self.dirty = True
        setter.cdv_input = name   # a batch of inputs is set by name at once (cdv_fmi_base)
        self.register_variable(self.FMI.Real(name, causality=self.FMI.Causality.input, description=description,
                                    setter=setter))
        self._inputs.append(name)

    def output(self, name: str, getter: Callable[[], float], description: str,
               depends_on: Iterable[str] = (), unit: str | None = None) -> None:
        """An output computed by `getter` when read; `depends_on` names the inputs it depends on
        directly (feedthrough). Outputs that depend on no input depend on the state only."""
        self._unit(name, unit)
        self.register_variable(self.FMI.Real(name, causality=self.FMI.Causality.output,
                                    initial=self.FMI.Initial.calculated, description=description,
                                    getter=getter))
        self._output_deps[name] = tuple(depends_on)

    # --- model hooks --------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the first invalid parameter."""

    def initialize(self) -> None:
        """Set the initial internal state from the parameters (called after validate)."""

    def step(self, t: float, dt: float) -> None:
        """Advance the internal state from t to t + dt; raise to fail the step."""
        raise NotImplementedError

    # --- FMI ----------------------------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.time = float(start_time)

    def exit_initialization_mode(self):
        try:
            self.validate()
            self.initialize()
        except Exception as err:  # logged, then fmi2Error
            self.log(f"{self.instance_name}: initialization failed: {err}", self.FMI.Status.error)
            raise
        self._fmi_initialized = True
        self.dirty = True

    def do_step(self, current_time: float, step_size: float) -> bool:
        self.dirty = True
        if self._failure is not None:
            self.log(f"{self.instance_name}: doStep(t = {current_time:.9g} s) refused: an earlier "
                     f"step failed ({self._failure})", self.FMI.Status.error)
            return False
        try:
            get = self._get_inputs
            if get is None or self._n_got != len(self._inputs):
                get = self._get_inputs = (operator.attrgetter(*self._inputs) if self._inputs
                                          else (lambda obj: ()))
                self._n_got = len(self._inputs)
            values = get(self)
            if len(self._inputs) == 1:
                values = (values,)
            if not math.isfinite(sum(values)):   # one check; then name the input
                for name, v in zip(self._inputs, values):
                    if not math.isfinite(v):
                        raise ValueError(f"input {name} = {v} is not finite at t = "
                                         f"{current_time:.9g} s")
            self.step(current_time, step_size)
        except Exception as err:  # fmi2Discard with the reason logged; the state is not advanced
            self._failure = str(err)
            self.log(f"{self.instance_name}: doStep(t = {current_time:.9g} s, h = {step_size:.9g} s) "
                     f"failed: {err}", self.FMI.Status.error)
            return False
        self.time = current_time + step_size
        self.inputs_fresh = False
        return True

    # --- FMU state (see the module docstring) --------------------------------------------
    def _get_fmu_state(self) -> dict:
        try:
            return {
                "format": STATE_FORMAT, "model": type(self).__name__,
                "initialized": self._fmi_initialized, "time": self.time,
                "failure": self._failure, "inputs_fresh": self.inputs_fresh,
                "parameters": {n: capture(getattr(self, n), n) for n in self._parameters},
                "inputs": {n: getattr(self, n) for n in self._inputs},
                "attributes": {n: capture(getattr(self, n), n) for n in self.FMU_STATE},
            }
        except Exception as err:
            self.log(f"{self.instance_name}: {self.FMI.get_state} failed: {err}", self.FMI.Status.error)
            raise

    def _set_fmu_state(self, state: dict) -> None:
        try:
            if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
                raise ValueError(f"not an FMU state of this project (format {STATE_FORMAT})")
            if state["model"] != type(self).__name__:
                raise ValueError(f"the state is of {state['model']}, not {type(self).__name__}")
            for group in ("parameters", "inputs"):
                for n, v in state[group].items():
                    setattr(self, n, restore(getattr(self, n, _MISSING), v))
            self.time = state["time"]
            attrs = state["attributes"]
            for n, v in attrs.items():   # what needs no rebuilding (e.g. the record of
                if not _holds_code(v):    # explicitly set parameters that validate() reads)
                    setattr(self, n, restore(getattr(self, n, _MISSING), v))
            if state["initialized"]:      # the model objects, from the parameters as set
                self.validate()
                self.initialize()
            for n, v in attrs.items():
                setattr(self, n, restore(getattr(self, n, _MISSING), v))
            self.time = state["time"]
            self._failure = state["failure"]
            self.inputs_fresh = state["inputs_fresh"]
            self._fmi_initialized = state["initialized"]
            self.dirty = True
        except Exception as err:
            self.log(f"{self.instance_name}: {self.FMI.set_state} failed: {err}", self.FMI.Status.error)
            raise

    @staticmethod
    def _fmu_state_to_bytes(state: dict) -> bytes:
        return pickle.dumps(state, protocol=4)

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict:
        state = _PlainUnpickler(io.BytesIO(data)).load()
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError(f"the bytes are not an FMU state of this project ({STATE_FORMAT})")
        return state

    def _structure(self) -> list[tuple[str, list[str], list[str]]]:
        """ModelStructure: per output (name, the inputs it depends on directly, what it depends
        on at initialization: those inputs and every parameter)."""
        out = []
        for name, deps in self._output_deps.items():
            init = list(dict.fromkeys(list(deps) + self._parameters))
            out.append((name, list(deps), init))
        return out

    def _write_units(self, root, cosim, element_of) -> None:
        """unit= on every Real (Float64) variable, declared or stated in its description, and
        the UnitDefinitions of the units used right after `cosim` (the element order of FMI 2.0
        and 3.0). `element_of(model_variable_element)` is the element that carries unit=, or None
        for a variable that is not a Real."""
        for old in root.findall("UnitDefinitions"):
            root.remove(old)
        used = []
        for sv in root.find("ModelVariables"):
            el = element_of(sv)
            if el is None:
                continue
            unit = self._unit_of(sv.get("name"), sv.get("description"))
            el.set("unit", unit)
            if unit not in used:
                used.append(unit)
        defs = root.makeelement("UnitDefinitions", {})
        for unit in sorted(used):
            exps, displays = UNITS[unit]
            el = defs.makeelement("Unit", {"name": unit})
            el.append(el.makeelement("BaseUnit", {k: str(v) for k, v in exps.items()}))
            for name, factor in displays:
                el.append(el.makeelement("DisplayUnit", {"name": name, "factor": repr(factor)}))
            defs.append(el)
        root.insert(list(root).index(cosim) + 1, defs)

    def _unit_of(self, name: str, description: str | None) -> str:
        """The unit= of a Real: declared, else the one its description states."""
        return self._units.get(name) or unit_in(description or "")


def check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"parameter {name} = {value} is not finite")


def check_positive(name: str, value: float) -> None:
    check_finite(name, value)
    if value <= 0.0:
        raise ValueError(f"parameter {name} = {value} must be > 0")
