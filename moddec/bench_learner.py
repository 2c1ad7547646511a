"""How many actors one learner serves: synthetic actors replay real recorded chunks, each paced
at a real actor's rate, from other processes through a Zenoh router into one real learner
process; for every number of simulated actors, what the learner received, validated, batched and
trained, its update time, and what broadcasting its weights to that many actors costs.

Each synthetic-actor process simulates many actors. Every simulated actor has a Zenoh session of
its own (as a real actor has: the router sends every session its own copy of the weights), its
own actor id, incarnation and sequence numbers, and stamps its chunks with the newest weights
version it has received, so the learner checks and de-duplicates them like a real actor's.
The chunks' bytes are re-stamped, never rebuilt: the map's other fields are packed once and the
stamped fields (actor, incarnation, seq, episode, policy_version) are packed in front of them.

Run as ``python -m moddec.bench_learner SPEC.json``, a synthetic-actor process (what the
benchmark starts); ``moddec bench learner`` is the benchmark.
"""

from __future__ import annotations

import heapq
import json
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import click
import msgpack

RUN = "bench"
STAMPED = ("actor", "incarnation", "seq", "episode", "policy_version")


# ---- recorded chunks -------------------------------------------------------------------------------
def record_chunks(scenario: str, chunks: int, chunk_steps: int, seed: int = 0) -> tuple[list[bytes], float]:
    """``chunks`` encoded chunks of a real actor's collector (a fresh default LBM policy on
    ``scenario``) and the collector's steps/s: the rate of a real actor, measured here and now."""
    from moddec.bench_distributed import default_weights
    from moddec.common.collector import Collector
    from moddec.common.scenarios import get_scenario
    from moddec.common.stack.observation import LAYOUT_VERSION
    from moddec.common.wire.messages import ChunkId, TrajChunk, decode, encode_chunk, policy_from_weights

    policy = policy_from_weights(decode(default_weights(RUN), "weights"), LAYOUT_VERSION, seed=seed)
    variant = get_scenario(scenario)
    collector = Collector(variant, policy, seed=seed)
    payloads, t0 = [], time.perf_counter()
    try:
        for seq in range(chunks):
            episode = collector.episode - 1
            segment = collector.collect(chunk_steps)
            payloads.append(encode_chunk(TrajChunk(RUN, ChunkId("recorded", "0.0", seq), episode, 0, policy.algorithm.name,
                                                   variant.label, LAYOUT_VERSION, segment.batch, segment.episodes)))
    finally:
        collector.close()
    return payloads, chunks * chunk_steps / (time.perf_counter() - t0)


class Restamper:
    """A recorded chunk's bytes with new stamps: ``stamp(actor, incarnation, seq, episode, version)``.
    The unstamped fields are packed once; the result decodes to the recorded message with those
    five fields replaced."""

    def __init__(self, payload: bytes) -> None:
        msg = msgpack.unpackb(payload, raw=False)
        self.episode, self.episodes = msg["episode"], len(msg["episodes"])
        packer = msgpack.Packer(use_bin_type=True)
        self._head = packer.pack_map_header(len(msg))
        self._rest = b"".join(packer.pack(k) + packer.pack(v) for k, v in msg.items() if k not in STAMPED)

    def stamp(self, actor: str, incarnation: str, seq: int, episode: int, version: int) -> bytes:
        p = msgpack.packb
        return b"".join((self._head, p("actor"), p(actor), p("incarnation"), p(incarnation), p("seq"), p(seq),
                         p("episode"), p(episode), p("policy_version"), p(version), self._rest))


