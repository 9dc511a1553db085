"""`cdvsim robustness`: issue 9's table of real-world conditions for the three controllers, on
Dask, with the noise-level curve, the mismatch distributions and an ablation of the paper's
blocks under noise.

Every number is a co-simulated run of a bundled scenario (the FMUs), measured by the TRUE
tracking error max |plant.x1 - x1d| over the window (metrics `errors.x1_true`), not by the
controller's z1, and by the RMS of the applied torque plant.tau_s over the window:

| row | scenario | what varies |
|---|---|---|
| ideal | caseN | nothing |
| noise (and RMS tau_s) | caseN_sensors | white noise of issue 9's row 2 (sigma 1 mm, 1 cm/s, 1 mrad, 10 mrad/s, 1 ms) |
| mismatch | caseN_sensors | every Table 1 plant parameter uniform +-20 % (controller nominal), `--samples` plants |
| hydraulic | caseN_hydraulic | the winch between controller and plant, drum speed not connected |
| hydraulic_coupled | caseN_hydraulic_coupled | drum speed connected, valve sized for the task |
| realistic | caseN_realistic | everything at once |

plus the noise curve (caseN_sensors with every sigma scaled by NOISE_LEVELS) and the ablation
(I-BTSMC behind the row-2 noise with one block of the paper off). All tasks go to one Dask
client (sweep.run_tasks); each row reaches DIR/robustness.partial.csv as it arrives, so an
interrupted study keeps its rows and `--resume` runs only the missing ones (the definition is
fingerprinted in DIR/robustness.json). At the end: DIR/robustness.csv (sorted),
DIR/table.json, DIR/robustness.md (the table, the curve, the distributions, the ablation,
each with the command) and the figures.
"""
from __future__ import annotations

import math
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UsageError
from .scenario import CONTROLLERS

#: issue 9, row 2: the measurement noise of the sensors scenarios
ROW2_SIGMA = {"sigma1": 1e-3, "sigma2": 1e-2, "sigma3": 1e-3, "sigma4": 1e-2, "sigma5": 1e-3,
              "sigma6": 1e-2}
#: Table 1 of the paper: the plant parameters of the mismatch row
TABLE1 = ("M", "dM", "Cd", "rho", "A", "K11", "K12", "K21", "K22", "K31", "K32", "R", "J1",
          "J2", "n")
NOISE_LEVELS = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
#: I-BTSMC behind the row-2 noise with one block off (levers of cdv_controller_core)
ABLATION = {
    "all blocks (default)": [],
    "without RRBFNN": ["controller.use_rbf=false"],
    "without adaptive robust term": ["controller.use_robust_term=false"],
    "without disturbance observers": ["controller.use_observer=false"],
    "without terminal reaching term": ["controller.use_terminal_term=false"],
    "without integral of the surface": ["controller.use_integral=false"],
    "without anti-windup": ["controller.anti_windup=false"],
    "without state estimator": ["controller.state_estimator=false"],
}
#: (row, case) -> bound on the true error (m) or, for "rms", on RMS tau_s (N.m); mismatch: on
#: the 95th percentile, and no sample may diverge
TARGETS = {("ideal", 1): 0.0005, ("ideal", 2): 0.01, ("noise", 1): 0.01, ("noise", 2): 0.02,
           ("rms", 1): 100.0, ("rms", 2): 100.0, ("mismatch", 1): 0.01, ("mismatch", 2): 0.02,
           ("hydraulic", 1): 0.01, ("hydraulic", 2): 0.03, ("hydraulic_coupled", 1): 0.01,
           ("hydraulic_coupled", 2): 0.03, ("realistic", 1): 0.02, ("realistic", 2): 0.04}
ROWS = ("ideal", "noise", "rms", "mismatch", "hydraulic", "hydraulic_coupled", "realistic")
#: a run diverged when it failed or its true error over the window exceeds this (m)
DIVERGED_M = 1.0
PARTIAL, DEFINITION = "robustness.partial.csv", "robustness.json"


