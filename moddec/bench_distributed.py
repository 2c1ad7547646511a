"""Benchmarks of the distributed system against the single-process trainer on this host:
environment steps per second into learner updates, and weight-broadcast latency."""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from pathlib import Path

import click

from moddec.common.demos.collect import CollectConfig, collect
from moddec.common.models.acting import module_params
from moddec.common.scenarios import get_scenario
from moddec.learner.trainer import Trainer, TrainConfig


def _rate(history: list[dict]) -> float:
    """Steps per second between the first and the last update (start-up excluded alike for both)."""
    return (history[-1]["env_steps"] - history[0]["env_steps"]) / max(1e-9, history[-1]["t"] - history[0]["t"])


def single_process(cfg: TrainConfig) -> float:
    trainer = Trainer(cfg).prepare()
    history = []
    try:
        while trainer.iteration < trainer.iterations:
            row = trainer.step()
            history.append({"env_steps": row["env_steps"], "t": time.perf_counter()})
    finally:
        trainer.close()
    return _rate(history)


def distributed(cfg: TrainConfig, actors: int, chunk_steps: int, port: int, logs: Path) -> tuple[float, dict]:
    from moddec.common.wire.keys import Keys
    from moddec.common.wire.messages import decode
    from moddec.common.wire.session import SessionConfig, open_session
    from moddec.launch import Processes, wait_for_port, train_args

    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--run", "bench", "--router", endpoint]
    procs = Processes(logs)
    history, status = [], {}
    try:
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_for_port(port, router)
        session = open_session(SessionConfig(connect=(endpoint,)))

        def on_update(sample) -> None:
            u = decode(sample.payload.to_bytes(), "update")
            history.append({"env_steps": u["stats"]["env_steps"], "t": time.perf_counter()})

        def on_status(sample) -> None:
            status.update(decode(sample.payload.to_bytes(), "learner_status"))

        subs = [session.declare_subscriber(Keys("bench").updates, on_update),
                session.declare_subscriber(Keys("bench").status("learner"), on_status)]
        learner = procs.start("learner", ["learner", *train_args(cfg), *common, "--no-resume"])
        for i in range(actors):
            procs.start(f"actor-{i}", ["actor", *common, "--actor-id", f"actor-{i}", "--index", str(i),
                                       "--chunk-steps", str(chunk_steps), *[a for s in cfg.scenarios for a in ("-s", s)]])
        learner.wait(timeout=3600)
        for s in subs:
            s.undeclare()
        session.close()
    finally:
        procs.stop([f"actor-{i}" for i in range(actors)] + ["learner"])
        procs.stop(["router"])
    return _rate(history), status


def default_weights(run: str) -> bytes:
    """An encoded weights message of a fresh default LBM policy (what a starting actor fetches)."""
    from moddec.common.stack.decision import DecisionSpace
    from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
    from moddec.common.wire.messages import encode, weights_message
    from moddec.learner.algo import Learner, LearnerConfig

    lr = Learner(LAYOUT.size, DecisionSpace().sizes, LearnerConfig())
    return encode(weights_message(run, 0, "lbm", module_params(lr.policy), lr.norm, lr.cfg.net, lr.obs_size, lr.head_sizes,
                                  LAYOUT_VERSION))