class Replay:
    """One simulated actor's endless stream: the recorded chunks in order, over and over, with
    sequence numbers from 0 and episode indices that keep rising across the repeats."""

    def __init__(self, stampers: list[Restamper], actor: str, incarnation: str) -> None:
        self.stampers, self.actor, self.incarnation = stampers, actor, incarnation
        first, last = stampers[0], stampers[-1]
        self.episodes_per_pass = max(1, last.episode + last.episodes - first.episode)
        self.seq = 0

    def next(self, version: int) -> bytes:
        n = len(self.stampers)
        s = self.stampers[self.seq % n]
        episode = s.episode - self.stampers[0].episode + (self.seq // n) * self.episodes_per_pass
        payload = s.stamp(self.actor, self.incarnation, self.seq, episode, version)
        self.seq += 1
        return payload


def intake_profile(payloads: list[bytes], actors: int = 64, chunks: int = 2000, batch: int = 512,
                   backlog: int = 256) -> dict:
    """The learner's intake path in this process, one thread, no transport: microseconds per chunk
    to decode and validate (``decode_chunk``), to offer (decode, validation, de-duplication,
    bookkeeping) and per batch to take and assemble, with ``actors`` re-stamped streams and
    ``backlog`` chunks waiting (an intake ahead of its updates)."""
    from moddec.common.batch import concat_batches
    from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
    from moddec.common.wire.messages import decode_chunk
    from moddec.learner.intake import ChunkIntake, IntakeConfig

    stampers = [Restamper(p) for p in payloads]
    replays = [Replay(stampers, f"syn-{i}", "0.profile") for i in range(actors)]
    stream = [(f"moddec/{RUN}/traj/syn-{i % actors}", replays[i % actors].next(0)) for i in range(chunks)]
    t0 = time.perf_counter()
    for _, p in stream[:500]:
        decode_chunk(p, LAYOUT.size, LAYOUT_VERSION)
    decode_us = (time.perf_counter() - t0) / 500 * 1e6
    intake = ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, "lbm", RUN))
    offer_s = take_s = 0.0
    batches = 0
    for i, (key, p) in enumerate(stream):
        t0 = time.perf_counter()
        intake.offer(p, 0, key)
        t1 = time.perf_counter()
        taken = intake.take(batch, 0) if i >= backlog else None
        if taken is not None:
            concat_batches([c.batch for c in taken])
            batches += 1
        take_s += time.perf_counter() - t1
        offer_s += t1 - t0
    steps = sum(a["steps"] for a in intake.summary()["actors"].values())
    if intake.rejected or steps != chunks * len(msgpack.unpackb(payloads[0])["dones"]["data"]):
        raise RuntimeError(f"the intake refused re-stamped chunks: {dict(intake.rejected)}")
    total = offer_s + take_s
    return {"decode_us": decode_us, "offer_us": offer_s / chunks * 1e6, "batch_us": take_s / max(1, batches) * 1e6,
            "steps_per_s": steps / total}


# ---- a synthetic-actor process ----------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticSpec:
    endpoint: str
    chunks_file: str        # the recorded chunks, a msgpack list of payloads
    actors: list[str]       # the actor ids this process simulates
    level: int              # which step of the benchmark (part of every incarnation)
    steps_per_s: float      # each simulated actor's rate
    chunk_steps: int
    ready_file: str         # written once every simulated actor holds weights
    out_file: str           # what was sent and received, written on SIGTERM


