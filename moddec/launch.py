"""Single-host mode: router, learner, watchdog (which runs the actors) and recorder as local
processes on 127.0.0.1, a progress bar fed by the learner's status, and an orderly shutdown on
Ctrl-C or when training is done. Children run in sessions of their own (the terminal's Ctrl-C
reaches only this process, which stops them in order) and die with it if it is killed.
"""

from __future__ import annotations

import dataclasses
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import click

from moddec.actor.service import ActorConfig
from moddec.actor.watchdog import WatchdogConfig
from moddec.common.wire.keys import DEFAULT_RUN
from moddec.common.wire.session import DEFAULT_ENDPOINT
from moddec.common.workers import die_with_parent
from moddec.learner.service import LearnerServiceConfig
from moddec.learner.trainer import TrainConfig


@dataclass(frozen=True)
class Launch:
    """A single-host run; every default is the one of the service it configures."""
    train: TrainConfig = field(default_factory=TrainConfig)
    actors: int = WatchdogConfig.actors
    run: str = DEFAULT_RUN
    port: int = int(DEFAULT_ENDPOINT.rpartition(":")[2])
    chunk_steps: int = ActorConfig.chunk_steps
    record: bool = True
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    max_lag: int = LearnerServiceConfig.max_lag

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"


def train_args(cfg: TrainConfig) -> list[str]:
    """The command-line form of a TrainConfig, for the learner process."""
    args = [a for s in cfg.scenarios for a in ("-s", s)]
    args += ["--algo", cfg.algo, "--steps", str(cfg.steps), "--batch", str(cfg.batch), "--seed", str(cfg.seed),
             "--out", cfg.out, "--window", str(cfg.learner.gail.window),
             "--grad-penalty", str(cfg.learner.gail.grad_penalty), "--optimizer", cfg.learner.optimizer,
             "--disc-replay", str(cfg.learner.gail.policy_replay)]
    args += ["--state-baseline"] if cfg.learner.gail.state_baseline else []
    args += ["--disc-inputs", ",".join(cfg.learner.gail.disc_inputs)] if cfg.learner.gail.disc_inputs else []
    args += ["--demos-dir", cfg.demos_dir, "--demo-keep", str(cfg.demo_keep), "--eval-every", str(cfg.eval_every),
             "--eval-episodes", str(cfg.eval_episodes), "--warm-start", str(cfg.warm_start), "--anchor", str(cfg.anchor),
             "--anchor-floor", str(cfg.anchor_floor), "--infer-episodes", str(cfg.infer.max_episodes), "--hold", str(cfg.hold),
             "--commit", str(cfg.commit)]
    args += ["--bc-warm-start", str(cfg.bc_warm_start)] + ([] if cfg.safety_masks else ["--no-safety-masks"])
    args += [] if cfg.junction_safety else ["--no-junction-safety"]
    return args + (["--dataset", cfg.dataset] if cfg.dataset else [])


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the router exited with status {proc.returncode} (is port {port} in use?)")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"the router did not open port {port} within {timeout:.0f} s")


