"""Shared by the tests that run the distributed system: free ports, waiting, and a Zenoh client
that watches a run's events, heartbeats and learner status."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

from moddec.common.wire.keys import Keys
from moddec.common.wire.messages import decode
from moddec.common.wire.session import SessionConfig, open_session


def moddec(*args, log: Path) -> subprocess.Popen:
    """``python -m moddec ARGS`` in the background, its output appended to ``log``."""
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", "moddec", *args], stdout=out, stderr=subprocess.STDOUT)


def stop_processes(procs: dict, names: tuple[str, ...] = ("watchdog", "learner", "router"), grace_s: float = 30) -> None:
    """SIGTERM each (in order), SIGKILL what does not exit within ``grace_s``."""
    for name in names:
        p = procs[name]
        if p.poll() is None:
            p.terminate()
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            p.kill()


def print_logs(root: Path, tail: int = 3000) -> None:
    """The end of every log under ``root`` and ``root/logs`` (shown when a test fails)."""
    for f in sorted(root.glob("*.log")) + sorted((root / "logs").glob("*.log")):
        print(f"==== {f.name}\n" + f.read_text()[-tail:])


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

    def __init__(self, endpoint: str, run: str, config_file: str | None = None) -> None:
        self.keys = Keys(run)
        self.session = open_session(SessionConfig(connect=(endpoint,), config_file=config_file))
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

    def query(self, service: str, timeout: float = 5.0) -> dict | None:
        """The status a service serves on its queryable (None: no answer)."""
        for reply in self.session.get(self.keys.status(service), timeout=timeout):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), f"{service}_status")
        return None

    def close(self):
        self.session.close()


def synthetic_chunk(run: str, actor: str, seq: int, version: int = 0, algo: str = "e2e", steps: int = 8,
                    incarnation: str = "0.x", seed: int = 0) -> bytes:
    """A well-formed chunk of random steps (what an intruder who knows the format could send)."""
    import numpy as np

    from moddec.common.batch import Batch
    from moddec.common.stack.decision import DecisionSpace
    from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
    from moddec.common.wire.messages import ChunkId, TrajChunk, encode_chunk

    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((steps, LAYOUT.size)).astype(np.float32)
    dones = np.zeros(steps, bool)
    dones[-1] = True
    if algo == "lbm":
        sizes = DecisionSpace().sizes
        actions = np.stack([rng.integers(0, k, steps) for k in sizes], 1)
        log_prob, masks = np.full((steps, len(sizes)), -1.0, np.float32), [np.ones((steps, k), bool) for k in sizes]
    else:
        actions, log_prob, masks = rng.uniform(-1, 1, (steps, 2)).astype(np.float32), np.full((steps, 2), -1.0, np.float32), None
    batch = Batch(obs, actions, log_prob, rng.uniform(-1, 1, (steps, 2)).astype(np.float32), np.array([0]), dones,
                  np.zeros(steps, bool), [""] * steps, obs, masks)
    return encode_chunk(TrajChunk(run, ChunkId(actor, incarnation, seq), 0, version, algo, "crossroad_merge@25",
                                  LAYOUT_VERSION, batch, []))

