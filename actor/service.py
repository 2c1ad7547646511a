"""An actor: one PyBullet scene driven by the latest policy it has, publishing its experience.

It reuses the trainer's Collector unchanged (GENERATE-TRAJ through the modular stack for LBM),
so a chunk is exactly a segment the single-process trainer would have collected. Weights are
fetched from the learner's queryable on start and then taken from pushes, only between chunks,
so every step of a chunk is stamped with the one version it was collected with. Heartbeats go out
from the simulation loop itself: a loop that stops stops them, which is how the watchdog tells a
hung actor from a live one. Each heartbeat carries the actor's state (``STATES``, in order): the
watchdog judges start-up (connecting, waiting for the learner's first weights, building the scene)
by time-outs of its own and only the ``running`` state by simulation progress.

Every chunk goes through an ``Outbox`` (spooled on disk, then published) and stays there until
the learner acknowledges it as durably held; the learner's acknowledgements (``acks``) also say
what it has received, and what it has not is published again. On a stop the actor waits up to
``drain_s`` for its last chunks' acknowledgements; once the learner has said training has ended,
what is still unacknowledged is abandoned (and counted), otherwise it stays in the spool for the
next start of this actor.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from moddec.actor.outbox import Outbox, OutboxConfig, default_spool
from moddec.common.collector import Collector
from moddec.common.models.acting import ActingPolicy
from moddec.common.scenarios import expand_scenarios
from moddec.common.stack.observation import LAYOUT_VERSION
from moddec.common.stack.rollout import check_schedule
from moddec.common.wire.keys import DEFAULT_RUN, Keys, check_name
from moddec.common.wire.messages import (ChunkId, TrajChunk, WireError, command_callback, decode, decode_acks, encode,
                                         encode_chunk, message, now, policy_from_weights)
from moddec.common.wire.session import SessionConfig, open_session
from moddec.common.wire.signals import stop_on_signals

log = logging.getLogger("moddec.actor")

# what an actor reports in its heartbeats, in the order it passes through them
STATES = ("starting", "waiting_weights", "building_scene", "running", "stopping")


@dataclass(frozen=True)
class ActorConfig:
    run: str = DEFAULT_RUN
    actor_id: str = "actor-0"
    index: int = field(default=0, metadata={"help": "Which scenario of the mix this actor drives; part of its episode seeds."})
    restart: int = 0                   # how many times this actor slot was restarted (seeds, incarnation)
    scenarios: tuple[str, ...] = ("single_lane_following",)
    seed: int = 0
    chunk_steps: int = field(default=128, metadata={"help": "Steps per published chunk (a segment of the trainer's kind)."})
    hold: int = field(default=1, metadata={"help": "LBM: a new decision every N ticks (the learner's --hold)."})
    commit: int = field(default=20, metadata={"help": "LBM: committed decisions, N ticks at most (the learner's --commit)."})
    max_chunks: int | None = field(default=None, metadata={"help": "Stop after this many chunks (tests, benchmarks)."})
    weights_query_s: float = 2.0       # while waiting for the first weights: how long one query waits for the
    weights_retry_s: float = 0.5       # learner's answer (a busy host answers late), and the pause between queries
    heartbeat_s: float = 1.0           # at most this long between heartbeats while running
    debug_commands: bool = field(default=False, metadata={
        "help": "Obey the `hang` command: the simulation loop blocks while the process and its Zenoh session live on "
                "(fault-injection tests and `moddec soak`; never in production)."})
    health_file: str | None = field(default="/tmp/moddec-actor.alive", metadata={
        "help": "Rewritten with every heartbeat, with the state (container healthchecks, `moddec status actor`)."})
    spool_dir: str | None = field(default="/tmp/moddec-spool", metadata={
        "help": "Where unacknowledged chunks are kept on disk (<dir>/<run>/<actor>/...), so that a restarted actor "
                "publishes what its predecessor could not deliver; '' keeps them in memory only."})
    drain_s: float = field(default=20.0, metadata={
        "help": "On stopping, how long to wait for the learner to acknowledge the last chunks."})
    outbox: OutboxConfig = field(default_factory=OutboxConfig)
    session: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        check_name("actor id", self.actor_id)
        check_schedule(self.hold, self.commit)
        expand_scenarios(self.scenarios)  # unknown names fail here, listing the valid ones

    @property
    def episode_seed(self) -> int:
        """The first episode's seed; restarts never replay an earlier incarnation's episodes."""
        return self.seed * 7919 + self.index + 100_003 * self.restart


class Actor:
    def __init__(self, cfg: ActorConfig) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.incarnation = f"{cfg.restart}.{secrets.token_hex(4)}"
        self.stop = threading.Event()
        self.hang = threading.Event()     # set by the `hang` debug command
        self.state = "starting"
        self.sim_steps = self.chunks_sent = self.episodes = 0
        self.policy: ActingPolicy | None = None
        self.outbox: Outbox | None = None
        self.training = "unknown"         # the learner's training id, from its weights

    # ---- messages -----------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        msg = message(
            "heartbeat", self.cfg.run, actor=self.cfg.actor_id, incarnation=self.incarnation, pid=os.getpid(),
            state=self.state, sim_steps=self.sim_steps, chunks_sent=self.chunks_sent, last_seq=self.chunks_sent - 1,
            episodes=self.episodes, policy_version=self.policy.version if self.policy else -1, time=now(),
            **(self.outbox.counts() if self.outbox is not None else {}))
        self.hb_pub.put(encode(msg))
        self._last_beat = time.monotonic()
        if self.cfg.health_file:  # its age says the loop lives, its content what it does (`moddec status actor`)
            tmp = Path(f"{self.cfg.health_file}.{os.getpid()}.tmp")  # local actors may share one file
            tmp.write_text(json.dumps({k: msg[k] for k in ("actor", "state", "sim_steps", "chunks_sent", "policy_version")}))
            tmp.replace(self.cfg.health_file)

    def _enter(self, state: str) -> None:
        """A new state, announced at once: the watchdog's clock for it starts with this heartbeat."""
        self.state = state
        self._heartbeat()
        log.info("%s: %s", self.cfg.actor_id, state.replace("_", " "))

    def _policy_from(self, payload: bytes) -> ActingPolicy | None:
        try:
            msg = decode(payload, "weights")
            policy = policy_from_weights(msg, LAYOUT_VERSION, seed=self.cfg.episode_seed)
        except WireError as e:
            log.warning("ignoring weights: %s", e)
            return None
        if self.outbox is None:
            self.training = str(msg.get("training") or "unknown")
        return policy

    def _on_acks(self, sample) -> None:
        """Zenoh's thread: keep the newest acknowledgement readable (the loop applies it)."""
        try:
            self._acks = (*decode_acks(sample.payload.to_bytes(), self.cfg.run, self.cfg.actor_id), time.monotonic())
        except WireError as e:
            log.warning("ignoring acks: %s", e)

    def _serve_outbox(self) -> None:
        """Apply the newest acknowledgement: forget what is durable, publish again what is missing."""
        acks, self._acks = self._acks, None
        if acks is not None and self.outbox is not None:
            for payload in self.outbox.acknowledge(*acks):
                self.traj_pub.put(payload)

    def _drain(self) -> None:
        """Stopping: wait (beating) until the learner has received the last chunks; once it says
        training has ended, abandon (and count) what it will never take. Received but not yet
        durable chunks stay in the spool: a later start of this actor forgets or resends them."""
        if self.outbox is None:
            return
        end = time.monotonic() + self.cfg.drain_s
        while len(self.outbox) and time.monotonic() < end:
            self._serve_outbox()
            if self.outbox.delivered() or self.outbox.hopeless():
                break
            if time.monotonic() - self._last_beat > self.cfg.heartbeat_s:
                self._heartbeat()
            time.sleep(0.05)
        if self.outbox.final and len(self.outbox):
            log.warning("%s: %d chunks abandoned (training ended before the learner took them)", self.cfg.actor_id,
                        self.outbox.abandon())
        elif len(self.outbox):
            where = f"in {self.outbox.spool} for the next start" if self.outbox.spool else "nowhere (no spool)"
            log.info("%s: %d chunks not yet durable at the learner%s; kept %s", self.cfg.actor_id, len(self.outbox),
                     "" if self.outbox.delivered() else f" (not all received within {self.cfg.drain_s:.0f} s)", where)
        self.outbox.tidy()
        self._heartbeat()

    def _fetch_weights(self) -> ActingPolicy:
        """The learner's latest weights, asking again until it answers (it may start after us)."""
        self._enter("waiting_weights")
        while not self.stop.is_set():
            self._heartbeat()
            for reply in self.session.get(self.keys.weights, timeout=self.cfg.weights_query_s):
                if reply.ok is not None and (p := self._policy_from(reply.ok.payload.to_bytes())) is not None:
                    return p
            self.stop.wait(self.cfg.weights_retry_s)
        raise SystemExit(0)

    def _newest_pushed(self) -> None:
        """Adopt the newest pushed weights (the ring keeps only the last push), if newer than ours."""
        sample = self.weights_sub.try_recv()
        if sample is not None and (p := self._policy_from(sample.payload.to_bytes())) is not None \
                and p.version > self.policy.version:
            self.policy.adopt(p)

    def _tick(self) -> None:
        """After every simulation step: count it, and beat about once a second even within a long chunk."""
        if self.hang.is_set():   # a stuck simulation loop: no step, no heartbeat, the session and token live on
            log.warning("%s: hanging on command", self.cfg.actor_id)
            self.stop.wait()
        self.sim_steps += 1
        if time.monotonic() - self._last_beat > self.cfg.heartbeat_s:
            self._serve_outbox()
            self._heartbeat()

    # ---- the loop -----------------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.cfg
        scenario = expand_scenarios(cfg.scenarios)
        scenario = scenario[cfg.index % len(scenario)]
        self.session = open_session(cfg.session)
        try:
            self.token = self.session.liveliness().declare_token(self.keys.alive(cfg.actor_id))
            self.hb_pub = self.session.declare_publisher(self.keys.heartbeat(cfg.actor_id))
            self._enter("starting")
            self.traj_pub = self.session.declare_publisher(self.keys.traj(cfg.actor_id),
                                                           congestion_control=zenoh.CongestionControl.BLOCK)
            self._acks = None
            subs = [self.session.declare_subscriber(self.keys.acks, self._on_acks)]
            # only the newest push matters: a ring of one never blocks Zenoh's thread
            self.weights_sub = self.session.declare_subscriber(self.keys.weights, zenoh.handlers.RingChannel(1))
            on_command = command_callback({"stop": self.stop.set, **({"hang": self.hang.set} if cfg.debug_commands else {})},
                                          log)
            subs += [self.session.declare_subscriber(self.keys.control(t), on_command)
                     for t in ("actors", cfg.actor_id)]
            self.policy = self._fetch_weights()
            spool = default_spool(cfg.spool_dir, cfg.run, cfg.actor_id) if cfg.spool_dir else None
            self.outbox = Outbox(cfg.outbox, spool, self.training)
            if found := self.outbox.recover():
                log.info("%s: %d unacknowledged chunks of earlier incarnations found in the spool", cfg.actor_id, found)
            self._enter("building_scene")   # one blocking call: no heartbeat until it returns
            collector = Collector(scenario, self.policy, seed=cfg.episode_seed, hold=cfg.hold, commit=cfg.commit)
            self._enter("running")
            log.info("%s (%s) driving %s with weights v%d", cfg.actor_id, self.incarnation, scenario.label, self.policy.version)
            while not self.stop.is_set() and (cfg.max_chunks is None or self.chunks_sent < cfg.max_chunks):
                self._newest_pushed()
                episode = collector.episode - 1
                segment = collector.collect(cfg.chunk_steps, on_tick=self._tick)
                self.episodes += len(segment.episodes)
                chunk = TrajChunk(cfg.run, ChunkId(cfg.actor_id, self.incarnation, self.chunks_sent), episode,
                                  self.policy.version, self.policy.algorithm.name, scenario.label, LAYOUT_VERSION,
                                  segment.batch, segment.episodes)
                payload = encode_chunk(chunk)
                self.outbox.add(self.incarnation, self.chunks_sent, payload, time.monotonic())
                self.traj_pub.put(payload)
                self.chunks_sent += 1
                self._serve_outbox()
                self._heartbeat()
            self._enter("stopping")
            self._drain()
            collector.close()
            for s in subs:
                s.undeclare()
            self.token.undeclare()
            return 0
        finally:
            self.session.close()


def run_actor(cfg: ActorConfig) -> int:
    """The process entry point: SIGTERM and SIGINT finish the chunk being collected, then exit 0."""
    actor = Actor(cfg)
    stop_on_signals(actor.stop)
    start = time.monotonic()
    code = actor.run()
    log.info("%s stopped after %d chunks, %d steps, %.0f s", cfg.actor_id, actor.chunks_sent, actor.sim_steps,
             time.monotonic() - start)
    return code
