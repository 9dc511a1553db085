"""Scenario files: TOML, parsed and validated into small dataclasses.

The format is documented in docs/scenario-format.md. Validation happens in two stages:
`load_scenario` checks the file on its own (syntax, fields, types, references to declared
instances), `bind` checks it against the models' variables (names, causality, types). Every
problem raises `ScenarioError` (a UsageError: exit status 2) with one line naming the file, the
field and the value.
"""
from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .errors import UsageError

ALGORITHMS = ("gauss-seidel", "jacobi")
INTERPOLATIONS = ("linear", "hold")
#: the binding instance names of the paper's scenarios
PLANT, CONTROLLER = "plant", "controller"
CONTROLLERS = ("IBTSMC", "ABTSMC", "IBC")
PRESETS = ("paper", "tuned")

VarRef = tuple[str, str]


class ScenarioError(UsageError):
    """A scenario (or an override of it) is invalid."""


@dataclass
class Component:
    name: str
    fmu: str                                  # a project FMU name or a path to an .fmu
    start: dict[str, Any] = field(default_factory=dict)


@dataclass
class InputTable:
    """A CSV table driving inputs: column `time`, then one column per driven input."""
    file: Path
    interpolation: str
    targets: list[VarRef]
    times: list[float]
    columns: list[list[float]]               # one list of values per target

    def function(self, j: int):
        """t -> value of target j (linear interpolation or zero-order hold)."""
        import bisect
        ts, ys, linear = self.times, self.columns[j], self.interpolation == "linear"
        last = len(ts) - 1

        def f(t: float) -> float:
            i = bisect.bisect_right(ts, t) - 1
            if i >= last:
                return ys[last]
            if i < 0:
                return ys[0]
            if not linear:
                return ys[i]
            t0, t1 = ts[i], ts[i + 1]
            return ys[i] + (ys[i + 1] - ys[i]) * (t - t0) / (t1 - t0)
        return f


@dataclass
class Scenario:
    path: Path
    name: str
    description: str
    start_time: float
    stop_time: float
    step_size: float
    algorithm: str
    window: tuple[float, float]
    components: dict[str, Component]
    connections: list[tuple[VarRef, VarRef]]
    record: list[str]                         # "instance.variable" or "instance.*"
    inputs: list[InputTable]
    #: start values given on the command line: (instance, variable) -> "--set ..." (messages)
    overridden: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return round((self.stop_time - self.start_time) / self.step_size)

    def where(self, fld: str) -> str:
        return f"{self.path}: {fld}"


def divides(h: float, t0: float, t1: float) -> bool:
    """Whether the communication step h (s) divides [t0, t1] into a whole number (>= 1) of
    steps, to 1e-9 relative."""
    n = round((t1 - t0) / h) if h > 0.0 else 0
    return n >= 1 and abs(n * h - (t1 - t0)) <= 1e-9 * max(1.0, abs(t1))


# --- parsing helpers ---------------------------------------------------------------------

