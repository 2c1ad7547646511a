"""Shared by the tests that run the distributed system: free ports, waiting, and a Zenoh client
that watches a run's events, heartbeats and learner status."""

from __future__ import annotations

import socket
import time

from moddec.common.wire.keys import Keys
from moddec.common.wire.messages import decode
from moddec.common.wire.session import SessionConfig, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, poll: float = 0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Monitor:
    """A client of the run that keeps every event, the latest heartbeat per actor and the learner status."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.keys = Keys(run)
        self.session = open_session(SessionConfig(connect=(endpoint,)))
        self.events, self.heartbeats, self.status, self.versions = [], {}, {}, []
        self.subs = [self.session.declare_subscriber(self.keys.events(), self._event),
                     self.session.declare_subscriber(self.keys.heartbeat(), self._beat),
                     self.session.declare_subscriber(self.keys.status("learner"), self._status)]

    def _event(self, s):
        self.events.append((time.monotonic(), decode(s.payload.to_bytes(), "event")))

    def _beat(self, s):
        hb = decode(s.payload.to_bytes(), "heartbeat")
        self.heartbeats[hb["actor"]] = hb

    def _status(self, s):
        self.status = decode(s.payload.to_bytes(), "learner_status")
        self.versions.append((time.monotonic(), self.status["version"]))

    def event(self, name, actor=None, after=0.0):
        return next((t for t, e in self.events if e["event"] == name and (actor is None or e["actor"] == actor)
                     and t >= after), None)

    def version(self) -> int:
        return self.status.get("version", -1)

    def close(self):
        self.session.close()
