"""``moddec soak``: a distributed training run on this host with random faults injected at a
steady rate, and at the end an account of every step that proves none was lost.

The run is the single-host one (router, learner, recorder, watchdog with its actors), with the
watchdog and its actors reaching the router through a ``Relay`` so that a partition can cut them
off. Faults, drawn by a seeded generator, one every ``--fault-every`` seconds:

    kill_actor      SIGKILL of a random actor (the watchdog restarts it; its spool is resent)
    hang_actor      the ``hang`` debug command: its simulation loop blocks, its process lives on
    kill_learner    SIGKILL of the learner, restarted at once (it resumes from its checkpoint)
    restart_router  SIGKILL of the router, started again 2 s later
    partition       the actors and their watchdog cut off from the router for ``--partition`` seconds
    forge           forged chunks: a version never published, a replay under another actor's key, a duplicate

Published counts come from the actors' heartbeats (the highest seen per incarnation; a heartbeat
lost in a partition only lowers them) and, for what heartbeats never told, from the spools: a
chunk leaves its actor's spool only once the learner acknowledges it as durable or the actor
abandons it (counted), so whatever is left in a spool at the end is lost.

At the end the soak sends the learner ``finish`` (it stops the actors and acknowledges their last
chunks as final), then balances the account: every chunk an actor published must have been
received by the learner, unless explicitly abandoned; every received step used, discarded (stale,
unfinished episode) or surplus; versions never going back. It exits 1 when the account does not
balance.
"""

from __future__ import annotations

import dataclasses
import json
import random
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import click


FAULTS = ("kill_actor", "hang_actor", "kill_learner", "restart_router", "partition", "forge")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Observer:
    """A client of the run that keeps what the account needs: every heartbeat's counters per
    actor incarnation, the learner's status and versions over time, the watchdog's events, the
    final acknowledgement, and the latest real chunk of each actor (to forge from)."""

    def __init__(self, endpoint: str, run: str) -> None:
        from moddec.common.wire.keys import Keys
        from moddec.common.wire.session import SessionConfig, open_session

        self.keys = Keys(run)
        self.session = open_session(SessionConfig(connect=(endpoint,), connect_timeout_s=None))
        self.lock = threading.Lock()
        self.incarnations: dict[tuple[str, str], dict] = {}   # (actor, incarnation) -> latest heartbeat
        self.heartbeat: dict[str, dict] = {}
        self.status: dict = {}
        self.versions: list[tuple[float, int]] = []
        self.events: list[dict] = []
        self.acks: dict | None = None
        self.chunks: dict[str, bytes] = {}
        k = self.keys
        self.subs = [self.session.declare_subscriber(k.heartbeat(), self._beat),
                     self.session.declare_subscriber(k.status("learner"), self._status),
                     self.session.declare_subscriber(k.events(), self._event),
                     self.session.declare_subscriber(k.acks, self._acks),
                     self.session.declare_subscriber(k.traj(), self._chunk)]

    def _decoded(self, sample, kind: str) -> dict | None:
        from moddec.common.wire.messages import WireError, decode
        try:
            return decode(sample.payload.to_bytes(), kind)
        except WireError:
            return None

    def _beat(self, sample) -> None:
        if (hb := self._decoded(sample, "heartbeat")) is not None:
            with self.lock:
                key = (hb["actor"], hb["incarnation"])
                old = self.incarnations.get(key, {})
                # counters only grow within a process: keep the largest seen (heartbeats may overtake)
                self.incarnations[key] = {f: max(hb.get(f, 0), old.get(f, 0)) for f in
                                          ("chunks_sent", "resent", "dropped", "abandoned", "unacked")}
                self.incarnations[key]["unacked"] = hb.get("unacked", 0)
                self.heartbeat[hb["actor"]] = hb

    def _status(self, sample) -> None:
        if (st := self._decoded(sample, "learner_status")) is not None:
            with self.lock:
                self.status = st
                self.versions.append((time.monotonic(), st["version"]))

    def _event(self, sample) -> None:
        if (ev := self._decoded(sample, "event")) is not None:
            with self.lock:
                self.events.append(ev)

    def _acks(self, sample) -> None:
        if (a := self._decoded(sample, "ack")) is not None:
            self.acks = a

    def _chunk(self, sample) -> None:
        actor = str(sample.key_expr).rsplit("/", 1)[-1]
        if actor.startswith("actor-"):
            self.chunks[actor] = sample.payload.to_bytes()

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def close(self) -> None:
        self.session.close()


