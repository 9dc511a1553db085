"""FMU state of every FMU through fmpy: get/set and serialize/deserialize restore the complete
internal state, bit for bit (issue 11, item 1).

Each loop runs to T_SAVE, saves every FMU's state, runs to T_END and records every output at
every step; then (a) restores the saved states in the same instances and runs to T_END again,
and (b) serializes the saved states, frees the instances, instantiates new ones (no
initialization: fmi2SetFMUstate is allowed right after fmi2Instantiate), deserializes and runs
to T_END once more. Both repetitions must give exactly the same outputs (==, not a tolerance).
The issue asks for 5 s and 10 s; 0.5 s and 1.0 s keep CI cheap and test the same property
(every internal state, including the controllers' adaptive terms and observers, has moved
from its initial value by 0.5 s). If a restore missed any state, the repeated run would start
from the state at T_END instead of T_SAVE and differ at once.
"""
from __future__ import annotations

import math
import pickle
import xml.etree.ElementTree as ET
import zipfile

import pytest
from fmpy.fmi2 import FMU2Slave

from fmi_helpers import open_fmu

H = 1e-3
N_SAVE, N_END = 500, 1000          # T_SAVE = 0.5 s, T_END = 1.0 s
STATE_NAMES = ["x1", "x2", "x3", "x4", "x5", "x6"]


class Fmu:
    """An fmpy instance with its output names (for recording)."""

    def __init__(self, path, instance, start):
        self.path, self.instance = path, instance
        self.f = open_fmu(path, instance, start)
        self.f.outputs = self._output_names()
        self.out_vr = [self.f.vr[n] for n in self.f.outputs]

    def _output_names(self):
        with zipfile.ZipFile(self.path) as zf:
            root = ET.fromstring(zf.read("modelDescription.xml"))
        return [v.get("name") for v in root.iter("ScalarVariable")
                if v.get("causality") == "output"]

    def record(self) -> list[float]:
        return self.f.slave.getReal(self.out_vr)

    def renew(self, data: bytes) -> None:
        """Free this instance, instantiate a new one and set the deserialized state into it."""
        self.f.close()
        self.f = open_fmu(self.path, self.instance, initialize=False)
        self.f.outputs = self._output_names()
        state = self.f.slave.deSerializeFMUstate(data)
        self.f.slave.setFMUstate(state)
        self.f.slave.freeFMUstate(state)


def _check_rollback(fmus: list[Fmu], step) -> None:
    """The save / restore / serialize protocol of the module docstring on one loop; step(k)
    advances every FMU from t_k to t_k+1 and returns the values to compare."""
    for k in range(N_SAVE):
        step(k)
    saved = [m.f.slave.getFMUstate() for m in fmus]
    first = [step(k) for k in range(N_SAVE, N_END)]
    for m, s in zip(fmus, saved):
        m.f.slave.setFMUstate(s)
    again = [step(k) for k in range(N_SAVE, N_END)]
    assert again == first, "restored run differs from the first run"
    data = [m.f.slave.serializeFMUstate(s) for m, s in zip(fmus, saved)]
    for m, s in zip(fmus, saved):
        m.f.slave.freeFMUstate(s)
    # the bytes are plain data (pickle, no globals): the test may look at them
    for d in data:
        st = pickle.loads(d)
        assert st["format"].startswith("cdvsim-fmu-state") and st["initialized"]
        assert abs(st["time"] - N_SAVE * H) < 1e-12
    for m, d in zip(fmus, data):
        m.renew(d)
    fresh = [step(k) for k in range(N_SAVE, N_END)]
    assert fresh == first, "deserialized run in new instances differs from the first run"
    for m in fmus:
        assert not [msg for st, msg in m.f.log if st >= 3], m.f.messages()
        m.f.close()


def test_plant_alone(fmu_dir):
    plant = Fmu(fmu_dir / "CableDrivenVehicle.fmu", "plant", {"uncertainty_case": 2,
                                                              "x1_0": 0.3})

    def step(k):
        t = k * H
        plant.f.set(tau=400.0 * math.sin(3.0 * t))
        plant.f.slave.doStep(t, H)
        return plant.record()
    _check_rollback([plant], step)


@pytest.mark.parametrize("kind", ["IBTSMC", "ABTSMC", "IBC"])
def test_closed_loop(fmu_dir, kind):
    """Plant + controller, Gauss-Seidel as the project's master: the controller reads the
    plant state, u goes to the plant at the same instant, both step."""
    plant = Fmu(fmu_dir / "CableDrivenVehicle.fmu", "plant", {"uncertainty_case": 1})
    ctrl = Fmu(fmu_dir / f"{kind}.fmu", "controller", {"trajectory_case": 1})
    fmus = [plant, ctrl]

    def step(k):
        t = k * H
        x = plant.f.get(*STATE_NAMES)
        ctrl.f.set(**dict(zip(STATE_NAMES, x)))
        out = ctrl.record()                 # u and every other output at t_k
        plant.f.set(tau=out[ctrl.f.outputs.index("u")])
        p_out = plant.record()
        plant.f.slave.doStep(t, H)
        ctrl.f.slave.doStep(t, H)
        # after doStep, before the inputs: the outputs read ahead (D16), and which evaluation
        # the last u came from: part of the state
        return out + p_out + ctrl.record()
    _check_rollback(fmus, step)


