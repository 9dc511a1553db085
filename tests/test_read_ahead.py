"""The controller read ahead of its measurement (a Jacobi host: libcosim's fixed-step algorithm
reads every output after doStep, before it sets the inputs): the outputs of t_k at the
estimator's one-step prediction, the torque booked as the one the host read, and the
measurement that arrives after it correcting the estimator only (fmus/controller/README.md).
A host that reads early and then sets the inputs and reads again gets the Gauss-Seidel run
bit for bit."""
from __future__ import annotations

import hashlib
import struct

import pytest

from cdvsim.master import run_cmd
from cdvsim.master.slaves import InProcessSlave


def _run(scenario, controller, step_size=None, stop_time=None):
    prep = run_cmd.prepare(scenario, controller, None, [], step_size=step_size,
                           stop_time=stop_time)
    res = run_cmd.execute(prep, mode="monolithic")
    return prep, res


def _digest(res) -> str:
    h = hashlib.sha256()
    for t, row in zip(res.times, res.rows):
        h.update(struct.pack(f"{len(row) + 1}d", t, *row))
    return h.hexdigest()


@pytest.mark.parametrize("controller", ["IBTSMC", "IBC"])
def test_a_read_before_the_inputs_changes_nothing_under_gauss_seidel(monkeypatch, controller):
    """A Gauss-Seidel host that also reads every controller output right after each doStep
    (a recorder of the stepped instant): the controller evaluates ahead there, then the host
    sets the inputs and reads u again. Behind the row-2 noise the jump observer switches from
    0.017 s on (Case 1 noise; measured), so 1 s covers the switches that output() must not
    carry from one evaluation of an instant to the next."""
    _, plain = _run("case1_sensors", controller, stop_time=1.0)
    orig = InProcessSlave.do_step

    def do_step(self, t, h):
        orig(self, t, h)
        if self.instance == "controller":
            self.slave.get_real([v.vr for v in self.variables.values()
                                 if v.causality == "output"])
    monkeypatch.setattr(InProcessSlave, "do_step", do_step)
    _, early = _run("case1_sensors", controller, stop_time=1.0)
    assert plain.status == early.status == "ok"
    assert _digest(early) == _digest(plain)


def _jacobi(tmp_path, case):
    """The bundled scenario under a Jacobi host (docs/tools/jacobi_grid.py's copy)."""
    return _tool("jacobi_grid").jacobi_copy(case, tmp_path)


def _tool(name: str):
    """The module docs/tools/<name>.py (its folder on sys.path while it loads)."""
    import importlib.util
    import sys
    from pathlib import Path
    tools = Path(__file__).resolve().parent.parent / "docs" / "tools"
    sys.path.insert(0, str(tools))
    try:
        spec = importlib.util.spec_from_file_location(name, tools / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(tools))
    return mod


#: (scenario, communication step s): bound on the TRUE error max |x1 - x1d| over the window,
#: m, of the default controller under a Jacobi host (measured 1.22 and 2.02 cm in Case 2 and
#: 0.13 cm through the winch in Case 1; with the outputs held at the last sample instead of
#: read ahead each of them diverged; Gauss-Seidel at 5 and 10 ms gives 0.86 and 1.41 cm in
#: Case 2 and 0.0477 cm in the winch's Case 1)
JACOBI = {("case2", 0.005): 0.015, ("case2", 0.01): 0.025, ("case1_hydraulic", 0.01): 0.003}


@pytest.mark.parametrize("case,h", sorted(JACOBI))
def test_a_jacobi_host_at_long_steps_is_tracked(tmp_path, case, h):
    prep, res = _run(_jacobi(tmp_path, case), "IBTSMC", step_size=h)
    m = run_cmd.summary(prep, res, "monolithic")
    assert res.status == "ok"
    assert m["errors"]["x1_true"]["max_abs"] <= JACOBI[(case, h)]


@pytest.fixture(scope="module")
def host_orders():
    """docs/tools/host_orders.py (the hand-written hosts of docs/robustness.md's "Host
    orders")."""
    return _tool("host_orders")


def test_the_hand_written_hosts_are_the_masters(host_orders, monkeypatch, tmp_path):
    """The tool's Gauss-Seidel and Jacobi hosts give the master's runs bit for bit (x1 over 1 s
    of Case 2 at 5 ms), and a host that steps the controller first, with the outputs held
    (read_ahead = false), is Gauss-Seidel: the u read after doStep is u(t_k, x_k)."""
    monkeypatch.setattr(host_orders, "T_END", 1.0)
    h = 0.005
    for order, path in (("gauss-seidel", "case2"), ("jacobi", _jacobi(tmp_path, "case2"))):
        x1 = host_orders.run("case2", "IBTSMC", h, order)
        _, res = _run(path, "IBTSMC", step_size=h, stop_time=1.0)
        assert x1 == [r[res.columns.index("plant.x1")] for r in res.rows], order
    gs = host_orders.run("case2", "IBTSMC", h, "gauss-seidel")
    held = host_orders.run("case2", "IBTSMC", h, "step-first", ["controller.read_ahead=false"])
    assert held == gs
    assert host_orders.run("case2", "IBTSMC", h, "step-first") != gs

