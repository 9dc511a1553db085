"""Co-simulation slaves: the interface the master drives, and its fmpy-backed implementation.

A slave is one instance of a model. The master only needs, per instance: the variables with
their type, causality and output dependencies; fast bulk get/set by value reference; and the
FMI life cycle (setup, initialization, doStep, terminate). `FmuSlave` implements it on fmpy's
`FMU2Slave`; tests implement it with plain Python fake slaves.

Every failing FMU call raises `SlaveError` naming the instance, the FMI call, the simulation
time and the FMU's own reason (the error messages it logged through the logger callback).
"""
from __future__ import annotations

import atexit
import ctypes
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

#: FMI base types the master handles
TYPES = ("Real", "Integer", "Boolean")


@dataclass(frozen=True)
class Variable:
    """A scalar variable of a model."""
    name: str
    vr: int
    type: str                      # "Real" | "Integer" | "Boolean" | "String"
    causality: str                 # "parameter" | "input" | "output" | "local" | ...
    variability: str = "continuous"
    start: object = None
    #: for outputs: names of the inputs it depends on directly; None = not declared (then it
    #: is taken to depend on every input, as FMI 2.0 prescribes)
    depends_on: tuple[str, ...] | None = None
    description: str = ""


class SlaveError(RuntimeError):
    """An FMU call failed: which instance, which call, at what time, and why."""

    def __init__(self, instance: str, call: str, time: float | None, reason: str):
        self.instance, self.call, self.time, self.reason = instance, call, time, reason
        at = "" if time is None else f" at t = {time:.9g} s"
        super().__init__(f"{instance}: {call}{at} failed: {reason}")


class Slave:
    """Interface of a co-simulation slave (one model instance).

    Subclasses provide `variables` (name -> Variable) and the methods below; `getter` and
    `setter` return callables bound to a fixed list of value references so that a slave can
    prepare buffers once (the master calls them once per communication step).
    """

    instance: str
    variables: dict[str, Variable]

    # life cycle ------------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time: float | None = None) -> None: ...
    def enter_initialization_mode(self) -> None: ...
    def exit_initialization_mode(self) -> None: ...
    def do_step(self, t: float, h: float) -> None: raise NotImplementedError
    def terminate(self) -> None: ...
    def free(self) -> None: ...

    def reset(self) -> None:
        """Back to the state after instantiation (fmi2Reset), for another run."""
        raise NotImplementedError

    @property
    def reusable(self) -> bool:
        """Whether reset() may be called (False after fmi2Fatal or free)."""
        return False

    # values ----------------------------------------------------------------------------
    def get(self, type_: str, vrs: Sequence[int]) -> list: raise NotImplementedError
    def set(self, type_: str, vrs: Sequence[int], values: Sequence) -> None: raise NotImplementedError

    def getter(self, type_: str, vrs: Sequence[int]) -> Callable[[], list]:
        vrs = list(vrs)
        return lambda: self.get(type_, vrs)

    def setter(self, type_: str, vrs: Sequence[int]) -> Callable[[Sequence], None]:
        vrs = list(vrs)
        return lambda values: self.set(type_, vrs, values)

    # helpers ---------------------------------------------------------------------------
    def variable(self, name: str) -> Variable:
        try:
            return self.variables[name]
        except KeyError:
            raise KeyError(f"instance '{self.instance}' has no variable '{name}'") from None

    def inputs(self) -> list[Variable]:
        return [v for v in self.variables.values() if v.causality == "input"]

    def output_dependencies(self, name: str) -> tuple[str, ...]:
        """Inputs the output `name` depends on directly (all inputs if not declared)."""
        v = self.variable(name)
        if v.depends_on is None:
            return tuple(i.name for i in self.inputs())
        return v.depends_on

    def set_start_values(self, values: dict[str, object]) -> None:
        """Set values by name (parameters before initialization, inputs)."""
        by_type: dict[str, tuple[list, list]] = {}
        for name, value in values.items():
            v = self.variable(name)
            vrs, vals = by_type.setdefault(v.type, ([], []))
            vrs.append(v.vr)
            vals.append(value)
        for t, (vrs, vals) in by_type.items():
            self.set(t, vrs, vals)