@dataclass(frozen=True)
class Study:
    """One kind of run: a scenario with --set overrides, for some controllers; `vary`: sampled
    plant parameters (mismatch), else one run."""
    name: str
    scenario: str
    sets: tuple = ()
    vary: tuple = ()
    controllers: tuple = CONTROLLERS

    def key(self, case: int, controller: str) -> str:
        return f"{self.name}|{case}|{controller}"


def studies(controllers) -> list[Study]:
    c = tuple(controllers)
    out = [Study("ideal", "case{c}", controllers=c),
           Study("noise", "case{c}_sensors", controllers=c),
           Study("mismatch", "case{c}_sensors", vary=tuple(f"plant.{p}=pct(20)" for p in TABLE1),
                 controllers=c),
           Study("hydraulic", "case{c}_hydraulic", controllers=c),
           Study("hydraulic_coupled", "case{c}_hydraulic_coupled", controllers=c),
           Study("realistic", "case{c}_realistic", controllers=c)]
    for s in NOISE_LEVELS:
        sets = tuple(f"sensors.{k}={v * s!r}" for k, v in ROW2_SIGMA.items())
        out.append(Study(f"curve:{s:g}", "case{c}_sensors", sets, controllers=c))
    if "IBTSMC" in c:
        for name, sets in ABLATION.items():
            out.append(Study(f"ablation:{name}", "case{c}_sensors", tuple(sets),
                             controllers=("IBTSMC",)))
    return out


@dataclass
class Plan:
    studies: list
    samples: int
    seed: int
    stop_time: float | None
    preps: dict = field(default_factory=dict)   # task key -> Prepared
    variations: dict = field(default_factory=dict)   # study name -> [Variation]


def prepare(controllers, samples: int, seed: int, stop_time: float | None) -> Plan:
    """Every scenario of every study, checked on the client (bad input exits 2 here)."""
    from . import run_cmd
    from .sweep import merge_variations

    plan = Plan(studies(controllers), samples, seed, stop_time)
    for st in plan.studies:
        plan.variations[st.name] = merge_variations(st.vary, ()) if st.vary else []
        for case in (1, 2):
            for ctrl in st.controllers:
                prep = run_cmd.prepare(st.scenario.format(c=case), ctrl, None, list(st.sets))
                if stop_time:
                    prep = run_cmd.shorten(prep, stop_time)
                plan.preps[st.key(case, ctrl)] = prep
    return plan


def iter_tasks(plan: Plan, done=frozenset()):
    """(Task) of every study, case, controller and sample not in `done` ((sample, key))."""
    from .sweep import sample_values
    from .sweep_runner import Task

    for st in plan.studies:
        variations = plan.variations[st.name]
        n = plan.samples if variations else 1
        for case in (1, 2):
            keys = [st.key(case, c) for c in st.controllers]

            def nominal(inst, param, prep=plan.preps[keys[0]]):
                v = prep.start_value(inst, param)
                return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None
            for i in range(n):
                if all((i, k) in done for k in keys):
                    continue
                values = sample_values(variations, i, plan.seed, nominal) if variations else {}
                for k in keys:
                    if (i, k) not in done:
                        yield Task(i, k, values)


def total_tasks(plan: Plan) -> int:
    return sum((plan.samples if plan.variations[st.name] else 1) * 2 * len(st.controllers)
               for st in plan.studies)


def columns(plan: Plan) -> list[str]:
    from . import run_cmd
    from .cosim import RunResult
    from .sweep_runner import _flatten

    metric = set()
    for prep in plan.preps.values():
        empty = RunResult([f"{i}.{v}" for i, v in prep.bound.record], [], [], status="failed")
        metric |= set(_flatten(run_cmd.summary(prep, empty, "cosim")))
    varied = [v.column for vs in plan.variations.values() for v in vs]
    return ["sample", "controller", *dict.fromkeys(varied), "status", "error",
            *sorted(metric - {"status", "error"})]


