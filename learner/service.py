"""The distributed learner: the single-process trainer's update, fed by remote actors over Zenoh.

Chunks arrive on ``moddec/<run>/traj/*`` into a bounded FIFO read by a thread of its own (never
slow work in a Zenoh callback); ``ChunkIntake`` validates, de-duplicates and rejects stale data;
the main loop takes a batch of at least ``batch`` steps, calls ``Trainer.learn`` (the very update
the single-process trainer calls), checkpoints, then publishes the new weights, the update's
manifest and its status. Checkpointing before publishing means a restarted learner rarely
loses an update; every published version is also written to an append-only journal
(``versions.jsonl`` in the run folder) before it goes out, so should updates have been lost anyway
(``--checkpoint-every`` above 1), the restarted learner continues past the journal's last version:
versions only increase, data collected with the lost ones is stale, and the learner learns this
from its own durable state, never from what a chunk claims (a chunk stamped with a version the
learner has not published is refused as ``future_version``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from moddec.common.algorithms import get_algorithm
from moddec.common.batch import concat_batches
from moddec.common.progress import Stages, progress as progress_display
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import DEFAULT_RUN, Keys
from moddec.common.wire.messages import command_callback, encode, message, now, weights_message
from moddec.common.wire.session import SessionConfig, open_session
from moddec.common.wire.signals import exit_on_signals, stop_on_signals
from moddec.learner.intake import ChunkIntake, IntakeConfig
from moddec.learner.journal import VersionJournal
from moddec.learner.trainer import Trainer, TrainConfig, check_dataset

log = logging.getLogger("moddec.learner")

STAGE_UNITS = {"demonstrations": "episode", "inferring decisions": "episode", "warm start": "epoch"}
# the trainer's preparation stages as the status names them
PHASES = {"demonstrations": "collecting_demonstrations", "inferring decisions": "inferring_decisions",
          "warm start": "pre_training"}


@dataclass(frozen=True)
class LearnerServiceConfig:
    train: TrainConfig = field(default_factory=lambda: TrainConfig(envs=0, checkpoint_every=1))
    run: str = DEFAULT_RUN
    max_lag: int = field(default=IntakeConfig.max_lag, metadata={
        "help": "Policy versions a chunk may lag behind and still be used."})
    queue: int = 1024              # chunks buffered between Zenoh and the intake thread
    resume: bool = field(default=True, metadata={
        "help": "Continue from the run folder's checkpoint when it exists (--no-resume: start afresh)."})
    stop_actors_when_done: bool = True
    session: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        if not get_algorithm(self.train.algo).has_rollouts:
            raise ValueError(f"the distributed learner trains from actors' rollouts; {self.train.algo!r} has none")
        if self.train.envs != 0:
            object.__setattr__(self, "train", dataclasses.replace(self.train, envs=0))


class LearnerService:
    def __init__(self, cfg: LearnerServiceConfig) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run)
        self.stop = threading.Event()
        self._checkpoint_now = threading.Event()
        ckpt = Path(cfg.train.out) / "checkpoint.pt"
        self.resumed = cfg.resume and ckpt.exists()
        # cheap: the slow preparation (demonstrations, inferred decisions, warm start) runs in run(),
        # with the status already served, its stages reported through self.stages
        self.stages = Stages(units=STAGE_UNITS)
        check_dataset(cfg.train)   # a missing or incomplete --dataset is an error now, not after connecting
        self.trainer = Trainer(cfg.train, resume=ckpt if self.resumed else None, on_progress=self.stages)
        self.intake = ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, cfg.train.algo, cfg.run, cfg.max_lag))
        self.journal = VersionJournal(Path(cfg.train.out) / "versions.jsonl")
        self.version = -1              # known once prepared (a resumed learner's comes from its checkpoint)
        self.state = "starting"
        self.started = time.monotonic()
        self.prepared = False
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
                       target_steps=self.cfg.train.steps, time=now(), phase=self.phase(),
                       last={k: v for k, v in last.items() if isinstance(v, (int, float))}, **self.intake.summary())

    def phase(self) -> dict:
        """What the learner is doing, how far it is and about how long it has left (eta_s: None when
        it cannot tell), for ``moddec status learner`` from the first second on."""
        if not self.prepared:
            stage = self.stages.phase()
            if stage is not None:
                return {**stage, "name": PHASES.get(stage["name"], stage["name"].replace(" ", "_"))}
            return {"name": "preparing" if self.state == "starting" else self.state, "done": 0, "total": 0,
                    "unit": "", "elapsed_s": round(time.monotonic() - self.started, 1), "eta_s": None}
        done, total = self.trainer.env_steps, self.cfg.train.steps
        name = {"waiting": "waiting_for_chunks"}.get(self.state, self.state)
        eta = (total - done) / self.steps_per_s if self.steps_per_s > 0 and name == "training" else None
        return {"name": name, "done": done, "total": total, "unit": "step",
                "elapsed_s": round(time.monotonic() - self.started, 1), "eta_s": None if eta is None else round(eta, 1)}

    def _reply_status(self, query) -> None:
        """The status queryable: served from the start (while preparing, a fresh status per query)."""
        query.reply(query.key_expr, self.latest_status if self.prepared else encode(self.status()))

    def _prepare(self) -> None:
        """The trainer's slow steps; the status (served meanwhile) names each with its progress."""
        log.info("preparing: demonstrations%s", ", inferred decisions and warm start" if
                 self.cfg.train.uses_inferred_decisions else "")
        with exit_on_signals():   # minutes of collection: SIGTERM exits at once
            self.trainer.prepare()
        self.version = self.trainer.checkpoint_extra.get("weights_version", self.trainer.learner.updates)
        if not self.resumed:
            self.journal.reset()
        published = self.journal.highest()
        if published > self.version:  # published before a crash, but not in the checkpoint
            self._jump(published)
        self.state = "waiting"
        self.latest_status = encode(self.status())
        self.prepared = True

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
                self.intake.offer(sample.payload.to_bytes(), self.version, str(sample.key_expr))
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
        """Version past ``lost`` (published before a crash, not in the checkpoint: the journal says
        so); data collected with anything older is stale."""
        checkpointed = self.version
        self.version = lost + 1
        self.intake.floor = self.version
        self.trainer.checkpoint_extra["weights_version"] = self.version
        self._event("version_jump", f"the journal has version {lost}, the checkpoint {checkpointed}: now {self.version}")

    def _publish_weights(self, pub) -> None:
        """The current weights, journalled (durably) before they go out."""
        self.latest_weights = self._weights()
        self.journal.record(self.version, self.latest_checksum)
        pub.put(self.latest_weights)

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, progress=None) -> int:
        cfg, tr = self.cfg, self.trainer
        self.session = open_session(cfg.session)
        writer = own_progress = None
        try:
            s = self.session
            status_q = s.declare_queryable(self.keys.status("learner"), self._reply_status)
            self._prepare()
            stop_on_signals(self.stop)
            writer = tr.open_writer(tensorboard=True)
            if progress is None:   # log lines in a container, a bar in a terminal
                progress = own_progress = progress_display(total=tr.iterations, initial=tr.iteration, desc="training",
                                                           unit="update")
            token = s.liveliness().declare_token(self.keys.alive("learner"))
            weights_pub = s.declare_publisher(self.keys.weights, congestion_control=zenoh.CongestionControl.BLOCK)
            status_pub = s.declare_publisher(self.keys.status("learner"))
            updates_pub = s.declare_publisher(self.keys.updates, congestion_control=zenoh.CongestionControl.BLOCK)
            traj_sub = s.declare_subscriber(self.keys.traj(), zenoh.handlers.FifoChannel(cfg.queue))
            self.latest_weights, self.latest_status = self._weights(), encode(self.status())
            queryables = [s.declare_queryable(self.keys.weights, lambda q: q.reply(q.key_expr, self.latest_weights)),
                          status_q]
            others = [s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive),
                      s.declare_subscriber(self.keys.control("learner"), command_callback(
                          {"stop": self.stop.set, "checkpoint": self._checkpoint_now.set}, log))]
            reader = threading.Thread(target=self._read_chunks, args=(traj_sub,), name="chunk-intake", daemon=True)
            reader.start()
            self._event("learner_resumed" if self.resumed else "learner_started",
                        f"version {self.version}, {tr.env_steps} steps, target {cfg.train.steps}")
            self._publish_weights(weights_pub)
            last_status = 0.0
            while tr.iteration < tr.iterations and not self.stop.is_set():
                if self._checkpoint_now.is_set():
                    self._checkpoint_now.clear()
                    tr.checkpoint()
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
                self._publish_weights(weights_pub)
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
            if own_progress is not None:
                own_progress.close()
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
    """The process entry point: SIGTERM exits while preparing, then stops after the update in hand."""
    return LearnerService(cfg).run(progress)
