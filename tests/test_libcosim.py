"""The FMUs in libcosim (Open Simulation Platform), from the exported OspSystemStructure.xml and
SystemStructure.ssd of each case, against the project's own master.

libcosim's fixed-step algorithm steps every FMU, then transfers values: every connection carries
one communication step of delay (a Jacobi scheme). The project's master does the same with
`algorithm = "jacobi"`, and then the two agree to round-off; its default Gauss-Seidel order
closes the controller's direct feedthrough without that delay.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

libcosim = pytest.importorskip("libcosimpy")
from libcosimpy.CosimEnums import CosimVariableType  # noqa: E402
from libcosimpy.CosimExecution import CosimExecution  # noqa: E402
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level  # noqa: E402
from libcosimpy.CosimObserver import CosimObserver  # noqa: E402

from cdvsim.master import export, run_cmd  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
log_output_level(CosimLogLevel.ERROR)


def run_libcosim(description: Path, t_end: float, h: float, series: list[tuple[str, str]]):
    """Run an exported description in libcosim; the sampled values of `series` at t_k."""
    if description.suffix == ".ssd":
        ex = CosimExecution.from_ssp_file(ssp_path=str(description), step_size=round(h * 1e9))
    else:
        ex = CosimExecution.from_osp_config_file(osp_path=str(description))
    index = {s.name.decode(): s.index for s in ex.slave_infos()}
    n = round(t_end / h)
    obs = CosimObserver.create_time_series(buffer_size=n + 10)
    ex.add_observer(observer=obs)
    refs = {}
    for inst, var in series:
        vr = {v.name.decode(): v.reference for v in ex.slave_variables(index[inst])}[var]
        refs[(inst, var)] = vr
        obs.start_time_series(index[inst], vr, CosimVariableType.REAL)
    assert ex.simulate_until(target_time=round(t_end * 1e9))
    out = {}
    for key, vr in refs.items():
        _, steps, values = obs.time_series_real_samples(index[key[0]], vr, 0, n + 1)
        out[key] = np.array(values)
    return out


def run_master(scenario: str, controller: str, t_end: float, algorithm: str):
    prep = run_cmd.prepare(ROOT / "scenarios" / f"{scenario}.toml", controller)
    sc = dataclasses.replace(prep.bound.scenario, stop_time=t_end, algorithm=algorithm)
    prep.bound = dataclasses.replace(prep.bound, scenario=sc)
    # monolithic: the same slave classes and numbers as the FMUs (tests/test_run.py,
    # test_cosim_equals_monolithic) at less cost; libcosim runs the FMUs themselves
    res = run_cmd.execute(prep, "monolithic")
    assert res.status == "ok", res.error
    cols = res.columns
    rows = np.array(res.rows, dtype=float)
    return {tuple(c.split(".", 1)): rows[:, cols.index(c)] for c in cols}


@pytest.mark.parametrize("case", ["case1", "case2"])
def test_committed_descriptions_are_the_exporters_output(case):
    prep = run_cmd.prepare(ROOT / "scenarios" / f"{case}.toml")
    folder = ROOT / "scenarios" / "libcosim" / case
    assert (folder / "OspSystemStructure.xml").read_text() == export.osp_xml(prep)
    assert (folder / "SystemStructure.ssd").read_text() == export.ssd_xml(prep)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each case, exported with its FMUs, for each controller."""
    out = {}
    for case in ("case1", "case2"):
        for ctrl in ("IBTSMC", "ABTSMC", "IBC"):
            d = tmp_path_factory.mktemp(f"{case}_{ctrl}")
            export.export(run_cmd.prepare(ROOT / "scenarios" / f"{case}.toml", ctrl), d)
            out[(case, ctrl)] = d
    return out


SERIES = [("plant", "x1"), ("controller", "z1"), ("controller", "u")]


def _compare(exported, closed_loop, case, ctrl, t_end):
    d = exported[(case, ctrl)]
    lib = run_libcosim(d / "OspSystemStructure.xml", t_end, 1e-3, SERIES)
    jac = run_master(case, ctrl, t_end, "jacobi")
    # the master's default order: the session's tuned run (conftest.closed_loop), equal bit
    # for bit to run_master(case, ctrl, t_end, "gauss-seidel") (the scenario file's plant and
    # controller; test_gauss_seidel_reference_is_the_scenario_run)
    r = closed_loop(ctrl, int(case[-1]), t_end)
    gs = {("plant", "x1"): r["x"][:, 0], ("controller", "z1"): r["z1"], ("controller", "u"): r["u"]}
    return lib, jac, gs