class Processes:
    def __init__(self, log_dir: Path) -> None:
        self.log_dir, self.procs = log_dir, {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        with open(self.log_dir / f"{name}.log", "ab") as out:
            p = subprocess.Popen([sys.executable, "-m", "moddec", *args], stdout=out, stderr=subprocess.STDOUT,
                                 start_new_session=True, preexec_fn=die_with_parent)
        self.procs[name] = p
        return p

    def stop(self, names: list[str], grace_s: float = 30.0) -> None:
        for n in names:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.terminate()
        for n in names:
            p = self.procs.get(n)
            if p is None:
                continue
            try:
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                click.echo(f"{n} did not stop within {grace_s:.0f} s: killing it", err=True)
                p.kill()
                p.wait()


def launch_single_host(launch: Launch) -> int:
    from moddec.common.progress import progress
    from moddec.common.wire.keys import Keys
    from moddec.common.wire.messages import WireError, decode
    from moddec.common.wire.session import SessionConfig, open_session

    from moddec.learner.trainer import inference_episodes, inferred_decisions, load_expert

    cfg = launch.train
    out = Path(cfg.out)
    # demonstrations first, in this process with a progress bar (every service then finds them)
    dataset = load_expert(cfg, progress=True)
    cfg = dataclasses.replace(cfg, dataset=str(dataset.root))
    if cfg.uses_inferred_decisions:
        with progress(total=inference_episodes(cfg, dataset), desc="inferring decisions", unit="episode") as bar:
            inferred_decisions(cfg, dataset, progress=bar)  # here, with its progress; the learner then reads the cache
    procs = Processes(out / "logs")
    common = ["--run", launch.run, "--router", launch.endpoint]
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    click.echo(f"single-host run {launch.run!r}: router {launch.endpoint}, learner, watchdog with {launch.actors} actors"
               f"{', recorder' if launch.record else ''}; logs in {out / 'logs'}/")
    code = 1
    try:
        router = procs.start("router", ["router", "--listen", launch.endpoint])
        wait_for_port(launch.port, router)
        learner = procs.start("learner", ["learner", *train_args(cfg), *common, "--max-lag", str(launch.max_lag)])
        if launch.record:
            procs.start("recorder", ["recorder", *common, "--out", str(out / "recordings")])
        actor_args = [a for s in cfg.scenarios for a in ("--actor-arg=-s", f"--actor-arg={s}")]
        actor_args += [f"--actor-arg=--seed={cfg.seed}", f"--actor-arg=--chunk-steps={launch.chunk_steps}",
                       f"--actor-arg=--hold={cfg.hold}", f"--actor-arg=--commit={cfg.commit}", f"--actor-arg=--spool-dir={out / 'spool'}"]
        procs.start("watchdog", ["watchdog", *common, "--actors", str(launch.actors), "--log-dir", str(out / "logs"),
                                 "--hang-timeout", str(launch.watchdog.hang_timeout_s), *actor_args])
        session = open_session(SessionConfig(connect=(launch.endpoint,)))
        status: dict = {}

        def on_status(sample) -> None:
            try:
                status.update(decode(sample.payload.to_bytes(), "learner_status"))
            except WireError:
                pass

        sub = session.declare_subscriber(Keys(launch.run).status("learner"), on_status)
        with progress(total=cfg.steps, desc=f"train {cfg.algo} ({launch.actors} actors)", unit="step") as bar:
            asked, recorder_lost = 0.0, False
            while not stop.is_set():
                if not status and time.monotonic() - asked > 1.0:   # preparing: it serves its phase, puts nothing
                    asked = time.monotonic()
                    for reply in session.get(Keys(launch.run).status("learner"), timeout=0.5):
                        if reply.ok is not None:
                            try:
                                phase = decode(reply.ok.payload.to_bytes(), "learner_status").get("phase") or {}
                            except WireError:
                                continue
                            left = f", about {phase['eta_s']:.0f} s left" if phase.get("eta_s") is not None else ""
                            bar.set_postfix_str(f"learner {phase.get('name', 'starting').replace('_', ' ')}"
                                                + (f" {phase['done']}/{phase['total']}" if phase.get("total") else "") + left)
                if status:
                    bar.n = min(status["env_steps"], cfg.steps)
                    rej = sum(status["rejected"].values())
                    bar.set_postfix_str(f"v{status['version']} {status['steps_per_s']:.0f} steps/s lag "
                                        f"{status['lag']['mean']:.1f} rejected {rej}", refresh=False)
                    bar.refresh()
                if learner.poll() is not None:
                    code = learner.returncode
                    break
                # the watchdog ends cleanly (0) once training is done and its actors stopped: that is no failure;
                # a recorder that stopped (a full disk) loses the recording, not the training
                recorder = procs.procs.get("recorder")
                if recorder is not None and recorder.poll() not in (None, 0) and not recorder_lost:
                    recorder_lost = True
                    click.echo(f"the recorder stopped (status {recorder.returncode}, see {out / 'logs' / 'recorder.log'}); "
                               "training goes on without a recording", err=True)
                dead = [n for n in ("router", "watchdog") if procs.procs[n].poll() not in (None, 0)]
                if dead:
                    click.echo(f"{', '.join(dead)} exited unexpectedly (see {out / 'logs'}); stopping", err=True)
                    break
                time.sleep(0.25)
        if stop.is_set():
            click.echo("stopping (Ctrl-C): actors, learner (checkpoint), recorder, router", err=True)
            code = 130
        sub.undeclare()
        session.close()
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
    finally:
        procs.stop(["watchdog"])            # it stops its actors first
        procs.stop(["learner", "recorder"])
        procs.stop(["router"])
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if code == 0:
        click.echo(f"done: checkpoint, metrics.csv, tb/ and learning_curve.png in {out}/"
                   + (f", recordings in {out / 'recordings'}/" if launch.record else ""))
    return code
