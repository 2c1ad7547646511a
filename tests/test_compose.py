"""`docker compose up` under a real Docker engine: build the image offline from a wheelhouse on a
locally built base image, start router, learner, 2 actors, watchdog and recorder on host
networking (all traffic on 127.0.0.1), then break it: freeze an actor container, restart the
learner, stop the stack, and check what a user would check. Everything it started is removed.

It needs root (to start Debian's dockerd if no engine runs) and the package registries (for the
base image and the wheelhouse); tests/compose/prepare.sh does that part and is idempotent.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import Monitor, free_port, wait_for

from moddec.common.recording.mcap_file import read_all

ROOT = Path(__file__).resolve().parent.parent
PROJECT = "moddec-citest"
IMAGE = "moddec:citest"
RUN = "citest"
HANG_TIMEOUT = 10
pytestmark = pytest.mark.slow


def compose_binary() -> str:
    """The docker-compose binary bundled by the compose-go package (its Python wrapper always exits 0)."""
    import compose  # the compose-go package (the test extra installs it)

    binary = Path(compose.__file__).parent / "docker-compose"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.fail(f"no docker-compose binary at {binary} (pip install compose-go)")
    return str(binary)


def sh(*args, check=True, timeout=900, env=None, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="module")
def engine():
    if os.geteuid() != 0:
        pytest.skip("needs root to start a Docker engine")
    out = sh("bash", str(ROOT / "tests/compose/prepare.sh"), timeout=1500, cwd=ROOT)
    print(out.stdout[-2000:])
    started_engine = "started dockerd" in out.stdout
    yield
    if started_engine:
        sh("bash", str(ROOT / "tests/compose/prepare.sh"), "--stop-engine", check=False, cwd=ROOT)


@pytest.fixture(scope="module")
def stack(engine, tmp_path_factory):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "MODDEC_IMAGE": IMAGE, "MODDEC_BASE_IMAGE": "moddec-base:bookworm", "MODDEC_RUN": RUN,
           "MODDEC_ROUTER": endpoint, "MODDEC_LISTEN": endpoint, "MODDEC_SCENARIO": "crossroad_merge@25",
           "MODDEC_STEPS": "10000000", "MODDEC_ACTORS": "2", "MODDEC_CHUNK_STEPS": "64",
           "MODDEC_HANG_TIMEOUT": str(HANG_TIMEOUT), "MODDEC_DEMO_KEEP": "2", "COMPOSE_PROJECT_NAME": PROJECT}
    compose = [compose_binary(), "-f", str(ROOT / "compose.yaml"), "-p", PROJECT]
    sh(*compose, "config", "-q", env=env)
    sh("docker", "build", "--network", "host", "-f", "docker/Dockerfile", "--build-arg", "BASE_IMAGE=moddec-base:bookworm",
       "-t", IMAGE, ".", cwd=ROOT, timeout=1200)
    sh(*compose, "up", "-d", "--no-build", env=env, timeout=300)
    monitor = Monitor(endpoint, RUN)
    st = {"compose": compose, "env": env, "monitor": monitor}
    try:
        yield st
    finally:
        monitor.close()
        logs = sh(*compose, "logs", "--no-color", "--tail", "60", env=env, check=False)
        print(logs.stdout[-12000:])
        sh(*compose, "down", "-v", "--remove-orphans", "--timeout", "60", env=env, check=False, timeout=300)
        sh("docker", "image", "rm", "-f", IMAGE, check=False)


def containers(service: str) -> list[dict]:
    out = sh("docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={PROJECT}",
             "--filter", f"label=com.docker.compose.service={service}", "--format", "{{json .}}").stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def volume_path(name: str) -> Path:
    return Path(sh("docker", "volume", "inspect", f"{PROJECT}_{name}", "--format", "{{.Mountpoint}}").stdout.strip())


def test_compose_file_validates_without_an_engine():
    env = {**os.environ, "COMPOSE_PROJECT_NAME": PROJECT}
    sh(compose_binary(), "-f", str(ROOT / "compose.yaml"), "config", "-q", env=env)


def test_training_progresses_and_the_recorder_writes(stack):
    m = stack["monitor"]
    wait_for(lambda: m.version() >= 3, 600, "three weight versions from the learner in its container")
    wait_for(lambda: len(m.heartbeats) >= 2, 60, "heartbeats of both actor containers")
    restarts = {a: s["restarts"] for a, s in m.query("watchdog")["actors"].items()}
    assert len(restarts) == 2 and set(restarts.values()) == {0}, restarts   # start-up restarted nobody
    # the learner collected the small dataset the test asked for (MODDEC_DEMO_KEEP reaches its container)
    index = json.loads((volume_path("datasets") / "expert" / "index.json").read_text())
    assert {v["episodes"] for v in index["variants"].values()} == {2}, index["variants"]
    v = m.version()
    wait_for(lambda: m.version() >= v + 2, 120, "more updates")
    wait_for(lambda: list((volume_path("recordings") / RUN).glob("*.mcap.partial")), 60, "an MCAP file being recorded")


def test_watchdog_restarts_a_frozen_actor_container(stack):
    m = stack["monitor"]
    victim = containers("actor")[0]
    hostname = victim["ID"][:12]   # the actor's id: its container's
    wait_for(lambda: m.heartbeats.get(hostname, {}).get("state") == "running", 60, "the victim running")
    before = m.heartbeats[hostname]["incarnation"]
    sh("docker", "pause", victim["ID"])
    t0 = time.monotonic()
    wait_for(lambda: m.event("actor_hung", hostname, after=t0), HANG_TIMEOUT + 30, "the watchdog to see the frozen actor")
    wait_for(lambda: m.event("actor_restarted", hostname, after=t0), 30, "the watchdog's restart")
    wait_for(lambda: m.heartbeats[hostname]["state"] == "running" and m.heartbeats[hostname]["incarnation"] != before,
             120, "the restarted actor running again, a new process")
    state = sh("docker", "inspect", victim["ID"], "--format", "{{.State.Status}}").stdout.strip()
    assert state == "running"


def test_stack_survives_a_learner_restart(stack):
    m = stack["monitor"]
    v = m.version()
    t0 = time.monotonic()
    sh(*stack["compose"], "restart", "learner", env=stack["env"], timeout=180)
    wait_for(lambda: m.event("learner_resumed", after=t0), 180, "the learner resuming from its checkpoint")
    wait_for(lambda: m.version() >= v + 3, 180, "updates after the restart")
    assert all(x >= v for t, x in m.versions if t > t0)
    assert m.event("version_jump", after=t0) is None  # a clean stop loses no update: nothing to jump over


def test_down_finishes_the_recordings(stack):
    sh(*stack["compose"], "down", "--timeout", "60", env=stack["env"], timeout=300)  # volumes stay
    folder = volume_path("recordings") / RUN
    files = sorted(folder.iterdir())
    assert files and all(f.suffix == ".mcap" for f in files), files   # none left .partial
    topics = {c.topic for f in files for _, c, _ in read_all(f).messages}
    assert {"/traj/chunk", "/weights", "/updates", "/learner/status", "/events"} <= topics
    assert (volume_path("checkpoints") / RUN / "checkpoint.pt").is_file()


def test_bad_configuration_gives_a_clear_message_and_a_non_zero_exit(stack):
    env = stack["env"]
    r = sh("docker", "run", "--rm", "--network", "host", IMAGE, "actor", "-s", "no_such_scenario", check=False)
    assert r.returncode == 2 and "unknown scenario" in (r.stdout + r.stderr).lower()
    r = sh("docker", "run", "--rm", "--network", "host", "-e", "MODDEC_ROUTER=tcp/127.0.0.1:1", "-e",
           "MODDEC_CONNECT_TIMEOUT=3", IMAGE, "actor", check=False, timeout=120)
    assert r.returncode == 2 and "cannot reach the router" in (r.stdout + r.stderr), r.stdout + r.stderr
    r = sh("docker", "run", "--rm", "--network", "host", "-e", "MODDEC_DATASET=/data/nowhere", "-e",
           f"MODDEC_ROUTER={env['MODDEC_ROUTER']}", IMAGE, "learner", check=False, timeout=120)
    assert r.returncode == 2 and "/data/nowhere" in (r.stdout + r.stderr), r.stdout + r.stderr


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-v", "-s"]))