def synthetic_actors(spec: SyntheticSpec) -> None:
    """Open a session per simulated actor, fetch the learner's weights as a starting actor does,
    then publish every actor's chunks on a staggered schedule at ``steps_per_s`` until SIGTERM."""
    import zenoh

    from moddec.common.wire.keys import Keys
    from moddec.common.wire.session import SessionConfig, open_session

    import os

    stop = threading.Event()
    # until the actors publish, nothing is worth keeping: SIGTERM exits at once
    signal.signal(signal.SIGTERM, lambda *_: os._exit(1))
    keys = Keys(RUN)
    stampers = [Restamper(p) for p in msgpack.unpackb(Path(spec.chunks_file).read_bytes())]
    n = len(spec.actors)
    versions = [-1] * n
    arrivals: list[list] = []      # [version, actor index, wall time] of every weights push received

    def on_weights(i: int):
        def callback(sample) -> None:
            t = time.time()
            v = msgpack.unpackb(sample.payload.to_bytes())["version"]
            versions[i] = max(versions[i], v)
            arrivals.append([v, i, t])
        return callback

    sessions, pubs, subs = [], [], []
    for i, actor in enumerate(spec.actors):
        s = open_session(SessionConfig(connect=(spec.endpoint,)))
        sessions.append(s)
        pubs.append(s.declare_publisher(keys.traj(actor), congestion_control=zenoh.CongestionControl.BLOCK))
        subs.append(s.declare_subscriber(keys.weights, on_weights(i)))
        subs.append(s.declare_subscriber(keys.acks, lambda _sample: None))   # every actor receives the acks too
    for i, s in enumerate(sessions):
        while versions[i] < 0 and not stop.is_set():
            for reply in s.get(keys.weights, timeout=5.0):
                if reply.ok is not None:
                    versions[i] = max(versions[i], msgpack.unpackb(reply.ok.payload.to_bytes())["version"])
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    Path(spec.ready_file).write_text("ready")
    replays = [Replay(stampers, a, f"{spec.level}.{secrets.token_hex(4)}") for a in spec.actors]
    interval = spec.chunk_steps / spec.steps_per_s
    start = time.perf_counter()
    due = [(start + interval * i / n, i) for i in range(n)]   # staggered: the actors do not send in step
    heapq.heapify(due)
    sends, behind = [], 0.0    # sends: [wall time, actor index]; behind: seconds the schedule slipped in all
    while not stop.is_set():
        t, i = due[0]
        wait = t - time.perf_counter()
        if wait > 0:
            stop.wait(min(wait, 0.05))
            continue
        pubs[i].put(replays[i].next(versions[i]))
        sends.append([time.time(), i])
        now = time.perf_counter()
        nxt = t + interval
        if nxt < now - interval:      # more than a chunk behind (blocked or starved): lose the time, as an actor would
            behind += now - nxt
            nxt = now
        heapq.heapreplace(due, (nxt, i))
    Path(spec.out_file).write_text(json.dumps({"sends": sends, "arrivals": list(arrivals), "behind_s": behind,
                                               "actors": n}))
    for x in subs + pubs:
        x.undeclare()
    for s in sessions:
        s.close()


