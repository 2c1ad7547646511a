"""What computed a result: hashes of the code's syntax trees, so that a cached or finished result
is reused only by the code that made it (comments, docstrings and layout do not count)."""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path


def source_hash(source: str) -> str:
    """The hash of a module's syntax tree without its docstrings: comments, docstrings and layout
    do not change it, code does."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest()


def import_closure(start: str, within: tuple[str, ...]) -> dict[str, Path]:
    """The modules of the packages ``within`` that running module ``start`` can import: its imports
    wherever they stand (at the top or inside a function), theirs, and the packages above each (their
    ``__init__`` runs first), transitively; module name -> source file. ``start`` itself is followed
    but counts only if it lies ``within``. Read from the syntax trees: nothing is imported."""
    import importlib.util

    def inside(name: str) -> bool:
        return any(name == w or name.startswith(w + ".") for w in within)

    def source(name: str) -> Path | None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):      # a name imported from a module, not a module
            return None
        return Path(spec.origin) if spec is not None and spec.origin and spec.origin.endswith(".py") else None

    found: dict[str, Path] = {}
    seen, todo = set(), [start]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        path = source(name)
        if path is None:
            continue
        if inside(name):
            found[name] = path
            todo.extend(".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                todo.extend(a.name for a in node.names if inside(a.name))
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                if inside(base):
                    todo.append(base)
                    todo.extend(f"{base}.{a.name}" for a in node.names)   # from a package import a module
    return found


def closure_hash(start: str, within: tuple[str, ...]) -> str:
    """16 hex digits over the syntax trees of ``import_closure(start, within)``: the code that running
    ``start`` can reach, and only that (a module it never imports cannot change what it computes)."""
    h = hashlib.sha256()
    for name, path in sorted(import_closure(start, within).items()):
        h.update(name.encode())
        h.update(source_hash(path.read_text()).encode())
    return h.hexdigest()[:16]
