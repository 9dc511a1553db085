"""`cdvsim export`: a scenario as a self-contained folder for other FMI tools.

`DIR/OspSystemStructure.xml` (libcosim / Open Simulation Platform), `DIR/SystemStructure.ssd`
(SSP 1.0 system description) and `DIR/fmus/*.fmu`. Both descriptions hold the scenario's
components with their start values, its connections and its step size; the FMU sources are
relative paths (`fmus/NAME.fmu`), so the folder can be moved. CSV input tables have no
equivalent in these formats and are refused.

The files under `scenarios/libcosim/` are this exporter's output for the paper's cases
(a test keeps them identical).

`--ssp FILE`: the same system as an SSP 1.0 package (a zip: `SystemStructure.ssd` at the root,
the FMUs in `resources/`, the components' sources `resources/NAME.fmu`).

`--cross-check DIR`: each FMU of the scenario in the layout of the FMI Cross-Check rules
(modelica/fmi-cross-check, FMI-CROSS-CHECK-RULES.md 9.1.4-9.1.5):
`DIR/fmus/2.0/cs/linux64/cdvsim/<version>/<Model>/` with `<Model>.fmu`, `<Model>_in.csv` (every
input of that FMU as the scenario's master set it at each communication point t_k = t0 + k h,
held over [t_k, t_k + h]), `<Model>_ref.csv` (time and at most 10 outputs), `<Model>_ref.opt`
(StartTime, StopTime, StepSize, RelTol, AbsTol, SolverType, OutputIntervalLength), `ReadMe.txt`
and `LICENSE.txt`. The reference is sampled as a standalone importer samples a co-simulation
FMU (fmpy, fmuCheck): the inputs of t_k are set, the FMU steps to t_k+1, the outputs are read
before the inputs of t_k+1 are set. It is produced by running the FMU alone on `_in.csv` with
that protocol, and checked against the scenario's run: every output without direct
feedthrough (ModelStructure) must equal the run's at every t_k (to 1e-12 relative), every
output at t0. An output with direct feedthrough therefore shows the value of the previous
communication point (the controllers hold u between sampling instants). The scenario's start
values are listed in ReadMe.txt (and `<Model>_start.csv`): the cross-check files have no place
for parameters, so an importer must set them.
"""
from __future__ import annotations

import csv
import io
import shutil
from pathlib import Path
from xml.dom import minidom
from xml.etree.ElementTree import Element, SubElement, tostring

from .errors import UsageError

OSP_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _pretty(root: Element) -> str:
    return minidom.parseString(tostring(root, "unicode")).toprettyxml(indent="  ")


def _components(prep):
    """(instance, fmu file name, [(variable, type, value)]) in scenario order."""
    out = []
    for inst, path in prep.fmus.items():
        starts = []
        for name, value in prep.bound.start_values.get(inst, {}).items():
            starts.append((name, prep.variables[inst][name].type, value))
        out.append((inst, Path(path).name, starts))
    return out


def osp_xml(prep, fmu_dir: str = "fmus") -> str:
    sc = prep.scenario
    root = Element("OspSystemStructure", {"xmlns": OSP_NS, "version": "0.1"})
    SubElement(root, "StartTime").text = _value(float(sc.start_time))
    SubElement(root, "BaseStepSize").text = _value(float(sc.step_size))
    SubElement(root, "Algorithm").text = "fixedStep"
    sims = SubElement(root, "Simulators")
    for inst, fmu, starts in _components(prep):
        sim = SubElement(sims, "Simulator", {"name": inst, "source": f"{fmu_dir}/{fmu}"})
        if starts:
            ivs = SubElement(sim, "InitialValues")
            for name, typ, value in starts:
                iv = SubElement(ivs, "InitialValue", {"variable": name})
                SubElement(iv, typ, {"value": _value(value)})
    conns = SubElement(root, "Connections")
    for (si, sv), (di, dv) in prep.bound.connections:
        vc = SubElement(conns, "VariableConnection")
        SubElement(vc, "Variable", {"simulator": si, "name": sv})
        SubElement(vc, "Variable", {"simulator": di, "name": dv})
    return _pretty(root)


