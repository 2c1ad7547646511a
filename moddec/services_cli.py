"""The distributed system's roles as commands: ``moddec router|learner|actor|watchdog``
(``moddec recorder`` and ``moddec replay`` live with the recorder). Each is one process; compose
runs one per container, ``moddec train --actors N`` runs them all on this host."""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import socket
import secrets
import time
import zlib
from pathlib import Path

import click

from moddec.errors import ModdecError
from moddec.options import config_option
from moddec.train_cli import train_config, train_options

SESSION = "moddec.common.wire.session:SessionConfig"
ACTOR = "moddec.actor.service:ActorConfig"
WATCHDOG = "moddec.actor.watchdog:WatchdogConfig"
LEARNER = "moddec.learner.service:LearnerServiceConfig"
RECORDER = "moddec.common.recording.recorder:RecorderConfig"


def client_options(f):
    """--run, --router, --zenoh-config and --connect-timeout (each with its MODDEC_ variable) become
    ``run_id`` and a ``session`` for the command; an unreachable router becomes a one-line error."""
    @config_option("--run", "run_id", envvar="MODDEC_RUN", source="moddec.common.wire.keys:DEFAULT_RUN",
                   help="Run id: part of every key expression.")
    @config_option("--router", "routers", multiple=True, envvar="MODDEC_ROUTER",
                   source="moddec.common.wire.session:DEFAULT_ENDPOINTS",
                   help="Router endpoint(s) to connect to (several: comma-separated or repeated).")
    @click.option("--zenoh-config", type=click.Path(dir_okay=False), envvar="MODDEC_ZENOH_CONFIG", default=None,
                  show_envvar=True, help="A Zenoh JSON5 config file for TLS, authentication and the like.")
    @config_option("--connect-timeout", type=float, envvar="MODDEC_CONNECT_TIMEOUT", source=f"{SESSION}.connect_timeout_s",
                   help="Give up on the router after this many seconds (exit status 2; 0: wait).")
    @functools.wraps(f)
    def wrapper(run_id, routers, zenoh_config, connect_timeout, **kw):
        from moddec.common.wire.keys import check_name
        from moddec.common.wire.session import RouterUnreachable, SessionConfig

        eps = tuple(e.strip() for r in routers for e in r.split(",") if e.strip())
        try:
            check_name("run id", run_id)
            session = SessionConfig(connect=eps, config_file=zenoh_config,
                                    connect_timeout_s=connect_timeout if connect_timeout else None)
            return f(run_id=run_id, session=session, **kw)
        except (RouterUnreachable, FileNotFoundError, ValueError) as e:
            raise ModdecError(str(e)) from None
    return wrapper


def _logging(role: str) -> None:
    """Log lines to stderr and, where MODDEC_LOG_DIR is set (compose's logs volume), to a file."""
    from moddec.common.wire.identity import process_name

    handlers: list[logging.Handler] = [logging.StreamHandler()]
    log_dir = os.environ.get("MODDEC_LOG_DIR")
    if log_dir:
        try:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            handlers.append(logging.FileHandler(Path(log_dir) / f"{role}-{process_name()}.log"))
        except OSError as e:
            raise ModdecError(f"cannot write logs to {log_dir} (MODDEC_LOG_DIR): {e}") from None
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", handlers=handlers)


@click.command()
@config_option("--listen", multiple=True, envvar="MODDEC_LISTEN", source="moddec.common.wire.session:RouterConfig.listen")
@click.option("--zenoh-config", type=click.Path(dir_okay=False), envvar="MODDEC_ZENOH_CONFIG", default=None,
              help="A Zenoh JSON5 config file for TLS, authentication and the like (env MODDEC_ZENOH_CONFIG).")