@dataclasses.dataclass(frozen=True)
class SoakConfig:
    minutes: float = 30.0
    fault_every_s: float = 30.0
    faults: tuple[str, ...] = FAULTS
    partition_s: float = 20.0
    actors: int = 2
    scenario: str = "crossroad_merge@25"
    chunk_steps: int = 64
    batch: int = 512
    # above Zenoh's 10 s lease: a watchdog partitioned with its actors notices it is deaf (and holds
    # its clocks) before it would judge their silence a hang
    hang_timeout_s: float = 20.0
    seed: int = 0
    out: str = "outputs/soak"
    run: str = "soak"


class Soak:
    def __init__(self, cfg: SoakConfig) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.rng = random.Random(cfg.seed)
        self.injected: Counter = Counter()
        self.forged: Counter = Counter()
        self.log: list[dict] = []

    # ---- the run --------------------------------------------------------------------------------
    def start(self) -> None:
        from moddec.common.demos.collect import CollectConfig, collect
        from moddec.common.scenarios import get_scenario
        from moddec.common.wire.relay import Relay
        from moddec.launch import Processes

        cfg = self.cfg
        for old in ("run", "spool", "recordings", "logs"):   # a soak starts afresh (the demonstrations stay)
            shutil.rmtree(self.out / old, ignore_errors=True)
        dataset = self.out / "demos"
        if not (dataset / "index.json").exists():
            collect([get_scenario(cfg.scenario)], dataset, CollectConfig(episodes=4, keep=3))
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs = Processes(self.out / "logs")
        common = ["--run", cfg.run, "--router", self.endpoint]
        self.router_args = ["router", "--listen", self.endpoint]
        self.learner_args = ["learner", "-s", cfg.scenario, "--steps", str(10 ** 9), "--batch", str(cfg.batch),
                             "--dataset", str(dataset), "--out", str(self.out / "run"), "--checkpoint-every", "1",
                             "--no-resume", *common]
        self._start_router()
        self.procs.start("learner", self.learner_args)
        self.learner_args = [a for a in self.learner_args if a != "--no-resume"]   # restarts resume
        self.procs.start("recorder", ["recorder", *common, "--out", str(self.out / "recordings")])
        self.relay = Relay(self.port)
        self.procs.start("watchdog", ["watchdog", "--run", cfg.run, "--router", self.relay.endpoint,
                                      "--actors", str(cfg.actors), "--hang-timeout", str(cfg.hang_timeout_s),
                                      "--log-dir", str(self.out / "logs"), "--actor-arg=-s", f"--actor-arg={cfg.scenario}",
                                      f"--actor-arg=--chunk-steps={cfg.chunk_steps}", "--actor-arg=--debug-commands",
                                      f"--actor-arg=--spool-dir={self.out / 'spool'}"])
        self.obs = Observer(self.endpoint, cfg.run)

    def _start_router(self) -> None:
        from moddec.launch import wait_for_port
        wait_for_port(self.port, self.procs.start("router", self.router_args))

    def _note(self, fault: str, detail: str) -> None:
        self.injected[fault] += 1
        self.log.append({"t": round(time.monotonic() - self.t0, 1), "fault": fault, "detail": detail})

    # ---- faults ---------------------------------------------------------------------------------
    def inject(self, fault: str) -> None:
        import os

        from moddec.common.wire.messages import encode, message, now
        obs, keys = self.obs, self.obs.keys
        actors = sorted(a for a, hb in obs.heartbeat.items() if a.startswith("actor-") and hb["state"] == "running")
        if fault in ("kill_actor", "hang_actor", "forge") and not actors:
            return self._note("skipped", f"{fault}: no running actor")
        if fault == "kill_actor":
            a = self.rng.choice(actors)
            try:
                os.kill(obs.heartbeat[a]["pid"], signal.SIGKILL)
                self._note(fault, a)
            except ProcessLookupError:
                self._note("skipped", f"kill_actor: {a} already gone")
        elif fault == "hang_actor":
            a = self.rng.choice(actors)
            obs.put(keys.control(a), encode(message("command", self.cfg.run, command="hang", target=a, time=now())))
            self._note(fault, a)
        elif fault == "kill_learner":
            p = self.procs.procs["learner"]
            p.send_signal(signal.SIGKILL)
            p.wait()
            self.procs.start("learner", self.learner_args)
            self._note(fault, f"pid {p.pid}")
        elif fault == "restart_router":
            p = self.procs.procs["router"]
            p.send_signal(signal.SIGKILL)
            p.wait()
            time.sleep(2.0)
            self._start_router()
            self._note(fault, "down 2 s")
        elif fault == "partition":
            self.relay.partition()
            self._note(fault, f"{self.cfg.partition_s:g} s")
            time.sleep(self.cfg.partition_s)
            self.relay.restore()
        elif fault == "forge":
            self._forge(self.rng.choice([a for a in actors if a in obs.chunks] or actors))

    def _forge(self, actor: str) -> None:
        from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
        from moddec.common.wire.messages import ChunkId, decode_chunk, encode_chunk
        real = self.obs.chunks.get(actor)
        if real is None:
            return self._note("skipped", f"forge: no chunk of {actor} seen yet")
        chunk = decode_chunk(real, LAYOUT.size, LAYOUT_VERSION)
        keys, version = self.obs.keys, self.obs.status.get("version", 0)
        future = dataclasses.replace(chunk, id=ChunkId("intruder", "0.forged", self.injected["forge"]),
                                     policy_version=version + 1000)
        other = "actor-1" if actor != "actor-1" else "actor-0"
        self.obs.put(keys.traj("intruder"), encode_chunk(future))      # a version never published
        self.obs.put(keys.traj(other), real)                            # another actor's chunk on this key
        self.obs.put(keys.traj(actor), real)                            # a replay: a duplicate
        self.forged.update(future_version=1, key_mismatch=1, duplicate=1)
        self._note("forge", f"3 chunks about {actor}")

    # ---- the end --------------------------------------------------------------------------------
    def finish(self, timeout_s: float = 120.0) -> int | None:
        """``finish`` to the learner; wait for it (it stops the actors and drains), then for the rest."""
        from moddec.common.wire.messages import encode, message, now
        learner, end, code = self.procs.procs["learner"], time.monotonic() + timeout_s, None
        while time.monotonic() < end:   # again every 5 s: a learner still resuming has no command subscriber yet
            self.obs.put(self.obs.keys.control("learner"), encode(message("command", self.cfg.run, command="finish",
                                                                          target="learner", time=now())))
            try:
                code = learner.wait(timeout=5.0)
                break
            except subprocess.TimeoutExpired:
                continue
        watchdog = self.procs.procs["watchdog"]
        try:
            watchdog.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        time.sleep(1.0)   # the last heartbeats and events
        return code

    def close(self) -> None:
        self.obs.close()
        self.procs.stop(["watchdog"])
        self.procs.stop(["learner", "recorder"])
        self.procs.stop(["router"])
        self.relay.close()

    # ---- the account ----------------------------------------------------------------------------
    def account(self, learner_code: int | None) -> dict:
        obs, cfg = self.obs, self.cfg
        st, acks = obs.status, obs.acks or {"streams": [], "final": False}
        received_mark = {(a, i): r for a, i, r, _ in acks["streams"]}
        per = {}
        unreceived = 0
        for (a, i), c in sorted(obs.incarnations.items()):
            got = received_mark.get((a, i), -1) + 1
            missing = max(0, c["chunks_sent"] - got)
            unreceived += missing
            per[f"{a}/{i}"] = {**c, "received": got, "missing": missing}
        published = sum(c["chunks_sent"] for c in obs.incarnations.values())
        resent = sum(c["resent"] for c in obs.incarnations.values())
        dropped = sum(c["dropped"] for c in obs.incarnations.values())
        abandoned = sum(c["abandoned"] for c in obs.incarnations.values())
        discarded = st.get("discarded_steps", {})
        received_steps, used = st.get("steps_received", 0), st.get("used_steps", 0)
        accounted = used + sum(discarded.values()) + st.get("surplus_steps", 0) + st.get("pending_steps", 0)
        # restarts from the watchdog's own log: its events do not reach us while it is partitioned
        restarts: Counter = Counter()
        wlog = self.out / "logs" / "watchdog.log"
        for line in (wlog.read_text().splitlines() if wlog.exists() else []):
            for event in ("actor_dead", "actor_hung"):
                if f" {event} " in line:
                    detail = line.split(f" {event} ", 1)[1]
                    cause = ("killed" if "-9" in detail else "exited" if "exited" in detail else
                             "no heartbeat" if "no heartbeat" in detail else "no progress" if "progress" in detail
                             else detail)
                    restarts[f"{event.removeprefix('actor_')}: {cause}"] += 1
        # what no acknowledgement made durable stays in a spool: at the end nothing may be left there
        spooled = sum(1 for _ in (self.out / "spool").rglob("*.chunk"))
        versions = [v for _, v in obs.versions]
        monotonic = all(b >= a for a, b in zip(versions, versions[1:]))
        changes = [t for (t, v), (_, w) in zip(obs.versions, obs.versions[1:]) if w != v]
        longest = max((b - a for a, b in zip(changes, changes[1:])), default=float("nan"))
        lost = max(unreceived - abandoned, 0) + spooled
        balanced = (lost == 0 and dropped == 0 and received_steps == accounted and monotonic and acks["final"]
                    and learner_code == 0)
        return {
            "minutes": round((time.monotonic() - self.t0) / 60, 1), "faults": dict(self.injected),
            "chunk_steps": cfg.chunk_steps,
            "steps": {"published": published * cfg.chunk_steps, "received": received_steps, "used": used,
                      "discarded": discarded, "surplus": st.get("surplus_steps", 0), "pending": st.get("pending_steps", 0),
                      "env_steps": st.get("env_steps", 0)},
            "chunks": {"published": published, "resent": resent, "dropped": dropped, "abandoned": abandoned,
                       "unreceived": unreceived, "left_in_spool": spooled, "lost": lost},
            "rejected": st.get("rejected", {}), "forged_sent": dict(self.forged),
            "restarts": dict(restarts), "updates": st.get("updates", 0), "final_version": st.get("version", -1),
            "longest_without_update_s": round(longest, 1), "versions_monotonic": monotonic,
            "final_acknowledgement": acks["final"], "learner_exit": learner_code,
            "balanced": balanced, "incarnations": per, "fault_log": self.log,
        }