# ---- the benchmark --------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LearnerWatch:
    """The learner's status and update messages as they arrive, in this process."""

    def __init__(self, session) -> None:
        from moddec.common.wire.keys import Keys
        from moddec.common.wire.messages import decode

        self.status: dict = {}
        self.updates: list[dict] = []
        self._lock = threading.Lock()

        def on_status(sample) -> None:
            msg = decode(sample.payload.to_bytes(), "learner_status")
            with self._lock:
                self.status = msg

        def on_update(sample) -> None:
            msg = decode(sample.payload.to_bytes(), "update")
            with self._lock:
                self.updates.append({"version": msg["version"], "time": msg["time"], **msg["stats"]})

        keys = Keys(RUN)
        self._subs = [session.declare_subscriber(keys.status("learner"), on_status),
                      session.declare_subscriber(keys.updates, on_update)]

    def snapshot(self) -> dict:
        with self._lock:
            return dict(self.status)

    def updates_between(self, t0: float, t1: float) -> list[dict]:
        with self._lock:
            return [u for u in self.updates if t0 <= u["time"] <= t1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def received_chunks(status: dict) -> int:
    """Chunks the learner's intake was offered: those it accepted and those it refused (stale and
    unfinished-episode chunks were accepted first: the actors' counts hold them)."""
    accepted = sum(a["chunks"] for a in status["actors"].values())
    refused = sum(v for k, v in status["rejected"].items() if k not in ("stale", "unfinished_episode"))
    return accepted + refused


def level_row(actors: int, rate: float, chunk_steps: int, a: dict, b: dict, updates: list[dict], results: list[dict],
              cpu: dict[str, float], window: tuple[float, float]) -> dict:
    """One line of the table from two learner statuses ``a`` and ``b`` and what the synthetic
    actors report. The window is the statuses' span; a learner whose statuses span less than half
    of the bench's own ``window`` (wall-clock start and end) was too busy to say what it did: then
    the window is the bench's, its rates are what its statuses counted over it, and the row does not
    keep up."""
    silent = b["time"] - a["time"] < 0.5 * (window[1] - window[0])
    t0, t1 = window if silent else (a["time"], b["time"])
    dt = t1 - t0
    updates = [u for u in updates if t0 <= u["time"] <= t1]
    sent = sum(1 for r in results for t, _ in r["sends"] if t0 <= t < t1) * chunk_steps
    arrivals: dict[int, list[float]] = {}
    for r in results:
        for v, _, t in r["arrivals"]:
            arrivals.setdefault(v, []).append(t)
    published = {u["version"]: u["time"] for u in updates}
    # the weights go out just before the update message is stamped: its time is the push's
    fanout = [max(arrivals[v]) - published[v] for v in published if len(arrivals.get(v, ())) >= actors]
    refused = {k: b["rejected"].get(k, 0) - a["rejected"].get(k, 0) for k in b["rejected"]}
    return {"actors": actors, "offered": actors * rate, "sent": sent / dt, "seconds": dt, "chunk_steps": chunk_steps,
            "received": (received_chunks(b) - received_chunks(a)) * chunk_steps / dt,
            "validated": (b["steps_received"] - a["steps_received"]) / dt,
            "batched": (b["used_steps"] - a["used_steps"]) / dt,
            "trained": (b["env_steps"] - a["env_steps"]) / dt,
            "updates": len(updates), "update_steps_max": max((u.get("steps", 0) for u in updates), default=0),
            "update_ms": 1e3 * statistics.median(u["update_s"] for u in updates) if updates else float("nan"),
            "fanout_ms": 1e3 * statistics.median(fanout) if fanout else float("nan"),
            "fanout_p95_ms": 1e3 * sorted(fanout)[int(0.95 * len(fanout))] if fanout else float("nan"),
            "behind_s": sum(r["behind_s"] for r in results), "pending": b["pending_steps"],
            "refused": {k: v for k, v in refused.items() if v}, "cpu": cpu, "learner_silent": silent}


def keeps_up(r: dict, keep_up: float = 0.9) -> bool:
    """The learner validated and trained at least ``keep_up`` of what the actors offered, give or
    take the two chunks (validated) and the one update (trained) by which a window of whole chunks
    and updates can miss a rate; a learner too busy to report does not. A learner that takes steps
    in and lets them go stale does not serve those actors."""
    if r.get("learner_silent"):
        return False
    want = keep_up * r["offered"]
    return (r["validated"] >= want - 2 * r["chunk_steps"] / r["seconds"]
            and r["trained"] >= want - r.get("update_steps_max", 0) / r["seconds"])


def saturation(rows: list[dict]) -> dict | None:
    """The largest row (most actors) up to which the learner kept up in every row; None if even
    the first fell behind."""
    best = None
    for r in rows:
        if not keeps_up(r):
            break
        best = r
    return best


def start_synthetic(spec: SyntheticSpec, log: Path) -> subprocess.Popen:
    from moddec.common.workers import die_with_parent

    spec_file = Path(spec.out_file).with_suffix(".spec.json")
    spec_file.write_text(json.dumps(spec.__dict__))
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", "moddec.bench_learner", str(spec_file)], stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent)


def stop_children(children: list[subprocess.Popen], grace_s: float = 20.0) -> None:
    for c in children:
        c.terminate()
    for c in children:
        try:
            c.wait(grace_s)
        except subprocess.TimeoutExpired:
            c.kill()
            c.wait()


def wait_for(paths: list[Path], procs: list[subprocess.Popen], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not all(p.exists() for p in paths):
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f"{what}: a process exited early")
        if time.monotonic() > end:
            raise RuntimeError(f"{what}: not ready within {timeout:.0f} s")
        time.sleep(0.05)


def run_level(actors: int, procs: int, endpoint: str, chunks_file: Path, rate: float, chunk_steps: int, seconds: float,
              warmup: float, watch: LearnerWatch, pids: dict[str, int], tmp: Path, level: int) -> dict:
    """One step of the benchmark: ``actors`` simulated actors in ``procs`` processes for ``seconds``."""
    ids = [f"syn-{i}" for i in range(actors)]
    parts = [ids[k::procs] for k in range(min(procs, actors))]
    specs = [SyntheticSpec(endpoint, str(chunks_file), part, level, rate, chunk_steps, str(tmp / f"l{level}p{k}.ready"),
                           str(tmp / f"l{level}p{k}.json")) for k, part in enumerate(parts)]
    children = [start_synthetic(s, tmp / f"synthetic-l{level}p{k}.log") for k, s in enumerate(specs)]
    try:
        wait_for([Path(s.ready_file) for s in specs], children, 120, f"{actors} synthetic actors")
        time.sleep(warmup)
        a = watch.snapshot()
        e0 = time.time()   # the bench's own window, on the wall clock every message is stamped with
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()} | {"actors": sum(cpu_seconds(c.pid) for c in children)}
        time.sleep(seconds)
        b = watch.snapshot()
        cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()} | {"actors": sum(cpu_seconds(c.pid) for c in children)}
        e1 = time.time()
    finally:
        stop_children(children)
    results = [json.loads(Path(s.out_file).read_text()) for s in specs]
    cpu = {k: (cpu1[k] - cpu0[k]) / (e1 - e0) for k in cpu0}
    updates = watch.updates_between(min(a["time"], e0), max(b["time"], e1))
    return level_row(actors, rate, chunk_steps, a, b, updates, results, cpu, (e0, e1))


