"""cdvsim build: every FMU, offline and byte-for-byte repeatable; bad input exits 2."""
from __future__ import annotations

import zipfile

from cdvsim.master import build, cli


def test_build_is_repeatable(tmp_path):
    a = build.build_fmu("CableDrivenVehicle", tmp_path / "a")
    b = build.build_fmu("CableDrivenVehicle", tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        names = zf.namelist()
        md = zf.read("modelDescription.xml").decode()
    assert "resources/cdv_plant_model.py" in names and "resources/cdv_fmi_base.py" in names
    assert "binaries/linux64/CableDrivenVehicle.so" in names   # the loader (cdv_loader.c)
    assert "binaries/linux64/CableDrivenVehicle_pythonfmu.so" in names   # pythonfmu's wrapper
    assert "generationDateAndTime" not in md


def test_cli_build_writes_every_fmu(tmp_path, capsys):
    assert cli.main(["build", "--out", str(tmp_path)]) == 0
    for name in build.FMU_SOURCES:
        assert (tmp_path / f"{name}.fmu").is_file()


def test_cli_build_unknown_fmu_exits_2(tmp_path, capsys):
    assert cli.main(["build", "--out", str(tmp_path), "--fmu", "NoSuchFmu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "NoSuchFmu" in err[0]


def test_ensure_fmu_rebuilds_when_built_from_other_sources(tmp_path):
    """By the sources' content, not by time: an FMU of another tree (two venvs sharing the
    per-user build folder; here its digest rewritten) is rebuilt even when it is newer than
    this tree's sources, and this tree's FMU is kept even when it looks older."""
    import os
    fmu = build.ensure_fmu("CableDrivenVehicle", tmp_path)
    assert build.built_from(fmu) == build.sources_digest("CableDrivenVehicle")
    assert build.sources_digest("CableDrivenVehicle", 3) != build.sources_digest("CableDrivenVehicle")
    os.utime(fmu, (0, 0))
    assert build.ensure_fmu("CableDrivenVehicle", tmp_path).stat().st_mtime == 0  # kept
    with zipfile.ZipFile(fmu) as zf:
        entries = {i.filename: zf.read(i.filename) for i in zf.infolist()}
    entries[build.SOURCES_ENTRY] = b"0" * 64          # built from other sources
    with zipfile.ZipFile(fmu, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    assert build.ensure_fmu("CableDrivenVehicle", tmp_path).stat().st_mtime > 0   # rebuilt
    assert build.built_from(fmu) == build.sources_digest("CableDrivenVehicle")
    fmu.write_bytes(b"not a zip")                     # unreadable: rebuilt too
    assert build.built_from(build.ensure_fmu("CableDrivenVehicle", tmp_path)) is not None


def test_cli_build_without_a_c_compiler_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc")
    assert cli.main(["build", "--out", str(tmp_path), "--fmu", "Sensors"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no C compiler: 'no-such-cc' not found" in err[0]
    assert "--no-loader" in err[0]
    # --no-loader: pythonfmu's wrapper alone, as before the loader
    assert cli.main(["build", "--out", str(tmp_path), "--fmu", "Sensors", "--no-loader"]) == 0
    with zipfile.ZipFile(tmp_path / "Sensors.fmu") as zf:
        bins = sorted(n for n in zf.namelist() if n.startswith("binaries/linux64/"))
    assert bins == ["binaries/linux64/Sensors.so"]


def test_project_version_is_the_installed_distributions():
    """The version in the per-user FMU cache's path: read off the dist-info folder beside the
    installed package (an install), or importlib.metadata's (an editable install); the same
    string either way."""
    from importlib.metadata import version
    build._project_version.cache_clear()
    assert build._project_version() == version("cdvsim")
    assert build._project_version() == version("cdvsim")
    assert build._project_version.cache_info().misses == 1     # once per process
