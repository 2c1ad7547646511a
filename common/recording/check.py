"""Does a recording hold only what its schemas allow? Every message of every MCAP file is read with
the official reader (``mcap.reader``) and validated against the JSON Schema its own channel
registered (msgpack or JSON as the channel says), so the check needs nothing but the file."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import msgpack
from jsonschema import Draft202012Validator
from mcap.reader import make_reader


@dataclass
class RecordingCheck:
    files: int = 0
    messages: Counter = field(default_factory=Counter)     # per channel
    invalid: list = field(default_factory=list)            # (file, channel, log time, what is wrong)

    @property
    def ok(self) -> bool:
        return self.files > 0 and not self.invalid


@lru_cache(maxsize=64)
def _validator(schema_bytes: bytes) -> Draft202012Validator:
    return Draft202012Validator(json.loads(schema_bytes))


def check_recordings(paths: list[Path], max_reported: int = 20) -> RecordingCheck:
    """Validate every message of the MCAP files under ``paths`` (files or folders)."""
    files = sorted(f for p in paths for f in ([p] if Path(p).is_file() else Path(p).glob("*.mcap")))
    out = RecordingCheck(files=len(files))
    for f in files:
        with open(f, "rb") as fh:
            for schema, channel, msg in make_reader(fh).iter_messages():
                out.messages[channel.topic] += 1
                try:
                    doc = (json.loads(msg.data) if channel.message_encoding == "json"
                           else msgpack.unpackb(msg.data, raw=False))
                    if schema is None or schema.encoding != "jsonschema":
                        raise ValueError("no JSON Schema registered for the channel")
                    error = next(iter(_validator(bytes(schema.data)).iter_errors(doc)), None)
                    if error is not None:
                        where = "/".join(str(p) for p in error.path) or "(top level)"
                        raise ValueError(f"at {where}: {error.message[:160]}")
                except Exception as e:   # json, msgpack and schema errors alike
                    if len(out.invalid) < max_reported:
                        out.invalid.append((f.name, channel.topic, msg.log_time, str(e)))
                    else:
                        out.invalid.append(None)
    return out