#: measured (see the module docstring): libcosim = our Jacobi to 2e-10 m in x1; against the
#: Gauss-Seidel run (no delay) the one-step delay of u moves x1 by at most 5.6e-4 m (Case 2,
#: I-BTSMC, at the 15 s switch) and max |z1| over the window by at most 2.9e-4 m
CASES = [(c, k) for c in ("case1", "case2") for k in ("IBTSMC", "ABTSMC", "IBC")]
#: the headline run (the bound in libcosim, over the whole window) is the one full-length run;
#: the coupling properties hold on any horizon: 3 s covers the transient
FULL = ("case2", "IBTSMC")


@pytest.mark.parametrize("case,ctrl", CASES)
def test_libcosim_runs_each_case_and_controller(exported, closed_loop, case, ctrl):
    t_end = 20.0 if (case, ctrl) == FULL else 3.0
    lib, jac, gs = _compare(exported, closed_loop, case, ctrl, t_end)
    n = len(gs[("plant", "x1")])
    assert len(lib[("plant", "x1")]) >= n - 1
    n = min(n, len(lib[("plant", "x1")]))
    x_lib, x_jac, x_gs = (r[("plant", "x1")][:n] for r in (lib, jac, gs))
    # libcosim's coupling is the Jacobi scheme: the same numbers up to round-off, the
    # controller's outputs too (both read them after doStep, before the inputs: D16's
    # evaluation at the estimator's prediction)
    assert np.max(np.abs(x_lib - x_jac)) <= 1e-8
    for key in (("controller", "z1"), ("controller", "u")):
        assert np.max(np.abs(lib[key][:n] - jac[key][:n])) <= 1e-8 * max(1.0, np.max(np.abs(jac[key][:n]))), key
    # against the project's default (Gauss-Seidel, no delay): the one-step delay of u is a
    # small, bounded perturbation
    # (measured 0.42 mm at most in x1 and 0.28 mm in max |z1|, Case 2 with I-BTSMC and I-BC,
    # with D16; 0.23 mm held, 0.31 mm before D14, 2.8 mm before the radius scale's joint filter)
    assert np.max(np.abs(x_lib - x_gs)) <= 5e-3
    w = np.arange(n) * 1e-3 >= t_end / 2
    z_lib = np.max(np.abs(lib[("controller", "z1")][:n][w]))
    z_gs = np.max(np.abs(gs[("controller", "z1")][:n][w]))
    assert abs(z_lib - z_gs) <= 1e-3
    if (case, ctrl) == FULL:  # the whole window [10, 20] s was compared (measured: the
        assert w.sum() >= 10000   # Jacobi host costs 0.23 mm, 0.835 cm against 0.812 cm)


@pytest.mark.parametrize("case,ctrl", CASES)
def test_gauss_seidel_reference_is_the_scenario_run(closed_loop, case, ctrl):
    """The reference above: the scenario file's monolithic Gauss-Seidel run equals the
    session's closed loop (loop.simulate_closed_loop) bit for bit (over 0.5 s: the same
    slaves, start values and transfer order)."""
    gs = run_master(case, ctrl, 0.5, "gauss-seidel")
    r = closed_loop(ctrl, int(case[-1]), 0.5)
    for key, ref in ((("plant", "x1"), r["x"][:, 0]), (("controller", "z1"), r["z1"]),
                     (("controller", "u"), r["u"])):
        assert np.array_equal(gs[key], ref), key


def test_libcosim_reads_the_ssp_description_like_the_osp_one(exported):
    d = exported[("case2", "IBTSMC")]
    osp = run_libcosim(d / "OspSystemStructure.xml", 1.0, 1e-3, SERIES)
    ssd = run_libcosim(d / "SystemStructure.ssd", 1.0, 1e-3, SERIES)
    for key in SERIES:
        assert np.array_equal(osp[key], ssd[key])