def runner(plan: Plan, mode: str = "cosim"):
    """The workers' SampleRunner: the studies' FMUs through FMI (`cosim`, their files sent to
    the workers) or their slave classes in the worker (`monolithic`: the same numbers bit for
    bit, without FMI)."""
    import uuid

    from . import run_cmd
    from .sweep_runner import SampleRunner
    blobs = {}
    if mode == "monolithic":   # (every component one of the project's FMUs, or exit 2)
        for prep in plan.preps.values():
            run_cmd.check_monolithic(prep)
    else:
        for prep in plan.preps.values():
            for p in prep.fmus.values():
                blobs[Path(p).name] = Path(p).read_bytes()
    return SampleRunner(uuid.uuid4().hex, mode, plan.preps, blobs, keep_instances=False)


def definition_fields(plan: Plan, controllers, mode: str = "cosim") -> dict:
    """What a resumed study must share with the one it continues (the mode only when it is
    not the default, so that a study begun before the option resumes as it was)."""
    from .resumable import content_hash
    from .sweep_runner import scenario_content

    fields = {"controllers": list(controllers), "samples": plan.samples, "seed": plan.seed,
              "stop_time": plan.stop_time,
              "studies": [[s.name, s.scenario, list(s.sets), list(s.vary), list(s.controllers)]
                          for s in plan.studies],
              "scenarios": {k: content_hash(scenario_content(p.scenario))
                            for k, p in sorted(plan.preps.items())}}
    if mode != "cosim":
        fields["mode"] = mode
    return fields


# --- the table ---------------------------------------------------------------------------

def _num(text: str) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def aggregate(cols: list[str], rows: list[list[str]]) -> dict:
    """{key: [row dicts]} -> per (study, case, controller): error (m), rms (N.m), status; and
    for the mismatch study the 95th percentile, the maximum and the diverged count."""
    import numpy as np

    from . import metrics

    by: dict = {}
    for r in rows:
        d = dict(zip(cols, r))
        by.setdefault(d["controller"], []).append(d)
    out = {}
    for key, ds in by.items():
        study, case, ctrl = key.split("|")
        errs, rms, diverged = [], [], 0
        for d in ds:
            e = _num(d.get("x1_true_max_abs"))
            ok = d["status"] == "ok" and e is not None and e <= DIVERGED_M
            diverged += not ok
            errs.append(e if (d["status"] == "ok" and e is not None) else math.inf)
            rms.append(_num(d.get("tau_s_rms")))
        e_arr = np.asarray(errs, dtype=float)
        finite_rms = [v for v in rms if v is not None]
        out[(study, int(case), ctrl)] = {
            "n": len(ds), "diverged": diverged,
            "error_m": float(e_arr[0]) if len(ds) == 1 else None,
            "p95_m": metrics.percentile95(e_arr) if len(ds) > 1 else None,
            "max_m": float(np.max(e_arr)), "median_m": float(np.median(e_arr)),
            "errors_m": [float(v) for v in e_arr],
            "rms_Nm": finite_rms[0] if len(ds) == 1 and finite_rms else
            (float(np.median(finite_rms)) if finite_rms else None),
            "status": ds[0]["status"] if len(ds) == 1 else None,
            "error": ds[0].get("error", "") if len(ds) == 1 else "",
        }
    return out


#: (deviation m, gain m per rad/s) of the wheel damping tried for the plants whose wheel
#: escapes under perfect tracking (analyze.wheel_zero_dynamics' deviation, damping): the
#: mismatch row's bound of Case 2 (2 cm) at four gains, then 5 and 20 cm
WHEEL_DAMPING = ((0.02, 0.073), (0.02, 0.2), (0.02, 1.0), (0.02, 10.0), (0.05, 0.2),
                 (0.2, 10.0))