# --- model descriptions and extraction ---------------------------------------------------

def variables_from_model_description(md) -> dict[str, Variable]:
    """Variables of an fmpy ModelDescription, with the declared output dependencies."""
    deps: dict[str, tuple[str, ...] | None] = {}
    for unknown in md.outputs:
        d = unknown.dependencies
        deps[unknown.variable.name] = None if d is None else tuple(x.name for x in d)
    out = {}
    for v in md.modelVariables:
        out[v.name] = Variable(
            name=v.name, vr=v.valueReference, type=v.type, causality=v.causality,
            variability=v.variability, start=_typed_start(v.type, v.start),
            depends_on=deps.get(v.name) if v.causality == "output" else None,
            description=v.description or "")
    return out


def _typed_start(type_: str, start):
    """fmpy gives start values as strings: convert them to the variable's type."""
    if start is None or not isinstance(start, str):
        return start
    try:
        if type_ == "Real":
            return float(start)
        if type_ in ("Integer", "Enumeration"):
            return int(start)
        if type_ == "Boolean":
            return start.strip().lower() in ("true", "1")
    except ValueError:
        return start
    return start


_EXTRACTED: dict[tuple[str, float], tuple[object, str]] = {}
_TMP_ROOT: list[Path] = []


def _tmp_root() -> Path:
    if not _TMP_ROOT:
        root = Path(tempfile.mkdtemp(prefix="cdvsim_fmus_"))
        atexit.register(shutil.rmtree, root, True)
        _TMP_ROOT.append(root)
    return _TMP_ROOT[0]


def load_fmu(path: str | Path):
    """(model description, unzip dir) of an FMU, extracted once per process and file version
    (see `_extract`)."""
    from fmpy import read_model_description

    path = Path(path).resolve()
    key = (str(path), path.stat().st_mtime)
    if key not in _EXTRACTED:
        md = read_model_description(str(path))
        if md.coSimulation is None:
            raise ValueError(f"{path}: not a co-simulation FMU")
        _EXTRACTED[key] = (md, _extract(path))
    return _EXTRACTED[key]


#: where the project's own FMUs (those in the build folder) are kept extracted between
#: processes, beside them: <build folder>/EXTRACTED_DIR/<name>-<mtime_ns>-<size>/
EXTRACTED_DIR = ".extracted"
#: an extraction of an older build of an FMU is removed once it is this old (s): a process
#: started before the rebuild may still be using it
STALE_AFTER_S = 600.0


def _extract(path: Path) -> str:
    """The FMU's unzip folder. Other FMUs: a temporary folder of this process. The project's
    FMUs in the build folder: a folder that lasts (one per build of the FMU, shared by every
    process), with the Python modules of its resources compiled to bytecode once, so that a
    process does not unzip and compile them again (30-50 ms per `cdvsim run`; the FMU's
    Python cannot write its own bytecode when the environment sets PYTHONDONTWRITEBYTECODE).
    Filled in a temporary folder and renamed into place: concurrent processes (a sweep's
    workers) each find it complete or make their own."""
    from fmpy import extract

    root = _lasting_root(path)
    if root is not None:
        try:
            return _extract_lasting(path, root)
        except OSError:   # e.g. a read-only build folder: this process's own copy
            pass
    return extract(str(path), unzipdir=tempfile.mkdtemp(prefix=path.stem + "_",
                                                        dir=_tmp_root()))


def _extract_lasting(path: Path, root: Path) -> str:
    from fmpy import extract

    st = path.stat()
    final = root / f"{path.stem}-{st.st_mtime_ns}-{st.st_size}"
    if not (final / "modelDescription.xml").is_file():
        import compileall
        import os

        root.mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".{path.stem}-", dir=root)
        try:
            extract(str(path), unzipdir=tmp)
            resources = Path(tmp) / "resources"
            if resources.is_dir():
                compileall.compile_dir(str(resources), quiet=2)
            os.rename(tmp, final)
        except OSError:
            if not (final / "modelDescription.xml").is_file():
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            shutil.rmtree(tmp, ignore_errors=True)   # another process was first
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _prune(root, path.stem, final.name)
    return str(final)