def print_account(acc: dict) -> None:
    s, c = acc["steps"], acc["chunks"]
    click.echo(f"\nsoak account after {acc['minutes']} min, faults: "
               + ", ".join(f"{k} {v}" for k, v in sorted(acc["faults"].items())))
    click.echo(f"  steps    published {s['published']}, received {s['received']} = used {s['used']} + discarded "
               f"{sum(s['discarded'].values())} {s['discarded']} + surplus {s['surplus']} + pending {s['pending']}")
    click.echo(f"  chunks   published {c['published']}, resent {c['resent']}, dropped {c['dropped']}, "
               f"abandoned {c['abandoned']}, unreceived {c['unreceived']}, left in spools {c['left_in_spool']}, "
               f"lost {c['lost']}")
    click.echo(f"  rejected {acc['rejected']} (forged sent: {acc['forged_sent']})")
    click.echo(f"  restarts {acc['restarts']}")
    click.echo(f"  updates  {acc['updates']} (final version {acc['final_version']}), longest without an update "
               f"{acc['longest_without_update_s']} s, versions monotonic: {acc['versions_monotonic']}")
    click.echo(f"  final acknowledgement: {acc['final_acknowledgement']}, learner exit: {acc['learner_exit']}")
    click.echo("  BALANCED" if acc["balanced"] else "  NOT BALANCED")