def _err(path: Path, fld: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{path}: {fld}: {msg}" if fld else f"{path}: {msg}")


def _number(path, fld, v, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(path, fld, f"expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise _err(path, fld, f"expected a finite number, got {v}")
    if positive and v <= 0:
        raise _err(path, fld, f"must be > 0, got {v}")
    return v


def _string(path, fld, v) -> str:
    if not isinstance(v, str) or not v:
        raise _err(path, fld, f"expected a non-empty string, got {v!r}")
    return v


def _table(path, fld, v) -> dict:
    if not isinstance(v, dict):
        raise _err(path, fld, f"expected a table, got {v!r}")
    return v


def _unknown_keys(path, fld, table: dict, known: tuple[str, ...]) -> None:
    for k in table:
        if k not in known:
            where = f"{fld}.{k}" if fld else k
            raise _err(path, where, f"unknown field (known: {', '.join(known)})")


def split_ref(path, fld, text, instances) -> VarRef:
    """'instance.variable' -> (instance, variable), the instance must be declared."""
    if not isinstance(text, str) or "." not in text:
        raise _err(path, fld, f"expected 'instance.variable', got {text!r}")
    inst, var = text.split(".", 1)
    if inst not in instances:
        raise _err(path, fld, f"unknown instance '{inst}' in {text!r} "
                   f"(declared: {', '.join(instances)})")
    if not var:
        raise _err(path, fld, f"missing variable name in {text!r}")
    return inst, var


# --- loading -----------------------------------------------------------------------------

def find_scenario(name: str | Path) -> Path:
    """A scenario path; a bare name such as `case1` is looked up in ./scenarios and in the
    project's scenarios folder."""
    p = Path(name)
    if p.is_file():
        return p
    candidates = []
    if p.suffix != ".toml":
        candidates.append(Path("scenarios") / f"{p.name}.toml")
        candidates += [d / f"{p.name}.toml" for d in scenario_dirs()]
    for c in candidates:
        if c.is_file():
            return c
    raise ScenarioError(f"{name}: scenario file not found")


def scenario_dirs() -> list[Path]:
    """Where the paper's scenario files live: the source checkout, else the installed package."""
    here = Path(__file__).resolve().parent
    return [d for d in (here.parent / "scenarios", here / "scenarios", Path.cwd() / "scenarios")
            if d.is_dir()]


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{path}: scenario file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {err}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    return parse_scenario(data, path)


def parse_scenario(data: dict, path: Path) -> Scenario:
    _unknown_keys(path, "", data, ("name", "description", "simulation", "analysis",
                                   "components", "connections", "record", "inputs"))
    name = _string(path, "name", data.get("name", path.stem))
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _err(path, "description", f"expected a string, got {description!r}")

    sim = _table(path, "simulation", data.get("simulation", {}))
    _unknown_keys(path, "simulation", sim, ("start_time", "stop_time", "step_size", "algorithm"))
    t0 = _number(path, "simulation.start_time", sim.get("start_time", 0.0))
    t1 = _number(path, "simulation.stop_time", sim.get("stop_time", 20.0))
    h = _number(path, "simulation.step_size", sim.get("step_size", 1e-3), positive=True)
    if t1 <= t0:
        raise _err(path, "simulation.stop_time", f"{t1} must be > start_time {t0}")
    if not divides(h, t0, t1):
        raise _err(path, "simulation.step_size",
                   f"stop_time - start_time = {t1 - t0} is not a multiple of {h}")
    algorithm = sim.get("algorithm", "gauss-seidel")
    if algorithm not in ALGORITHMS:
        raise _err(path, "simulation.algorithm",
                   f"unknown algorithm {algorithm!r} (known: {', '.join(ALGORITHMS)})")

    ana = _table(path, "analysis", data.get("analysis", {}))
    _unknown_keys(path, "analysis", ana, ("window",))
    window = ana.get("window", [max(t0, 10.0), t1] if t1 > 10.0 else [t0, t1])
    if not isinstance(window, list) or len(window) != 2:
        raise _err(path, "analysis.window", f"expected [t_start, t_end], got {window!r}")
    w0 = _number(path, "analysis.window[0]", window[0])
    w1 = _number(path, "analysis.window[1]", window[1])
    if not (t0 <= w0 < w1 <= t1 + 1e-12):
        raise _err(path, "analysis.window", f"[{w0}, {w1}] must lie inside [{t0}, {t1}] "
                   "with start < end")

    comps_raw = _table(path, "components", data.get("components", None) or
                       _missing(path, "components"))
    components: dict[str, Component] = {}
    for inst, c in comps_raw.items():
        fld = f"components.{inst}"
        if not inst.isidentifier():
            raise _err(path, fld, f"instance name {inst!r} must be an identifier")
        c = _table(path, fld, c)
        _unknown_keys(path, fld, c, ("fmu", "start"))
        if "fmu" not in c:
            raise _err(path, f"{fld}.fmu", "missing (an FMU name or a path to an .fmu file)")
        fmu = _string(path, f"{fld}.fmu", c["fmu"])
        start = _table(path, f"{fld}.start", c.get("start", {}))
        for k, v in start.items():
            if not isinstance(v, (bool, int, float, str)):
                raise _err(path, f"{fld}.start.{k}", f"expected a number, boolean or string, "
                           f"got {v!r}")
        components[inst] = Component(inst, fmu, dict(start))
    instances = list(components)

    conns: list[tuple[VarRef, VarRef]] = []
    raw = data.get("connections", [])
    if not isinstance(raw, list):
        raise _err(path, "connections", "expected an array of tables ([[connections]])")
    for i, c in enumerate(raw):
        fld = f"connections[{i}]"
        c = _table(path, fld, c)
        _unknown_keys(path, fld, c, ("from", "to", "variables"))
        if "from" not in c or "to" not in c:
            raise _err(path, fld, "needs 'from' and 'to'")
        if "variables" in c:
            src_inst, dst_inst = c["from"], c["to"]
            for k, inst in (("from", src_inst), ("to", dst_inst)):
                if inst not in components:
                    raise _err(path, f"{fld}.{k}", f"unknown instance {inst!r} "
                               f"(declared: {', '.join(instances)})")
            names = c["variables"]
            if not isinstance(names, list) or not names:
                raise _err(path, f"{fld}.variables", f"expected a list of names, got {names!r}")
            for v in names:
                v = _string(path, f"{fld}.variables", v)
                a, b = ((x.strip() for x in v.split("->", 1)) if "->" in v else (v, v))
                conns.append(((src_inst, a), (dst_inst, b)))
        else:
            src = split_ref(path, f"{fld}.from", c["from"], components)
            dsts = c["to"] if isinstance(c["to"], list) else [c["to"]]
            for d in dsts:
                conns.append((src, split_ref(path, f"{fld}.to", d, components)))

    rec = data.get("record", {})
    rec = _table(path, "record", rec)
    _unknown_keys(path, "record", rec, ("variables",))
    record = rec.get("variables", [f"{i}.*" for i in instances])
    if not isinstance(record, list):
        raise _err(path, "record.variables", f"expected a list, got {record!r}")
    for r in record:
        split_ref(path, "record.variables", r, components)

    tables = []
    raw = data.get("inputs", [])
    if not isinstance(raw, list):
        raise _err(path, "inputs", "expected an array of tables ([[inputs]])")
    for i, tb in enumerate(raw):
        fld = f"inputs[{i}]"
        tb = _table(path, fld, tb)
        _unknown_keys(path, fld, tb, ("file", "interpolation", "columns"))
        file = Path(_string(path, f"{fld}.file", tb.get("file")))
        if not file.is_absolute():
            file = path.parent / file
        interp = tb.get("interpolation", "linear")
        if interp not in INTERPOLATIONS:
            raise _err(path, f"{fld}.interpolation", f"unknown interpolation {interp!r} "
                       f"(known: {', '.join(INTERPOLATIONS)})")
        mapping = _table(path, f"{fld}.columns", tb.get("columns", {}))
        tables.append(_read_table(path, fld, file, interp, mapping, components, t0, t1))
    return Scenario(path, name, description, t0, t1, h, algorithm, (w0, w1), components,
                    conns, list(record), tables)


def _missing(path, fld):
    raise _err(path, fld, "missing")


def _read_table(path, fld, file: Path, interp, mapping: dict, components, t0, t1) -> InputTable:
    try:
        with open(file, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    except OSError as err:
        raise _err(path, f"{fld}.file", f"cannot read {file}: {err.strerror or err}") from None
    if not rows:
        raise _err(path, f"{fld}.file", f"{file} is empty")
    header = [h.strip() for h in rows[0]]
    if header[0] != "time":
        raise ScenarioError(f"{file}: the first column must be 'time', got {header[0]!r}")
    targets = []
    for col in header[1:]:
        target = mapping.get(col, col)
        targets.append(split_ref(file, f"column {col!r}", target, components))
    times: list[float] = []
    columns: list[list[float]] = [[] for _ in targets]
    for ln, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ScenarioError(f"{file}: line {ln}: {len(row)} values, expected {len(header)}")
        try:
            vals = [float(x) for x in row]
        except ValueError:
            raise ScenarioError(f"{file}: line {ln}: not a number in {row!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ScenarioError(f"{file}: line {ln}: value not finite in {row!r}")
        if times and vals[0] <= times[-1]:
            raise ScenarioError(f"{file}: line {ln}: time {vals[0]} does not increase")
        times.append(vals[0])
        for j, v in enumerate(vals[1:]):
            columns[j].append(v)
    if not times:
        raise ScenarioError(f"{file}: no data rows")
    if times[0] > t0 + 1e-12 or times[-1] < t1 - 1e-12:
        raise ScenarioError(f"{file}: covers [{times[0]}, {times[-1]}] s, the scenario needs "
                            f"[{t0}, {t1}] s")
    return InputTable(file, interp, targets, times, columns)


# --- values and overrides ----------------------------------------------------------------

def parse_value(text: str):
    """A command-line value: true/false, an integer, a float (nan, inf too) or a string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def apply_overrides(sc: Scenario, controller: str | None = None, preset: str | None = None,
                    sets: list[str] | None = None) -> Scenario:
    """--controller, --preset and --set applied to a copy of the scenario."""
    comps = {k: replace(c, start=dict(c.start)) for k, c in sc.components.items()}
    overridden = dict(sc.overridden)
    if controller is not None:
        if controller not in CONTROLLERS:
            raise ScenarioError(f"--controller: unknown controller {controller!r} "
                                f"(known: {', '.join(CONTROLLERS)})")
        if CONTROLLER not in comps:
            raise ScenarioError(f"--controller: {sc.path} has no instance '{CONTROLLER}'")
        comps[CONTROLLER].fmu = controller
    if preset is not None:
        if preset not in PRESETS:
            raise ScenarioError(f"--preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
        if CONTROLLER not in comps:
            raise ScenarioError(f"--preset: {sc.path} has no instance '{CONTROLLER}'")
        comps[CONTROLLER].start["preset"] = preset
        overridden[(CONTROLLER, "preset")] = f"--preset {preset}"
    for s in sets or []:
        if "=" not in s:
            raise ScenarioError(f"--set {s!r}: expected INSTANCE.VARIABLE=VALUE")
        key, value = s.split("=", 1)
        inst, var = split_ref(Path("--set"), "", key.strip(), comps) if "." in key else (None, None)
        if inst is None:
            raise ScenarioError(f"--set {s!r}: expected INSTANCE.VARIABLE=VALUE")
        comps[inst].start[var] = parse_value(value)
        overridden[(inst, var)] = f"--set {s}"
    return replace(sc, components=comps, overridden=overridden)


# --- binding to the models ---------------------------------------------------------------

def _a(word: str) -> str:
    return f"{'an' if word[:1] in 'aeiou' else 'a'} {word}"


def check_value(where: str, var, value):
    """The start value converted to the variable's type, or ScenarioError."""
    t = var.type
    if t == "Real":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{where}: {var.name} is a Real, got {value!r}")
        return float(value)
    if t == "Integer":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ScenarioError(f"{where}: {var.name} is an Integer, got {value!r}")
        return value
    if t == "Boolean":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: {var.name} is a Boolean (true/false), got {value!r}")
        return value
    if t == "String":
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: {var.name} is a String, got {value!r}")
        return value
    raise ScenarioError(f"{where}: {var.name} has type {t}, which the master does not handle")


@dataclass
class Bound:
    """A scenario checked against its models: what the master needs."""
    scenario: Scenario
    start_values: dict[str, dict[str, Any]]
    connections: list[tuple[VarRef, VarRef]]
    record: list[VarRef]
    sources: dict[VarRef, Any]                # input -> function of t


def bind(sc: Scenario, variables: dict[str, dict]) -> Bound:
    """Check the scenario against the variables of each instance's model (name -> Variable)."""
    p = sc.path

    def var(inst, name, fld):
        vs = variables[inst]
        if name not in vs:
            raise ScenarioError(f"{p}: {fld}: instance '{inst}' ({sc.components[inst].fmu}) "
                                f"has no variable '{name}'")
        return vs[name]

    start: dict[str, dict] = {}
    for inst, c in sc.components.items():
        start[inst] = {}
        for k, v in c.start.items():
            fld = f"components.{inst}.start.{k}"
            origin = sc.overridden.get((inst, k))
            where = origin if origin else f"{p}: {fld}"
            if k not in variables[inst]:
                raise ScenarioError(f"{where}: instance '{inst}' ({c.fmu}) has no variable '{k}'")
            x = variables[inst][k]
            if x.causality not in ("parameter", "input") or x.variability == "constant":
                raise ScenarioError(f"{where}: {inst}.{k} is not a parameter or input "
                                    f"(causality {x.causality}) and cannot be set")
            start[inst][k] = check_value(where, x, v)
    seen: dict[VarRef, VarRef] = {}
    for i, (s, d) in enumerate(sc.connections):
        fld = f"connections ({s[0]}.{s[1]} -> {d[0]}.{d[1]})"
        vs, vd = var(*s, fld), var(*d, fld)
        if vs.causality != "output":
            raise ScenarioError(f"{p}: {fld}: {s[0]}.{s[1]} is {_a(vs.causality)}, not an output")
        if vd.causality != "input":
            raise ScenarioError(f"{p}: {fld}: {d[0]}.{d[1]} is {_a(vd.causality)}, not an input")
        if vs.type != vd.type:
            raise ScenarioError(f"{p}: {fld}: incompatible types {vs.type} -> {vd.type}")
        if d in seen:
            raise ScenarioError(f"{p}: {fld}: {d[0]}.{d[1]} is already driven by "
                                f"{seen[d][0]}.{seen[d][1]}")
        seen[d] = s
    sources = {}
    for tb in sc.inputs:
        for j, d in enumerate(tb.targets):
            fld = f"{tb.file}: column {d[0]}.{d[1]}"
            x = variables[d[0]].get(d[1])
            if x is None:
                raise ScenarioError(f"{fld}: instance '{d[0]}' has no variable '{d[1]}'")
            if x.causality != "input" or x.type != "Real":
                raise ScenarioError(f"{fld}: a table drives Real inputs; {d[0]}.{d[1]} is "
                                    f"{_a(x.type)} {x.causality}")
            if d in seen or d in sources:
                raise ScenarioError(f"{fld}: {d[0]}.{d[1]} is already driven")
            sources[d] = tb.function(j)
    record: list[VarRef] = []
    for r in sc.record:
        inst, name = split_ref(p, "record.variables", r, sc.components)
        if name == "*":
            record += [(inst, v.name) for v in variables[inst].values() if v.causality == "output"]
            continue
        x = var(inst, name, "record.variables")
        if x.causality not in ("output", "input"):
            raise ScenarioError(f"{p}: record.variables: {r} is {_a(x.causality)}; record "
                                "outputs and inputs")
        record.append((inst, name))
    record = list(dict.fromkeys(record))
    return Bound(sc, start, list(sc.connections), record, sources)