def wheel_check(cols: list[str], rows: list[list[str]], case: int = 2,
                t_end: float = 20.0) -> dict:
    """Per controller, the mismatch samples of Case `case` against the guide wheel's zero
    dynamics of their plant (analyze.wheel_zero_dynamics: the vehicle on the reference
    exactly, the wheel free): {ctrl: {"diverged": n, "diverged_escape": of those, how many
    wheels escape under perfect tracking too, "kept": n not diverged, "kept_escape": ...}} and
    "escapes": the number of plants whose wheel escapes at all. The zero dynamics depend on the
    plant only, so a divergence whose plant escapes there is not the controller's doing.
    "damped": [(deviation, gain, of the escaping plants how many still escape with the vehicle
    allowed that far off the reference to damp the wheel at that gain)] (WHEEL_DAMPING)."""
    from ..fmus.plant import cdv_plant_model as pm
    from .analyze import wheel_zero_dynamics

    names = [c for c in cols if c.startswith("plant.")]
    esc: dict = {}
    params: dict = {}
    out: dict = {}
    for r in rows:
        d = dict(zip(cols, r))
        study, k, ctrl = d["controller"].split("|")
        if study != "mismatch" or int(k) != case:
            continue
        i = int(d["sample"])
        if i not in esc:
            vals = {n.split(".", 1)[1]: float(d[n]) for n in names if _num(d.get(n)) is not None}
            params[i] = pm.PlantParams(**vals)
            esc[i] = wheel_zero_dynamics(params[i], case, t_end, rtol=1e-7)["escape_t"]
        e = _num(d.get("x1_true_max_abs"))
        div = not (d["status"] == "ok" and e is not None and e <= DIVERGED_M)
        o = out.setdefault(ctrl, {"diverged": 0, "diverged_escape": 0, "kept": 0, "kept_escape": 0})
        o["diverged" if div else "kept"] += 1
        if esc[i] is not None:
            o["diverged_escape" if div else "kept_escape"] += 1
    escaping = [i for i, v in esc.items() if v is not None]
    damped = [(dev, g, sum(wheel_zero_dynamics(params[i], case, t_end, rtol=1e-7, deviation=dev,
                                               damping=g)["escape_t"] is not None
                           for i in escaping))
              for dev, g in WHEEL_DAMPING]
    return {"controllers": out, "escapes": len(escaping), "plants": len(esc),
            "damped": damped}


def cell(agg: dict, row: str, case: int, ctrl: str) -> tuple[float | None, str]:
    """(value, text) of one table cell: error in cm, RMS in N.m, mismatch p95 in cm."""
    study = "noise" if row == "rms" else row
    a = agg.get((study, case, ctrl))
    if a is None:
        return None, "not run"
    if row == "rms":
        v = a["rms_Nm"]
        return v, ("n/a" if v is None else f"{v:.0f} N.m")
    if row == "mismatch":
        v = a["p95_m"]
        text = "diverged" if v is None or not math.isfinite(v) else f"p95 {100 * v:.3g} cm"
        return v, f"{text}, {a['diverged']}/{a['n']} diverged"
    v = a["error_m"]
    if a["status"] != "ok" or v is None or not math.isfinite(v):
        return None, "failed"
    return v, (f"{100 * v:.3g} cm" + (" (diverged)" if v > DIVERGED_M else ""))


def met(agg: dict, row: str, case: int, ctrl: str) -> bool | None:
    v, _ = cell(agg, row, case, ctrl)
    target = TARGETS[(row, case)]
    if (("noise" if row == "rms" else row), case, ctrl) not in agg:
        return None
    if row == "mismatch":
        a = agg[("mismatch", case, ctrl)]
        return v is not None and math.isfinite(v) and v <= target and a["diverged"] == 0
    return v is not None and v <= target


