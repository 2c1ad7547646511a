"""The distributed system's roles as commands: ``moddec router|learner|actor|watchdog``
(``moddec recorder`` and ``moddec replay`` live with the recorder). Each is one process; compose
runs one per container, ``moddec train --actors N`` runs them all on this host."""

from __future__ import annotations

import logging
import socket
import time
from pathlib import Path

import click

from moddec.cli import ModdecError, bench, main
from moddec.train_cli import train_config, train_options

RUN = click.option("--run", "run_id", envvar="MODDEC_RUN", default="default", show_default=True,
                   help="Run id: part of every key expression (env MODDEC_RUN).")
ROUTER = click.option("--router", "routers", multiple=True, envvar="MODDEC_ROUTER",
                      help="Router endpoint(s) to connect to (env MODDEC_ROUTER, default tcp/127.0.0.1:7447).")
ZCONFIG = click.option("--zenoh-config", type=click.Path(dir_okay=False), envvar="MODDEC_ZENOH_CONFIG", default=None,
                       help="A Zenoh JSON5 config file for TLS, authentication and the like (env MODDEC_ZENOH_CONFIG).")


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _session(routers, zenoh_config):
    from common.wire.session import SessionConfig

    eps = tuple(e for r in routers for e in r.split(",") if e)
    return SessionConfig(connect=eps, config_file=zenoh_config)


@main.command()
@click.option("--listen", multiple=True, default=("tcp/127.0.0.1:7447",), show_default=True,
              help="Endpoint(s) to listen on (tcp/0.0.0.0:7447 for other hosts).")
@ZCONFIG
def router(listen, zenoh_config) -> None:
    """A Zenoh router in this process: pub/sub, queries and liveliness for every other role."""
    import signal
    import threading

    from common.wire.session import SessionConfig, open_session

    _logging()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(SessionConfig(mode="router", listen=tuple(listen), config_file=zenoh_config))
    except Exception as e:
        raise ModdecError(f"router could not listen on {', '.join(listen)}: {e}") from None
    logging.getLogger("moddec.router").info("listening on %s", ", ".join(listen))
    stop.wait()
    session.close()


@main.command()
@train_options
@RUN
@ROUTER
@ZCONFIG
@click.option("--max-lag", type=int, default=3, show_default=True, help="Policy versions a chunk may lag and still be used.")
@click.option("--checkpoint-every", type=int, default=1, show_default=True, help="Updates between checkpoints.")
@click.option("--no-resume", is_flag=True, help="Start afresh even if the run folder has a checkpoint.")
def learner(run_id, routers, zenoh_config, max_lag, checkpoint_every, no_resume, **opts) -> None:
    """The distributed learner: updates from actors' chunks, publishes weights (resumes by default)."""
    import torch

    from common.recording.mcap_file import RecordingError
    from learner.checkpoint import CheckpointError
    from learner.service import LearnerServiceConfig, run_learner

    _logging()
    torch.set_num_threads(1)
    try:
        cfg = LearnerServiceConfig(train=train_config(envs=0, checkpoint_every=checkpoint_every, **opts), run=run_id,
                                   max_lag=max_lag, resume=not no_resume, session=_session(routers, zenoh_config))
        code = run_learner(cfg)
    except (KeyError, ValueError, RecordingError, CheckpointError, FileNotFoundError) as e:
        raise ModdecError(str(e).strip('"')) from None
    except FloatingPointError as e:
        raise ModdecError(f"training stopped: {e}") from None
    raise SystemExit(code)


@main.command()
@RUN
@ROUTER
@ZCONFIG
@click.option("--actor-id", envvar="MODDEC_ACTOR_ID", default=None, help="Default: this host's name (a container's id).")
@click.option("--index", type=int, envvar="MODDEC_ACTOR_INDEX", default=0, show_default=True,
              help="Which scenario of the mix this actor drives; part of its episode seeds.")
