"""What the learner does with incoming chunks before they reach an update: validate, de-duplicate,
reject stale ones, count everything, and hand out batches. Pure Python, no transport, so every
rule here is tested without Zenoh and the distributed learner and the replay share it.

Nothing a chunk says about itself is believed beyond what the learner knows: its sender must be
the actor its key names (``key_mismatch``), its policy version one the learner has published
(``future_version``: a forged or confused version never moves the learner), and everything a
stream of messages could make grow — the de-duplication state, the backlog, the sequence numbers
ahead of the contiguous mark — has a cap from ``IntakeConfig`` (``capacity``, ``backlog``,
``seq_jump``).

Delivery is at least once, use exactly once: the intake tracks per actor incarnation which
sequence numbers it has *received* (so a resent chunk counts once) and which it is *done with*
(used in an update, stale, dropped, or surplus after training ended). The service checkpoints the
done-with windows (``state``) and acknowledges them only once written, so an acknowledgement
survives a learner crash; chunks received but not yet used are lost with a crash and, never
acknowledged, are resent by their actors to the restarted learner, whose received windows start
from the checkpoint's (``restore``).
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
class SeqWindow:
    """The sequence numbers received from one actor incarnation: all below ``next``, and ``above``."""
    next: int = 0
    above: set = field(default_factory=set)

    def mark(self) -> int:
        """The highest sequence number up to which every one is in the window (-1: none)."""
        return self.next - 1

    def as_list(self) -> list:
        return [self.next, sorted(self.above)]

    @classmethod
    def from_list(cls, x: list) -> "SeqWindow":
        return cls(int(x[0]), set(int(v) for v in x[1]))

    def add(self, seq: int) -> bool:
        """Record ``seq``; False if it was received before."""
        if seq < self.next or seq in self.above:
            return False
        self.above.add(seq)
        while self.next in self.above:
            self.above.remove(self.next)
            self.next += 1
        return True


@dataclass
class IntakeConfig:
    obs_size: int
    layout_version: str
    algo: str
    run: str
    max_lag: int = 3                  # a chunk collected with weights older than version - max_lag is dropped
    max_message_bytes: int = MAX_MESSAGE_BYTES
    max_streams: int = 1024           # actor incarnations whose sequence numbers are tracked at once
    max_seq_ahead: int = 4096         # a sequence number this far past an incarnation's contiguous mark is refused
    max_pending_steps: int = 65_536   # steps waiting for an update (about 140 MB of observations)


@dataclass
class ChunkIntake:
    cfg: IntakeConfig
    rejected: Counter = field(default_factory=Counter)
    actors: dict = field(default_factory=lambda: defaultdict(ActorCounts))
    steps_received: int = 0
    lags: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._pending: list[TrajChunk] = []
        self._pending_n = 0      # steps in self._pending
        self._swept = (-1, -1)   # (version, floor) at which every pending chunk but the newest _unswept was fresh
        self._unswept = 0
        self._seen: dict[tuple[str, str], SeqWindow] = {}      # received
        self._settled: dict[tuple[str, str], SeqWindow] = {}   # received and done with
        self._lock = threading.Lock()
        self.floor = 0           # chunks collected with versions below this are stale whatever the lag
        self.closed = False      # training has ended: what still arrives is acknowledged as surplus
        self.surplus_steps = 0
        self.used_steps = 0
        self.discarded_steps: Counter = Counter()   # received, never used: stale, unfinished_episode

    @property
    def pending_steps(self) -> int:
        with self._lock:
            return self._pending_steps()

    def _pending_steps(self) -> int:
        return self._pending_n

    def _set_pending(self, chunks: list[TrajChunk]) -> None:
        self._pending = chunks
        self._pending_n = sum(len(c.batch.obs) for c in chunks)
        self._unswept = min(self._unswept, len(chunks))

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
            if chunk.policy_version > version:
                self._reject("future_version")   # weights this learner never published: believed by no one
                return None
            window = self._window(chunk.id.actor, chunk.id.incarnation)
            if window is None:
                self._reject("capacity")
                return None
            if chunk.id.seq - window.next > self.cfg.max_seq_ahead:
                self._reject("seq_jump")
                return None
            n = len(chunk.batch.obs)
            if self._pending_steps() + n > self.cfg.max_pending_steps:
                self._reject("backlog")           # not recorded as received: a resend is not a duplicate
                return None
            if not window.add(chunk.id.seq):
                self._reject("duplicate")
                return None
            counts = self.actors[chunk.id.actor]
            counts.chunks += 1             # received: whether or not it is fresh enough to use
            counts.steps += n
            if counts.incarnation != chunk.id.incarnation:
                counts.incarnation, counts.open_episode = chunk.id.incarnation, 0
            counts.episodes += len(chunk.episodes)
            counts.open_episode = max(counts.open_episode, chunk.episode + len(chunk.episodes))
            self.steps_received += n
            if self.closed:
                self.surplus_steps += n
                self._settle(chunk)
                return None
            if not self._fresh(chunk, version):
                self._discard(chunk, "stale")
                return None
            self._pending.append(chunk)
            self._pending_n += n
            self._unswept += 1
            return chunk

    def _discard(self, chunk: TrajChunk, reason: str) -> None:
        self.discarded_steps[reason] += len(chunk.batch.obs)
        self._settle(chunk)

    def _settle(self, chunk: TrajChunk) -> None:
        key = (chunk.id.actor, chunk.id.incarnation)
        self._settled.setdefault(key, SeqWindow()).add(chunk.id.seq)

    def _window(self, actor: str, incarnation: str) -> SeqWindow | None:
        """The incarnation's sequence window; a new one only while fewer than ``max_streams`` are
        tracked, after forgetting, when full, the incarnations that are no longer their actor's latest
        (this one counting as its actor's latest)."""
        key = (actor, incarnation)
        if key in self._seen:
            return self._seen[key]
        if len(self._seen) >= self.cfg.max_streams:
            current = {(a, c.incarnation) for a, c in self.actors.items() if a != actor} | {key}
            self._seen = {k: w for k, w in self._seen.items() if k in current}
            self._settled = {k: w for k, w in self._settled.items() if k in current}
            if len(self._seen) >= self.cfg.max_streams:
                return None
        self._seen[key] = window = SeqWindow()
        return window

    def acknowledged(self) -> dict[tuple[str, str], int]:
        """Per (actor, incarnation): the highest sequence number up to which every chunk was received (-1: none)."""
        with self._lock:
            return {k: w.mark() for k, w in self._seen.items()}

    def settled(self) -> dict[tuple[str, str], int]:
        """Per (actor, incarnation): the highest sequence number up to which every chunk is done with."""
        with self._lock:
            return {k: w.mark() for k, w in self._settled.items()}

    def close(self) -> int:
        """Training has ended: the pending chunks and everything that still arrives are surplus,
        received and acknowledged but never used; returns the pending steps so settled."""
        with self._lock:
            self.closed = True
            steps = self._pending_steps()
            for c in self._pending:
                self._settle(c)
            self._set_pending([])
            self.surplus_steps += steps
            return steps

    def state(self) -> dict:
        """What a checkpoint keeps: the done-with windows and the counts, less the chunks still
        pending (a crash loses those, their actors resend them, and they are counted again)."""
        with self._lock:
            counts = {a: vars(c).copy() for a, c in self.actors.items()}
            for c in self._pending:
                counts[c.id.actor]["chunks"] -= 1
                counts[c.id.actor]["steps"] -= len(c.batch.obs)
            return {"settled": [[a, i, *w.as_list()] for (a, i), w in self._settled.items()],
                    "actors": counts, "steps_received": self.steps_received - self._pending_steps(),
                    "surplus_steps": self.surplus_steps, "used_steps": self.used_steps, "rejected": dict(self.rejected),
                    "discarded_steps": dict(self.discarded_steps)}

    @staticmethod
    def settled_marks(state: dict) -> dict[tuple[str, str], int]:
        """The done-with marks a ``state()`` holds, as ``settled()`` gives them."""
        return {(a, i): SeqWindow.from_list([nxt, above]).mark() for a, i, nxt, above in state["settled"]}

    def restore(self, state: dict) -> None:
        """Continue from a checkpoint's ``state()``: received is what was done with then."""
        with self._lock:
            self._settled = {(a, i): SeqWindow.from_list([nxt, above]) for a, i, nxt, above in state["settled"]}
            self._seen = {k: SeqWindow(w.next, set(w.above)) for k, w in self._settled.items()}
            self.actors.clear()
            self.actors.update({a: ActorCounts(**c) for a, c in state["actors"].items()})
            self.steps_received, self.surplus_steps = state["steps_received"], state["surplus_steps"]
            self.used_steps = state["used_steps"]
            self.rejected.clear()
            self.rejected.update(state["rejected"])
            self.discarded_steps.clear()
            self.discarded_steps.update(state.get("discarded_steps", {}))

    def _fresh(self, chunk: TrajChunk, version: int, count: bool = True) -> bool:
        if version - chunk.policy_version > self.cfg.max_lag or chunk.policy_version < self.floor:
            if count:
                self._reject("stale")
            return False
        return True

    def take(self, steps: int, version: int, max_steps: int | None = None) -> list[TrajChunk] | None:
        """Chunks totalling at least ``steps`` steps in arrival order, once that many are pending,
        and, given ``max_steps``, as many more of the pending ones as fit within that many steps;
        chunks that went stale while waiting are dropped (and counted) here."""
        with self._lock:
            self._sweep(version)
            total, cut = 0, None
            for i, c in enumerate(self._pending):
                n = len(c.batch.obs)
                if cut is not None and (max_steps is None or total + n > max_steps):
                    break
                total += n
                if total >= steps:
                    cut = i + 1
            if cut is None:
                return None
            out = self._pending[:cut]
            self._pending, self._pending_n = self._pending[cut:], self._pending_n - total
            self._unswept = min(self._unswept, len(self._pending))
            for c in out:
                self._settle(c)
            self.used_steps += total
            self.lags = (self.lags + [version - c.policy_version for c in out])[-1000:]
            return out

    def _sweep(self, version: int) -> None:
        """Drop (and count) the pending chunks that are stale at ``version``: all of them when the
        version or the floor moved since the last sweep, otherwise only those that arrived since."""
        start = len(self._pending) - self._unswept if (version, self.floor) == self._swept else 0
        stale = [c for c in self._pending[start:] if not self._fresh(c, version, count=False)]
        if stale:
            for c in stale:
                self._reject("stale")
                self._discard(c, "stale")
            gone = {id(c) for c in stale}
            self._set_pending([c for c in self._pending if id(c) not in gone])
        self._swept, self._unswept = (version, self.floor), 0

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
            for c in self._pending:
                if id(c) in drop:
                    self._discard(c, "unfinished_episode")
            self._set_pending([c for c in self._pending if id(c) not in drop])
            if drop:
                self.rejected["unfinished_episode"] += len(drop)
            return steps

    def summary(self) -> dict:
        with self._lock:  # the reader thread adds actors and counts while the main loop reports
            lags = self.lags[-1000:]
            return {"rejected": dict(self.rejected), "steps_received": self.steps_received,
                    "pending_steps": self._pending_steps(), "surplus_steps": self.surplus_steps,
                    "used_steps": self.used_steps, "discarded_steps": dict(self.discarded_steps),
                    "actors": {a: vars(c).copy() for a, c in self.actors.items()},
                    "lag": {"mean": float(sum(lags) / len(lags)) if lags else 0.0, "max": max(lags) if lags else 0}}