def run_learner_bench(scenario: str, levels: list[int], seconds: float, warmup: float, procs: int, chunk_steps: int,
                      batch: int, port: int, chunks: int = 8, echo=click.echo, keep: Path | None = None,
                      max_batch: int | None = None) -> dict:
    """The benchmark; prints as it goes and returns the reference rate, the rows and the saturation point.
    ``max_batch``: the learner's (None: the learner service's default)."""
    from moddec.common.demos.collect import CollectConfig, collect
    from moddec.common.scenarios import get_scenario
    from moddec.common.wire.session import SessionConfig, open_session
    from moddec.launch import Processes, wait_for_port
    from moddec.learner.service import LearnerServiceConfig

    if max_batch is None:
        max_batch = LearnerServiceConfig.max_batch

    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(keep or tmp_dir)
        tmp.mkdir(parents=True, exist_ok=True)
        echo(f"recording {chunks} chunks of {chunk_steps} steps ({scenario}, a real actor's collector) ...")
        payloads, rate = record_chunks(scenario, chunks, chunk_steps)
        echo(f"  reference: one actor collects {rate:.0f} steps/s; a chunk is {len(payloads[0]) / 1024:.0f} KiB")
        profile = intake_profile(payloads)
        echo(f"  the intake in one thread, no transport: decode and validate {profile['decode_us']:.0f} us/chunk, "
             f"offer {profile['offer_us']:.0f} us/chunk, take and assemble {profile['batch_us']:.0f} us/batch: "
             f"{profile['steps_per_s']:.0f} steps/s = {profile['steps_per_s'] / rate:.0f} actors' worth")
        chunks_file = tmp / "chunks.msgpack"
        chunks_file.write_bytes(msgpack.packb(payloads, use_bin_type=True))
        echo(f"demonstrations for the learner ({scenario}, 2 episodes) ...")
        collect([get_scenario(scenario)], tmp / "demos", CollectConfig(episodes=5, keep=2))
        endpoint = f"tcp/127.0.0.1:{port}"
        processes = Processes(tmp / "logs")
        rows = []
        try:
            router = processes.start("router", ["router", "--listen", endpoint])
            wait_for_port(port, router)
            session = open_session(SessionConfig(connect=(endpoint,)))
            watch = LearnerWatch(session)
            learner = processes.start("learner", [
                "learner", "--run", RUN, "--router", endpoint, "-s", scenario, "--dataset", str(tmp / "demos"),
                "--warm-start", "0", "--steps", str(10 ** 9), "--batch", str(batch), "--out", str(tmp / "learner"),
                "--no-resume", "--drain", "0", "--max-batch", str(max_batch)])
            end = time.monotonic() + 300
            while watch.snapshot().get("state") not in ("waiting", "training"):
                if learner.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"the learner did not start (log: {tmp / 'logs' / 'learner.log'})")
                time.sleep(0.1)
            echo(f"router, learner (batch {batch}" + (f", up to {max_batch}x when that much waits" if max_batch > 1 else "")
                 + f") and synthetic actors in up to {procs} processes, {seconds:g} s per step:")
            echo(TABLE_HEAD)
            pids = {"learner": learner.pid, "router": router.pid}
            for level, n in enumerate(levels):
                row = run_level(n, procs, endpoint, chunks_file, rate, chunk_steps, seconds, warmup, watch, pids, tmp, level)
                rows.append(row)
                echo(table_line(row))
            watch.close()
            session.close()
        finally:
            processes.stop(["learner"])
            processes.stop(["router"])
    sat = saturation(rows)
    echo(summary_line(sat, rows, rate))
    best = max(rows, key=lambda r: r["trained"])
    echo(f"training: {best['trained']:.0f} steps/s at most ({best['trained'] / rate:.1f} actors' worth), "
         f"updates of {best['update_ms']:.0f} ms ({batch} steps" + (f", up to {batch * max_batch}" if max_batch > 1 else "")
         + "); what arrives beyond that goes stale and is discarded")
    return {"reference_steps_per_s": rate, "rows": rows, "saturation": sat, "chunk_bytes": len(payloads[0]),
            "intake": profile}


