"""Build the project's FMUs with pythonfmu, offline and byte-for-byte repeatably.

Each FMU is a slave script plus the pure model modules it imports, all with project-unique
file names (PythonFMU #228). The sources are staged side by side in a temporary folder (inside
an FMU they are top-level modules), built with pythonfmu's FmuBuilder, and the archive is then
normalised: fixed zip timestamps, sorted entries, no generation date, and a GUID derived from
the content, so the same sources give the same bytes.

Linux loader. pythonfmu's Linux wrapper does not link libpython, so a C or C++ host without
Python in it cannot load it (`undefined symbol: _Py_NoneStruct`) unless started with
LD_PRELOAD=libpython3.X.so. The build therefore puts a small loader in its place
(binaries/<platform>/<model>.so, compiled here from fmus/loader/cdv_loader.c with the system C
compiler, `$CC` or `cc`) and renames pythonfmu's wrapper to <model>_pythonfmu.so next to it:
on the first FMI call the loader finds and loads a libpython (see cdv_loader.c for the order,
overridable with CDVSIM_LIBPYTHON / CDVSIM_PYTHON) unless the process already has Python, then
loads the wrapper and forwards every FMI function to it. The loader is compiled without debug
information, stripped and without a build id, so that the same compiler gives the same bytes.
"""
from __future__ import annotations

import functools
import hashlib
import io
import os
import re
import shlex
import shutil
import subprocess
import sysconfig
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path

# fmus/ sits next to master/ both in the repository and installed (cdvsim/fmus, cdvsim/master)
FMUS_DIR = Path(__file__).resolve().parent.parent / "fmus"
LOADER_DIR = FMUS_DIR / "loader"
#: the loader's sources (part of every FMU's sources, for ensure_fmu's staleness check)
LOADER_FILES = ("cdv_loader.c", "fmi2TypesPlatform.h", "fmi2FunctionTypes.h",
                "fmi3PlatformTypes.h", "fmi3FunctionTypes.h")
#: per FMI version: the header of the function types, the status type, its error value and
#: the Linux binaries folder
FMI_ABI = {2: ("fmi2FunctionTypes.h", "fmi2Status", "fmi2Error", "linux64"),
           3: ("fmi3FunctionTypes.h", "fmi3Status", "fmi3Error", "x86_64-linux")}
#: the name of pythonfmu's wrapper inside the FMU, next to the loader <model>.so
WRAPPER_SUFFIX = "_pythonfmu.so"


class NoCompiler(RuntimeError):
    """No C compiler to build the Linux loader with."""


@dataclass(frozen=True)
class FmuSource:
    """An FMU: its slave script and the modules it imports, relative to fmus/."""
    name: str
    script: str
    modules: tuple[str, ...]

    def files(self) -> list[Path]:
        return [FMUS_DIR / self.script] + [FMUS_DIR / m for m in self.modules]


FMU_SOURCES: dict[str, FmuSource] = {
    s.name: s for s in (
        FmuSource("CableDrivenVehicle", "plant/CableDrivenVehicle.py",
                  ("cdv_fmi_base.py", "cdv_fmi_common.py", "cdv_autodiff.py", "plant/cdv_plant_model.py")),
        *(FmuSource(k, f"controller/{k}.py",
                    ("cdv_fmi_base.py", "cdv_fmi_common.py", "plant/cdv_plant_model.py", "controller/cdv_rrbfnn.py",
                     "cdv_autodiff.py", "controller/cdv_chain_core.py",
                     "controller/cdv_state_estimator.py", "controller/cdv_reference.py",
                     "controller/cdv_controller_core.py",
                     "controller/cdv_controller_slave.py"))
          for k in ("IBTSMC", "ABTSMC", "IBC")),
        FmuSource("HydraulicWinch", "hydraulic/HydraulicWinch.py",
                  ("cdv_fmi_base.py", "cdv_fmi_common.py", "hydraulic/cdv_hydraulic_model.py")),
        FmuSource("Sensors", "sensors/Sensors.py",
                  ("cdv_fmi_base.py", "cdv_fmi_common.py", "sensors/cdv_sensors_model.py")),
    )
}


