"""Where the watchdog's actors run: local processes (single-host mode) or Docker containers."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

from moddec.actor.watchdog import Slot
from moddec.common.workers import die_with_parent

log = logging.getLogger("moddec.watchdog")


class LocalProcessBackend:
    """Each actor is a child process (``command(slot)`` gives its argv); logs go to ``log_dir``."""

    def __init__(self, command: Callable[[Slot], list[str]], log_dir: Path | None = None) -> None:
        self.command, self.log_dir = command, log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, slot: Slot) -> None:
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{slot.actor_id}.log", "ab")
        self.procs[slot.actor_id] = subprocess.Popen(self.command(slot), stdout=out, stderr=subprocess.STDOUT,
                                                     preexec_fn=die_with_parent, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if out is not subprocess.DEVNULL:
            out.close()

    def exit_code(self, slot: Slot) -> int | None:
        p = self.procs.get(slot.actor_id)
        return None if p is None else p.poll()

    def kill(self, slot: Slot) -> None:
        p = self.procs.get(slot.actor_id)
        if p is not None and p.poll() is None:
            p.kill()          # SIGKILL also ends a SIGSTOPped process
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                log.error("actor %s (pid %d) survived SIGKILL for 10 s", slot.actor_id, p.pid)

    def close(self, grace_s: float = 10.0) -> None:
        """SIGTERM every actor (they finish their chunk), then SIGKILL what is left."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)   # a stopped process cannot handle SIGTERM
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def actor_command(slot: Slot, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "moddec", "actor", "--actor-id", slot.actor_id, "--index", str(slot.index),
            "--restart", str(slot.restarts), *args]


class DockerBackend:
    """Actors are containers of a compose service; hung ones are restarted through the Docker API
    (compose's restart policy only restarts containers that exit, never hung ones). Actor ids are
    short container ids (the actor's default id inside a container: with host networking every
    container has the host's name)."""

    finite = False   # containers can be started again: the watchdog keeps watching

    def __init__(self, service: str = "actor", project: str | None = None, client=None,
                 exit_grace_s: float = 30.0, cache_s: float = 0.5) -> None:
        import docker

        self.client = client or docker.from_env()
        self.labels = [f"com.docker.compose.service={service}"] + ([f"com.docker.compose.project={project}"] if project else [])
        self.exit_grace_s, self.cache_s = exit_grace_s, cache_s
        self._cache: tuple[float, dict] = (-1e9, {})

    def containers(self) -> dict:
        """Actor containers by short id: one listing per ``cache_s`` (each costs the Docker API)."""
        t = time.monotonic()
        if t - self._cache[0] > self.cache_s:
            found = self.client.containers.list(all=True, filters={"label": self.labels}, ignore_removed=True)
            self._cache = (t, {c.id[:12]: c for c in found})
        return self._cache[1]

    def running_again(self, slot: Slot) -> bool:
        c = self.containers().get(slot.actor_id)
        return c is not None and c.status == "running"

    def discover(self) -> list[Slot]:
        """One slot per actor container (``docker compose up --scale actor=N`` adds some at any time)."""
        return [Slot(actor_id=h, index=i) for i, h in enumerate(sorted(self.containers()))]

    def start(self, slot: Slot) -> None:
        c = self.containers().get(slot.actor_id)
        if c is None:
            log.warning("no container for actor %s", slot.actor_id)
            return
        if slot.restarts:
            c.restart(timeout=5)
        elif c.status != "running":
            c.start()

    def exit_code(self, slot: Slot) -> int | None:
        """A clean exit at once; a failed one only once compose's restart policy has had
        ``exit_grace_s`` to act (two parties restarting the same container conflict)."""
        c = self.containers().get(slot.actor_id)
        if c is None or c.status not in ("exited", "dead"):
            return None
        state = c.attrs["State"]
        code = int(state["ExitCode"])
        if code == 0:
            return 0
        finished = datetime.fromisoformat(state["FinishedAt"][:26].rstrip("Z") + "+00:00")
        return code if (datetime.now(timezone.utc) - finished).total_seconds() > self.exit_grace_s else None

    def kill(self, slot: Slot) -> None:
        c = self.containers().get(slot.actor_id)
        if c is not None and c.status in ("running", "paused"):
            if c.status == "paused":
                c.unpause()
            c.kill()

    def close(self) -> None:
        self.client.close()