def test_closed_loop_after_the_chain_was_remade(fmu_dir):
    """A state saved after the controller remade its chain (D17: a 150 N.m plant limit found
    from the delivered torque tau_s at 4 ms) is restored with the remade chain's compiled
    functions, not the ones the parameters make (the restore builds the controller from its
    parameters first): the integral surface's lambda 30 -> 2.7 1/s is folded into them."""
    plant = Fmu(fmu_dir / "CableDrivenVehicle.fmu", "plant",
                {"uncertainty_case": 1, "tau_max": 150.0})
    ctrl = Fmu(fmu_dir / "IBTSMC.fmu", "controller", {"trajectory_case": 1})

    def step(k):
        t = k * H
        x = plant.f.get(*STATE_NAMES, "tau_s")
        ctrl.f.set(**dict(zip(STATE_NAMES + ["tau_s"], x)))
        out = ctrl.record()
        plant.f.set(tau=out[ctrl.f.outputs.index("u")])
        plant.f.slave.doStep(t, H)
        ctrl.f.slave.doStep(t, H)
        return out + plant.record()
    _check_rollback([plant, ctrl], step)


def test_closed_loop_through_winch(fmu_dir):
    """scenarios/case1_hydraulic.toml's loop, with a transport delay (the delay line)."""
    plant = Fmu(fmu_dir / "CableDrivenVehicle.fmu", "plant",
                {"uncertainty_case": 1, "tau_max": 1e9})
    ctrl = Fmu(fmu_dir / "IBTSMC.fmu", "controller", {"trajectory_case": 1, "use_tau_s": True})
    act = Fmu(fmu_dir / "HydraulicWinch.fmu", "actuator", {"T_d": 0.0025})

    def step(k):
        t = k * H
        x = plant.f.get(*STATE_NAMES)
        ctrl.f.set(**dict(zip(STATE_NAMES, x)))
        u = ctrl.f.get("u")[0]
        act.f.set(u=u)
        tau_s = act.f.get("tau_s")[0]
        plant.f.set(tau=tau_s)
        ctrl.f.set(tau_s=tau_s)
        rec = plant.record() + ctrl.record() + act.record()
        for m in (plant, ctrl, act):
            m.f.slave.doStep(t, H)
        return rec
    _check_rollback([plant, ctrl, act], step)


def test_winch_alone_with_load_observer(fmu_dir):
    """Delay line (T_d not a multiple of the step) and load observer (J_load > 0) together."""
    act = Fmu(fmu_dir / "HydraulicWinch.fmu", "actuator", {"T_d": 0.0025, "J_load": 200.0})

    def step(k):
        t = k * H
        act.f.set(u=300.0 * math.sin(5.0 * t), omega=0.5 * math.cos(2.0 * t))
        rec = act.record()
        act.f.slave.doStep(t, H)
        return rec
    _check_rollback([act], step)


def test_capability_flags(fmu_dir):
    for name in ("CableDrivenVehicle", "IBTSMC", "ABTSMC", "IBC", "HydraulicWinch"):
        with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as zf:
            cs = ET.fromstring(zf.read("modelDescription.xml")).find("CoSimulation")
        assert cs.get("canGetAndSetFMUstate") == "true", name
        assert cs.get("canSerializeFMUstate") == "true", name


def test_state_bytes_refuse_code():
    """Deserialization reads plain data only: a pickle that names a global is refused."""
    from cdvsim.fmus.cdv_fmi_base import STATE_FORMAT, CdvSlave

    evil = pickle.dumps({"format": STATE_FORMAT, "f": print})
    with pytest.raises(pickle.UnpicklingError):
        CdvSlave._fmu_state_from_bytes(evil)
    with pytest.raises(ValueError):
        CdvSlave._fmu_state_from_bytes(pickle.dumps({"format": "other"}))


def test_capture_restore_in_place():
    """restore keeps the identity of containers that closures hold (the controller's spec
    closures hold its monitoring dict), re-creates objects and deques, names bad values."""
    from collections import deque

    from cdvsim.fmus.cdv_fmi_base import capture, restore

    class Box:
        pass
    box = Box()
    box.mon = {"a": 1.0}
    box.f = lambda: box.mon["a"]
    box.q = deque([(0.0, 1.0)])
    data = capture(box)
    box.mon["a"] = 2.0
    box.q.append((1.0, 2.0))
    box.extra = 3
    mon = box.mon
    assert restore(box, data) is box and box.mon is mon and box.f() == 1.0
    assert list(box.q) == [(0.0, 1.0)] and not hasattr(box, "extra")
    with pytest.raises(TypeError, match=r"state\.bad"):
        box.bad = range(3)
        capture(box)


