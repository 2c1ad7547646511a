"""The house's layers: ``moddec.common`` is the floor (it imports nothing above it), ``moddec.learner``
and ``moddec.actor`` stand on it, the command line (``moddec.*`` outside those) on top; no module
imports, directly or through others, a module that imports it back. Every import counts, also those
inside functions: a cycle hidden in a function body is still a cycle.

The packaging half: pyproject.toml lists every source folder under the one ``moddec`` namespace."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = {"moddec.common": ROOT / "common", "moddec.actor": ROOT / "actor", "moddec.learner": ROOT / "learner",
           "moddec": ROOT / "moddec"}
# what each layer may import (besides itself and third-party code)
ALLOWED = {"moddec.common": ("moddec.common",),
           "moddec.learner": ("moddec.common", "moddec.learner"),
           "moddec.actor": ("moddec.common", "moddec.actor"),
           "moddec": ("moddec",)}


def _modules() -> dict[str, Path]:
    mods = {}
    for prefix, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([prefix, *parts])] = path
    return mods


MODULES = _modules()


def _layer(module: str) -> str:
    for prefix in ("moddec.common", "moddec.actor", "moddec.learner"):
        if module == prefix or module.startswith(prefix + "."):
            return prefix
    return "moddec"


def _imports(module: str, path: Path) -> set[str]:
    """The project modules that ``module`` imports anywhere in its body."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        for name in names:
            while name and name not in MODULES:  # `import a.b.c` of a symbol path: the module that holds it
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def test_no_module_imports_a_layer_above_its_own():
    upward = []
    for module, targets in GRAPH.items():
        allowed = ALLOWED[_layer(module)]
        for target in targets:
            if not any(target == a or target.startswith(a + ".") for a in allowed):
                upward.append(f"{module} imports {target}")
    assert not upward, "imports that point up or sideways:\n" + "\n".join(sorted(upward))


def test_no_import_cycles():
    # Tarjan's strongly connected components; a component of more than one module is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_checker_sees_imports_inside_functions_and_relative_ones(tmp_path):
    # the walker must not miss the imports it exists to find
    assert "moddec.common.scenarios" in GRAPH["moddec.cli"]
    assert any(t.startswith("moddec.common") for t in GRAPH["moddec.learner.trainer"])


def test_pyproject_lists_every_source_folder_under_the_moddec_namespace():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    folders = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    folders |= {m.rpartition(".")[0] for m in MODULES if m.count(".") > 1 or m.startswith("moddec.")}
    folders = {f for f in folders if f in MODULES or any(m.startswith(f + ".") for m in MODULES)}
    assert folders - listed == set(), f"source folders missing from pyproject's packages: {sorted(folders - listed)}"
    assert all(name == "moddec" or name.startswith("moddec.") for name in listed)
    mapping = cfg["package-dir"]
    for prefix, folder in FOLDERS.items():
        assert (ROOT / mapping[prefix]).resolve() == folder.resolve()


def test_the_built_wheel_holds_only_the_moddec_namespace_with_its_schemas(tmp_path):
    import subprocess
    import sys
    import zipfile

    import shutil

    had_build = (ROOT / "build").exists()
    try:
        subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet", str(ROOT),
                        "-w", str(tmp_path / "dist")], check=True, capture_output=True, cwd=tmp_path)
    finally:
        if not had_build:  # setuptools builds in the source tree: leave no stale copies of the modules there
            shutil.rmtree(ROOT / "build", ignore_errors=True)
    (wheel,) = (tmp_path / "dist").glob("moddec-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        z.extractall(tmp_path / "site")
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"moddec"}, top
    schemas = {p.name for p in (ROOT / "proto").glob("*.json")}
    assert schemas and all(f"moddec/proto/{s}" in names for s in schemas)
    # from the unpacked wheel alone (not this checkout): the schemas load, and there is no `common` to import
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from moddec.common import proto; "
            "assert proto.schema('traj_chunk.v1.schema.json')['title']; "
            "import importlib.util; print(importlib.util.find_spec('common'))")
    out = subprocess.run([sys.executable, "-I", "-c", code, str(tmp_path / "site")], capture_output=True, text=True,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None"


def test_acting_imports_neither_torch_nor_scipy_interpolate():
    """An actor, an evaluation and the rule-based stack act in numpy: torch (about 2 s of an
    actor's start) and scipy.interpolate stay out of their import graph."""
    import subprocess
    import sys

    code = ("import sys; import moddec.actor.service, moddec.common.evaluation, moddec.common.wire.messages; "
            "print(' '.join(m for m in ('torch', 'scipy.interpolate') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported by acting: {out.stdout.strip()}"
