"""The run recorder: everything that crosses the wire, into rotating, crash-safe MCAP files.

A recording holds what the run accepted: every message is checked first (``wire.validate``: its
kind, its schema field by field, the run, and that a chunk's or heartbeat's sender is the one its
key names), so each typed channel holds only messages that its own schema says are valid. Trajectory
chunks, weights and update manifests are kept as the exact msgpack bytes that were published, so
``moddec replay`` can feed them to a learner again; the learner's status, events and heartbeats are
also written as JSON under the same schemas so that Foxglove can plot and list them. Anything
refused goes, raw and with its reason, to ``/rejected`` (``proto/rejected.v1``): nothing that
arrived is lost, and nothing invalid poses as valid. Zenoh callbacks only enqueue; one thread
checks and writes. Files rotate by size and age; each is ``.partial`` until finished (see mcap_file).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


from moddec.common.recording.mcap_file import ChannelSpec, McapFileWriter
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import DEFAULT_RUN, Keys
from moddec.common.wire.messages import WireError, encode, message, now
from moddec.common.wire.session import SessionConfig, open_session
from moddec.common.wire.validate import check_message, rejected_record

log = logging.getLogger("moddec.recorder")

@dataclass(frozen=True)
class Stream:
    key: Callable[[Keys], str]   # the key expression it is subscribed on
    topic: str                   # the MCAP channel
    kind: str                    # the message type, whose proto/ schema the channel carries
    as_json: bool                # re-encoded as JSON (Foxglove plots and lists those), else the exact bytes

    @property
    def encoding(self) -> str:
        return "json" if self.as_json else "msgpack"

    @property
    def schema_name(self) -> str:
        return "moddec." + "".join(w.capitalize() for w in self.kind.split("_"))


STREAMS = [
    Stream(lambda k: k.traj(), "/traj/chunk", "traj_chunk", False),
    Stream(lambda k: k.weights, "/weights", "weights", False),
    Stream(lambda k: k.updates, "/updates", "update", False),
    Stream(lambda k: k.status("learner"), "/learner/status", "learner_status", True),
    Stream(lambda k: k.events(), "/events", "event", True),
    Stream(lambda k: k.heartbeat(), "/heartbeat", "heartbeat", True),
    Stream(lambda k: k.acks, "/acks", "ack", True),
]
STREAM = {s.topic: s for s in STREAMS}
REJECTED = ChannelSpec("/rejected", "msgpack", "moddec.Rejected", "rejected.v1.schema.json")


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
    run: str = DEFAULT_RUN
    out: str = field(default="outputs/recordings", metadata={"help": "Folder of the MCAP files."})
    rotate_bytes: int = 256 * 1024 * 1024   # start a new file after this many bytes ...
    rotate_s: float = field(default=600.0, metadata={"help": "... or after this many seconds."})

    @property
    def rotate_mb(self) -> int:
        return self.rotate_bytes // (1024 * 1024)
    session: SessionConfig = field(default_factory=SessionConfig)


class Recorder:
    def __init__(self, cfg: RecorderConfig) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run)
        self.stop = threading.Event()
        self.queue: queue.Queue = queue.Queue()
        self.files: list[Path] = []
        self.counts: dict[str, int] = {s.topic: 0 for s in STREAMS} | {REJECTED.topic: 0}
        self.rejected: Counter = Counter()   # refused messages by reason
        self._writer: McapFileWriter | None = None
        self.error: str | None = None
        self._counts_lock = threading.Lock()   # the writer counts, the status queryable reads

    def _open(self) -> None:
        index = len(self.files)
        path = Path(self.cfg.out) / f"{self.cfg.run}-{time.strftime('%Y%m%d-%H%M%S')}-{index:04d}.mcap"
        self._writer = McapFileWriter(path, [ChannelSpec(s.topic, s.encoding, s.schema_name, f"{s.kind}.v1.schema.json")
                                             for s in STREAMS] + [REJECTED])
        self._writer.metadata("moddec.recording", {"run": self.cfg.run, "index": index, "started": time.time()})
        self._opened_at, self._bytes = time.monotonic(), 0
        self.files.append(path)

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            log.info("finished %s", self._writer.path)
            self._writer = None

    def _write(self, topic: str, key: str, t_ns: int, payload: bytes) -> None:
        if self._writer is None or self._bytes > self.cfg.rotate_bytes or time.monotonic() - self._opened_at > self.cfg.rotate_s:
            self._close()
            self._open()
        stream = STREAM[topic]
        try:
            msg = check_message(stream.kind, payload, key, self.cfg.run, LAYOUT.size, LAYOUT_VERSION)
            if stream.as_json:
                payload = json.dumps(_json_safe(msg), allow_nan=False).encode()
        except (WireError, TypeError, ValueError) as e:  # TypeError: bytes where the JSON channel needs text
            with self._counts_lock:
                self.rejected[e.reason if isinstance(e, WireError) else "invalid"] += 1
            topic, payload = REJECTED.topic, rejected_record(self.cfg.run, key, topic, e, payload, t_ns / 1e9)
        self._writer.write(topic, t_ns, payload)
        self._bytes += len(payload)
        with self._counts_lock:
            self.counts[topic] += 1

    def status(self) -> dict:
        state = "error" if self.error else "stopped" if self.stop.is_set() else "recording"
        with self._counts_lock:
            messages, rejected = dict(self.counts), dict(self.rejected)
        return message("recorder_status", self.cfg.run, state=state, files=len(self.files),
                       current=str(self._writer.path) if self._writer is not None else None,
                       messages=messages, rejected=rejected,
                       bytes=getattr(self, "_bytes", 0), error=self.error, time=now())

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
            for stream in STREAMS:
                def enqueue(sample, topic=stream.topic):
                    self.queue.put((topic, str(sample.key_expr), time.time_ns(), sample.payload.to_bytes()))
                subs.append(session.declare_subscriber(stream.key(self.keys), enqueue))
            status_q = session.declare_queryable(self.keys.status("recorder"),
                                                 lambda q: q.reply(q.key_expr, encode(self.status())))
            writer = threading.Thread(target=self._drain, name="mcap-writer")
            writer.start()
            log.info("recording run %s into %s", self.cfg.run, self.cfg.out)
            self.stop.wait()
            for s in subs + [status_q]:
                s.undeclare()
            self.queue.put(None)
            writer.join()
            if self.error is None:
                self._close()
        finally:
            session.close()
        log.info("recorded %s in %d file(s)", ", ".join(f"{n} {t}" for t, n in self.counts.items()), len(self.files))
        return 1 if self.error else 0
