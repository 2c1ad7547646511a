"""The versioned schemas in ``proto/``: one place that knows where they live and how they are named."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

PROTO_DIR = Path(__file__).resolve().parent.parent / "proto"


@lru_cache(maxsize=None)
def schema_text(file: str) -> bytes:
    """The schema file's bytes, as registered in MCAP recordings."""
    path = PROTO_DIR / file
    if not path.is_file():
        raise FileNotFoundError(f"schema {file} not found in {PROTO_DIR}")
    return path.read_bytes()


def schema(file: str) -> dict:
    return json.loads(schema_text(file))
