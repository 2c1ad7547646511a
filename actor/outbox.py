"""An actor's published chunks that the learner has not yet acknowledged durably: kept until it
has, published again when it seems not to have them, bounded in memory and on disk, and counted
whenever one has to go.

Delivery is at least once: a chunk is written to the spool (when there is one) before it is
published, so a killed actor's successor finds it and publishes it again; the learner
de-duplicates by (actor, incarnation, seq), so each step is used once. The learner's
acknowledgements say, per incarnation, how far it has *received* every chunk and how far it holds
every chunk *durably* (checkpointed). A chunk is forgotten once durable; it is published again
when an acknowledgement that arrived ``resend_grace_s`` after it was (last) published still does
not list it as received, with an exponential back-off per chunk so that a learner busy refusing
(``backlog``) is not flooded.

The spool is ``<spool>/<training>/<incarnation>/<seq>.chunk``: one folder per training (the
learner's random id, carried by its weights), so chunks never cross from one training to another
that reuses the run id. Pure Python and files, no transport: tested without Zenoh.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from moddec.common.wire.messages import Ack

log = logging.getLogger("moddec.actor")


@dataclass
class Entry:
    incarnation: str
    seq: int
    size: int
    sent_at: float           # when it was last published (-inf: recovered from the spool, never by us)
    attempts: int = 0        # publications after the first
    payload: bytes | None = None   # None: only in the spool
    path: Path | None = None


@dataclass(frozen=True)
class OutboxConfig:
    memory_bytes: int = 64 * 1024 * 1024    # chunk bytes kept in memory (older ones live only in the spool)
    disk_bytes: int = 512 * 1024 * 1024     # chunk bytes in the spool; beyond it the oldest are dropped
    resend_grace_s: float = 2.0             # how long a chunk may take to arrive before it counts as missing
    resend_max_s: float = 30.0              # the longest back-off between two publications of one chunk


class Outbox:
    def __init__(self, cfg: OutboxConfig, spool: Path | None, training: str) -> None:
        self.cfg, self.training = cfg, training
        self.spool = None if spool is None else Path(spool) / training
        self.entries: OrderedDict[tuple[str, int], Entry] = OrderedDict()   # oldest first
        self.memory = self.disk = 0
        self.resent = self.dropped = self.abandoned = 0
        self.final = False                  # the learner said training has ended
        self.last_ack_at: float | None = None
        self.marks: dict[str, Ack] = {}     # the latest acknowledgement's marks per incarnation

    def __len__(self) -> int:
        return len(self.entries)

    # ---- in -------------------------------------------------------------------------------------
    def add(self, incarnation: str, seq: int, payload: bytes, t: float) -> None:
        """A chunk about to be published: into the spool first (a kill from now on loses nothing), then memory."""
        e = Entry(incarnation, seq, len(payload), t, payload=payload)
        if self.spool is not None:
            e.path = self.spool / incarnation / f"{seq:09d}.chunk"
            e.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = e.path.with_suffix(".tmp")
            try:
                tmp.write_bytes(payload)
                tmp.replace(e.path)
                self.disk += e.size
            except OSError as err:   # a full disk: the chunk lives in memory only
                log.warning("spool: cannot write %s (%s); keeping it in memory only", e.path.name, err)
                tmp.unlink(missing_ok=True)
                e.path = None
        self.entries[(incarnation, seq)] = e
        self.memory += e.size
        self._bound()

    def recover(self) -> int:
        """Chunks an earlier incarnation of this actor left in the spool: publish them again at the
        first chance. Spool folders of other trainings are deleted (their chunks abandoned)."""
        if self.spool is None:
            return 0
        for other in self.spool.parent.glob("*"):
            if other.is_dir() and other != self.spool:
                n = sum(1 for _ in other.glob("*/*.chunk"))
                self.abandoned += n
                shutil.rmtree(other, ignore_errors=True)
                if n:
                    log.info("spool: %d chunks of another training (%s) abandoned", n, other.name)
        found = 0
        for path in sorted(self.spool.glob("*/*.chunk")):
            try:
                seq, size = int(path.stem), path.stat().st_size
            except (ValueError, OSError):
                continue
            key = (path.parent.name, seq)
            if key not in self.entries:
                self.entries[key] = Entry(path.parent.name, seq, size, float("-inf"), path=path)
                self.disk += size
                found += 1
        for tmp in self.spool.glob("*/*.tmp"):
            tmp.unlink(missing_ok=True)
        self.tidy()
        self._bound()
        return found

    # ---- acknowledgements -------------------------------------------------------------------------
    def acknowledge(self, training: str, final: bool, acks: dict[str, Ack], t: float) -> list[bytes]:
        """Apply one acknowledgement message (this actor's streams of it); returns the payloads to
        publish again now."""
        if training != self.training:
            return []
        self.final, self.last_ack_at, self.marks = final, t, acks
        resend = []
        for key, e in list(self.entries.items()):
            mark = acks.get(e.incarnation, Ack(-1, -1))
            if e.seq <= mark.durable:
                self._forget(key)
            elif e.seq > mark.received and t - e.sent_at >= self._backoff(e):
                payload = self._payload(key)
                if payload is not None:
                    e.sent_at, e.attempts = t, e.attempts + 1
                    self.resent += 1
                    resend.append(payload)
        return resend

    def delivered(self) -> bool:
        """The latest acknowledgement lists every chunk as received (maybe not yet durable: those
        stay in the spool until a later start of this actor hears that they are)."""
        return all(e.seq <= self.marks.get(e.incarnation, Ack(-1, -1)).received for e in self.entries.values())

    def hopeless(self) -> bool:
        """Training has ended and the learner, having had the time to receive what is left, has not."""
        return self.final and self.last_ack_at is not None and all(
            e.sent_at + self.cfg.resend_grace_s <= self.last_ack_at for e in self.entries.values())

    def _backoff(self, e: Entry) -> float:
        return min(self.cfg.resend_max_s, self.cfg.resend_grace_s * 2 ** e.attempts) if e.attempts else self.cfg.resend_grace_s

    def abandon(self) -> int:
        """Give up on everything left (training has ended); returns how many chunks that was."""
        n = len(self.entries)
        for key in list(self.entries):
            self._forget(key)
        self.abandoned += n
        return n

    # ---- bounds -----------------------------------------------------------------------------------
    def _payload(self, key) -> bytes | None:
        e = self.entries[key]
        if e.payload is not None:
            return e.payload
        try:
            return e.path.read_bytes()
        except OSError:
            log.warning("spool: %s vanished; chunk %s/%d dropped", e.path, e.incarnation, e.seq)
            self._forget(key)
            self.dropped += 1
            return None

    def _forget(self, key) -> None:
        e = self.entries.pop(key)
        if e.payload is not None:
            self.memory -= e.size
        if e.path is not None:
            e.path.unlink(missing_ok=True)
            self.disk -= e.size

    def _bound(self) -> None:
        """Memory over its bound: the oldest payloads leave memory (dropped if not spooled); the
        spool over its bound: the oldest chunks are dropped."""
        for key, e in list(self.entries.items()):
            if self.memory <= self.cfg.memory_bytes:
                break
            if e.payload is None:
                continue
            if e.path is None:
                self._forget(key)
                self.dropped += 1
            else:
                e.payload = None
                self.memory -= e.size
        for key, e in list(self.entries.items()):
            if self.disk <= self.cfg.disk_bytes:
                break
            if e.path is not None:
                self._forget(key)
                self.dropped += 1

    def tidy(self) -> None:
        """Remove the spool's emptied incarnation folders."""
        if self.spool is not None and self.spool.is_dir():
            for d in self.spool.iterdir():
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()

    def counts(self) -> dict:
        return {"unacked": len(self.entries), "resent": self.resent, "dropped": self.dropped, "abandoned": self.abandoned}


def default_spool(root: str | os.PathLike, run: str, actor: str) -> Path:
    return Path(root) / run / actor
