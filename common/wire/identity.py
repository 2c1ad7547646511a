"""Who this process is, for ids and log names. Inside a container with host networking the host
name is the host's (every replica would share it), so the container's own id is used instead."""

from __future__ import annotations

import re
import socket
from functools import lru_cache

_CONTAINER = re.compile(r"/docker/containers/([0-9a-f]{64})/")


@lru_cache(maxsize=None)
def container_id() -> str | None:
    """This container's short id (12 hex digits, as Docker shows it), or None outside Docker."""
    try:
        with open("/proc/self/mountinfo") as fh:
            m = _CONTAINER.search(fh.read())
    except OSError:
        return None
    return m.group(1)[:12] if m else None


def process_name() -> str:
    return container_id() or socket.gethostname()
