"""The watchdog: restarts actors that died or hung.

Dead: the backend says the process or container exited (a vanished liveliness token is logged;
the exit or the missing heartbeats then decide).
Hung: alive but not progressing, which liveliness cannot see (Zenoh's own threads keep a stuck
process's session and token up): no heartbeat for ``hang_timeout_s``, or heartbeats whose
simulation step counter has not moved for that long while the actor says it is running. Start-up
is judged by its own clocks, each started when the actor enters the state (its heartbeat says
which): ``start_grace_s`` to the first heartbeat, ``scene_timeout_s`` to build the scene (one call
without heartbeats), ``weights_timeout_s`` to get the learner's first weights (heartbeats go on
meanwhile; by default it may wait as long as the learner takes). Restarts
back off exponentially, and after ``max_restarts`` within ``restart_window_s`` a circuit breaker
stops restarting that actor. Every event is logged and published; the status is served.
While the watchdog has lost its router it cannot hear anyone: its clocks of heartbeats and
progress stand still, so a router restart makes no actor look hung.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import zenoh

from moddec.common.wire.keys import DEFAULT_RUN, Keys
from moddec.common.wire.messages import WireError, decode, encode, message, now
from moddec.common.wire.session import SessionConfig, open_session

log = logging.getLogger("moddec.watchdog")


@dataclass(frozen=True)
class WatchdogConfig:
    run: str = DEFAULT_RUN
    actors: int = field(default=2, metadata={"help": "local backend: how many actors to run."})
    # 30 s: a running actor beats every second, so only a stuck loop stays silent that long, while a
    # false restart costs the actor's unfinished episode (the learner drops it) and a restart (imports,
    # scene) on a host whose cores the learner's updates share. A hang costs one actor's share for 30 s.
    hang_timeout_s: float = field(default=30.0, metadata={
        "help": "Seconds a running actor may go without a heartbeat or without simulation progress."})
    # above the connect time-out services are given in compose (60 s) plus the imports: an actor that
    # cannot reach the router exits with its own message before the watchdog would restart it
    start_grace_s: float = field(default=120.0, metadata={
        "help": "Seconds a (re)started actor has to send its first heartbeat (imports, connecting to the router)."})
    scene_timeout_s: float = field(default=120.0, metadata={
        "help": "Seconds an actor may take to build its scene (it sends no heartbeat meanwhile)."})
    weights_timeout_s: float | None = field(default=None, metadata={
        "help": "Seconds an actor may wait for the learner's first weights while it sends heartbeats (default: "
                "no limit; the learner may collect demonstrations for many minutes)."})
    poll_s: float = 0.2
    backoff_initial_s: float = 0.0      # the first restart is immediate
    backoff_max_s: float = 30.0
    max_restarts: int = field(default=5, metadata={"help": "Restarts of one actor within 5 minutes before its circuit opens."})
    restart_window_s: float = 300.0
    discover_s: float = 10.0            # backends that can (Docker) are asked this often for new actors
    session: SessionConfig = field(default_factory=SessionConfig)


@dataclass
class Slot:
    """One actor the watchdog keeps running."""
    actor_id: str
    index: int
    restarts: int = 0
    started_at: float = 0.0
    last_beat_at: float | None = None
    last_progress_at: float | None = None
    sim_steps: int = -1
    incarnation: str = ""
    state: str = "starting"
    state_since: float = 0.0               # when the actor entered its state (the state's own clock)
    restart_times: list = field(default_factory=list)
    next_start_at: float | None = None     # a scheduled restart (back-off)
    dead_incarnations: set = field(default_factory=set)  # late heartbeats of killed processes are ignored
    circuit_open: bool = False
    finished: bool = False                 # exited cleanly: not restarted


class Backend(Protocol):
    """How actors are started and stopped: local processes or Docker containers."""

    def start(self, slot: Slot) -> None: ...

    def exit_code(self, slot: Slot) -> int | None:
        """The exit status once the actor has exited; None while it runs."""

    def kill(self, slot: Slot) -> None: ...

    def close(self) -> None: ...


class Watchdog:
    def __init__(self, cfg: WatchdogConfig, backend: Backend, slots: list[Slot]) -> None:
        self.cfg, self.backend, self.slots = cfg, backend, {s.actor_id: s for s in slots}
        self.keys = Keys(cfg.run)
        self.stop = threading.Event()
        self.events: list[dict] = []
        self._lock = threading.Lock()

    # ---- inputs -------------------------------------------------------------------------------
    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except WireError as e:
            log.warning("ignoring heartbeat: %s", e)
            return
        if not isinstance(hb["sim_steps"], int) or not isinstance(hb["incarnation"], str):
            log.warning("ignoring a heartbeat with malformed fields from %r", hb.get("actor"))
            return
        with self._lock:
            slot = self.slots.get(hb["actor"])
            if slot is None or hb["incarnation"] in slot.dead_incarnations:
                return
            t = time.monotonic()
            new = hb["incarnation"] != slot.incarnation
            if new:   # a new process of this slot
                slot.incarnation, slot.sim_steps = hb["incarnation"], -1
            if new or hb["state"] != slot.state:   # the progress clock starts when the actor starts running
                slot.state, slot.state_since, slot.last_progress_at = hb["state"], t, t
            slot.last_beat_at = t
            if hb["sim_steps"] > slot.sim_steps:
                slot.sim_steps, slot.last_progress_at = hb["sim_steps"], t

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            actor = self.keys.last_segment(sample.key_expr)
            if actor in self.slots:
                self._event("token_lost", actor, "liveliness token vanished")

    # ---- decisions ----------------------------------------------------------------------------
    def _event(self, event: str, actor: str | None, detail: str = "") -> None:
        msg = message("event", self.cfg.run, source="watchdog", event=event, actor=actor, detail=detail, time=now())
        self.events.append(msg)
        log.info("%s %s %s", event, actor or "", detail)
        if getattr(self, "session", None) is not None:
            self.session.put(self.keys.events("watchdog"), encode(msg))

    def problem(self, slot: Slot, t: float, code: int | None) -> str | None:
        """Why this actor needs a restart now (``code``: its exit status, None while it runs), or None."""
        if code is not None:
            return f"exited with status {code}"
        if slot.last_beat_at is None or slot.last_beat_at < slot.started_at:
            return f"no heartbeat {t - slot.started_at:.1f} s after start" if t - slot.started_at > self.cfg.start_grace_s else None
        cfg = self.cfg
        silent = t - slot.last_beat_at
        if silent > (cfg.scene_timeout_s if slot.state == "building_scene" else cfg.hang_timeout_s):
            return f"no heartbeat for {silent:.1f} s ({slot.state.replace('_', ' ')})"
        if slot.state == "running" and t - slot.last_progress_at > cfg.hang_timeout_s:
            return f"no simulation progress for {t - slot.last_progress_at:.1f} s (step {slot.sim_steps})"
        if slot.state == "waiting_weights" and cfg.weights_timeout_s and t - slot.state_since > cfg.weights_timeout_s:
            return f"no weights from the learner in {t - slot.state_since:.0f} s"
        return None

    def _start(self, slot: Slot, t: float) -> None:
        slot.started_at, slot.last_beat_at, slot.next_start_at, slot.state = t, None, None, "starting"
        slot.state_since = slot.last_progress_at = t
        self.backend.start(slot)

    def _check(self, slot: Slot, t: float) -> None:
        if slot.finished and getattr(self.backend, "running_again", lambda s: False)(slot):
            slot.finished = False        # a container started again after a clean stop
            self._start(slot, t)
        if slot.finished or slot.circuit_open:
            return
        if slot.next_start_at is not None:
            if t >= slot.next_start_at:
                self._start(slot, t)
                self._event("actor_restarted", slot.actor_id, f"restart {slot.restarts}")
            return
        code = self.backend.exit_code(slot)
        why = self.problem(slot, t, code)
        if why is None:
            return
        if code == 0:  # a clean exit is deliberate (stop command, SIGTERM): not restarted
            slot.finished = True
            self._event("actor_finished", slot.actor_id, "exited cleanly")
            return
        hung = code is None
        self._event("actor_hung" if hung else "actor_dead", slot.actor_id, why)
        with self._lock:
            slot.dead_incarnations.add(slot.incarnation)
        if hung:
            self.backend.kill(slot)
        slot.restart_times = [x for x in slot.restart_times if t - x < self.cfg.restart_window_s] + [t]
        if len(slot.restart_times) > self.cfg.max_restarts:
            slot.circuit_open = True
            self._event("circuit_open", slot.actor_id,
                        f"{len(slot.restart_times)} failures within {self.cfg.restart_window_s:.0f} s; not restarting")
            return
        slot.restarts += 1
        recent = len(slot.restart_times) - 1
        delay = 0.0 if recent == 0 else min(self.cfg.backoff_max_s, max(self.cfg.backoff_initial_s, 1.0) * 2 ** (recent - 1))
        slot.next_start_at = t + delay
        if delay:
            self._event("restart_backoff", slot.actor_id, f"restarting in {delay:.0f} s")
        else:
            self._check(slot, t)

    def _hold_clocks(self, t: float) -> None:
        with self._lock:
            for slot in self.slots.values():
                if slot.last_beat_at is not None:
                    slot.last_beat_at = slot.last_progress_at = t

    def status(self) -> dict:
        with self._lock:
            t = time.monotonic()
            actors = {a: {"restarts": s.restarts, "state": s.state, "sim_steps": s.sim_steps,
                          "circuit_open": s.circuit_open, "finished": s.finished,
                          "state_s": round(t - s.state_since, 1)} for a, s in self.slots.items()}
        return message("watchdog_status", self.cfg.run, actors=actors, events=len(self.events), time=now())

    @property
    def all_finished(self) -> bool:
        """Every actor exited cleanly or gave up (local mode ends then; a Docker watchdog never does:
        containers can be started again)."""
        return getattr(self.backend, "finite", True) and all(s.finished or s.circuit_open for s in self.slots.values())

    # ---- the loop -----------------------------------------------------------------------------
    def run(self) -> int:
        self.session = open_session(self.cfg.session)
        s = self.session
        try:
            subs = [s.declare_subscriber(self.keys.heartbeat(), self._on_heartbeat),
                    s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive, history=True)]
            self.latest_status = encode(self.status())
            status_q = s.declare_queryable(self.keys.status("watchdog"), lambda q: q.reply(q.key_expr, self.latest_status))
            t = time.monotonic()
            for slot in self.slots.values():
                self._start(slot, t)
                self._event("actor_started", slot.actor_id, f"index {slot.index}")
            last_discovery = time.monotonic()
            while not self.stop.is_set() and not self.all_finished:
                t = time.monotonic()
                if not s.info.routers_zid():   # deaf, not facing silence: the clocks stand still
                    self._hold_clocks(t)
                if hasattr(self.backend, "discover") and t - last_discovery > self.cfg.discover_s:
                    last_discovery = t
                    for slot in self.backend.discover():
                        if slot.actor_id not in self.slots:
                            with self._lock:
                                self.slots[slot.actor_id] = slot
                            self._start(slot, t)
                            self._event("actor_discovered", slot.actor_id, "a new actor container")
                for slot in list(self.slots.values()):
                    try:  # backend calls (Docker API) happen outside the lock the heartbeat callback takes
                        self._check(slot, t)
                    except Exception as e:
                        self._event("backend_error", slot.actor_id, f"{type(e).__name__}: {str(e)[:160]}")
                self.latest_status = encode(self.status())
                self.stop.wait(self.cfg.poll_s)
            for x in subs + [status_q]:
                x.undeclare()
        finally:
            self.backend.close()
            s.close()
        return 0


def run_watchdog(watchdog: Watchdog) -> int:
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: watchdog.stop.set())
    return watchdog.run()