def _lasting_root(path: Path) -> Path | None:
    """EXTRACTED_DIR of the build folder when `path` is one of the FMUs built there."""
    from . import build
    try:
        if path.parent == build.default_build_dir().resolve() and path.stem in build.FMU_SOURCES:
            return path.parent / EXTRACTED_DIR
    except OSError:
        pass
    return None


def _prune(root: Path, stem: str, keep: str) -> None:
    """Remove the extractions of older builds of `stem`, and the partial ones a killed process
    left, once older than STALE_AFTER_S."""
    import itertools
    import time
    now = time.time()
    for d in itertools.chain(root.glob(f"{stem}-*"), root.glob(f".{stem}-*")):
        try:
            if d.name != keep and now - d.stat().st_mtime > STALE_AFTER_S:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass


# --- the fmpy implementation -------------------------------------------------------------

_STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]


class FmuSlave(Slave):
    """One instance of a co-simulation FMU, through fmpy's FMU2Slave.

    The FMU's log messages are captured with a logger callback; when a call fails, the
    messages it logged at warning level or above during that call become the reason.
    """

    #: log categories asked for when the FMU declares them (pythonfmu does): problems only
    LOG_CATEGORIES = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal")

    def __init__(self, path: str | Path, instance: str, logging_on: bool = True):
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        self.instance = instance
        self.path = Path(path)
        self.time: float | None = None
        self.messages: list[tuple[str, str]] = []   # (status, message), every message logged
        self._pending: list[tuple[int, str]] = []    # (status, message) since the last call
        md, unzip = load_fmu(path)
        self.model_description = md
        self.variables = variables_from_model_description(md)

        def logger(component, instance_name, status, category, message):
            text = message.decode("utf-8", "replace") if message else ""
            label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
            self.messages.append((label, text))
            if status >= 1:
                self._pending.append((status, text))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        # No fmpy.logging.addLoggerProxy here: its native proxy keeps one logger for the whole
        # process (the last one registered), so every instance's messages reached the last
        # instance's callback (a plant's reason showed up in the controller's log). Python
        # FMUs pass finished messages, so the printf formatting it adds is not needed.
        self._callbacks = cb
        self._fatal = False
        self._freed = True  # until instantiated
        self._logger = logger  # keep the callback alive
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                             modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName=instance)
        self._call("fmi2Instantiate", lambda: self.fmu.instantiate(callbacks=cb,
                                                                  loggingOn=logging_on))
        self._freed = False
        if logging_on:
            declared = {getattr(c, "name", c) for c in (getattr(md, "logCategories", None) or ())}
            wanted = [c for c in self.LOG_CATEGORIES if c in declared]
            if wanted:
                self._call("fmi2SetDebugLogging", lambda: self.fmu.setDebugLogging(True, wanted))
        # raw entry points, for the per-step calls (fmpy's wrappers build arrays every call)
        funcs = getattr(self.fmu, "_functions", {})
        self._raw = {n: funcs.get(n) for n in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep")}

    # errors ----------------------------------------------------------------------------
    def _fail(self, call: str, detail: str) -> SlaveError:
        # the model's own reason (logged at error level) first; runtime noise only if alone
        errors = [m for s, m in self._pending if s == 3 and m]
        reasons = errors or [m.splitlines()[0] for s, m in self._pending if m]
        self._pending.clear()
        reason = "; ".join(reasons) if reasons else detail
        return SlaveError(self.instance, call, self.time, reason)

    def _call(self, call: str, fn):
        from fmpy.fmi1 import FMICallException
        self._pending.clear()
        try:
            return fn()
        except FMICallException as err:
            if err.status >= 4:
                self._fatal = True
            raise self._fail(call, str(err)) from None
        except Exception as err:  # e.g. "Failed to instantiate model"
            raise self._fail(call, str(err) or type(err).__name__) from None

    # life cycle ------------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time: float | None = None) -> None:
        self.time = start_time
        self._call("fmi2SetupExperiment",
                   lambda: self.fmu.setupExperiment(startTime=start_time, stopTime=stop_time))

    def enter_initialization_mode(self) -> None:
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)

    def exit_initialization_mode(self) -> None:
        self._call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)

    def do_step(self, t: float, h: float) -> None:
        self.time = t
        self._call("fmi2DoStep", lambda: self.fmu.doStep(t, h))
        self.time = t + h

    def stepper(self) -> Callable[[float, float], None]:
        """A fast do_step(t, h)."""
        raw = self._raw.get("fmi2DoStep")
        if raw is None:
            return self.do_step
        comp = self.fmu.component
        slave = self

        def step(t: float, h: float) -> None:
            status = raw(comp, t, h, 1)
            slave.time = t + h
            if status > 1:
                slave.time = t
                slave._fatal = slave._fatal or status >= 4
                raise slave._fail("fmi2DoStep", f"fmi2DoStep returned status {status} "
                                  f"({_STATUS[status] if status < 6 else status})")
        return step

    def terminate(self) -> None:
        self._call("fmi2Terminate", self.fmu.terminate)

    def reset(self) -> None:
        self._call("fmi2Reset", self.fmu.reset)
        self.time = None
        self.messages.clear()

    @property
    def reusable(self) -> bool:
        return not self._fatal and not self._freed

    def free(self) -> None:
        """Free the instance, unless a call returned fmi2Fatal: then no FMI function may be
        called again (freeing a pythonfmu 0.7.0 instance after fmi2Fatal crashes the process)."""
        if not self._freed and not self._fatal:
            self._freed = True
            try:
                self.fmu.freeInstance()
            except Exception:
                pass

    # values ----------------------------------------------------------------------------
    def get(self, type_: str, vrs: Sequence[int]) -> list:
        fn = getattr(self.fmu, f"get{type_}")
        return self._call(f"fmi2Get{type_}", lambda: fn(list(vrs)))

    def set(self, type_: str, vrs: Sequence[int], values: Sequence) -> None:
        if type_ == "Boolean":
            values = [bool(v) for v in values]
        fn = getattr(self.fmu, f"set{type_}")
        self._call(f"fmi2Set{type_}", lambda: fn(list(vrs), list(values)))

    def getter(self, type_: str, vrs: Sequence[int]) -> Callable[[], list]:
        raw = self._raw.get("fmi2GetReal")
        if type_ != "Real" or raw is None:
            return super().getter(type_, vrs)
        n = len(vrs)
        vr_arr = (ctypes.c_uint * n)(*vrs)
        val_arr = (ctypes.c_double * n)()
        comp = self.fmu.component
        slave = self

        def get() -> list:
            status = raw(comp, vr_arr, n, val_arr)
            if status > 1:
                slave._fatal = slave._fatal or status >= 4
                raise slave._fail("fmi2GetReal", f"fmi2GetReal returned status {status}")
            return val_arr[:]
        return get

    def setter(self, type_: str, vrs: Sequence[int]) -> Callable[[Sequence], None]:
        raw = self._raw.get("fmi2SetReal")
        if type_ != "Real" or raw is None:
            return super().setter(type_, vrs)
        n = len(vrs)
        vr_arr = (ctypes.c_uint * n)(*vrs)
        val_arr = (ctypes.c_double * n)()
        comp = self.fmu.component
        slave = self

        def set_(values: Sequence) -> None:
            val_arr[:] = values
            status = raw(comp, vr_arr, n, val_arr)
            if status > 1:
                slave._fatal = slave._fatal or status >= 4
                raise slave._fail("fmi2SetReal", f"fmi2SetReal returned status {status}")
        return set_