def ssd_xml(prep, fmu_dir: str = "fmus") -> str:
    sc = prep.scenario
    root = Element("ssd:SystemStructureDescription", {
        "xmlns:ssd": SSD_NS, "xmlns:ssc": SSC_NS, "xmlns:ssv": SSV_NS,
        "version": "1.0", "name": sc.name})
    system = SubElement(root, "ssd:System", {"name": sc.name})
    elements = SubElement(system, "ssd:Elements")
    used: dict[str, set[str]] = {}
    for (si, sv), (di, dv) in prep.bound.connections:
        used.setdefault(si, set()).add(sv)
        used.setdefault(di, set()).add(dv)
    for inst, fmu, starts in _components(prep):
        comp = SubElement(elements, "ssd:Component", {
            "name": inst, "source": f"{fmu_dir}/{fmu}", "type": "application/x-fmu-sharedlibrary"})
        names = sorted(used.get(inst, ()), key=lambda n: prep.variables[inst][n].vr)
        if names:
            cons = SubElement(comp, "ssd:Connectors")
            for n in names:
                var = prep.variables[inst][n]
                c = SubElement(cons, "ssd:Connector", {"name": n, "kind": var.causality})
                SubElement(c, f"ssc:{var.type}")
        if starts:
            pb = SubElement(SubElement(comp, "ssd:ParameterBindings"), "ssd:ParameterBinding")
            ps = SubElement(SubElement(pb, "ssd:ParameterValues"), "ssv:ParameterSet",
                            {"version": "1.0", "name": f"{inst}_start"})
            params = SubElement(ps, "ssv:Parameters")
            for name, typ, value in starts:
                p = SubElement(params, "ssv:Parameter", {"name": name})
                SubElement(p, f"ssv:{typ}", {"value": _value(value)})
    conns = SubElement(system, "ssd:Connections")
    for (si, sv), (di, dv) in prep.bound.connections:
        SubElement(conns, "ssd:Connection", {"startElement": si, "startConnector": sv,
                                              "endElement": di, "endConnector": dv})
    SubElement(root, "ssd:DefaultExperiment", {"startTime": _value(float(sc.start_time)),
                                               "stopTime": _value(float(sc.stop_time))})
    return _pretty(root)


def ssp_archive(prep, path: Path) -> Path:
    """The scenario as an SSP 1.0 package: SystemStructure.ssd at the root, the FMUs in
    resources/ (fixed timestamps, sorted entries: the same FMUs give the same bytes)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    entries = {"SystemStructure.ssd": ssd_xml(prep, fmu_dir="resources").encode()}
    for fmu in dict.fromkeys(prep.fmus.values()):
        entries[f"resources/{Path(fmu).name}"] = Path(fmu).read_bytes()
    from .build import write_zip
    write_zip(path, entries)
    return path


#: relative and absolute tolerance stated in <Model>_ref.opt (the replay is exact)
REL_TOL, ABS_TOL = 1e-9, 1e-12
#: at most this many outputs in a reference (FMI-CROSS-CHECK-RULES.md 9.1.4)
MAX_REF_OUTPUTS = 10

LICENSE_TEXT = """MIT License

Copyright (c) cdvsim contributors

Permission is hereby granted, free of charge, to any person obtaining a copy of this software
and associated documentation files (the "Software"), to deal in the Software without
restriction, including without limitation the rights to use, copy, modify, merge, publish,
distribute, sublicense, and/or sell copies of the Software, and to permit persons to whom the
Software is furnished to do so, subject to the following conditions:

The above copyright notice and this permission notice shall be included in all copies or
substantial portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING
BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND
NONINFRINGEMENT. IN NO EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM,
DAMAGES OR OTHER LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE SOFTWARE.
"""


def _csv(header: list[str], rows) -> str:
    """CSV by the cross-check rules: quoted names, unquoted C float literals, no trailing ','."""
    buf = io.StringIO()
    buf.write(",".join(f'"{h}"' for h in header) + "\n")
    for row in rows:
        buf.write(",".join(repr(float(v)) for v in row) + "\n")
    return buf.getvalue()


def _replay(fmu: Path, md, starts: dict, inputs: list[str], in_rows, times, outputs: list[str]):
    """The FMU alone, the standalone importer's protocol: start values, the inputs of t0 set
    in initialization mode, outputs read at t0; then per step: inputs of t_k set, doStep, the
    outputs read at t_k+1. Rows of output values, one per time."""
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave

    vr = {v.name: v for v in md.modelVariables}
    unzip = extract(str(fmu))
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="cross_check")
    try:
        s.instantiate()
        s.setupExperiment(startTime=times[0])
        for name, value in starts.items():
            v = vr[name]
            setter = {"Real": s.setReal, "Integer": s.setInteger, "Boolean": s.setBoolean,
                      "String": s.setString}[v.type]
            setter([v.valueReference], [value])
        s.enterInitializationMode()
        in_vrs = [vr[n].valueReference for n in inputs]
        out_vrs = [vr[n].valueReference for n in outputs]
        if in_vrs:
            s.setReal(in_vrs, list(in_rows[0]))
        s.exitInitializationMode()
        rows = [tuple(s.getReal(out_vrs))]
        for k in range(len(times) - 1):
            if in_vrs:
                s.setReal(in_vrs, list(in_rows[k]))
            s.doStep(times[k], times[k + 1] - times[k])
            rows.append(tuple(s.getReal(out_vrs)))
        s.terminate()
    finally:
        s.freeInstance()
        shutil.rmtree(unzip, ignore_errors=True)
    return rows


def cross_check(prep, out: Path, stop_time: float | None = None) -> list[Path]:
    """The cross-check folders of every FMU of a prepared scenario (see the module docstring)."""
    from fmpy import read_model_description

    from .build import _project_version
    from .run_cmd import execute, shorten

    if stop_time is not None:
        shorten(prep, stop_time)
    sc = prep.scenario
    models = {}
    for inst, path in prep.fmus.items():
        model = Path(path).stem
        if model in models:
            raise UsageError(f"{sc.path}: --cross-check: instances {models[model]} and {inst} "
                             f"are both {model}: the cross-check layout holds one per model")
        models[model] = inst
    record = []
    for inst in prep.fmus:
        record += [(inst, n) for n, v in prep.variables[inst].items()
                   if v.causality in ("input", "output") and v.type == "Real"]
    prep.bound.record = record
    result = execute(prep)
    if result.status != "ok":
        raise RuntimeError(f"the scenario's run failed: {result.error}")
    col = {c: i for i, c in enumerate(result.columns)}
    times = list(result.times)
    written = []
    root = Path(out) / "fmus" / "2.0" / "cs" / "linux64" / "cdvsim" / _project_version()
    for model, inst in models.items():
        fmu = Path(prep.fmus[inst])
        md = read_model_description(str(fmu))
        variables = prep.variables[inst]
        inputs = [n for n, v in variables.items() if v.causality == "input" and v.type == "Real"]
        connected = {d[1] for _, d in prep.bound.connections if d[0] == inst}
        connected |= {s[1] for s, _ in prep.bound.connections if s[0] == inst}
        outs = [n for n, v in variables.items() if v.causality == "output" and v.type == "Real"]
        outputs = ([n for n in outs if n in connected] + [n for n in outs if n not in connected])
        outputs = outputs[:MAX_REF_OUTPUTS]
        in_rows = [tuple(r[col[f"{inst}.{n}"]] for n in inputs) for r in result.rows]
        starts = dict(prep.bound.start_values.get(inst, {}))
        ref_rows = _replay(fmu, md, starts, inputs, in_rows, times, outputs)
        # the replay against the scenario's run
        for j, n in enumerate(outputs):
            run = [r[col[f"{inst}.{n}"]] for r in result.rows]
            feedthrough = variables[n].depends_on is None or bool(variables[n].depends_on)
            # rounding relative to the output's range over the run (a pressure that passes
            # 2e3 Pa on its way to 1e7 Pa carries the rounding of 1e7), not to its value now
            scale = max([1.0] + [abs(v) for v in run])
            for k in (range(1) if feedthrough else range(len(times))):
                a, b = ref_rows[k][j], run[k]
                if abs(a - b) > 1e-12 * scale:
                    raise RuntimeError(f"{model}: alone on its inputs, {n} at t = {times[k]:.9g} s "
                                       f"is {a!r}, in the scenario's run {b!r}")
        d = root / model
        d.mkdir(parents=True, exist_ok=True)
        files = {
            f"{model}_in.csv": _csv(["time"] + inputs, ([t, *r] for t, r in zip(times, in_rows))),
            f"{model}_ref.csv": _csv(["time"] + outputs, ([t, *r] for t, r in zip(times, ref_rows))),
            f"{model}_ref.opt": (f"StartTime, {float(times[0])!r}\nStopTime, {float(times[-1])!r}\n"
                                 f"StepSize, {float(sc.step_size)!r}\nRelTol, {REL_TOL!r}\n"
                                 f"AbsTol, {ABS_TOL!r}\nSolverType, FixedStep\n"
                                 f"OutputIntervalLength, {float(sc.step_size)!r}\n"),
            f"{model}_start.csv": _start_csv(starts),
            "ReadMe.txt": _readme(model, inst, sc, starts, inputs, outputs, variables),
            "LICENSE.txt": LICENSE_TEXT,
        }
        for name, text in files.items():
            (d / name).write_text(text)
            written.append(d / name)
        shutil.copyfile(fmu, d / f"{model}.fmu")
        written.append(d / f"{model}.fmu")
    return written


def _start_csv(starts: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "value"])
    for name, value in starts.items():
        w.writerow([name, _value(value)])
    return buf.getvalue()


def _readme(model, inst, sc, starts, inputs, outputs, variables) -> str:
    deps = [n for n in outputs if variables[n].depends_on is None or variables[n].depends_on]
    lines = [
        f"{model}: a cdvsim FMU (FMI 2.0 co-simulation, pythonfmu), instance '{inst}' of the "
        f"scenario {sc.name} ({sc.path.name}).",
        "",
        f"{model}_in.csv: every input as the scenario's master set it at each communication "
        f"point t_k = {sc.start_time!r} + k * {sc.step_size!r} s, held over the step (one row "
        "per communication point: interpolating between rows gives the held value at t_k).",
        f"{model}_ref.csv: the outputs as a standalone importer samples them: inputs of t_k set, "
        "doStep to t_k+1, outputs read before the inputs of t_k+1 are set (at t0: after "
        "initialization with the inputs of t0).",
        f"The outputs with direct feedthrough ({', '.join(deps) or 'none'}) therefore show the "
        "value of the previous communication point; the others equal the scenario's run.",
        f"Tolerance (_ref.opt): |y - y_ref| <= {ABS_TOL!r} + {REL_TOL!r} * |y_ref| (the "
        "replay is exact in fmpy).",
        "",
        f"Start values (also in {model}_start.csv; set them before initialization, the "
        "reference depends on them):",
        *(f"  {n} = {_value(v)}" for n, v in starts.items()),
        *(["  (none: the FMU's defaults)"] if not starts else []),
        "",
        "Needs a CPython 3.8+ with a shared libpython on the importing machine (standard library "
        "only). The Linux binary finds it itself (CDVSIM_LIBPYTHON=/path/to/libpython3.X.so or "
        "CDVSIM_PYTHON=/path/to/python3 override the search); no LD_PRELOAD is needed.",
        "Made by `cdvsim export SCENARIO --cross-check DIR`.",
    ]
    return "\n".join(lines) + "\n"


def export(prep, out: Path, copy_fmus: bool = True) -> list[Path]:
    """Write the OSP and SSP descriptions (and the FMUs) of a prepared scenario into `out`."""
    if prep.scenario.inputs:
        raise UsageError(f"{prep.scenario.path}: inputs: CSV input tables cannot be exported "
                         "to OSP/SSP descriptions")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("OspSystemStructure.xml", osp_xml(prep)), ("SystemStructure.ssd", ssd_xml(prep))):
        p = out / name
        tmp = out / f".{name}.part"
        tmp.write_text(text)
        tmp.replace(p)
        written.append(p)
    if copy_fmus:
        (out / "fmus").mkdir(exist_ok=True)
        for path in dict.fromkeys(prep.fmus.values()):
            dst = out / "fmus" / Path(path).name
            shutil.copyfile(path, dst)
            written.append(dst)
    return written


def _cmd_export(args) -> int:
    from .run_cmd import prepare
    if not (args.out or args.ssp or args.cross_check):
        raise UsageError("say where: --out DIR, --ssp FILE and/or --cross-check DIR")
    if args.stop_time is not None and args.stop_time <= 0:
        raise UsageError(f"--stop-time {args.stop_time} must be > 0")
    prep = prepare(args.scenario, args.controller, args.preset, args.set)
    if args.stop_time is not None:
        from .run_cmd import shorten
        shorten(prep, args.stop_time)
    written = []
    if args.out:
        written += export(prep, Path(args.out), copy_fmus=not args.no_fmus)
    if args.ssp:
        if prep.scenario.inputs:
            raise UsageError(f"{prep.scenario.path}: inputs: CSV input tables cannot be "
                             "exported to an SSP package")
        written.append(ssp_archive(prep, Path(args.ssp)))
    if args.cross_check:
        written += cross_check(prep, Path(args.cross_check))
    for p in written:
        print(p)
    return 0


def register(sub) -> None:
    from .scenario import CONTROLLERS, PRESETS
    p = sub.add_parser("export", help="a scenario as OspSystemStructure.xml + SystemStructure.ssd "
                       "+ FMUs, for libcosim and other SSP tools")
    p.add_argument("scenario", help="scenario file (TOML), or the name of a bundled one")
    p.add_argument("--out", help="destination folder of OspSystemStructure.xml, "
                   "SystemStructure.ssd and fmus/")
    p.add_argument("--ssp", metavar="FILE", help="also (or only) an SSP 1.0 package (.ssp)")
    p.add_argument("--cross-check", metavar="DIR", help="each FMU in the FMI cross-check "
                   "layout, with _in.csv, _ref.csv and _ref.opt from a run of the scenario")
    p.add_argument("--stop-time", type=float, metavar="T", help="a shorter horizon (s) for "
                   "the cross-check run and the descriptions")
    p.add_argument("--controller", choices=CONTROLLERS)
    p.add_argument("--preset", choices=PRESETS)
    p.add_argument("--set", action="append", default=[], metavar="INSTANCE.VAR=VALUE")
    p.add_argument("--no-fmus", action="store_true", help="write only the descriptions")
    p.set_defaults(func=_cmd_export)