def router(listen, zenoh_config) -> None:
    """A Zenoh router in this process: pub/sub, queries and liveliness for every other role."""
    import signal
    import threading

    from moddec.common.wire.session import SessionConfig, open_session

    _logging("router")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(SessionConfig(mode="router", listen=tuple(listen), config_file=zenoh_config))
    except Exception as e:
        raise ModdecError(f"router could not listen on {', '.join(listen)}: {e}") from None
    log = logging.getLogger("moddec.router")
    log.info("listening on %s", ", ".join(listen))
    stop.wait()
    # a router holds no state worth a wait: Zenoh's close, which has been seen to take over 30 s on
    # a loaded core, gets 5 s, then the process exits anyway
    closer = threading.Thread(target=session.close, daemon=True)
    closer.start()
    closer.join(5.0)
    if closer.is_alive():
        log.warning("the Zenoh session did not close within 5 s; exiting without waiting for it")
        logging.shutdown()
        os._exit(0)


@click.command()
@train_options
@client_options
@config_option("--max-lag", envvar="MODDEC_MAX_LAG", source=f"{LEARNER}.max_lag")
@config_option("--checkpoint-every", envvar="MODDEC_CHECKPOINT_EVERY", source=f"{LEARNER}.train.checkpoint_every",
               help="Updates between checkpoints (each before the weights it holds are published).")
@config_option("--resume/--no-resume", source=f"{LEARNER}.resume")
@config_option("--drain", "drain_s", type=float, source=f"{LEARNER}.drain_s")
@config_option("--max-batch", envvar="MODDEC_MAX_BATCH", source=f"{LEARNER}.max_batch")
def learner(run_id, session, max_lag, checkpoint_every, resume, drain_s, max_batch, **opts) -> None:
    """The distributed learner: updates from actors' chunks, publishes weights (resumes by default)."""
    import torch

    from moddec.common.recording.mcap_file import RecordingError
    from moddec.learner.checkpoint import CheckpointError
    from moddec.learner.service import LearnerServiceConfig, run_learner

    _logging("learner")
    torch.set_num_threads(1)
    try:
        cfg = LearnerServiceConfig(train=train_config(envs=0, checkpoint_every=checkpoint_every, **opts), run=run_id,
                                   max_lag=max_lag, resume=resume, drain_s=drain_s, max_batch=max_batch,
                                   session=session)
        code = run_learner(cfg)
    except (KeyError, ValueError, RecordingError, CheckpointError, FileNotFoundError) as e:
        raise ModdecError(str(e).strip('"')) from None
    except FloatingPointError as e:
        raise ModdecError(f"training stopped: {e}") from None
    raise SystemExit(code)


@click.command()
@client_options
@click.option("--actor-id", envvar="MODDEC_ACTOR_ID", default=None,
              help="Default: the container's id inside Docker, else this host's name.")
@click.option("--index", type=int, envvar="MODDEC_ACTOR_INDEX", default=None, show_envvar=True,
              help="Which scenario of the mix this actor drives; part of its episode seeds (default: from the actor id).")
@click.option("--restart", type=int, default=None,
              help="Restart count, part of the episode seeds (the local watchdog sets it; default: a random one, so "
                   "that a container restarted by Docker never replays its episodes).")
@config_option("--scenario", "-s", "scenarios", multiple=True, envvar="MODDEC_SCENARIO", source=f"{ACTOR}.scenarios",
               help="Scenario name or NAME@SPEED (repeatable): actor i drives the i-th of the mix.")
