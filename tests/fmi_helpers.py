"""Open a built FMU with fmpy's FMU2Slave and capture its log (for tests)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.fmi2 import calloc, free

_EXTRACTED: dict[Path, str] = {}


@dataclass
class OpenFmu:
    slave: FMU2Slave
    vr: dict[str, int]
    types: dict[str, str]
    log: list[tuple[int, str]] = field(default_factory=list)
    callbacks: object = None

    def set(self, **values):
        for name, v in values.items():
            t = self.types[name]
            if t == "Real":
                self.slave.setReal([self.vr[name]], [float(v)])
            elif t == "Integer":
                self.slave.setInteger([self.vr[name]], [int(v)])
            elif t == "Boolean":
                self.slave.setBoolean([self.vr[name]], [bool(v)])
            else:
                self.slave.setString([self.vr[name]], [str(v)])

    def get(self, *names) -> list[float]:
        return self.slave.getReal([self.vr[n] for n in names])

    def messages(self) -> str:
        return "\n".join(m for _, m in self.log)

    def close(self, fatal: bool = False) -> None:
        """Free the instance, unless a call returned fmi2Fatal: then no FMI function may be
        called again (freeing a pythonfmu 0.7.0 instance after fmi2Fatal crashes the process)."""
        if not fatal:
            self.slave.terminate()
            self.slave.freeInstance()


def open_fmu(path: Path, instance: str = "inst", start: dict | None = None,
             initialize: bool = True, start_time: float = 0.0) -> OpenFmu:
    path = Path(path)
    md = read_model_description(str(path))
    if path not in _EXTRACTED:
        _EXTRACTED[path] = extract(str(path))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=_EXTRACTED[path],
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance)
    log: list[tuple[int, str]] = []

    def logger(env, name, status, category, message):
        log.append((status, message.decode("utf-8", "replace")))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    f = OpenFmu(slave, {v.name: v.valueReference for v in md.modelVariables},
                {v.name: v.type for v in md.modelVariables}, log, cb)
    slave.instantiate(callbacks=cb, loggingOn=True)
    if initialize:
        slave.setupExperiment(startTime=start_time)
        slave.enterInitializationMode()
        f.set(**(start or {}))
        slave.exitInitializationMode()
    return f


def rejection_log(path: Path, name: str, value, statuses=(4,)) -> str:
    """Set parameter `name` = value between enterInitializationMode and
    exitInitializationMode of a fresh instance of the FMU at `path`; assert that
    exitInitializationMode fails with one of `statuses` (pythonfmu 0.7.0 maps a Python
    exception to fmi2Fatal, 4; 3 is fmi2Error) and return the instance's log, for the caller's
    check that it names the parameter. The instance is not freed (no call after fmi2Fatal)."""
    f = open_fmu(path, initialize=False, instance=f"bad_{name}")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.set(**{name: value})
    with pytest.raises(FMICallException) as err:
        f.slave.exitInitializationMode()
    assert any(f"status {s}" in str(err.value) for s in statuses), str(err.value)
    f.close(fatal=True)
    return f.messages()