def test_fmu_state_as_fmpy_sees_it(fmu_dir):
    """FMU2Slave's state calls answer on a fresh, uninitialized instance too (no crash)."""
    f = open_fmu(fmu_dir / "IBC.fmu", "fresh", initialize=False)
    assert isinstance(f.slave, FMU2Slave)
    s = f.slave.getFMUstate()
    data = f.slave.serializeFMUstate(s)
    f.slave.setFMUstate(s)
    f.slave.freeFMUstate(s)
    assert pickle.loads(data)["initialized"] is False
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.slave.exitInitializationMode()
    f.slave.doStep(0.0, H)
    f.close()


def test_capture_random_generator():
    """A Sensors-like generator: random.Random is captured through getstate/setstate."""
    import random

    from cdvsim.fmus.cdv_fmi_base import capture, restore

    class Noise:
        def __init__(self):
            self.rng = random.Random(7)
    n = Noise()
    n.rng.gauss(0.0, 1.0)                      # leaves a cached gauss_next behind
    data = pickle.loads(pickle.dumps(capture(n), protocol=4))
    want = [n.rng.gauss(0.0, 1.0) for _ in range(5)]
    fresh = Noise()
    restore(fresh, data)
    assert [fresh.rng.gauss(0.0, 1.0) for _ in range(5)] == want


def test_sensors_in_the_loop(fmu_dir):
    """The Sensors FMU's generators, held samples and delay lines roll back and serialize too:
    plant -> noisy, quantized, delayed, 2 ms-sampled sensors -> I-BTSMC -> plant."""
    plant = Fmu(fmu_dir / "CableDrivenVehicle.fmu", "plant", {"uncertainty_case": 1})
    sens = Fmu(fmu_dir / "Sensors.fmu", "sensors",
               {"seed": 3, **{f"sigma{i}": 1e-3 for i in range(1, 7)},
                "quantum1": 1e-4, "sample_period2": 2e-3, "delay5": 2e-3})
    ctrl = Fmu(fmu_dir / "IBTSMC.fmu", "controller", {"trajectory_case": 1})

    def step(k):
        t = k * H
        x = dict(zip(STATE_NAMES, plant.f.get(*STATE_NAMES)))
        sens.f.set(**x)
        y = sens.f.get(*[f"y{i}" for i in range(1, 7)])
        ctrl.f.set(**dict(zip(STATE_NAMES, y)))
        (u,) = ctrl.f.get("u")
        plant.f.set(tau=u)
        for m in (plant, sens, ctrl):
            m.f.slave.doStep(t, H)
        return plant.record() + sens.record() + ctrl.record()
    _check_rollback([plant, sens, ctrl], step)


def test_controller_state_with_the_fast_observer():
    """D10's fast observer (the chain switched to lambda2 * est_jump_lambda while a jump
    shows): a state captured while it is on, and restored into the same controller after it
    has switched back, or into a fresh controller, gives the same outputs bit for bit (the
    switch is plain data; the compiled chains are kept)."""
    import random

    from cdvsim.fmus.cdv_fmi_base import capture, restore
    from cdvsim.fmus.controller import cdv_controller_core as cc
    from cdvsim.fmus.plant import cdv_plant_model as pm

    p = pm.PlantParams()

    def loop(c, x, k0, n, rng):
        out = []
        for k in range(k0, k0 + n):
            t = k * H
            y = [a + 1e-4 * rng.gauss(0.0, 1.0) for a in x]
            if k == 600:   # (Case 2's reference moves at 0.12 m/s: the fast observer may act)
                c.est.jump[0] = 1.0          # a detection (the weight the detector sets)
            u = c.output(t, y)["u"]
            out.append((u, c.core.fast))
            c.advance(t, H)
            x = pm.advance(t, x, u, H, p, 2)
        return out, x

    c = cc.make_controller("IBTSMC", "tuned", 2)
    x0 = [0.0] * 6
    c.reset(0.0, x0)
    rng = random.Random(5)
    first, x = loop(c, x0, 0, 700, rng)
    assert first[-1][1]                          # the fast observer is on
    data = pickle.loads(pickle.dumps(capture(c), protocol=4))
    rng_state = rng.getstate()
    ahead, _ = loop(c, x, 700, 800, rng)
    assert ahead[0][1] and not ahead[-1][1]      # ... and switched back off
    rng.setstate(rng_state)
    restore(c, data)
    again, _ = loop(c, x, 700, 800, rng)
    assert again == ahead
    fresh = cc.make_controller("IBTSMC", "tuned", 2)
    restore(fresh, data)
    rng.setstate(rng_state)
    assert loop(fresh, x, 700, 800, rng)[0] == ahead