@config_option("--seed", envvar="MODDEC_SEED", source=f"{ACTOR}.seed", help="Part of the episode seeds (the learner's --seed).")
@config_option("--chunk-steps", envvar="MODDEC_CHUNK_STEPS", source=f"{ACTOR}.chunk_steps")
@config_option("--hold", envvar="MODDEC_HOLD", source=f"{ACTOR}.hold")
@config_option("--commit", envvar="MODDEC_COMMIT", source=f"{ACTOR}.commit")
@config_option("--max-chunks", type=int, source=f"{ACTOR}.max_chunks")
@config_option("--health-file", type=click.Path(dir_okay=False), envvar="MODDEC_HEALTH_FILE", source=f"{ACTOR}.health_file")
@config_option("--debug-commands/--no-debug-commands", source=f"{ACTOR}.debug_commands")
@config_option("--spool-dir", envvar="MODDEC_SPOOL_DIR", source=f"{ACTOR}.spool_dir")
@config_option("--drain", "drain_s", type=float, source=f"{ACTOR}.drain_s")
def actor(run_id, session, actor_id, index, restart, scenarios, seed, chunk_steps, hold, commit, max_chunks, health_file,
          debug_commands, spool_dir, drain_s) -> None:
    """One actor: a PyBullet scene driven through the modular stack by the latest weights."""
    from moddec.actor.service import ActorConfig, run_actor

    _logging("actor")
    from moddec.common.wire.identity import process_name

    actor_id = actor_id or process_name()
    if index is None:  # compose replicas are alike: a stable index from the container's name
        index = zlib.crc32(actor_id.encode()) % 1000
    if restart is None:
        restart = 1 + secrets.randbelow(10 ** 6)
        logging.getLogger("moddec.actor").info("no --restart given: seeds from restart number %d", restart)
    try:
        cfg = ActorConfig(run=run_id, actor_id=actor_id, index=index, restart=restart, scenarios=tuple(scenarios),
                          seed=seed, chunk_steps=chunk_steps, hold=hold, commit=commit, max_chunks=max_chunks, health_file=health_file,
                          debug_commands=debug_commands, spool_dir=spool_dir or None, drain_s=drain_s, session=session)
    except (KeyError, ValueError) as e:
        raise ModdecError(str(e).strip('"')) from None
    raise SystemExit(run_actor(cfg))


@click.command()
@client_options
@click.option("--backend", type=click.Choice(["local", "docker"]), default="local", show_default=True,
              help="local: start N actor processes itself; docker: watch the compose project's actor containers.")
@config_option("--actors", envvar="MODDEC_ACTORS", source=f"{WATCHDOG}.actors")
@config_option("--hang-timeout", envvar="MODDEC_HANG_TIMEOUT", source=f"{WATCHDOG}.hang_timeout_s")
@config_option("--start-grace", envvar="MODDEC_START_GRACE", source=f"{WATCHDOG}.start_grace_s")
@config_option("--scene-timeout", envvar="MODDEC_SCENE_TIMEOUT", source=f"{WATCHDOG}.scene_timeout_s")
@config_option("--weights-timeout", type=float, envvar="MODDEC_WEIGHTS_TIMEOUT", source=f"{WATCHDOG}.weights_timeout_s")
@config_option("--max-restarts", envvar="MODDEC_MAX_RESTARTS", source=f"{WATCHDOG}.max_restarts")
@click.option("--log-dir", type=click.Path(file_okay=False, path_type=Path), default=None, help="local: actors' logs.")
@click.option("--actor-arg", "actor_args", multiple=True, help="local: an argument passed on to every actor (repeat).")
@click.option("--actor-zenoh-config", default=None, metavar="TEMPLATE",
              help="local: each actor's own Zenoh config file, '{actor}' standing for its id "
                   "(e.g. access/{actor}.json5 from `moddec access`: every actor logs in as itself).")
def watchdog(run_id, session, backend, actors, hang_timeout, start_grace, scene_timeout, weights_timeout, max_restarts,
             log_dir, actor_args, actor_zenoh_config) -> None:
    """Restart dead and hung actors (local processes or Docker containers)."""
    from moddec.actor.backends import DockerBackend, LocalProcessBackend, actor_command
    from moddec.actor.watchdog import Slot, Watchdog, WatchdogConfig, run_watchdog

    _logging("watchdog")
    cfg = WatchdogConfig(run=run_id, actors=actors, hang_timeout_s=hang_timeout, start_grace_s=start_grace,
                         scene_timeout_s=scene_timeout, weights_timeout_s=weights_timeout or None,
                         max_restarts=max_restarts, session=session)
    if backend == "local":
        passed = ["--run", run_id, *[a for r in session.connect for a in ("--router", r)], *actor_args]
        if actor_zenoh_config is not None and "{actor}" not in actor_zenoh_config:
            raise ModdecError("--actor-zenoh-config needs '{actor}' where each actor's id goes")

        def command(slot):
            own = [] if actor_zenoh_config is None else ["--zenoh-config", actor_zenoh_config.replace("{actor}", slot.actor_id)]
            return actor_command(slot, passed + own)

        be = LocalProcessBackend(command, log_dir)
        slots = [Slot(actor_id=f"actor-{i}", index=i) for i in range(actors)]
    else:
        try:
            be = DockerBackend(project=os.environ.get("MODDEC_COMPOSE_PROJECT"))
        except Exception as e:
            raise ModdecError(f"cannot reach the Docker engine (is /var/run/docker.sock mounted?): {e}") from None
        from moddec.common.wire.signals import exit_on_signals

        slots = []
        with exit_on_signals():
            for _ in range(30):  # compose may start the actors a little after us
                slots = be.discover()
                if slots:
                    break
                time.sleep(1)
        if not slots:
            raise ModdecError("no actor containers found (label com.docker.compose.service=actor)")
    raise SystemExit(run_watchdog(Watchdog(cfg, be, slots)))


