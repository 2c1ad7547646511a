"""The learner's own record of the weight versions it published: an append-only file, written
and synced before each publish, so that the learner knows its versions from durable state and
never from what a message claims.

A restarted learner resumes from its checkpoint, which may be older than its last published
version (``--checkpoint-every`` above 1, or a crash between checkpoint and publish). The journal
says how far it had published; the learner continues past that, so versions only increase, and
data collected with the lost versions is stale. A chunk claiming a version beyond the journal was
never made by this learner and is refused.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


class VersionJournal:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def highest(self) -> int:
        """The highest version recorded (-1 when none). A torn last line (a crash mid-write) is
        ignored; any other unreadable line is an error naming the file."""
        if not self.path.exists():
            return -1
        lines = self.path.read_text().splitlines()
        top = -1
        for i, line in enumerate(lines):
            try:
                entry = json.loads(line)
                version = entry["version"]
                if not isinstance(version, int) or version < 0:
                    raise ValueError(f"version {version!r}")
            except (ValueError, KeyError, TypeError) as e:
                if i == len(lines) - 1:
                    break
                raise ValueError(f"{self.path}: line {i + 1} is not a version record ({e})") from None
            top = max(top, version)
        return top

    def record(self, version: int, checksum: str) -> None:
        """Append one published version and make it durable (an OSError such as a full disk reaches the caller)."""
        with open(self.path, "a") as f:
            f.write(json.dumps({"version": version, "checksum": checksum, "time": time.time()}) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def reset(self) -> None:
        """A fresh start in the same folder: earlier versions belong to another training."""
        self.path.unlink(missing_ok=True)