#: the two trivial FMUs of `cdvsim bench`'s floor (not part of the project's components)
FLOOR_SOURCES: dict[str, FmuSource] = {
    s.name: s for s in (FmuSource("FloorPlant", "floor/FloorPlant.py", ()),
                        FmuSource("FloorController", "floor/FloorController.py", ()))
}


def _source(name: str) -> FmuSource:
    if name in FMU_SOURCES:
        return FMU_SOURCES[name]
    if name in FLOOR_SOURCES:
        return FLOOR_SOURCES[name]
    raise KeyError(f"unknown FMU '{name}'")


def _fmi_functions(fmi_version: int) -> list[tuple[str, str, list[str], list[str]]]:
    """(return type, name, parameter declarations, parameter names) of every function type
    `fmiXyzTYPE` of the FMI version's standard header."""
    text = (LOADER_DIR / FMI_ABI[fmi_version][0]).read_text()
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    text = re.sub(r"//[^\n]*", " ", text)
    out = []
    for m in re.finditer(r"typedef\s+([A-Za-z_][\w\s]*?\**)\s*\b(fmi%d\w+?)TYPE\s*\((.*?)\)\s*;"
                         % fmi_version, text, flags=re.S):
        ret, name, params = " ".join(m.group(1).split()), m.group(2), " ".join(m.group(3).split())
        decls = [] if params in ("", "void") else [p.strip() for p in params.split(",")]
        names = []
        for k, d in enumerate(decls):
            arg = re.findall(r"(\w+)\s*(?:\[\s*\])?$", d)[0]
            if re.fullmatch(r"fmi\d[A-Z]\w*", arg):   # an unnamed parameter: a type alone
                arg = f"arg{k}"
                decls[k] = re.sub(r"(\[\s*\])?$", lambda m, a=arg: f" {a}{m.group(0)}", d, count=1)
            names.append(arg)
        out.append((ret, name, decls, names))
    if not out:
        raise RuntimeError(f"no function types found in {FMI_ABI[fmi_version][0]}")
    return out


def _c_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def build_libpython() -> str:
    """The shared libpython of the interpreter that builds (the loader's last-but-one resort),
    or "" if it has none."""
    g = sysconfig.get_config_var
    if not g("Py_ENABLE_SHARED"):
        return ""
    lib = Path(g("LIBDIR") or "") / (g("INSTSONAME") or g("LDLIBRARY") or "")
    return str(lib) if lib.is_file() else ""


def loader_source(fmi_version: int, libpython: str | None = None) -> str:
    """The loader's C source for an FMI version: cdv_loader.c between the generated
    declarations and one forwarder per function of the standard header."""
    header, status, error, _ = FMI_ABI[fmi_version]
    funcs = _fmi_functions(fmi_version)
    lib = build_libpython() if libpython is None else libpython
    head = [f"/* generated by cdvsim.master.build from cdv_loader.c and {header} */",
            "#define _GNU_SOURCE", f'#include "{header}"',
            "static const char *const cdv_function_names[] = {",
            *(f'    "{name}",' for _, name, _, _ in funcs), "};",
            f"static void *cdv_functions[{len(funcs)}];",
            f"static const int cdv_function_count = {len(funcs)};",
            f"static const char cdv_build_libpython[] = {_c_string(lib)};",
            f"static const char cdv_wrapper_suffix[] = {_c_string(WRAPPER_SUFFIX)};", ""]
    tail = [""]
    for i, (ret, name, decls, names) in enumerate(funcs):
        if ret == status:
            fail = f"return {error};"
        elif ret == "void":
            fail = "return;"
        elif name.endswith("GetVersion"):
            fail = f'return "{fmi_version}.0";'
        elif name.endswith("GetTypesPlatform"):
            fail = 'return "default";'
        else:   # an instance
            fail = "return NULL;"
        call = f"(({name}TYPE *)f)({', '.join(names)})"
        tail += [f"CDV_EXPORT {ret} {name}({', '.join(decls) or 'void'}) {{",
                 f"    void *f = cdv_function({i});",
                 f"    if (!f) {fail}",
                 f"    {'' if ret == 'void' else 'return '}{call};", "}"]
    return "\n".join(head) + "\n" + (LOADER_DIR / "cdv_loader.c").read_text() + "\n".join(tail) + "\n"


