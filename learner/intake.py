"""What the learner does with incoming chunks before they reach an update: validate, de-duplicate,
reject stale ones, count everything, and hand out batches. Pure Python, no transport, so every
rule here is tested without Zenoh and the distributed learner and the replay share it.
"""

from __future__ import annotations

import threading
from collections import Counter, defaultdict
from dataclasses import dataclass, field

from moddec.common.wire.messages import MAX_MESSAGE_BYTES, TrajChunk, WireError, decode_chunk
from moddec.common.wire.validate import sender_of


@dataclass
class ActorCounts:
    chunks: int = 0
    steps: int = 0
    incarnation: str = ""
    episodes: int = 0
    open_episode: int = 0     # index of the episode the latest chunk ended in (not finished yet)


@dataclass
class IntakeConfig:
    obs_size: int
    layout_version: str
    algo: str
    run: str
    max_lag: int = 3                  # a chunk collected with weights older than version - max_lag is dropped
    max_version_jump: int = 10_000    # chunks from at most this many versions ahead can make the learner jump
    max_message_bytes: int = MAX_MESSAGE_BYTES


@dataclass
class ChunkIntake:
    cfg: IntakeConfig
    rejected: Counter = field(default_factory=Counter)
    actors: dict = field(default_factory=lambda: defaultdict(ActorCounts))
    steps_received: int = 0
    lags: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._pending: list[TrajChunk] = []
        self._seen: set[tuple[str, str, int]] = set()
        self._lock = threading.Lock()
        self.floor = 0           # chunks collected with versions below this are stale whatever the lag
        self.future_max = -1     # the highest version seen that this learner never published

    @property
    def pending_steps(self) -> int:
        with self._lock:
            return self._pending_steps()

    def _pending_steps(self) -> int:
        return sum(len(c.batch.obs) for c in self._pending)

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def offer(self, payload: bytes, version: int, key: str | None = None) -> TrajChunk | None:
        """Accept one message that arrived on ``key`` (a trajectory key, ``moddec/<run>/traj/<actor>``),
        or count why not. Without a key (a replay of recorded chunks) the sender is not checked."""
        try:
            chunk = decode_chunk(payload, self.cfg.obs_size, self.cfg.layout_version, self.cfg.max_message_bytes)
        except WireError as e:
            self._reject(e.reason)
            return None
        with self._lock:
            if chunk.run != self.cfg.run:
                self._reject("other_run")
                return None
            if key is not None and sender_of(key, "traj") != chunk.id.actor:
                self._reject("key_mismatch")   # the payload names another actor than the key it came on
                return None
            if chunk.algo != self.cfg.algo:
                self._reject("other_algo")
                return None
            key = (chunk.id.actor, chunk.id.incarnation, chunk.id.seq)
            if key in self._seen:
                self._reject("duplicate")
                return None
            self._seen.add(key)
            n = len(chunk.batch.obs)
            counts = self.actors[chunk.id.actor]
            counts.chunks += 1             # received: whether or not it is fresh enough to use
            counts.steps += n
            if counts.incarnation != chunk.id.incarnation:
                counts.incarnation, counts.open_episode = chunk.id.incarnation, 0
            counts.episodes += len(chunk.episodes)
            counts.open_episode = max(counts.open_episode, chunk.episode + len(chunk.episodes))
            self.steps_received += n
            if not self._fresh(chunk, version):
                return None
            self._pending.append(chunk)
            return chunk

    def _fresh(self, chunk: TrajChunk, version: int) -> bool:
        if chunk.policy_version > version:
            self._reject("unknown_version")   # weights this learner never published (updates lost in a crash)
            if chunk.policy_version - version <= self.cfg.max_version_jump:  # farther is no lost update: ignore
                self.future_max = max(self.future_max, chunk.policy_version)
            return False
        if version - chunk.policy_version > self.cfg.max_lag or chunk.policy_version < self.floor:
            self._reject("stale")
            return False
        return True

    def take(self, steps: int, version: int) -> list[TrajChunk] | None:
        """Chunks totalling at least ``steps`` steps in arrival order, once that many are pending;
        chunks that went stale while waiting are dropped (and counted) here."""
        with self._lock:
            self._pending = [c for c in self._pending if self._fresh(c, version)]
            total, cut = 0, None
            for i, c in enumerate(self._pending):
                total += len(c.batch.obs)
                if total >= steps:
                    cut = i + 1
                    break
            if cut is None:
                return None
            out, self._pending = self._pending[:cut], self._pending[cut:]
            self.lags = (self.lags + [version - c.policy_version for c in out])[-1000:]
            return out

    def forget(self, actor: str) -> int:
        """Drop the pending chunks of a departed actor's unfinished episode (chunks of its finished
        episodes stay usable; a chunk that also holds the end of the previous episode goes with
        it); returns the steps dropped."""
        with self._lock:
            counts = self.actors.get(actor)
            if counts is None:
                return 0
            # a chunk holds steps of the unfinished episode unless its last step ended an episode
            drop = {id(c) for c in self._pending if c.id.actor == actor and c.id.incarnation == counts.incarnation
                    and c.episode + len(c.episodes) == counts.open_episode and not c.batch.reasons[-1]}
            steps = sum(len(c.batch.obs) for c in self._pending if id(c) in drop)
            self._pending = [c for c in self._pending if id(c) not in drop]
            if drop:
                self.rejected["unfinished_episode"] += len(drop)
            return steps

    def summary(self) -> dict:
        with self._lock:  # the reader thread adds actors and counts while the main loop reports
            lags = self.lags[-1000:]
            return {"rejected": dict(self.rejected), "steps_received": self.steps_received,
                    "pending_steps": self._pending_steps(),
                    "actors": {a: vars(c).copy() for a, c in self.actors.items()},
                    "lag": {"mean": float(sum(lags) / len(lags)) if lags else 0.0, "max": max(lags) if lags else 0}}