def table_markdown(agg: dict, controllers) -> str:
    head = "| condition | target Case 1 | target Case 2 | " + " | ".join(
        f"{c} Case {k}" for c in controllers for k in (1, 2)) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(controllers))]
    names = {"ideal": "ideal sensors, ideal actuator", "noise": "white noise (row 2)",
             "rms": "RMS tau_s under that noise", "mismatch": "Table 1 +-20 % with the noise",
             "hydraulic": "HydraulicWinch, drum speed not connected",
             "hydraulic_coupled": "HydraulicWinch, drum speed connected, valve sized",
             "realistic": "realistic (everything at once)"}
    for row in ROWS:
        tg = []
        for k in (1, 2):
            t = TARGETS[(row, k)]
            tg.append(f"<= {t:g} N.m" if row == "rms" else
                      (f"p95 <= {100 * t:g} cm" if row == "mismatch" else f"<= {100 * t:g} cm"))
        cells = []
        for c in controllers:
            for k in (1, 2):
                _, text = cell(agg, row, k, c)
                ok = met(agg, row, k, c)
                mark = "" if ok is None or c != "IBTSMC" else (" (met)" if ok else " (NOT met)")
                cells.append(text + mark)
        lines.append(f"| {names[row]} | {tg[0]} | {tg[1]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- figures -------------------------------------------------------------------------------

def plot(out: Path, agg: dict, controllers) -> list[Path]:
    from . import plots
    plt = plots.pyplot()
    import numpy as np

    paths = []
    sig0 = ROW2_SIGMA["sigma1"]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for j, case in enumerate((1, 2)):
        for c in controllers:
            xs, es, rs = [], [], []
            for s in NOISE_LEVELS:
                a = agg.get((f"curve:{s:g}", case, c))
                if a is None:
                    continue
                xs.append(s * sig0 * 1e3)
                es.append(100 * a["error_m"] if a["status"] == "ok" and a["error_m"] is not None
                          and math.isfinite(a["error_m"]) else np.nan)
                rs.append(a["rms_Nm"] if a["rms_Nm"] is not None else np.nan)
            axes[0, j].loglog(xs, es, "o-", label=c)
            axes[1, j].loglog(xs, rs, "o-", label=c)
        axes[0, j].axhline(100 * TARGETS[("noise", case)], color="k", ls="--", lw=0.8)
        axes[1, j].axhline(TARGETS[("rms", case)], color="k", ls="--", lw=0.8)
        axes[0, j].set_title(f"Case {case}")
        axes[1, j].set_xlabel("sigma of x1 (mm); the other channels in proportion")
    axes[0, 0].set_ylabel("max |x1 - x1d| over the window (cm)")
    axes[1, 0].set_ylabel("RMS tau_s over the window (N.m)")
    for ax in axes.flat:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("True tracking error and applied torque against the measurement noise")
    fig.tight_layout()
    p = out / "robustness_noise_curve.png"
    plots.save(fig, p)
    paths.append(p)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for j, case in enumerate((1, 2)):
        data, labels = [], []
        for c in controllers:
            a = agg.get(("mismatch", case, c))
            if a is None:
                continue
            v = np.asarray(a["errors_m"]) * 100
            data.append(np.where(np.isfinite(v), np.minimum(v, 100 * DIVERGED_M), 100 * DIVERGED_M))
            labels.append(f"{c}\n({a['diverged']} diverged)")
        if data:
            axes[j].boxplot(data, whis=(5, 95))
            axes[j].set_xticks(range(1, len(labels) + 1), labels)
            axes[j].set_yscale("log")
        axes[j].axhline(100 * TARGETS[("mismatch", case)], color="k", ls="--", lw=0.8)
        axes[j].set_title(f"Case {case}: Table 1 +-20 %, with noise")
        axes[j].set_ylabel("max |x1 - x1d| (cm; diverged at 100)")
    fig.tight_layout()
    p = out / "robustness_mismatch.png"
    plots.save(fig, p)
    paths.append(p)
    return paths


def report(out: Path, agg: dict, controllers, plan: Plan, timing: dict, argv,
           wheel: dict | None = None) -> str:
    cmd = shlex.join(["cdvsim", *argv])
    lines = ["# Robustness: the controllers in real-world conditions (issue 9)", "",
             f"Generated by `{cmd}` ({timing.get('tasks_run', 0)} runs in "
             f"{timing.get('run_s', 0.0):.0f} s on {timing.get('workers', 0)} worker(s); "
             f"machine: {timing.get('machine', '')}). Every number is a co-simulated run of a "
             "bundled scenario; the error is the TRUE tracking error max |plant.x1 - x1d| over "
             f"the window, the torque the RMS of plant.tau_s over the window. Mismatch: "
             f"{plan.samples} plants per case (every Table 1 parameter uniform +-20 %, seed "
             f"{plan.seed}), the 95th percentile; a run diverged when it failed or its error "
             f"exceeds {DIVERGED_M:g} m."
             + (f" Horizon shortened to {plan.stop_time:g} s (window: its second half)."
                if plan.stop_time else ""), "",
             "## The table (default preset of each controller)", "",
             table_markdown(agg, controllers), "",
             "Scenarios: `scenarios/caseN.toml` (ideal), `caseN_sensors.toml` (noise, mismatch, "
             "curve, ablation), `caseN_hydraulic.toml`, `caseN_hydraulic_coupled.toml`, "
             "`caseN_realistic.toml`. One run of any cell: `cdvsim run scenarios/<file> "
             "--controller K` (mismatch: `cdvsim sweep scenarios/caseN_sensors.toml "
             "--no-default-vary --vary plant.P=pct(20) ...`).", "",
             "## Noise level", "",
             "Every sigma of row 2 scaled by " + ", ".join(f"{s:g}" for s in NOISE_LEVELS)
             + " (`--set sensors.sigmaK=...`):", "",
             "![noise curve](robustness_noise_curve.png)", "",
             "| sigma scale | " + " | ".join(f"{c} Case {k}" for c in controllers for k in (1, 2))
             + " |", "|---|" + "---|" * (2 * len(controllers))]
    for s in NOISE_LEVELS:
        cells = []
        for c in controllers:
            for k in (1, 2):
                a = agg.get((f"curve:{s:g}", k, c))
                if a is None:
                    cells.append("not run")
                elif a["status"] != "ok" or a["error_m"] is None or not math.isfinite(a["error_m"]):
                    cells.append("failed")
                else:
                    cells.append(f"{100 * a['error_m']:.3g} cm, {a['rms_Nm']:.0f} N.m")
        lines.append(f"| {s:g} | " + " | ".join(cells) + " |")
    lines += ["", "## Mismatch", "", "![mismatch](robustness_mismatch.png)", ""]
    for k in (1, 2):
        for c in controllers:
            a = agg.get(("mismatch", k, c))
            if a:
                lines.append(f"- Case {k}, {c}: median {100 * a['median_m']:.3g} cm, p95 "
                             f"{100 * a['p95_m']:.3g} cm, max {100 * a['max_m']:.3g} cm, "
                             f"{a['diverged']} of {a['n']} diverged")
    if wheel and wheel.get("plants"):
        lines += ["", f"The guide wheel under perfect tracking (`analyze.wheel_zero_dynamics`: "
                  f"the vehicle exactly on the reference, the wheel free): in Case 2 the wheel "
                  f"of {wheel['escapes']} of the {wheel['plants']} plants escapes (|x4| > "
                  f"50 rad/s) with no controller error at all."]
        for c, o in wheel["controllers"].items():
            lines.append(f"- {c}: of {o['diverged']} diverged runs, {o['diverged_escape']} "
                         f"are plants whose wheel escapes under perfect tracking; of "
                         f"{o['kept']} bounded runs, {o['kept_escape']}")
        if wheel.get("damped") and wheel["escapes"]:
            still = "; ".join(f"{100 * dev:g} cm, c = {g:g}: {n}" for dev, g, n in wheel["damped"])
            lines += ["", f"The same {wheel['escapes']} plants with the vehicle allowed a "
                      f"deviation D off the reference to damp the wheel "
                      f"(`analyze.wheel_zero_dynamics(..., deviation=D, damping=c)`: x1 = x1r + "
                      f"clip(-c (x4 - x1r'/R), +-D), c in m per rad/s, quasi-static), how many "
                      f"wheels still escape: {still} (the row's bound is "
                      f"{100 * TARGETS[('mismatch', 2)]:g} cm)."]
    lines += ["", "## Ablation of the paper's blocks under the row-2 noise (I-BTSMC)", "",
              "| variant | Case 1 | Case 2 |", "|---|---|---|"]
    for name in ABLATION:
        cells = []
        for k in (1, 2):
            a = agg.get((f"ablation:{name}", k, "IBTSMC"))
            if a is None:
                cells.append("not run")
            elif a["status"] != "ok" or a["error_m"] is None or not math.isfinite(a["error_m"]):
                cells.append("failed: " + (a["error"] or "")[:60])
            else:
                cells.append(f"{100 * a['error_m']:.3g} cm, {a['rms_Nm']:.0f} N.m")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "(`--set controller.use_rbf=false` etc. on `caseN_sensors.toml`: the levers "
              "of fmus/controller/README.md.)", ""]
    text = "\n".join(lines)
    (out / "robustness.md").write_text(text)
    return text