def run_soak(cfg: SoakConfig) -> int:
    from moddec.common.progress import progress

    soak = Soak(cfg)
    soak.out.mkdir(parents=True, exist_ok=True)
    soak.start()
    try:
        soak.t0 = time.monotonic()
        with progress(total=int(cfg.minutes * 60), desc="soak", unit="s") as bar:
            while soak.obs.status.get("version", -1) < 1:   # the learner prepares (demonstrations, warm start)
                if soak.procs.procs["learner"].poll() is not None:
                    raise click.ClickException("the learner exited while preparing; see " + str(soak.out / "logs"))
                time.sleep(0.5)
            soak.t0 = start = time.monotonic()
            next_fault = start + cfg.fault_every_s
            while (t := time.monotonic()) - start < cfg.minutes * 60:
                if t >= next_fault:
                    soak.inject(soak.rng.choice(cfg.faults))
                    next_fault = time.monotonic() + cfg.fault_every_s
                bar.n = int(min(time.monotonic() - start, cfg.minutes * 60))
                bar.set_postfix_str(f"v{soak.obs.status.get('version', -1)} faults {sum(soak.injected.values())} "
                                    f"rejected {sum(soak.obs.status.get('rejected', {}).values())}", refresh=False)
                bar.refresh()
                time.sleep(0.5)
        time.sleep(cfg.hang_timeout_s + 10)   # the last fault's recovery (a hang is found, a restart runs)
        code = soak.finish()
        acc = soak.account(code)
    finally:
        soak.close()
    (soak.out / "account.json").write_text(json.dumps(acc, indent=1) + "\n")
    print_account(acc)
    click.echo(f"account written to {soak.out / 'account.json'}")
    return 0 if acc["balanced"] else 1


