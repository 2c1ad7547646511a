"""The distributed learner: the single-process trainer's update, fed by remote actors over Zenoh.

Chunks arrive on ``moddec/<run>/traj/*`` into a bounded FIFO read by a thread of its own (never
slow work in a Zenoh callback); ``ChunkIntake`` validates, de-duplicates and rejects stale data;
the main loop takes a batch of at least ``batch`` steps, calls ``Trainer.learn`` (the very update
the single-process trainer calls), checkpoints, then publishes the new weights, the update's
manifest and its status. Checkpointing before publishing means a restarted learner never
publishes a version below one it published before; and should updates have been lost anyway
(``--checkpoint-every`` above 1), chunks stamped with versions it never published make it jump
past them, so versions still only increase and actors adopt the new weights.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from moddec.common.batch import concat_batches
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import Keys
from moddec.common.wire.messages import WireError, command_callback, decode, encode, message, now, weights_message
from moddec.common.wire.session import SessionConfig, open_session
from moddec.common.wire.signals import exit_on_signals, stop_on_signals
from moddec.learner.intake import ChunkIntake, IntakeConfig
from moddec.learner.trainer import Trainer, TrainConfig

log = logging.getLogger("moddec.learner")


@dataclass(frozen=True)
class LearnerServiceConfig:
    train: TrainConfig = field(default_factory=lambda: TrainConfig(envs=0, checkpoint_every=1))
    run: str = "default"
    max_lag: int = 3               # policy versions a chunk may lag behind and still be used
    queue: int = 1024              # chunks buffered between Zenoh and the intake thread
    resume: bool = True            # continue from <out>/checkpoint.pt when it exists
    stop_actors_when_done: bool = True
    resume_listen_s: float = 2.0   # on resume, listen this long to heartbeats for versions lost in a crash
    session: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        if self.train.algo not in ("lbm", "e2e"):
            raise ValueError(f"the distributed learner trains lbm or e2e, not {self.train.algo!r}")
        if self.train.envs != 0:
            object.__setattr__(self, "train", dataclasses.replace(self.train, envs=0))


class LearnerService:
    def __init__(self, cfg: LearnerServiceConfig) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run)
        self.stop = threading.Event()
        self._checkpoint_now = threading.Event()
        ckpt = Path(cfg.train.out) / "checkpoint.pt"
        self.resumed = cfg.resume and ckpt.exists()
        self.trainer = Trainer(cfg.train, resume=ckpt if self.resumed else None)
        self.intake = ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, cfg.train.algo, cfg.run, cfg.max_lag))
        self.version = self.trainer.checkpoint_extra.get("weights_version", self.trainer.learner.updates)
        self.state = "waiting"
        self._rate = (time.monotonic(), self.intake.steps_received)
        self.steps_per_s = 0.0

    # ---- messages -----------------------------------------------------------------------------
    def _weights(self) -> bytes:
        self.latest_checksum, payload = learner_weights(self.trainer.learner, self.cfg.run, self.version)
        return payload

    def status(self) -> dict:
        t, steps = time.monotonic(), self.intake.steps_received
        if t - self._rate[0] >= 1.0:
            self.steps_per_s = (steps - self._rate[1]) / (t - self._rate[0])
            self._rate = (t, steps)
        last = self.trainer.history[-1] if self.trainer.history else {}
        return message("learner_status", self.cfg.run, state=self.state, version=self.version,
                       updates=self.trainer.iteration, env_steps=self.trainer.env_steps,
                       steps_per_s=self.steps_per_s,
                       target_steps=self.cfg.train.steps, time=now(),
                       last={k: v for k, v in last.items() if isinstance(v, (int, float))}, **self.intake.summary())

    def _publish_status(self, pub) -> float:
        """Put the status (and keep it for the queryable); returns when, for the pacing of idle puts."""
        self.latest_status = encode(self.status())
        pub.put(self.latest_status)
        return time.monotonic()

    def _event(self, event: str, detail: str = "", actor: str | None = None) -> None:
        log.info("%s %s %s", event, actor or "", detail)
        self.session.put(self.keys.events("learner"), encode(message("event", self.cfg.run, source="learner", event=event,
                                                                     actor=actor, detail=detail, time=now())))

    def _read_chunks(self, sub) -> None:
        while not self.stop.is_set():
            try:
                sample = sub.recv()
            except Exception:  # the subscriber was undeclared: we are shutting down
                return
            try:
                self.intake.offer(sample.payload.to_bytes(), self.version)
            except Exception:  # never let one message stop the intake: count it and go on
                log.exception("chunk intake failed on a message")
                self.intake.rejected["internal"] += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        actor = self.keys.last_segment(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE and actor != "learner":
            dropped = self.intake.forget(actor)
            if dropped:
                self._event("partial_discarded", f"{dropped} pending steps of a dead actor", actor)

    def _jump(self, lost: int) -> None:
        """Version past ``lost`` (a version published before a crash, not in the checkpoint); data
        collected with anything older is stale."""
        self.version = lost + 1
        self.intake.floor = self.version
        self.trainer.checkpoint_extra["weights_version"] = self.version
        self.latest_weights = self._weights()
        self._event("version_jump", f"actors had version {lost}, lost with a crash: now {self.version}")

    def _skip_lost_versions(self, session) -> None:
        """Before publishing anything after a resume: the versions actors report in their heartbeats."""
        seen: list[int] = []

        def on_beat(sample) -> None:
            try:
                seen.append(decode(sample.payload.to_bytes(), "heartbeat")["policy_version"])
            except WireError:
                pass

        sub = session.declare_subscriber(self.keys.heartbeat(), on_beat)
        time.sleep(self.cfg.resume_listen_s)
        sub.undeclare()
        if seen and max(seen) > self.version:
            self._jump(max(seen))

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, progress=None) -> int:
        cfg, tr = self.cfg, self.trainer
        self.session = open_session(cfg.session)
        writer = tr.open_writer(tensorboard=True)
        try:
            s = self.session
            token = s.liveliness().declare_token(self.keys.alive("learner"))
            weights_pub = s.declare_publisher(self.keys.weights, congestion_control=zenoh.CongestionControl.BLOCK)
            status_pub = s.declare_publisher(self.keys.status("learner"))
            updates_pub = s.declare_publisher(self.keys.updates, congestion_control=zenoh.CongestionControl.BLOCK)
            traj_sub = s.declare_subscriber(self.keys.traj(), zenoh.handlers.FifoChannel(cfg.queue))
            if self.resumed:  # before anything is published or served
                self._skip_lost_versions(s)
            self.latest_weights, self.latest_status = self._weights(), encode(self.status())
            queryables = [s.declare_queryable(self.keys.weights, lambda q: q.reply(q.key_expr, self.latest_weights)),
                          s.declare_queryable(self.keys.status("learner"), lambda q: q.reply(q.key_expr, self.latest_status))]
            others = [s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive),
                      s.declare_subscriber(self.keys.control("learner"), command_callback(
                          {"stop": self.stop.set, "checkpoint": self._checkpoint_now.set}, log))]
            reader = threading.Thread(target=self._read_chunks, args=(traj_sub,), name="chunk-intake", daemon=True)
            reader.start()
            self._event("learner_resumed" if self.resumed else "learner_started",
                        f"version {self.version}, {tr.env_steps} steps, target {cfg.train.steps}")
            weights_pub.put(self.latest_weights)
            last_status = 0.0
            while tr.iteration < tr.iterations and not self.stop.is_set():
                if self._checkpoint_now.is_set():
                    self._checkpoint_now.clear()
                    tr.checkpoint()
                if self.intake.future_max >= self.version:  # actors hold weights of updates lost in a crash
                    self._jump(self.intake.future_max)
                    weights_pub.put(self.latest_weights)
                chunks = self.intake.take(cfg.train.batch, self.version)
                if chunks is None:
                    if time.monotonic() - last_status > 0.5:
                        last_status = self._publish_status(status_pub)
                    time.sleep(0.005)
                    continue
                self.state = "training"
                batch = concat_batches([c.batch for c in chunks])
                row = tr.learn(batch, [e for c in chunks for e in c.episodes])
                row["policy_lag"] = float(sum(self.version - c.policy_version for c in chunks) / len(chunks))
                self.version += 1
                tr.checkpoint_extra["weights_version"] = self.version
                tr.record(row, writer, progress)       # checkpoints (every update by default) before we publish
                self.latest_weights = self._weights()
                weights_pub.put(self.latest_weights)
                updates_pub.put(encode(message("update", cfg.run, version=self.version, steps=len(batch.obs),
                                               chunks=[c.id.as_list() for c in chunks], checksum=self.latest_checksum,
                                               stats={k: v for k, v in row.items() if isinstance(v, (int, float))},
                                               time=now())))
                last_status = self._publish_status(status_pub)
            tr.checkpoint()
            self.state = "done" if tr.iteration >= tr.iterations else "stopping"
            self._publish_status(status_pub)
            self._event("learner_" + self.state, f"version {self.version}, {tr.env_steps} steps")
            if self.state == "done" and cfg.stop_actors_when_done:
                s.put(self.keys.control("actors"), encode(message("command", cfg.run, command="stop", target="actors",
                                                                  time=now())))
            self.stop.set()
            for q in queryables + others:
                q.undeclare()
            token.undeclare()   # the chunk reader is blocked in recv(): closing the session ends it
        finally:
            if writer is not None:
                writer.close()
            self.session.close()
        if tr.history:
            tr.finish()
        return 0


def learner_weights(learner, run: str, version: int) -> tuple[str, bytes]:
    """The learner's policy as a weights message: (its checksum, the encoded bytes)."""
    msg = weights_message(run, version, learner.cfg.algo, learner.policy, learner.norm, learner.cfg.net,
                          learner.obs_size, learner.head_sizes, LAYOUT_VERSION)
    return msg["checksum"], encode(msg)


def run_learner(cfg: LearnerServiceConfig, progress=None) -> int:
    with exit_on_signals():  # building the service may collect demonstrations for minutes: SIGTERM exits
        service = LearnerService(cfg)
    stop_on_signals(service.stop)
    return service.run(progress)