# --- the command -------------------------------------------------------------------------

def _cmd_robustness(args) -> int:
    from .sweep import ResumableJob, _security, write_json_atomic

    if args.samples < 1:
        raise UsageError(f"--samples {args.samples}: must be >= 1")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    if args.stop_time is not None and not args.stop_time > 0:
        raise UsageError(f"--stop-time {args.stop_time}: must be > 0")
    security = _security(args)
    controllers = list(dict.fromkeys(args.controller or CONTROLLERS))
    plan = prepare(controllers, args.samples, args.seed, args.stop_time)
    out = Path(args.out)
    cols = columns(plan)
    argv = ["robustness", *sys.argv[2:]] if sys.argv[1:2] == ["robustness"] else ["robustness"]
    hint = "resume with: " + shlex.join(["cdvsim", *argv] + ([] if "--resume" in argv
                                                             else ["--resume"]))
    order = {k: j for j, k in enumerate(plan.preps)}
    run_one = runner(plan, args.mode)
    job = ResumableJob("robustness", out, PARTIAL, "robustness.csv", DEFINITION,
                       {**definition_fields(plan, controllers, args.mode), "columns": cols}, cols)
    status, rows, timing = job.run(
        lambda done: iter_tasks(plan, done), run_one, total_tasks(plan),
        lambda rows: sorted({(r[1], int(r[0])): r for r in rows}.values(),
                            key=lambda r: (order.get(r[1], len(order)), int(r[0]))),
        resume=args.resume, workers=args.workers, scheduler=args.scheduler,
        security=security, hint=hint)
    if status is not None:
        return status
    agg = aggregate(cols, rows)
    wheel = wheel_check(cols, rows, t_end=plan.stop_time or 20.0) if plan.samples > 1 else None
    write_json_atomic(out / "table.json", {
        "wheel_zero_dynamics_case2": wheel,
        "targets": {f"{r}/case{k}": v for (r, k), v in TARGETS.items()},
        "cells": {f"{r}/case{k}/{c}": {"text": cell(agg, r, k, c)[1], "value": cell(agg, r, k, c)[0],
                                       "met": met(agg, r, k, c)}
                  for r in ROWS for k in (1, 2) for c in controllers},
        "runs": {f"{s}/case{k}/{c}": v for (s, k, c), v in sorted(agg.items())}})
    if not args.no_plots:
        plot(out, agg, controllers)
    text = report(out, agg, controllers, plan, timing, argv, wheel)
    print(text.split("## Noise level")[0].rstrip())
    return 0


def register(sub) -> None:
    p = sub.add_parser("robustness", help="issue 9's table of real-world conditions, noise "
                       "curve, mismatch distributions and ablation, on Dask",
                       description=__doc__.splitlines()[0])
    p.add_argument("--controller", action="append", choices=CONTROLLERS,
                   help="controller(s) (default: all three)")
    p.add_argument("--samples", type=int, default=100,
                   help="plants of the mismatch row per case (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the mismatch plants")
    p.add_argument("--stop-time", type=float, default=None, metavar="S",
                   help="shorten every scenario to S seconds (window: the second half)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes "
                   "(default: the cores)")
    g.add_argument("--scheduler", help="an existing Dask scheduler, tcp:// or tls://")
    p.add_argument("--tls-ca-file", metavar="PEM")
    p.add_argument("--tls-cert", metavar="PEM")
    p.add_argument("--tls-key", metavar="PEM")
    p.add_argument("--mode", choices=("cosim", "monolithic"), default="cosim",
                   help="cosim: the FMUs through FMI (default); monolithic: their slave classes "
                   "in the workers, the same numbers without FMI, in less time (9-25 %% in the "
                   "README's sweeps)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted study in --out")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_robustness)