@click.command()
@client_options
@config_option("--out", type=click.Path(file_okay=False), source=f"{RECORDER}.out")
@config_option("--rotate-mb", source=f"{RECORDER}.rotate_mb", help="Start a new file after this many MB ...")
@config_option("--rotate-s", source=f"{RECORDER}.rotate_s")
def recorder(run_id, session, out, rotate_mb, rotate_s) -> None:
    """Record a run (chunks, weights, updates, status, events, heartbeats) to rotating MCAP files."""
    import signal

    from moddec.common.recording.recorder import Recorder, RecorderConfig

    _logging("recorder")
    rec = Recorder(RecorderConfig(run=run_id, out=out, rotate_bytes=rotate_mb * 1024 * 1024, rotate_s=rotate_s,
                                  session=session))
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: rec.stop.set())
    code = rec.run()
    if rec.error:
        raise ModdecError(rec.error)
    raise SystemExit(code)


@click.command()
@click.argument("recording", type=click.Path(exists=True, path_type=Path))
@train_options
def replay(recording, **opts) -> None:
    """Feed a recorded run to a fresh learner with the run's options and compare every update's weights."""
    import torch
    from moddec.common.progress import progress
    from moddec.common.recording.mcap_file import RecordingError
    from moddec.learner.replay import replay as run_replay

    torch.set_num_threads(1)
    try:
        opts["out"] = opts["out"] or Path("outputs/replay")
        cfg = train_config(envs=0, **opts)
        with progress(desc="replay", unit="update") as bar:
            r = run_replay(recording, cfg, progress=bar)
    except (KeyError, ValueError, RecordingError) as e:
        raise ModdecError(str(e).strip('"')) from None
    click.echo(f"replayed {r.updates} updates: {r.matched} reproduced the recorded weights exactly"
               + (f"; {r.missing_chunks} chunks missing from the recording" if r.missing_chunks else "")
               + (f"; first mismatch at version {r.first_mismatch}" if r.first_mismatch else ""))
    if r.matched != r.updates:
        raise SystemExit(1)


@click.command("distributed")
@click.option("--scenario", "-s", default="crossroad_merge@25", show_default=True)
@click.option("--steps", type=int, default=16384, show_default=True, help="Environment steps per run.")
@config_option("--actors", source=f"{WATCHDOG}.actors")
@config_option("--chunk-steps", source=f"{ACTOR}.chunk_steps")
@click.option("--port", type=int, default=17461, show_default=True)
def bench_distributed(scenario, steps, actors, chunk_steps, port) -> None:
    """Steps/s into learner updates: N actors over Zenoh vs the single-process trainer; weight-broadcast latency."""
    import torch

    from moddec.bench_distributed import run_bench

    torch.set_num_threads(1)
    run_bench(scenario, steps, actors, chunk_steps, port)


@click.command("startup")
@click.option("--scenario", "-s", default="crossroad_merge@25", show_default=True)
@click.option("--repeats", "-n", type=int, default=5, show_default=True, help="Actor starts to time.")
@config_option("--chunk-steps", source=f"{ACTOR}.chunk_steps")
@click.option("--port", type=int, default=17462, show_default=True)
def bench_startup(scenario, repeats, chunk_steps, port) -> None:
    """Actor exec to first chunk, phase by phase, against a stand-in learner that serves weights."""
    from moddec.bench_distributed import run_startup_bench

    run_startup_bench(scenario, repeats, chunk_steps, port)