def finite(values: Sequence[float]) -> bool:
    """True if every value is finite (one sum: NaN and inf propagate)."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


# --- the FMU slave classes in this process (monolithic mode) -------------------------------

class InProcessSlave(Slave):
    """One of the project's FMU slave classes (fmus/*/<Model>.py, a CdvSlave) instantiated in
    this process and driven through the same interface as an FMU: the same variables, value
    references and output dependencies, the same calls, the same Python code, without the FMI
    wrapper, the zip or ctypes. `--mode monolithic` is the co-simulation master on these: one
    closed loop for both modes, any topology of the project's FMUs."""

    def __init__(self, name: str, instance: str):
        import importlib

        from . import build
        src = build.FMU_SOURCES.get(name)
        if src is None:
            raise ValueError(f"{name} is not one of the project's FMUs (the monolithic mode "
                             f"runs {', '.join(build.FMU_SOURCES)})")
        module = importlib.import_module(
            "cdvsim.fmus." + src.script[:-3].replace("/", "."))
        self._cls = getattr(module, name)
        self.name, self.instance, self.time = name, instance, None
        self.messages: list[tuple[str, str]] = []
        self._new()
        self.variables = {}
        for vr, v in self.slave.vars.items():
            causality = v.causality.name if v.causality is not None else "local"
            deps = (self.slave._output_deps.get(v.name) if causality == "output" else None)
            self.variables[v.name] = Variable(
                name=v.name, vr=vr, type=type(v).__name__, causality=causality,
                variability=v.variability.name if v.variability is not None else "continuous",
                start=getattr(self.slave, v.name, None) if causality != "output" else None,
                depends_on=deps, description=v.description or "")

    def _new(self) -> None:
        self.slave = self._cls(instance_name=self.instance)
        self._fatal = False

    def _call(self, call: str, fn, *args):
        """fn(*args); an exception or a False answer becomes a SlaveError with the reason the
        slave logged (as FmuSlave reports an FMU's)."""
        queue = self.slave.log_queue
        queue.clear()
        try:
            ok = fn(*args)
        except Exception as err:
            self._fatal = True      # pythonfmu turns every exception into fmi2Fatal
            reason = "; ".join(m.msg for m in queue if m.status.value >= 3) or str(err)
            raise SlaveError(self.instance, call, self.time, reason) from None
        if ok is False:
            reason = "; ".join(m.msg for m in queue if m.status.value >= 3) or "returned false"
            raise SlaveError(self.instance, call, self.time, reason)
        self.messages += [(m.status.name, m.msg) for m in queue]
        return ok

    def setup_experiment(self, start_time: float, stop_time: float | None = None) -> None:
        self.time = start_time
        self._call("fmi2SetupExperiment", self.slave.setup_experiment, start_time, stop_time)

    def enter_initialization_mode(self) -> None:
        self._call("fmi2EnterInitializationMode", self.slave.enter_initialization_mode)

    def exit_initialization_mode(self) -> None:
        self._call("fmi2ExitInitializationMode", self.slave.exit_initialization_mode)

    def do_step(self, t: float, h: float) -> None:
        self.time = t
        self._call("fmi2DoStep", self.slave.do_step, t, h)
        self.time = t + h

    def terminate(self) -> None:
        self._call("fmi2Terminate", self.slave.terminate)

    def reset(self) -> None:
        self._new()
        self.time = None
        self.messages.clear()

    @property
    def reusable(self) -> bool:
        return not self._fatal

    def free(self) -> None:
        pass

    def get(self, type_: str, vrs: Sequence[int]) -> list:
        return self._call(f"fmi2Get{type_}", getattr(self.slave, f"get_{type_.lower()}"), list(vrs))

    def set(self, type_: str, vrs: Sequence[int], values: Sequence) -> None:
        if type_ == "Boolean":
            values = [bool(v) for v in values]
        self._call(f"fmi2Set{type_}", getattr(self.slave, f"set_{type_.lower()}"), list(vrs),
                   list(values))

    def getter(self, type_: str, vrs: Sequence[int]) -> Callable[[], list]:
        fn = getattr(self.slave, f"get_{type_.lower()}")
        vrs = list(vrs)

        def get() -> list:
            try:
                return fn(vrs)
            except Exception:
                return self.get(type_, vrs)   # again, to report the reason
        return get

    def setter(self, type_: str, vrs: Sequence[int]) -> Callable[[Sequence], None]:
        if type_ != "Real":
            return super().setter(type_, vrs)
        fn = self.slave.set_real
        vrs = list(vrs)
        return lambda values: fn(vrs, values)
