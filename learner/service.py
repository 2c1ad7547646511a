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

Acknowledgements (``acks``, about once a second and after every update) tell each actor
incarnation how far the learner has received its chunks and how far it holds them durably: a
chunk is durable once it is done with (used, stale, dropped) and a checkpoint holding that fact
is written, so a crash never loses an acknowledged chunk. When training is done the learner stops
the actors and drains: what still arrives is acknowledged as surplus (``final``) until every actor
has gone or ``drain_s`` has passed. A full disk pauses the learner (nothing is published that is
not written down: checkpoint, journal) and it retries until there is room again.
"""

from __future__ import annotations

import dataclasses
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from moddec.common.algorithms import get_algorithm
from moddec.common.batch import concat_batches
from moddec.common.models.acting import module_params
from moddec.common.progress import Stages, progress as progress_display
from moddec.common.stack.decision import DecisionSpace
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import DEFAULT_RUN, Keys
from moddec.common.wire.messages import Ack, ack_message, command_callback, encode, message, now, weights_message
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
    max_batch: int = field(default=32, metadata={
        "help": "An update takes up to N times --batch steps when that many are waiting and costs about what one "
                "batch's update costs (PPO passes over them epochs/N times, at least once; the discriminator trains on "
                "one batch's number of samples): the update is sized to the incoming rate, and the learner keeps up "
                "with more actors instead of discarding their steps as stale (1: always --batch steps)."})
    queue: int = 1024              # chunks buffered between Zenoh and the intake thread
    resume: bool = field(default=True, metadata={
        "help": "Continue from the run folder's checkpoint when it exists (--no-resume: start afresh)."})
    stop_actors_when_done: bool = True
    drain_s: float = field(default=30.0, metadata={
        "help": "When training is done: how long to keep acknowledging the actors' last chunks while they stop."})
    retry_disk_s: float = 5.0      # a full disk: how often to try writing the checkpoint or journal again
    session: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"--max-batch must be at least 1 (times --batch), got {self.max_batch}")
        if not get_algorithm(self.train.algo).has_rollouts:
            raise ValueError(f"the distributed learner trains from actors' rollouts; {self.train.algo!r} has none")
        if not self.train.safety_masks:
            raise ValueError("--no-safety-masks is for single-process training: the actors mask decisions with the "
                             "stack's safety masks")
        if self.train.junction_safety != DecisionSpace().junction_safety:
            raise ValueError(f"--{'' if self.train.junction_safety else 'no-'}junction-safety is for single-process "
                             "training: the actors mask decisions with the stack's default safety masks")
        if self.train.envs != 0:
            object.__setattr__(self, "train", dataclasses.replace(self.train, envs=0))


class LearnerService:
    def __init__(self, cfg: LearnerServiceConfig) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.run)
        self.stop = threading.Event()
        self._checkpoint_now = threading.Event()
        self._finish_now = threading.Event()   # the `finish` command: done now, as if the target were reached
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
        self.training = ""             # this training's random id (kept in the checkpoint), known once prepared
        self.durable: dict[tuple[str, str], int] = {}   # the done-with marks of the last checkpoint written
        self.final = False             # training has ended: acknowledgements are final
        self.alive_actors: set[str] = set()

    # ---- messages -----------------------------------------------------------------------------
    def _weights(self) -> bytes:
        self.latest_checksum, payload = learner_weights(self.trainer.learner, self.cfg.run, self.version, self.training)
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
        extra = self.trainer.checkpoint_extra
        self.version = extra.get("weights_version", self.trainer.learner.updates)
        self.training = extra.setdefault("training", secrets.token_hex(8))
        if "intake" in extra:           # a resumed learner: what it was done with, and its counts
            self.intake.restore(extra["intake"])
            self.durable = self.intake.settled()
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
        if actor == "learner":
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive_actors.add(actor)
            return
        self.alive_actors.discard(actor)
        if not self.session.info.routers_zid():   # we lost the router, not the actor: its tokens come back
            log.info("%s's token vanished with the router; its pending chunks stay", actor)
            return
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
        self._persist("version journal", lambda: self.journal.record(self.version, self.latest_checksum))
        pub.put(self.latest_weights)

    def _publish_acks(self) -> None:
        """Per actor incarnation: received (in memory) and durable (in the last checkpoint written)."""
        streams = {k: Ack(r, self.durable.get(k, -1)) for k, r in self.intake.acknowledged().items()}
        self.acks_pub.put(encode(ack_message(self.cfg.run, self.training, streams, self.final)))
        self._last_acks = time.monotonic()

    def _checkpoint(self) -> None:
        """A checkpoint with the intake's state; its done-with marks become durable once it is written."""
        state = self.intake.state()
        self.trainer.checkpoint_extra["intake"] = state
        self._persist("checkpoint", self.trainer.checkpoint)
        self.durable = self.intake.settled_marks(state)

    def _persist(self, what: str, write) -> None:
        """``write()``, retried every ``retry_disk_s`` while the disk refuses (full, read-only):
        meanwhile nothing is published but the status and acknowledgements (received, never durable)."""
        failing = None
        while True:
            try:
                write()
                break
            except OSError as e:
                if failing is None:
                    failing, previous = time.monotonic(), self.state
                    self.state = "disk_error"
                    self._event("disk_error", f"{what}: {e}; retrying every {self.cfg.retry_disk_s:g} s")
                if self.stop.is_set():
                    raise
                self._publish_status(self.status_pub)
                self._publish_acks()
                self.stop.wait(self.cfg.retry_disk_s)
        if failing is not None:
            self.state = previous
            self._event("disk_ok", f"{what} written after {time.monotonic() - failing:.0f} s")

    def _drain(self) -> None:
        """Training is done: acknowledge everything received as final until the actors are gone."""
        self.intake.close()
        self.final = True
        end = time.monotonic() + self.cfg.drain_s
        while time.monotonic() < end:
            self.durable = self.intake.settled()
            self._publish_acks()
            if not self.alive_actors:
                break
            time.sleep(0.25)
        self.durable = self.intake.settled()
        self._publish_acks()
        self._publish_status(self.status_pub)
        if self.alive_actors:
            log.info("drain: %s still alive after %.0f s", ", ".join(sorted(self.alive_actors)), self.cfg.drain_s)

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
            self.status_pub = status_pub = s.declare_publisher(self.keys.status("learner"))
            self.acks_pub = s.declare_publisher(self.keys.acks)
            updates_pub = s.declare_publisher(self.keys.updates, congestion_control=zenoh.CongestionControl.BLOCK)
            traj_sub = s.declare_subscriber(self.keys.traj(), zenoh.handlers.FifoChannel(cfg.queue))
            self.latest_weights, self.latest_status = self._weights(), encode(self.status())
            queryables = [s.declare_queryable(self.keys.weights, lambda q: q.reply(q.key_expr, self.latest_weights)),
                          status_q]
            others = [s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive, history=True),
                      s.declare_subscriber(self.keys.control("learner"), command_callback(
                          {"stop": self.stop.set, "checkpoint": self._checkpoint_now.set,
                           "finish": self._finish_now.set}, log))]
            reader = threading.Thread(target=self._read_chunks, args=(traj_sub,), name="chunk-intake", daemon=True)
            reader.start()
            self._event("learner_resumed" if self.resumed else "learner_started",
                        f"version {self.version}, {tr.env_steps} steps, target {cfg.train.steps}")
            self._publish_weights(weights_pub)
            last_status = self._last_acks = 0.0
            # with --max-batch an update may take several batches' steps: the run ends with the steps too
            while tr.iteration < tr.iterations and (cfg.max_batch == 1 or tr.env_steps < cfg.train.steps) \
                    and not self.stop.is_set() and not self._finish_now.is_set():
                if self._checkpoint_now.is_set():
                    self._checkpoint_now.clear()
                    self._checkpoint()
                chunks = self.intake.take(cfg.train.batch, self.version,
                                          cfg.train.batch * cfg.max_batch if cfg.max_batch > 1 else None)
                if chunks is None:
                    if time.monotonic() - last_status > 0.5:
                        last_status = self._publish_status(status_pub)
                    if time.monotonic() - self._last_acks > 1.0:
                        self._publish_acks()
                    time.sleep(0.005)
                    continue
                self.state = "training"
                batch = concat_batches([c.batch for c in chunks])
                row = tr.learn(batch, [e for c in chunks for e in c.episodes])
                row["policy_lag"] = float(sum(self.version - c.policy_version for c in chunks) / len(chunks))
                self.version += 1
                tr.checkpoint_extra["weights_version"] = self.version
                try:
                    tr.record(row, writer, progress, checkpoint=False)
                except OSError as e:   # metrics.csv or TensorBoard on a full disk: the row is lost, not the run
                    log.warning("update %d: metrics not written (%s)", tr.iteration, e)
                if tr.checkpoint_due:
                    self._checkpoint()       # every update by default, and always before we publish
                self._publish_weights(weights_pub)
                updates_pub.put(encode(message("update", cfg.run, version=self.version, steps=len(batch.obs),
                                               chunks=[c.id.as_list() for c in chunks], checksum=self.latest_checksum,
                                               stats={k: v for k, v in row.items() if isinstance(v, (int, float))},
                                               time=now())))
                last_status = self._publish_status(status_pub)
                self._publish_acks()
            self._checkpoint()
            self.state = "done" if tr.iteration >= tr.iterations or self._finish_now.is_set() else "stopping"
            self._publish_status(status_pub)
            self._publish_acks()
            self._event("learner_" + self.state, f"version {self.version}, {tr.env_steps} steps")
            if self.state == "done" and cfg.stop_actors_when_done:
                s.put(self.keys.control("actors"), encode(message("command", cfg.run, command="stop", target="actors",
                                                                  time=now())))
            if self.state == "done":
                self._drain()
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


def learner_weights(learner, run: str, version: int, training: str | None = None) -> tuple[str, bytes]:
    """The learner's policy as a weights message: (its checksum, the encoded bytes)."""
    msg = weights_message(run, version, learner.cfg.algo, module_params(learner.policy), learner.norm, learner.cfg.net,
                          learner.obs_size, learner.head_sizes, LAYOUT_VERSION, training)
    return msg["checksum"], encode(msg)


def run_learner(cfg: LearnerServiceConfig, progress=None) -> int:
    """The process entry point: SIGTERM exits while preparing, then stops after the update in hand."""
    return LearnerService(cfg).run(progress)