@click.option("--restart", type=int, default=0, show_default=True, help="Restart count (the watchdog sets it).")
@click.option("--scenario", "-s", "scenarios", multiple=True, default=("single_lane_following",), show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--chunk-steps", type=int, default=128, show_default=True)
@click.option("--max-chunks", type=int, default=None, help="Stop after this many chunks.")
def actor(run_id, routers, zenoh_config, actor_id, index, restart, scenarios, seed, chunk_steps, max_chunks) -> None:
    """One actor: a PyBullet scene driven through the modular stack by the latest weights."""
    import torch

    from actor.service import ActorConfig, run_actor

    _logging()
    torch.set_num_threads(1)
    try:
        cfg = ActorConfig(run=run_id, actor_id=actor_id or socket.gethostname(), index=index, restart=restart,
                          scenarios=tuple(scenarios), seed=seed, chunk_steps=chunk_steps, max_chunks=max_chunks,
                          session=_session(routers, zenoh_config))
    except (KeyError, ValueError) as e:
        raise ModdecError(str(e).strip('"')) from None
    raise SystemExit(run_actor(cfg))


@main.command()
@RUN
@ROUTER
@ZCONFIG
@click.option("--backend", type=click.Choice(["local", "docker"]), default="local", show_default=True,
              help="local: start N actor processes itself; docker: watch the compose project's actor containers.")
@click.option("--actors", type=int, default=2, show_default=True, help="local: how many actors.")
@click.option("--hang-timeout", type=float, default=10.0, show_default=True, help="Seconds without heartbeat or progress.")
@click.option("--start-grace", type=float, default=60.0, show_default=True, help="Seconds a started actor has to report.")
@click.option("--max-restarts", type=int, default=5, show_default=True, help="Within 5 minutes, then the circuit opens.")
@click.option("--log-dir", type=click.Path(file_okay=False, path_type=Path), default=None, help="local: actors' logs.")
@click.option("--actor-arg", "actor_args", multiple=True, help="local: an argument passed on to every actor (repeat).")
def watchdog(run_id, routers, zenoh_config, backend, actors, hang_timeout, start_grace, max_restarts, log_dir,
             actor_args) -> None:
    """Restart dead and hung actors (local processes or Docker containers)."""
    from actor.backends import DockerBackend, LocalProcessBackend, actor_command
    from actor.watchdog import Slot, Watchdog, WatchdogConfig, run_watchdog

    _logging()
    cfg = WatchdogConfig(run=run_id, hang_timeout_s=hang_timeout, start_grace_s=start_grace, max_restarts=max_restarts,
                         session=_session(routers, zenoh_config))
    if backend == "local":
        passed = ["--run", run_id, *[a for r in routers for a in ("--router", r)], *actor_args]
        be = LocalProcessBackend(lambda slot: actor_command(slot, passed), log_dir)
        slots = [Slot(actor_id=f"actor-{i}", index=i) for i in range(actors)]
    else:
        try:
            be = DockerBackend()
        except Exception as e:
            raise ModdecError(f"cannot reach the Docker engine (is /var/run/docker.sock mounted?): {e}") from None
        slots = []
        for _ in range(30):  # compose may start the actors a little after us
            slots = be.discover()
            if slots:
                break
            time.sleep(1)
        if not slots:
            raise ModdecError("no actor containers found (label com.docker.compose.service=actor)")
    raise SystemExit(run_watchdog(Watchdog(cfg, be, slots)))


@main.command()
@RUN
@ROUTER
@ZCONFIG
@click.option("--out", type=click.Path(file_okay=False), default="outputs/recordings", show_default=True)
@click.option("--rotate-mb", type=int, default=256, show_default=True, help="Start a new file after this many MB.")
@click.option("--rotate-s", type=float, default=600.0, show_default=True, help="... or after this many seconds.")
def recorder(run_id, routers, zenoh_config, out, rotate_mb, rotate_s) -> None:
    """Record a run (chunks, weights, updates, status, events, heartbeats) to rotating MCAP files."""
    import signal

    from common.recording.recorder import Recorder, RecorderConfig

    _logging()
    rec = Recorder(RecorderConfig(run=run_id, out=out, rotate_bytes=rotate_mb * 1024 * 1024, rotate_s=rotate_s,
                                  session=_session(routers, zenoh_config)))
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: rec.stop.set())
    code = rec.run()
    if rec.error:
        raise ModdecError(rec.error)
    raise SystemExit(code)


@main.command()
@click.argument("recording", type=click.Path(exists=True, path_type=Path))
@train_options
def replay(recording, **opts) -> None:
    """Feed a recorded run to a fresh learner with the run's options and compare every update's weights."""
    import torch
    from tqdm import tqdm

    from common.recording.mcap_file import RecordingError
    from learner.replay import replay as run_replay

    torch.set_num_threads(1)
    try:
        opts["out"] = opts["out"] or Path("outputs/replay")
        cfg = train_config(envs=0, **opts)
        with tqdm(desc="replay", unit="update", disable=None) as bar:
            r = run_replay(recording, cfg, progress=bar)
    except (KeyError, ValueError, RecordingError) as e:
        raise ModdecError(str(e).strip('"')) from None
    click.echo(f"replayed {r.updates} updates: {r.matched} reproduced the recorded weights exactly"
               + (f"; {r.missing_chunks} chunks missing from the recording" if r.missing_chunks else "")
               + (f"; first mismatch at version {r.first_mismatch}" if r.first_mismatch else ""))
    if r.matched != r.updates:
        raise SystemExit(1)


@bench.command("distributed")
@click.option("--scenario", "-s", default="crossroad_merge@25", show_default=True)
@click.option("--steps", type=int, default=16384, show_default=True, help="Environment steps per run.")
@click.option("--actors", type=int, default=2, show_default=True)
@click.option("--chunk-steps", type=int, default=128, show_default=True)
@click.option("--port", type=int, default=17461, show_default=True)
def bench_distributed(scenario, steps, actors, chunk_steps, port) -> None:
    """Steps/s into learner updates: N actors over Zenoh vs the single-process trainer; weight-broadcast latency."""
    import torch

    from moddec.bench_distributed import run_bench

    torch.set_num_threads(1)
    run_bench(scenario, steps, actors, chunk_steps, port)