TABLE_HEAD = (f"{'actors':>6} {'offered':>8} {'sent':>8} {'received':>8} {'valid':>8} {'batched':>8} {'trained':>8} "
              f"{'update':>7} {'fan-out':>13} {'cpu learner/router/actors':>26}  refused\n"
              f"{'':>6} {'steps/s':>8} {'steps/s':>8} {'steps/s':>8} {'steps/s':>8} {'steps/s':>8} {'steps/s':>8} "
              f"{'ms':>7} {'med/p95 ms':>13}")


def table_line(r: dict) -> str:
    cpu = r["cpu"]
    return (f"{r['actors']:>6} {r['offered']:>8.0f} {r['sent']:>8.0f} {r['received']:>8.0f} {r['validated']:>8.0f} "
            f"{r['batched']:>8.0f} {r['trained']:>8.0f} {r['update_ms']:>7.0f} "
            f"{r['fanout_ms']:>6.1f}/{r['fanout_p95_ms']:<6.1f} "
            f"{100 * cpu['learner']:>8.0f}%/{100 * cpu['router']:>4.0f}%/{100 * cpu['actors']:>4.0f}%  "
            f"{r['refused'] or ''}" + ("  the learner sent no status for most of the window (busy)" if r.get("learner_silent") else ""))


def summary_line(sat: dict | None, rows: list[dict], rate: float) -> str:
    if sat is None:
        return f"the learner fell behind already at {rows[0]['actors']} actors of {rate:.0f} steps/s"
    beyond = rows[rows.index(sat) + 1] if rows.index(sat) + 1 < len(rows) else None
    tail = (f" (at {beyond['actors']} it validated {beyond['validated']:.0f} and trained {beyond['trained']:.0f} of "
            f"{beyond['offered']:.0f} steps/s)" if beyond is not None else " (the most tried; it did not saturate)")
    return (f"one learner serves {sat['actors']} actors of {rate:.0f} steps/s: "
            f"{sat['validated']:.0f} steps/s validated, {sat['trained']:.0f} trained{tail}")


def main(argv: list[str]) -> None:
    spec = SyntheticSpec(**json.loads(Path(argv[0]).read_text()))
    synthetic_actors(spec)


if __name__ == "__main__":
    main(sys.argv[1:])
