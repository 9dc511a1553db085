"""Fixed-step co-simulation algorithm (in the style of libcosim's fixed-step algorithm).

Time is t_k = t0 + k*h with an integer step counter k. At every communication point t_k the
master transfers values along the connections, then records, then steps every slave from
t_k to t_k + h with its inputs held (zero-order hold: sampled-data semantics).

Transfer order
--------------
* ``gauss-seidel`` (default): values are transferred in the order of the variable dependency
  graph. Nodes are the connected (or recorded) outputs and the inputs; edges go from an output
  to the inputs it is connected to, and from an input to the outputs of the same instance that
  depend on it directly (the FMUs' declared ModelStructure; an output without declared
  dependencies depends on every input). An output is read only after every input it depends on
  has been set, so a controller with direct feedthrough (u depends on the measured state)
  closes the loop at t_k without delay. Gets and sets of one instance are batched into as few
  FMI calls as the order allows. A cycle in this graph is a true algebraic loop: it is reported
  as `AlgebraicLoopError` naming the variables on the cycle.
* ``jacobi``: all outputs, connected and recorded, are read first (with the inputs of the
  previous communication point), then all inputs are set: every feedthrough path carries one
  step of delay, as in libcosim.

External sources (for example the rows of a CSV table) drive inputs with a function of t_k;
inputs without a source keep their start values.
"""
from __future__ import annotations

import math
import operator
import time as _time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

from .slaves import Slave, SlaveError, finite

ALGORITHMS = ("gauss-seidel", "jacobi")

VarRef = tuple[str, str]  # (instance, variable)


def ref_str(ref: VarRef) -> str:
    return f"{ref[0]}.{ref[1]}"


@dataclass(frozen=True)
class Connection:
    """Output `src` of one instance drives input `dst` of another (or the same) instance."""
    src: VarRef
    dst: VarRef


class AlgebraicLoopError(ValueError):
    """The connections and the declared feedthrough form a cycle."""

    def __init__(self, cycle: Sequence[VarRef]):
        self.cycle = list(cycle)
        path = " -> ".join(ref_str(r) for r in self.cycle + self.cycle[:1])
        super().__init__(f"algebraic loop: {path} (each output on it depends directly on the "
                         "input before it); break it with a delay or declare the dependencies "
                         "correctly, or use the jacobi algorithm")


class DivergenceError(RuntimeError):
    """A value read from a slave is not finite."""

    def __init__(self, ref: VarRef, value: float, t: float):
        self.ref, self.value, self.time = ref, value, t
        super().__init__(f"{ref_str(ref)} = {value} is not finite at t = {t:.9g} s (diverged)")


@dataclass
class Action:
    """One batched FMI call of a communication point: get or set some variables."""
    kind: str            # "get" | "set"
    instance: str
    type: str
    names: list[str]
    slots: list[int]     # get: where the values go; set: where the values come from

    def __str__(self) -> str:
        return f"{self.kind} {self.instance}.{{{', '.join(self.names)}}}"


@dataclass
class RunResult:
    columns: list[str]            # "instance.variable", without time
    times: list[float]
    rows: list[tuple]
    status: str = "ok"            # "ok" | "failed"
    error: str | None = None
    wall_time_s: float = 0.0
    #: with profile=True: per instance, seconds spent in {"get/set", "doStep"} calls
    call_times_s: dict[str, dict] = field(default_factory=dict)
    n_steps: int = 0