def c_compiler() -> list[str]:
    """The system C compiler: `$CC` (may hold options) or `cc`; NoCompiler if there is none."""
    cc = shlex.split(os.environ.get("CC") or "") or ["cc"]
    if shutil.which(cc[0]) is None:
        raise NoCompiler(f"no C compiler: '{cc[0]}' not found (needed for the Linux loader that "
                         "lets C hosts load the FMUs without LD_PRELOAD; install one, e.g. "
                         "`apt-get install gcc`, set CC, or build with --no-loader)")
    return cc


_LOADERS: dict[int, bytes] = {}


def compile_loader(fmi_version: int = 2) -> bytes:
    """The loader's shared library for an FMI version (compiled once per process)."""
    if fmi_version not in _LOADERS:
        cc = c_compiler()
        with tempfile.TemporaryDirectory(prefix="cdvsim_loader_") as tmp:
            src = Path(tmp) / f"cdv_loader_fmi{fmi_version}.c"
            src.write_text(loader_source(fmi_version))
            r = subprocess.run([*cc, "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-pthread",
                                "-Wall", "-s", "-Wl,--build-id=none", "-I", str(LOADER_DIR),
                                "-o", "loader.so", src.name, "-ldl"],
                               cwd=tmp, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"compiling the FMI {fmi_version} loader with {' '.join(cc)} "
                                   f"failed: {r.stderr.strip()[-2000:]}")
            _LOADERS[fmi_version] = (Path(tmp) / "loader.so").read_bytes()
    return _LOADERS[fmi_version]


def _add_loader(entries: dict[str, bytes], loader: bytes, platform: str) -> None:
    """pythonfmu's wrapper binaries/PLATFORM/M.so becomes M_pythonfmu.so; the loader is M.so."""
    for name in [n for n in entries if n.startswith(f"binaries/{platform}/") and n.endswith(".so")]:
        if name.endswith(WRAPPER_SUFFIX):
            continue
        entries[name[:-3] + WRAPPER_SUFFIX] = entries.pop(name)
        entries[name] = loader


def _normalise(fmu: Path, loader: bytes | None = None, platform: str = "linux64",
               extra: dict | None = None) -> None:
    """Rewrite the archive so that it depends on its content only (and put the loader and the
    `extra` entries, name -> bytes, in)."""
    with zipfile.ZipFile(fmu) as zf:
        entries = {i.filename: zf.read(i.filename) for i in zf.infolist() if not i.is_dir()}
    entries.update(extra or {})
    if loader is not None:
        _add_loader(entries, loader, platform)
    md = entries["modelDescription.xml"].decode("utf-8")
    md = re.sub(r'\s+generationDateAndTime="[^"]*"', "", md)
    digest = hashlib.sha256()
    for name in sorted(entries):
        if name != "modelDescription.xml":
            digest.update(name.encode() + b"\0" + entries[name])
    token = r'(guid|instantiationToken)="[^"]*"'   # FMI 2.0 | 3.0
    digest.update(re.sub(token, "", md).encode())
    guid = uuid.UUID(bytes=digest.digest()[:16], version=4)
    md = re.sub(token, lambda m: f'{m.group(1)}="{{{guid}}}"', md, count=1)
    entries["modelDescription.xml"] = md.encode("utf-8")
    write_zip(fmu, entries)


