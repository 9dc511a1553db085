"""Every third-party module that the installed package imports unconditionally is one of its
declared dependencies (pyproject.toml [project] dependencies), so that `pip install .` on a
fresh machine runs every command. (A fresh clone's `cdvsim robustness` failed after its 682
runs on `import scipy`: scipy was only in the test extra, which the CI's install includes.)
Imports inside `try: ... except ImportError` are optional and not counted."""
from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: import names of the declared distributions where they differ from the distribution's name
IMPORT_NAMES = {"dask[distributed]": {"dask", "distributed"}}


def _declared() -> set[str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    out = set()
    for d in deps:
        name = re.split(r"[<>=!~ ;]", d, maxsplit=1)[0].strip()
        out |= IMPORT_NAMES.get(name, {name.split("[")[0].replace("-", "_").lower()})
    return out


def _optional(node, parents) -> bool:
    for p in parents:
        if isinstance(p, ast.Try) and node in ast.walk(ast.Module(body=p.body, type_ignores=[])):
            for h in p.handlers:
                names = ([h.type] if not isinstance(h.type, ast.Tuple) else h.type.elts) if h.type else []
                if any(isinstance(n, ast.Name) and n.id in ("ImportError", "ModuleNotFoundError")
                       for n in names):
                    return True
    return False


def _imports(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    stack = [(tree, [])]
    while stack:
        node, parents = stack.pop()
        for child in ast.iter_child_nodes(node):
            stack.append((child, parents + [node]))
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if not _optional(node, parents):
            for n in names:
                yield n.split(".")[0], node.lineno


def test_unconditional_imports_are_declared_dependencies():
    declared = _declared()
    own = {p.stem for p in ROOT.glob("fmus/**/*.py")} | {"cdvsim"}
    missing = []
    for path in sorted(list(ROOT.glob("master/**/*.py")) + list(ROOT.glob("fmus/**/*.py"))):
        for mod, line in _imports(path):
            if mod in sys.stdlib_module_names or mod in own or mod.startswith("{"):
                continue
            if mod.lower() not in declared:
                missing.append(f"{path.relative_to(ROOT)}:{line}: {mod}")
    assert not missing, "imported but not a declared dependency: " + ", ".join(missing)
