"""The run recorder: everything that crosses the wire, into rotating, crash-safe MCAP files.

Trajectory chunks, weights and update manifests are kept as the exact msgpack bytes that were
published (channels registered with their ``proto/`` schemas), so ``moddec replay`` can feed them
to a learner again; the learner's status, events and heartbeats are also written as JSON under
the same schemas so that Foxglove can plot and list them. Zenoh callbacks only enqueue; one thread
writes. Files rotate by size and age; each is ``.partial`` until finished (see mcap_file).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from moddec.common.recording.mcap_file import ChannelSpec, McapFileWriter
from moddec.common.wire.keys import Keys
from moddec.common.wire.session import SessionConfig, open_session

log = logging.getLogger("moddec.recorder")

# (the key it comes from, topic, file encoding, schema name, schema file, as JSON for Foxglove)
STREAMS = [
    (lambda k: k.traj(), "/traj/chunk", "msgpack", "moddec.TrajChunk", "traj_chunk.v1.schema.json", False),
    (lambda k: k.weights, "/weights", "msgpack", "moddec.Weights", "weights.v1.schema.json", False),
    (lambda k: k.updates, "/updates", "msgpack", "moddec.Update", "update.v1.schema.json", False),
    (lambda k: k.status("learner"), "/learner/status", "json", "moddec.LearnerStatus", "learner_status.v1.schema.json", True),
    (lambda k: k.events(), "/events", "json", "moddec.Event", "event.v1.schema.json", True),
    (lambda k: k.heartbeat(), "/heartbeat", "json", "moddec.Heartbeat", "heartbeat.v1.schema.json", True),
]


def _json_safe(x):
    """NaN and infinities become null: JSON has no such numbers and Foxglove refuses them."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


@dataclass(frozen=True)
class RecorderConfig:
    run: str = "default"
    out: str = "outputs/recordings"
    rotate_bytes: int = 256 * 1024 * 1024
    rotate_s: float = 600.0
    session: SessionConfig = field(default_factory=SessionConfig)


class Recorder:
    def __init__(self, cfg: RecorderConfig) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run)
        self.stop = threading.Event()
        self.queue: queue.Queue = queue.Queue()
        self.files: list[Path] = []
        self.counts: dict[str, int] = {s[1]: 0 for s in STREAMS}
        self._writer: McapFileWriter | None = None
        self.error: str | None = None

    def _open(self) -> None:
        index = len(self.files)
        path = Path(self.cfg.out) / f"{self.cfg.run}-{time.strftime('%Y%m%d-%H%M%S')}-{index:04d}.mcap"
        self._writer = McapFileWriter(path, [ChannelSpec(t, enc, name, f) for _, t, enc, name, f, _ in STREAMS])
        self._writer.metadata("moddec.recording", {"run": self.cfg.run, "index": index, "started": time.time()})
        self._opened_at, self._bytes = time.monotonic(), 0
        self.files.append(path)

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            log.info("finished %s", self._writer.path)
            self._writer = None

    def _write(self, topic: str, as_json: bool, t_ns: int, payload: bytes) -> None:
        if self._writer is None or self._bytes > self.cfg.rotate_bytes or time.monotonic() - self._opened_at > self.cfg.rotate_s:
            self._close()
            self._open()
        if as_json:
            try:
                payload = json.dumps(_json_safe(msgpack.unpackb(payload, raw=False)), allow_nan=False).encode()
            except Exception:  # not ours to judge: garbage is recorded as such on the raw channels only
                return
        self._writer.write(topic, t_ns, payload)
        self._bytes += len(payload)
        self.counts[topic] += 1

    def _drain(self) -> None:
        while True:  # until the end marker, which run() enqueues after the subscribers are gone
            item = self.queue.get()
            if item is None:
                return
            try:
                self._write(*item)
            except OSError as e:  # a full disk: keep what is written (salvageable), say so, stop
                self.error = (f"recording stopped: {e}; {self._writer.partial if self._writer else ''} keeps what was "
                              f"written (`moddec demos salvage FILE` makes it a valid file)")
                log.error(self.error)
                if self._writer is not None:
                    self._writer.abandon()
                    self._writer = None
                self.stop.set()
                return

    def run(self) -> int:
        session = open_session(self.cfg.session)
        try:
            subs = []
            for key_of, topic, _, _, _, as_json in STREAMS:
                def enqueue(sample, topic=topic, as_json=as_json):
                    self.queue.put((topic, as_json, time.time_ns(), sample.payload.to_bytes()))
                subs.append(session.declare_subscriber(key_of(self.keys), enqueue))
            writer = threading.Thread(target=self._drain, name="mcap-writer")
            writer.start()
            log.info("recording run %s into %s", self.cfg.run, self.cfg.out)
            self.stop.wait()
            for s in subs:
                s.undeclare()
            self.queue.put(None)
            writer.join()
            if self.error is None:
                self._close()
        finally:
            session.close()
        log.info("recorded %s in %d file(s)", ", ".join(f"{n} {t}" for t, n in self.counts.items()), len(self.files))
        return 1 if self.error else 0