class Master:
    """Fixed-step master over named slaves."""

    def __init__(self, slaves: dict[str, Slave], connections: Iterable[Connection],
                 step_size: float, stop_time: float, start_time: float = 0.0,
                 algorithm: str = "gauss-seidel",
                 sources: dict[VarRef, Callable[[float], float]] | None = None,
                 record: Iterable[VarRef] = (), start_values: dict[str, dict] | None = None,
                 profile: bool = False):
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm '{algorithm}' (known: {', '.join(ALGORITHMS)})")
        if not (step_size > 0 and math.isfinite(step_size)):
            raise ValueError(f"step size {step_size} must be a positive number")
        n = round((stop_time - start_time) / step_size)
        if n < 1 or abs(n * step_size - (stop_time - start_time)) > 1e-9 * max(1.0, abs(stop_time)):
            raise ValueError(f"stop time - start time = {stop_time - start_time} is not a positive "
                             f"multiple of the step size {step_size}")
        self.slaves = dict(slaves)
        self.connections = list(connections)
        self.h, self.t0, self.n_steps = float(step_size), float(start_time), int(n)
        self.algorithm = algorithm
        self.sources = dict(sources or {})
        self.record = list(record)
        self.start_values = start_values or {}
        self.profile = profile
        self._check()
        self._build_plan()

    # --- validation -----------------------------------------------------------------------
    def _var(self, ref: VarRef):
        inst, name = ref
        if inst not in self.slaves:
            raise ValueError(f"unknown instance '{inst}' in {ref_str(ref)}")
        if name not in self.slaves[inst].variables:
            raise ValueError(f"instance '{inst}' has no variable '{name}'")
        return self.slaves[inst].variables[name]

    def _check(self) -> None:
        self.source_of: dict[VarRef, VarRef] = {}
        for c in self.connections:
            s, d = self._var(c.src), self._var(c.dst)
            if s.causality != "output":
                raise ValueError(f"connection {ref_str(c.src)} -> {ref_str(c.dst)}: "
                                 f"{ref_str(c.src)} is a {s.causality}, not an output")
            if d.causality != "input":
                raise ValueError(f"connection {ref_str(c.src)} -> {ref_str(c.dst)}: "
                                 f"{ref_str(c.dst)} is a {d.causality}, not an input")
            if s.type != d.type:
                raise ValueError(f"connection {ref_str(c.src)} -> {ref_str(c.dst)}: "
                                 f"types differ ({s.type} -> {d.type})")
            if c.dst in self.source_of:
                raise ValueError(f"input {ref_str(c.dst)} is connected twice "
                                 f"(from {ref_str(self.source_of[c.dst])} and {ref_str(c.src)})")
            self.source_of[c.dst] = c.src
        for d in self.sources:
            v = self._var(d)
            if v.causality != "input":
                raise ValueError(f"{ref_str(d)} is a {v.causality}, not an input: a table can "
                                 "only drive inputs")
            if d in self.source_of:
                raise ValueError(f"input {ref_str(d)} is driven both by a table and by "
                                 f"{ref_str(self.source_of[d])}")
        for r in self.record:
            v = self._var(r)
            if v.causality not in ("output", "input"):
                raise ValueError(f"cannot record {ref_str(r)}: it is a {v.causality} "
                                 "(record outputs and inputs)")

    # --- plan -----------------------------------------------------------------------------
    def _build_plan(self) -> None:
        """The batched get/set actions of one communication point, and the value slots."""
        connected_out: list[VarRef] = []
        for c in self.connections:
            if c.src not in connected_out:
                connected_out.append(c.src)
        recorded_only = [r for r in self.record if self._var(r).causality == "output"
                         and r not in connected_out]
        recorded_only = list(dict.fromkeys(recorded_only))
        deps = {o: [(o[0], x) for x in self.slaves[o[0]].output_dependencies(o[1])]
                for o in connected_out + recorded_only}
        plan: list[tuple[str, str, list[VarRef]]] = []   # (kind, instance, refs)

        def emit(kind: str, inst: str, refs: list[VarRef]) -> None:
            if refs:
                plan.append((kind, inst, list(refs)))

        if self.algorithm == "jacobi":
            for inst in self.slaves:
                emit("get", inst, [r for r in connected_out if r[0] == inst])
            for inst in self.slaves:
                emit("set", inst, [d for d in list(self.source_of) + list(self.sources)
                                   if d[0] == inst])
        else:
            # Gauss-Seidel: Kahn's algorithm over the dependency graph, batched per instance;
            # sets are delayed until the instance is read (or stepped).
            driven = set(self.source_of) | set(self.sources)
            known: set[VarRef] = set(self.sources)
            pending: dict[str, list[VarRef]] = {i: [d for d in self.sources if d[0] == i]
                                                for i in self.slaves}
            remaining = list(connected_out)
            while remaining:
                ready = [o for o in remaining if all(d in known or d not in driven for d in deps[o])]
                if not ready:
                    raise AlgebraicLoopError(self._find_cycle(remaining, deps))
                inst = next(i for i in self.slaves if any(o[0] == i for o in ready))
                batch = [o for o in ready if o[0] == inst]
                emit("set", inst, pending[inst])
                pending[inst] = []
                emit("get", inst, batch)
                for o in batch:
                    remaining.remove(o)
                    for c in self.connections:
                        if c.src == o:
                            known.add(c.dst)
                            pending[c.dst[0]].append(c.dst)
            for inst in self.slaves:
                emit("set", inst, pending[inst])
        # recorded-only outputs join the first get of their instance that follows every set
        # of an input they depend on (under jacobi the first get: everything is read before
        # anything is set, as libcosim's observers read), or are read at the end
        for o in recorded_only:
            last_set = -1 if self.algorithm == "jacobi" else max(
                (j for j, (k, i, refs) in enumerate(plan)
                 if k == "set" and i == o[0] and set(refs) & set(deps[o])), default=-1)
            target = next((j for j, (k, i, _) in enumerate(plan)
                           if k == "get" and i == o[0] and j > last_set), None)
            if target is None:
                # after the last set of this instance, so that the value is the final one
                plan.append(("get", o[0], [o]))
            else:
                plan[target][2].append(o)
        # slots: sources, constants (recorded inputs without a source), then every get
        slots: dict[tuple, int] = {}
        self.constants: dict[int, object] = {}
        self.source_slots: list[tuple[int, Callable[[float], float]]] = []
        n = 0
        for d, fn in self.sources.items():
            slots[("source",) + d] = n
            self.source_slots.append((n, fn))
            n += 1
        for r in self.record:
            v = self._var(r)
            if v.causality == "input" and r not in self.source_of and r not in self.sources:
                value = self.start_values.get(r[0], {}).get(r[1], v.start)
                slots[("const",) + r] = n
                self.constants[n] = float(value) if value is not None else 0.0
                n += 1

        def input_slot(d: VarRef) -> int:
            if d in self.source_of:
                return slots[("out",) + self.source_of[d]]
            return slots[("source",) + d]

        actions: list[Action] = []
        for kind, inst, refs in plan:
            by_type: dict[str, list[VarRef]] = {}
            for r in refs:
                by_type.setdefault(self._var(r).type, []).append(r)
            for t, rs in by_type.items():
                if kind == "get":
                    first = n
                    for r in rs:
                        slots[("out",) + r] = n
                        n += 1
                    actions.append(Action("get", inst, t, [r[1] for r in rs],
                                          list(range(first, n))))
                else:
                    actions.append(Action("set", inst, t, [r[1] for r in rs], []))
        # set slots need the get slots, which are all known now
        for a in actions:
            if a.kind == "set":
                a.slots = [input_slot((a.instance, x)) for x in a.names]
        self.actions = actions
        self.n_slots = n
        self.record_slots = []
        for r in self.record:
            if self._var(r).causality == "output":
                self.record_slots.append(slots[("out",) + r])
            elif r in self.source_of or r in self.sources:
                self.record_slots.append(input_slot(r))
            else:
                self.record_slots.append(slots[("const",) + r])

    def _find_cycle(self, remaining: list[VarRef], deps: dict) -> list[VarRef]:
        """A cycle among the outputs that cannot be ordered: output -> input -> output ..."""
        succ: dict[VarRef, list[VarRef]] = {}
        for o in remaining:
            for c in self.connections:
                if c.src == o:
                    succ.setdefault(o, []).append(c.dst)
        for o in remaining:
            for d in deps[o]:
                succ.setdefault(d, []).append(o)
        color: dict[VarRef, int] = {}
        stack: list[VarRef] = []

        def dfs(v: VarRef):
            color[v] = 1
            stack.append(v)
            for w in succ.get(v, []):
                if color.get(w) == 1:
                    return stack[stack.index(w):]
                if w not in color:
                    cyc = dfs(w)
                    if cyc:
                        return cyc
            stack.pop()
            color[v] = 2
            return None

        for o in remaining:
            if o not in color:
                cyc = dfs(o)
                if cyc:
                    return cyc
        return list(remaining)  # pragma: no cover - Kahn found no order, so a cycle exists

    def describe_plan(self) -> list[str]:
        return [str(a) for a in self.actions] + [f"doStep {i}" for i in self.slaves]

    # --- run ------------------------------------------------------------------------------
    def run(self, progress: Callable[[int, int], None] | None = None,
            progress_every: int = 0, free: bool = True) -> RunResult:
        """Initialize, step to the stop time, terminate. Never raises for a failing slave or a
        divergence: the result then has status "failed", the error and the rows recorded so far.
        With free=False the instances are kept (for reset() and another run, as a sweep does)."""
        result = RunResult(columns=[ref_str(r) for r in self.record], times=[], rows=[],
                           n_steps=self.n_steps)
        profiler = Profiler(self.slaves) if self.profile else None
        recorder = Recorder(self.record_slots, result)
        vals: list = [0.0] * self.n_slots
        for i, v in self.constants.items():
            vals[i] = v
        transfers = self._transfers(profiler)
        steppers = self._steppers(profiler)
        sources = self.source_slots
        h, t0, N = self.h, self.t0, self.n_steps
        wall0 = _time.perf_counter()
        try:
            self._initialize()
            every = progress_every or max(1, N // 100)
            for k in range(N + 1):
                t = t0 + k * h
                for slot, fn in sources:           # manipulator: input tables
                    vals[slot] = fn(t)
                for tr in transfers:
                    tr(vals, t)
                recorder.observe(t, vals)           # observer
                if k == N:
                    break
                for step in steppers:
                    step(t, h)
                if progress is not None and (k + 1) % every == 0:
                    progress(k + 1, N)
            for s in self.slaves.values():
                s.terminate()
        except (SlaveError, DivergenceError) as err:
            result.status, result.error = "failed", str(err)
        finally:
            self._release(free)
        result.wall_time_s = _time.perf_counter() - wall0
        result.call_times_s = profiler.seconds if profiler else {}
        if progress is not None:
            progress(N if result.status == "ok" else len(result.times), N)
        return result

    def _initialize(self) -> None:
        """Setup, start values, then enter/exit initialization mode. The first transfer
        happens at t0, after initialization: reading outputs of a model whose parameters are
        not yet validated (exitInitializationMode does that) would fail without a reason
        (pythonfmu logs nothing for a failing getter)."""
        t0, end = self.t0, self.t0 + self.n_steps * self.h
        for name, s in self.slaves.items():
            s.setup_experiment(t0, end)
            sv = self.start_values.get(name)
            if sv:
                s.set_start_values(sv)
        for s in self.slaves.values():
            s.enter_initialization_mode()
        for s in self.slaves.values():
            s.exit_initialization_mode()

    def _release(self, free: bool) -> None:
        for s in self.slaves.values():
            if not free and s.reusable:
                continue
            try:
                s.free()
            except Exception:
                pass

    def _transfers(self, profiler: "Profiler | None") -> list[Callable[[list, float], None]]:
        """The plan's actions as callables tr(vals, t): a get fills its slots (and checks
        Reals are finite), a set sends the values of its slots."""
        out = []
        for a in self.actions:
            slave = self.slaves[a.instance]
            vrs = [slave.variables[x].vr for x in a.names]
            if a.kind == "get":
                fn = slave.getter(a.type, vrs)
                if profiler:
                    fn = profiler.timed(fn, a.instance, "get/set")
                out.append(GetTransfer(fn, a.slots[0], a.slots[-1] + 1, a.type == "Real",
                                       [(a.instance, x) for x in a.names]))
            else:
                fn = slave.setter(a.type, vrs)
                if profiler:
                    fn = profiler.timed(fn, a.instance, "get/set")
                out.append(SetTransfer(fn, a.slots))
        return out

    def _steppers(self, profiler: "Profiler | None") -> list[Callable[[float, float], None]]:
        out = []
        for name, s in self.slaves.items():
            stepper = getattr(s, "stepper", None)
            fn = stepper() if stepper else s.do_step
            if profiler:
                fn = profiler.timed(fn, name, "doStep")
            out.append(fn)
        return out


class GetTransfer:
    """Read one batch of outputs into vals[start:stop]; a non-finite Real is a divergence."""

    __slots__ = ("get", "start", "stop", "check", "refs")

    def __init__(self, get, start: int, stop: int, check: bool, refs: list[VarRef]):
        self.get, self.start, self.stop, self.check, self.refs = get, start, stop, check, refs

    def __call__(self, vals: list, t: float) -> None:
        chunk = self.get()
        if self.check and not finite(chunk):
            bad = next(i for i, x in enumerate(chunk) if not math.isfinite(x))
            raise DivergenceError(self.refs[bad], chunk[bad], t)
        vals[self.start:self.stop] = chunk


class SetTransfer:
    """Send vals[slots] to one batch of inputs."""

    __slots__ = ("set", "pick")

    def __init__(self, set_, slots: list[int]):
        self.set = set_
        self.pick = (operator.itemgetter(*slots) if len(slots) > 1
                     else (lambda v, i=slots[0]: (v[i],)))

    def __call__(self, vals: list, t: float) -> None:
        self.set(self.pick(vals))


class Recorder:
    """The observer: one row of the recorded slots per communication point, into a RunResult."""

    def __init__(self, slots: list[int], result: RunResult):
        self.times, self.rows = result.times, result.rows
        self.pick = (operator.itemgetter(*slots) if len(slots) > 1
                     else ((lambda v, i=slots[0]: (v[i],)) if slots else (lambda v: ())))

    def observe(self, t: float, vals: list) -> None:
        self.times.append(t)
        self.rows.append(self.pick(vals))


class Profiler:
    """Seconds spent per instance in {"get/set", "doStep"} calls (`cdvsim bench`, --profile)."""

    def __init__(self, slaves):
        self.seconds = {name: {"get/set": 0.0, "doStep": 0.0} for name in slaves}

    def timed(self, fn, instance: str, kind: str):
        acc, perf = self.seconds[instance], _time.perf_counter

        def wrapper(*args):
            a = perf()
            try:
                return fn(*args)
            finally:
                acc[kind] += perf() - a
        return wrapper