@click.command()
@click.option("--minutes", type=float, default=SoakConfig.minutes, show_default=True)
@click.option("--fault-every", "fault_every_s", type=float, default=SoakConfig.fault_every_s, show_default=True,
              help="Seconds between two faults.")
@click.option("--fault", "faults", multiple=True, type=click.Choice(FAULTS),
              help="A fault to draw from (repeatable; default: all).")
@click.option("--partition", "partition_s", type=float, default=SoakConfig.partition_s, show_default=True,
              help="Seconds a partition lasts.")
@click.option("--actors", type=click.IntRange(min=1), default=SoakConfig.actors, show_default=True)
@click.option("--seed", type=int, default=SoakConfig.seed, show_default=True, help="Which faults, when, and whom.")
@click.option("--out", type=click.Path(file_okay=False), default=SoakConfig.out, show_default=True)
def soak(minutes, fault_every_s, faults, partition_s, actors, seed, out) -> None:
    """A training run with random faults (actor kill and hang, learner kill, router restart,
    partition, forged chunks) and at the end an account of every step; exit 1 if it does not balance."""
    cfg = SoakConfig(minutes=minutes, fault_every_s=fault_every_s, faults=tuple(faults) or FAULTS,
                     partition_s=partition_s, actors=actors, seed=seed, out=out)
    raise SystemExit(run_soak(cfg))