def write_zip(path: Path, entries: dict[str, bytes]) -> None:
    """Write the archive `path` (name -> bytes) so that its bytes depend on the entries only
    (sorted names, a fixed date, fixed permissions), in place of any old one at once: written
    beside it, then renamed (an interrupted write leaves the old archive). The FMUs and the
    `cdvsim export` packages."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, entries[name])
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)


def build_fmu(name: str, out_dir: Path, fmi_version: int = 2, loader: bool | None = None) -> Path:
    """Build FMU `name` into out_dir/name.fmu and return its path."""
    return build_all(out_dir, [name], fmi_version=fmi_version, loader=loader)[0]


def has_c_compiler() -> bool:
    try:
        c_compiler()
        return True
    except NoCompiler:
        return False


def build_all(out_dir: Path, names: list[str] | None = None, fmi_version: int = 2,
              loader: bool | None = None) -> list[Path]:
    """Build FMUs (default: all) into out_dir, in a fresh Python process.

    `fmi_version` 2 (pythonfmu) or 3 (pythonfmu3). `loader`: put the Linux loader in (see the
    module docstring; NoCompiler if there is no C compiler), or not (pythonfmu's wrapper alone:
    fine for Python hosts, C hosts need LD_PRELOAD); None: when a C compiler is found.

    A fresh process because a process that has instantiated a pythonfmu FMU imports the FMU's
    embedded copy of pythonfmu (its resources/ come first on sys.path), which has no binaries:
    building there would write FMUs without binaries/.
    """
    names = list(names or FMU_SOURCES)
    for n in names:
        _source(n)
    if fmi_version not in FMI_ABI:
        raise ValueError(f"FMI version {fmi_version} is not 2 or 3")
    if loader is None:
        loader = has_c_compiler()
    elif loader:
        c_compiler()   # NoCompiler, with its message, before starting the build
    out_dir = Path(out_dir).resolve()
    flags = [f"--fmi-version={fmi_version}"] + ([] if loader else ["--no-loader"])
    r = subprocess.run([sys.executable, "-m", "cdvsim.master.build", str(out_dir), *flags, *names],
                       capture_output=True, text=True)
    if r.returncode != 0:
        lines = [ln for ln in (r.stderr or r.stdout).strip().splitlines() if ln.strip()]
        raise RuntimeError(lines[-1] if lines else f"building {', '.join(names)} failed")
    return [out_dir / f"{n}.fmu" for n in names]


def _build_here(name: str, out_dir: Path, fmi_version: int = 2, loader: bool = True) -> Path:
    """Build FMU `name` in this process (see build_all)."""
    if fmi_version == 3:
        from pythonfmu3.builder import FmuBuilder
    else:
        from pythonfmu.builder import FmuBuilder

    src = _source(name)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"cdvsim_{name}_") as tmp:
        stage = Path(tmp) / "src"
        stage.mkdir()
        staged = _stage(src, stage, fmi_version)
        before = set(sys.modules)
        try:
            target = Path(tmp) / f"{name}.fmu"
            # pythonfmu: dest is the file; pythonfmu3: the folder of <modelIdentifier>.fmu
            FmuBuilder.build_FMU(staged[0], dest=target if fmi_version == 2 else Path(tmp),
                                 project_files=staged[1:])
        finally:
            # the builder imports the staged modules top-level: forget them again
            for mod in set(sys.modules) - before:
                f = getattr(sys.modules[mod], "__file__", None) or ""
                if str(stage) in f or f.startswith(tempfile.gettempdir()):
                    del sys.modules[mod]
            while str(stage) in sys.path:
                sys.path.remove(str(stage))
        with zipfile.ZipFile(target) as zf:
            if not any(n.startswith("binaries/") for n in zf.namelist()):
                raise RuntimeError(f"{name}: pythonfmu wrote no binaries/ (pythonfmu imported "
                                   f"from {Path(sys.modules['pythonfmu'].__file__).parent})")
        platform = FMI_ABI[fmi_version][3]
        _normalise(target, compile_loader(fmi_version) if loader else None, platform,
                   extra={SOURCES_ENTRY: sources_digest(name, fmi_version).encode()})
        final = out_dir / f"{name}.fmu"
        tmp_final = out_dir / f".{name}.fmu.{os.getpid()}.part"  # parallel builds do not collide
        shutil.copyfile(target, tmp_final)
        tmp_final.replace(final)
    return final


#: FMI 3.0: the suffix of the staged modules that depend on the FMI layer (see _stage)
FMI3_SUFFIX = "_fmi3"
_FMI2_LAYER = "cdv_fmi_base"
_FMI3_LAYER = "cdv_fmi3_base"

FMI3_SHELL = '''"""FMI 3.0 slave script of {name}, generated by cdvsim.master.build.