def broadcast_latency(port: int, logs: Path, repeats: int = 200) -> dict:
    """Weights of the default LBM policy: put by one session, received by another, via the router;
    and fetched through a queryable as a starting actor does."""
    import zenoh

    from moddec.common.wire.session import SessionConfig, open_session
    from moddec.launch import Processes, wait_for_port

    payload = default_weights("bench")
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = Processes(logs)
    try:
        wait_for_port(port, procs.start("router", ["router", "--listen", endpoint]))
        a, b = (open_session(SessionConfig(connect=(endpoint,))) for _ in range(2))
        got = threading.Event()
        arrived = []
        sub = b.declare_subscriber("bench/weights", lambda s: (arrived.append(time.perf_counter()), got.set()))
        pub = a.declare_publisher("bench/weights", congestion_control=zenoh.CongestionControl.BLOCK)
        queryable = b.declare_queryable("bench/latest", lambda q: q.reply(q.key_expr, payload))
        time.sleep(0.5)
        push, fetch = [], []
        for _ in range(repeats):
            got.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            got.wait(5)
            push.append(arrived[-1] - t0)
        for _ in range(max(20, repeats // 5)):
            t0 = time.perf_counter()
            list(a.get("bench/latest", timeout=5))
            fetch.append(time.perf_counter() - t0)
        for x in (sub, pub, queryable):
            x.undeclare()
        a.close()
        b.close()
    finally:
        procs.stop(["router"])
    q = lambda xs: (statistics.median(xs) * 1e3, sorted(xs)[int(0.95 * len(xs))] * 1e3)  # noqa: E731
    return {"bytes": len(payload), "push_ms": q(push), "fetch_ms": q(fetch)}


def run_bench(scenario: str, steps: int, actors: int, chunk_steps: int, port: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        click.echo(f"demonstrations for {scenario} (2 episodes) ...")
        collect([get_scenario(scenario)], tmp / "demos", CollectConfig(episodes=5, keep=2))
        base = TrainConfig(scenarios=(scenario,), steps=steps, batch=512, dataset=str(tmp / "demos"), checkpoint_every=10**9)
        lat = broadcast_latency(port, tmp / "logs")
        click.echo(f"weight broadcast ({lat['bytes'] / 1024:.1f} KiB, via the router): push median {lat['push_ms'][0]:.2f} ms, "
                   f"p95 {lat['push_ms'][1]:.2f} ms; queryable fetch median {lat['fetch_ms'][0]:.2f} ms, p95 {lat['fetch_ms'][1]:.2f} ms")
        click.echo(f"single process, 2 environment copies, {steps} steps ...")
        single = single_process(TrainConfig(**{**base.__dict__, "envs": 2, "out": str(tmp / "single")}))
        click.echo(f"  {single:.0f} steps/s")
        click.echo(f"distributed: router, learner, {actors} actors over Zenoh, {steps} steps ...")
        dist, status = distributed(TrainConfig(**{**base.__dict__, "envs": 0, "out": str(tmp / "dist")}), actors,
                                   chunk_steps, port, tmp / "logs")
        click.echo(f"  {dist:.0f} steps/s; policy lag mean {status.get('lag', {}).get('mean', float('nan')):.2f} versions; "
                   f"rejected {status.get('rejected', {})}")
        click.echo(f"distributed / single process: {100 * dist / single:.0f} % (target >= 90 %)")


STARTUP_PHASES = ("starting", "waiting_weights", "building_scene", "running")


def startup(scenario: str, repeats: int, chunk_steps: int, port: int, logs: Path, on_start=lambda: None) -> list[dict]:
    """Actor processes started one after another against a router and a stand-in learner (a weights
    queryable and a chunk subscriber in this process): per start, the seconds from exec to each
    state its heartbeats announce and to its first chunk's arrival."""
    import subprocess
    import sys

    from moddec.common.wire.keys import Keys
    from moddec.common.wire.messages import decode
    from moddec.common.wire.session import SessionConfig, open_session
    from moddec.launch import Processes, wait_for_port

    keys, endpoint = Keys("bench"), f"tcp/127.0.0.1:{port}"
    payload = default_weights("bench")
    procs, seen, lock = Processes(logs), {}, threading.Lock()
    first_chunk = threading.Event()

    def mark(name: str) -> None:
        with lock:
            seen.setdefault(name, time.perf_counter())

    def on_heartbeat(sample) -> None:
        mark(decode(sample.payload.to_bytes(), "heartbeat")["state"])

    def on_chunk(_sample) -> None:
        mark("first_chunk")
        first_chunk.set()

    rows = []
    try:
        wait_for_port(port, procs.start("router", ["router", "--listen", endpoint]))
        session = open_session(SessionConfig(connect=(endpoint,)))
        ents = [session.declare_queryable(keys.weights, lambda q: q.reply(q.key_expr, payload)),
                session.declare_subscriber(keys.heartbeat(), on_heartbeat),
                session.declare_subscriber(keys.traj(), on_chunk)]
        for i in range(repeats):
            seen.clear()
            first_chunk.clear()
            t0 = time.perf_counter()
            with open(logs / f"actor-{i}.log", "w") as out:
                p = subprocess.Popen([sys.executable, "-m", "moddec", "actor", "--run", "bench", "--router", endpoint,
                                      "--actor-id", "actor-0", "--index", "0", "--restart", str(i + 1), "-s", scenario,
                                      "--chunk-steps", str(chunk_steps), "--max-chunks", "1", "--drain", "0"],
                                     stdout=out, stderr=subprocess.STDOUT)
                try:
                    if not first_chunk.wait(120):
                        raise RuntimeError(f"actor start {i} sent no chunk within 120 s (log: {logs / f'actor-{i}.log'})")
                    with lock:
                        rows.append({k: t - t0 for k, t in seen.items()})
                finally:
                    p.terminate()
                    p.wait(30)
            on_start()
        for e in ents:
            e.undeclare()
        session.close()
    finally:
        procs.stop(["router"])
    return rows


def run_startup_bench(scenario: str, repeats: int, chunk_steps: int, port: int) -> None:
    """Print exec → first chunk of an actor, phase by phase (medians), against the bare interpreter's start."""
    import subprocess
    import sys

    bare = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        bare.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp, click.progressbar(length=repeats, label="actor starts") as bar:
        rows = startup(scenario, repeats, chunk_steps, port, Path(tmp), on_start=lambda: bar.update(1))
    med = {k: statistics.median(r[k] for r in rows) for k in (*STARTUP_PHASES, "first_chunk")}
    before = 0.0
    click.echo(f"actor exec to first chunk ({chunk_steps} steps of {scenario}), median of {repeats} starts:")
    labels = {"starting": "imports, Zenoh session", "waiting_weights": "declaring keys",
              "building_scene": "weights fetched and decoded", "running": "scene built",
              "first_chunk": f"{chunk_steps} steps, chunk sent"}
    for k in (*STARTUP_PHASES, "first_chunk"):
        click.echo(f"  {labels[k]:<30} {med[k] - before:6.2f} s   (at {med[k]:.2f} s)")
        before = med[k]
    click.echo(f"exec to first chunk: {med['first_chunk']:.2f} s (target <= 2 s); "
               f"the bare interpreter starts in {statistics.median(bare):.3f} s")
