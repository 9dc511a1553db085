"""modelDescription.xml of every FMU: units, DefaultExperiment, descriptions (issue 11, item 4);
fmpy's validation of each FMU of the session's build (the sensor and winch FMUs built alone:
tests/test_sensors.py, tests/test_hydraulic.py)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
import zipfile

import pytest
from fmpy.validation import validate_fmu

NAMES = ("CableDrivenVehicle", "IBTSMC", "ABTSMC", "IBC", "HydraulicWinch")


def _md(fmu_dir, name):
    with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as zf:
        return ET.fromstring(zf.read("modelDescription.xml"))


@pytest.mark.parametrize("name", NAMES)
def test_units_and_default_experiment(fmu_dir, name):
    root = _md(fmu_dir, name)
    units = {u.get("name"): u for u in root.find("UnitDefinitions")}
    for sv in root.iter("ScalarVariable"):
        assert sv.get("description"), sv.get("name")
        real = sv.find("Real")
        if real is not None:
            assert real.get("unit") in units, (sv.get("name"), real.get("unit"))
    de = root.find("DefaultExperiment").attrib
    assert (float(de["startTime"]), float(de["stopTime"]), float(de["stepSize"])) == (0.0, 20.0, 1e-3)
    assert validate_fmu(str(fmu_dir / f"{name}.fmu")) == []


def test_expected_units(fmu_dir):
    def unit(name, var):
        root = _md(fmu_dir, name)
        sv = next(v for v in root.iter("ScalarVariable") if v.get("name") == var)
        return sv.find("Real").get("unit")
    assert [unit("CableDrivenVehicle", v) for v in ("x1", "x2", "x3", "x6", "tau", "F1", "M",
                                                   "J1", "A", "rho", "K12", "d2")] == \
        ["m", "m/s", "rad", "rad/s", "N.m", "N", "kg", "kg.m2", "m2", "kg/m3", "N/m3", "m/s2"]
    assert [unit("IBTSMC", v) for v in ("u", "z1", "z6", "s", "w", "k1", "tau_m", "r")] == \
        ["N.m", "m", "rad/s", "rad/s", "rad/s2", "1/s", "N.m", "1"]
    assert [unit("HydraulicWinch", v) for v in ("u", "omega", "tau_s", "p_L", "p_s", "Q_n",
                                               "D_m", "T_d", "x_v")] == \
        ["N.m", "rad/s", "N.m", "Pa", "Pa", "m3/s", "m3/rad", "s", "1"]
    root = _md(fmu_dir, "HydraulicWinch")
    pa = next(u for u in root.find("UnitDefinitions") if u.get("name") == "Pa")
    assert pa.find("BaseUnit").attrib == {"kg": "1", "m": "-1", "s": "-2"}
    assert {d.get("name"): float(d.get("factor")) for d in pa.iter("DisplayUnit")}["bar"] == 1e-5
    root = _md(fmu_dir, "CableDrivenVehicle")
    rad = next(u for u in root.find("UnitDefinitions") if u.get("name") == "rad")
    assert rad.find("DisplayUnit").get("name") == "deg"