pythonfmu3 finds the slave class by a base list that names Fmi3Slave: {name} here is the
model's slave class {name} (from {script}, staged as {model_module} with the FMI layer
cdv_fmi3_base) with nothing added.
"""
import cdv_fmi3_base as fmi
import {model_module} as model


class {name}(model.{name}, fmi.Fmi3Slave):
    """{doc}"""
'''


def _import_line(module: str) -> re.Pattern:
    return re.compile(rf"^(\s*)import {re.escape(module)} as (\w+)\s*$", re.M)


def _stage(src: FmuSource, stage: Path, fmi_version: int) -> list[Path]:
    """Copy the FMU's sources into `stage`; the slave script first.

    FMI 3.0: cdv_fmi3_base.py in place of cdv_fmi_base.py; every module that imports the FMI
    layer (`import cdv_fmi_base as fmi`), directly or through another such module (`import
    cdv_controller_slave as slave`), is staged as <module>_fmi3.py with those imports
    renamed, so that the FMI 2.0 and 3.0 variants of an FMU can share one interpreter
    (PythonFMU #228); the pure model modules are the same files. The slave script is a
    generated shell (FMI3_SHELL) over the model's slave class."""
    files = src.files()
    if fmi_version == 2:
        staged = []
        for f in files:
            shutil.copy2(f, stage / f.name)
            staged.append(stage / f.name)
        return staged
    texts = {f.stem: f.read_text() for f in files if f.name != f"{_FMI2_LAYER}.py"}
    texts[_FMI3_LAYER] = (FMUS_DIR / f"{_FMI3_LAYER}.py").read_text()
    renamed = {_FMI2_LAYER: _FMI3_LAYER}
    changed = True
    while changed:   # the modules that reach the FMI layer, to a fixed point
        changed = False
        for stem, text in texts.items():
            if stem not in renamed and stem != _FMI3_LAYER and any(
                    _import_line(m).search(text) for m in renamed):
                renamed[stem] = stem + FMI3_SUFFIX
                changed = True
    staged = []
    for stem, text in texts.items():
        for old, new in renamed.items():
            text = _import_line(old).sub(lambda m, new=new: f"{m.group(1)}import {new} as {m.group(2)}",
                                         text)
        path = stage / f"{renamed.get(stem, stem)}.py"
        path.write_text(text)
        staged.append(path)
    script = Path(src.script)
    if script.stem not in renamed:
        raise RuntimeError(f"{src.name}: {src.script} does not import {_FMI2_LAYER}")
    doc_match = re.search(rf"^class {src.name}\(.*?\):\n\s+\"\"\"(.*?)(?:\"\"\"|\n)",
                          texts[script.stem], re.M | re.S)
    shell = stage / f"{src.name}{FMI3_SUFFIX}_slave.py"
    shell.write_text(FMI3_SHELL.format(name=src.name, script=script.name,
                                       model_module=renamed[script.stem],
                                       doc=(doc_match.group(1).strip() if doc_match else src.name)))
    return [shell] + staged


#: the FMU's entry that names the sources it was built from (sources_digest)
SOURCES_ENTRY = "resources/cdvsim_sources.sha256"


def sources_digest(name: str, fmi_version: int = 2) -> str:
    """SHA-256 of the FMU's sources (its script, its modules and the loader's files, by name
    and content) and of the FMI version: what ensure_fmu compares with the digest the FMU
    carries. By content, not by time: two installs of the project (two venvs, an upgrade and a
    downgrade) share the per-user build folder, and an FMU newer than another tree's sources
    is not built from them."""
    h = hashlib.sha256(f"FMI {fmi_version}\0".encode())
    for f in sorted(_source(name).files() + [LOADER_DIR / f for f in LOADER_FILES]):
        h.update(f.relative_to(FMUS_DIR).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def built_from(fmu: Path) -> str | None:
    """The sources digest an FMU built here carries, or None (not such an FMU, unreadable)."""
    try:
        with zipfile.ZipFile(fmu) as zf:
            return zf.read(SOURCES_ENTRY).decode("ascii")
    except (OSError, KeyError, zipfile.BadZipFile, UnicodeDecodeError):
        return None


def ensure_fmu(name: str, cache_dir: Path) -> Path:
    """The FMU `name` (FMI 2.0) in cache_dir, (re)built when missing or built from other
    sources than this tree's (sources_digest)."""
    return ensure_fmus([name], cache_dir)[name]


@functools.lru_cache(maxsize=None)
def _project_version() -> str:
    """The installed distribution's version, once per process: read off the name of its
    `cdvsim-<version>.dist-info` folder beside the package (importing importlib.metadata
    costs 35-70 ms, a tenth of a short `cdvsim run`), else importlib.metadata's answer."""
    found = sorted(Path(__file__).resolve().parent.parent.parent.glob("cdvsim-*.dist-info"))
    if len(found) == 1:
        return found[0].name[len("cdvsim-"):-len(".dist-info")]
    try:
        from importlib.metadata import version
        return version("cdvsim")
    except Exception:  # pragma: no cover - not installed
        return "dev"


def default_build_dir() -> Path:
    """Where `run`, `reproduce`, `bench` and `sweep` keep the FMUs they build on demand.

    `$CDVSIM_BUILD_DIR` if set; else `<repo>/build/fmus` when running from a source checkout
    (the folder above master/ holds pyproject.toml); else a per-user cache folder,
    `$XDG_CACHE_HOME/cdvsim/fmus/<version>` (default `~/.cache/cdvsim/fmus/<version>`).
    """
    env = os.environ.get("CDVSIM_BUILD_DIR")
    if env:
        return Path(env).expanduser()
    root = Path(__file__).resolve().parent.parent
    if (root / "pyproject.toml").is_file():
        return root / "build" / "fmus"
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "cdvsim" / "fmus" / _project_version()


def ensure_fmus(names, cache_dir: Path | None = None) -> dict[str, Path]:
    """ensure_fmu for several names, into the default build folder: the ones to (re)build in
    one build process (one interpreter start and loader compilation for all: three FMUs 0.76 s
    against 0.63 s each)."""
    d = Path(cache_dir) if cache_dir is not None else default_build_dir()
    names = list(dict.fromkeys(names))
    stale = [n for n in names if built_from(d / f"{n}.fmu") != sources_digest(n)]
    if stale:
        build_all(d, stale)
    return {n: d / f"{n}.fmu" for n in names}


if __name__ == "__main__":  # python -m cdvsim.master.build OUT_DIR [FLAGS] NAME... (build_all)
    _out = Path(sys.argv[1])
    _flags = [a for a in sys.argv[2:] if a.startswith("--")]
    _fmi = int(next((a.split("=", 1)[1] for a in _flags if a.startswith("--fmi-version=")), 2))
    for _name in [a for a in sys.argv[2:] if not a.startswith("--")]:
        _build_here(_name, _out, fmi_version=_fmi, loader="--no-loader" not in _flags)
