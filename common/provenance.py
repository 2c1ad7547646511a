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


def code_hash(*packages) -> str:
    """16 hex digits over the syntax trees of every module of ``packages`` (imported packages)."""
    h = hashlib.sha256()
    for pkg in packages:
        root = Path(pkg.__path__[0])
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode())
            h.update(source_hash(f.read_text()).encode())
    return h.hexdigest()[:16]