@click.command("learner")
@click.option("--scenario", "-s", default="crossroad_merge@25", show_default=True, help="Where the recorded chunks come from.")
@click.option("--actors", "levels", default="1,2,4,8,16,32,64,128,256", show_default=True,
              help="Numbers of simulated actors to try, in order (comma-separated).")
@click.option("--seconds", type=float, default=5.0, show_default=True, help="Measured seconds per number of actors.")
@click.option("--warmup", type=float, default=1.5, show_default=True, help="Seconds before each measurement.")
@click.option("--procs", type=int, default=2, show_default=True, help="Synthetic-actor processes (each simulates many actors).")
@config_option("--chunk-steps", source=f"{ACTOR}.chunk_steps")
@click.option("--batch", type=int, default=512, show_default=True, help="The learner's steps per update.")
@config_option("--max-batch", source=f"{LEARNER}.max_batch")
@click.option("--port", type=int, default=17463, show_default=True)
def bench_learner(scenario, levels, seconds, warmup, procs, chunk_steps, batch, max_batch, port) -> None:
    """How many actors one learner serves: synthetic actors replay recorded chunks at a real actor's rate."""
    from moddec.bench_learner import run_learner_bench

    try:
        counts = [int(x) for x in levels.split(",") if x.strip()]
    except ValueError:
        raise ModdecError(f"--actors takes comma-separated numbers, not {levels!r}") from None
    if not counts or min(counts) < 1 or procs < 1 or seconds <= 0:
        raise ModdecError("--actors needs numbers >= 1, --procs >= 1 and --seconds > 0")
    run_learner_bench(scenario, counts, seconds, warmup, procs, chunk_steps, batch, port, max_batch=max_batch)


@click.command()
@click.argument("service", type=click.Choice(["router", "learner", "watchdog", "recorder", "actor"]))
@client_options
@click.option("--timeout", type=float, default=5.0, show_default=True, help="Seconds to wait for an answer.")
@click.option("--max-age", type=float, default=60.0, show_default=True,
              help="actor: the health file must be younger than this (seconds).")
@config_option("--health-file", envvar="MODDEC_HEALTH_FILE", source=f"{ACTOR}.health_file")
def status(service, run_id, session, timeout, max_age, health_file) -> None:
    """Is a service up? router: its port answers; learner, watchdog: their status (printed as JSON);
    actor (inside its container): its heartbeat file is fresh. Exit 0 if so, 1 if not (healthchecks)."""
    import json

    if service == "actor":
        age = time.time() - os.path.getmtime(health_file) if os.path.exists(health_file) else float("inf")
        try:
            last = json.loads(Path(health_file).read_text())   # the heartbeat's state, steps, chunks, version
        except (OSError, ValueError):
            last = None
        click.echo(f"last heartbeat {age:.1f} s ago" + (f": {json.dumps(last)}" if last else ""))
        raise SystemExit(0 if age < max_age else 1)
    if service == "router":
        endpoint = session.endpoints()[0]
        host, _, port = endpoint.split("/", 1)[1].rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=timeout).close()
        except OSError as e:
            click.echo(f"router {endpoint}: {e}")
            raise SystemExit(1)
        click.echo(f"router {endpoint}: up")
        return
    from moddec.common.wire.keys import Keys
    from moddec.common.wire.session import open_session

    s = open_session(dataclasses.replace(session, connect_timeout_s=timeout))  # a probe waits --timeout, no longer
    try:
        replies = list(s.get(Keys(run_id).status(service), timeout=timeout))
    finally:
        s.close()
    for r in replies:
        if r.ok is not None:
            import msgpack

            msg = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
            click.echo(json.dumps({k: v for k, v in msg.items() if k not in ("last",)}, default=str))
            return
    click.echo(f"no answer from the {service} of run {run_id!r} within {timeout:g} s")
    raise SystemExit(1)


@click.command()
@config_option("--run", "run_id", envvar="MODDEC_RUN", source="moddec.common.wire.keys:DEFAULT_RUN", help="Run id.")
@click.option("--actors", type=click.IntRange(min=0), default=2, show_default=True,
              help="Actor users actor-0 .. actor-(N-1), the ids the watchdog gives its actors.")
