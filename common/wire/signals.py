"""SIGTERM and SIGINT for the services: a graceful stop once running, an exit before that (PID 1
in a container ignores SIGTERM without a handler, and a stop would then wait for SIGKILL)."""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

SIGNALS = (signal.SIGTERM, signal.SIGINT)


def stop_on_signals(stop: threading.Event) -> None:
    for sig in SIGNALS:
        signal.signal(sig, lambda *_: stop.set())


@contextmanager
def exit_on_signals():
    """While starting up: a signal exits at once (status 128 + signal)."""
    for sig in SIGNALS:
        signal.signal(sig, lambda signum, _frame: sys.exit(128 + signum))
    yield