@click.option("--actor-id", "actor_ids", multiple=True, help="An actor user with this id instead (repeatable).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("access"), show_default=True)
def access(run_id, actors, actor_ids, out) -> None:
    """Credentials and access rules for a run that spans hosts: users.txt, the router's
    router.json5 (user/password login, deny-by-default rules: each actor publishes only on its own
    keys, only the learner publishes weights) and one client file per user (USER.json5)."""
    from moddec.common.wire.access import write_access_files

    ids = tuple(actor_ids) or tuple(f"actor-{i}" for i in range(actors))
    try:
        paths = write_access_files(out, run_id, ids)
    except ValueError as e:
        raise ModdecError(str(e)) from None
    click.echo(f"wrote {', '.join(p.name for p in paths.values())} to {out}/ (secrets: mode 0600)")
    click.echo(f"  moddec router --listen tcp/0.0.0.0:7447 --zenoh-config {out}/router.json5")
    click.echo(f"  moddec learner --run {run_id} --router tcp/HOST:7447 --zenoh-config {out}/learner.json5 ...")
    click.echo(f"  moddec watchdog --run {run_id} --router tcp/HOST:7447 --zenoh-config {out}/watchdog.json5 "
               f"--actor-zenoh-config '{out}/{{actor}}.json5' ...")
    click.echo(f"  moddec recorder --run {run_id} --router tcp/HOST:7447 --zenoh-config {out}/recorder.json5")
    click.echo(f"  moddec status learner --run {run_id} --router tcp/HOST:7447 --zenoh-config {out}/operator.json5")


@click.command("check-recording")
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
def check_recording(paths) -> None:
    """Validate every message of MCAP recordings (files or folders) against the JSON Schema its own
    channel registered, read with the official MCAP reader; exit 1 naming the first problems."""
    from moddec.common.recording.check import check_recordings

    r = check_recordings(list(paths))
    total = sum(r.messages.values())
    click.echo(f"{r.files} file(s), {total} messages: " + ", ".join(f"{t} {n}" for t, n in sorted(r.messages.items())))
    for item in r.invalid:
        click.echo("  ..." if item is None else f"  {item[0]} {item[1]} at {item[2]}: {item[3]}")
    if not r.files:
        raise ModdecError("no MCAP files found")
    if r.invalid:
        click.echo(f"{len(r.invalid)} invalid message(s)", err=True)
        raise SystemExit(1)
    click.echo("every message validates against its channel's schema")


LEARNER_COMMANDS = ("stop", "checkpoint", "finish")
ACTOR_COMMANDS = ("stop", "hang")


@click.command()
@click.argument("command", type=click.Choice(sorted(set(LEARNER_COMMANDS + ACTOR_COMMANDS))))
@click.argument("target")
@client_options
def send(command, target, run_id, session) -> None:
    """Send a command: TARGET is `learner` (stop: checkpoint and exit; checkpoint: now; finish: end
    training as if its step target were reached, stopping the actors and acknowledging their last
    chunks), `actors` (all of them) or one actor id (stop; hang: block its simulation loop, for
    actors started with --debug-commands)."""
    from moddec.common.wire.keys import Keys, check_name
    from moddec.common.wire.messages import encode, message, now
    from moddec.common.wire.session import open_session

    allowed = LEARNER_COMMANDS if target == "learner" else ACTOR_COMMANDS
    if command not in allowed:
        raise ModdecError(f"{target} takes {', '.join(allowed)}, not {command!r}")
    try:
        check_name("target", target)
    except ValueError as e:
        raise ModdecError(str(e)) from None
    s = open_session(session)
    try:
        s.put(Keys(run_id).control(target), encode(message("command", run_id, command=command, target=target, time=now())))
        time.sleep(0.2)   # let the put leave before the session closes
    finally:
        s.close()
    click.echo(f"sent {command} to {target} of run {run_id!r}")


COMMANDS = (router, learner, actor, watchdog, recorder, replay, check_recording, status, access, send)
BENCH_COMMANDS = (bench_distributed, bench_startup, bench_learner)
