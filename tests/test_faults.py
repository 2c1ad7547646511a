"""At-least-once delivery under the faults of a real cluster, on 127.0.0.1 with real processes: the
router killed and restarted, the learner killed and resumed, one actor cut off from the router
for 20 s by a relay that holds its traffic, and a full disk (a real tmpfs) under the learner's
checkpoint. Each fault hits a probe actor that publishes a fixed number of chunks; the learner must
end up with every one of them, counted once."""

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from helpers import Monitor, free_port, moddec, print_logs, stop_processes, wait_for

from moddec.common.demos.collect import CollectConfig, collect
from moddec.common.scenarios import get_scenario
from moddec.common.wire.relay import Relay

LABEL = "crossroad_merge@25"
RUN = "fault-test"
CHUNK_STEPS = 64
pytestmark = pytest.mark.slow


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def _router(endpoint: str, port: int, log: Path) -> subprocess.Popen:
    p = moddec("router", "--listen", endpoint, log=log)
    wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", port)) == 0, 20, "the router")
    return p


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    dataset = root / "demos"
    collect([get_scenario(LABEL)], dataset, CollectConfig(episodes=3, keep=2))
    disk = root / "disk"
    mounted = _mount_tmpfs(disk, "24m")   # the learner's run folder, to be filled up
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--run", RUN, "--router", endpoint]
    learner_args = ["learner", "-s", LABEL, "--steps", "10000000", "--batch", "256", "--dataset", str(dataset),
                    "--out", str(disk / "run"), "--checkpoint-every", "1", *common]
    procs = {"router": _router(endpoint, port, root / "router.log")}
    procs["learner"] = moddec(*learner_args, log=root / "learner.log")
    procs["watchdog"] = moddec("watchdog", *common, "--actors", "1", "--hang-timeout", "6", "--log-dir", str(root / "logs"),
                               "--actor-arg=-s", f"--actor-arg={LABEL}", f"--actor-arg=--chunk-steps={CHUNK_STEPS}",
                               f"--actor-arg=--spool-dir={root / 'spool'}", log=root / "watchdog.log")
    monitor = Monitor(endpoint, RUN)
    sys_ = {"root": root, "procs": procs, "monitor": monitor, "endpoint": endpoint, "port": port, "common": common,
            "learner_args": learner_args, "disk": disk if mounted else None, "relay": Relay(port)}
    try:
        wait_for(lambda: monitor.version() >= 2, 180, "the first learner updates")
        yield sys_
    finally:
        monitor.close()
        sys_["relay"].close()
        stop_processes(procs)
        if mounted:
            subprocess.run(["umount", "-l", str(disk)])
        print_logs(root)


def _probe(system, name: str, chunks: int, router: str | None = None) -> subprocess.Popen:
    """An actor outside the watchdog that publishes ``chunks`` chunks and stops once they are received."""
    return moddec("actor", "--run", RUN, "--router", router or system["endpoint"], "--actor-id", name, "--index", "5",
                  "-s", LABEL, "--chunk-steps", str(CHUNK_STEPS), "--max-chunks", str(chunks), "--drain", "120",
                  "--spool-dir", str(system["root"] / "spool"), log=system["root"] / f"{name}.log")


def _sent(m, name: str) -> int:
    return m.heartbeats.get(name, {}).get("chunks_sent", 0)


def _all_received(system, name: str, probe: subprocess.Popen, chunks: int) -> dict:
    """The probe ends cleanly and the learner has each of its chunks exactly once; its last heartbeat."""
    m = system["monitor"]
    assert probe.wait(timeout=300) == 0, (system["root"] / f"{name}.log").read_text()[-3000:]
    wait_for(lambda: m.status.get("actors", {}).get(name, {}).get("chunks") == chunks, 30,
             f"the learner's count of {chunks} chunks from {name} (has {m.status.get('actors', {}).get(name)})")
    assert m.status["actors"][name]["steps"] == chunks * CHUNK_STEPS
    hb = m.heartbeats[name]
    assert hb["chunks_sent"] == chunks and hb["dropped"] == 0 and hb["abandoned"] == 0
    return hb


def test_router_killed_and_restarted_loses_no_step_and_restarts_no_actor(system):
    m, procs = system["monitor"], system["procs"]
    restarts = m.query("watchdog")["actors"]["actor-0"]["restarts"]
    probe = _probe(system, "probe-router", 30)
    wait_for(lambda: _sent(m, "probe-router") >= 4, 120, "the probe's first chunks")
    procs["router"].send_signal(signal.SIGKILL)
    procs["router"].wait()
    time.sleep(3.0)
    procs["router"] = _router(system["endpoint"], system["port"], system["root"] / "router.log")
    v = m.version()
    hb = _all_received(system, "probe-router", probe, 30)
    assert hb["resent"] >= 1               # chunks published into the outage were published again
    wait_for(lambda: m.version() >= v + 2, 60, "updates after the router's restart")
    # the watchdog, deaf while its router was gone, held its clocks: nobody was restarted as hung
    assert m.query("watchdog")["actors"]["actor-0"]["restarts"] == restarts


def test_learner_killed_and_resumed_loses_no_step(system):
    m, procs, root = system["monitor"], system["procs"], system["root"]
    probe = _probe(system, "probe-learner", 30)
    wait_for(lambda: _sent(m, "probe-learner") >= 4, 120, "the probe's first chunks")
    procs["learner"].send_signal(signal.SIGKILL)
    procs["learner"].wait()
    t0 = time.monotonic()
    procs["learner"] = moddec(*system["learner_args"], log=root / "learner.log")
    wait_for(lambda: m.event("learner_resumed", after=t0), 120, "the learner's resume")
    # received but not yet used when it was killed: never acknowledged as durable, resent, counted once
    _all_received(system, "probe-learner", probe, 30)
    assert m.status["rejected"].get("future_version", 0) == 0


def test_a_20_s_partition_between_an_actor_and_the_router_loses_no_step(system):
    m, relay = system["monitor"], system["relay"]
    probe = _probe(system, "probe-partition", 40, router=relay.endpoint)
    wait_for(lambda: _sent(m, "probe-partition") >= 4, 120, "the probe's first chunks")
    relay.partition()
    time.sleep(20.0)
    relay.restore()
    hb = _all_received(system, "probe-partition", probe, 40)
    assert hb["resent"] >= 1


def test_a_full_disk_pauses_the_learner_without_losing_a_step_and_it_goes_on_when_there_is_room(system):
    if system["disk"] is None:
        pytest.skip("no tmpfs (mounting one needs root)")
    m, procs = system["monitor"], system["procs"]
    probe = _probe(system, "probe-disk", 30)
    wait_for(lambda: _sent(m, "probe-disk") >= 2, 120, "the probe's first chunks")
    filler = system["disk"] / "filler"
    t0 = time.monotonic()
    with open(filler, "wb", buffering=0) as f:    # fill the learner's disk to the last byte
        for block in (1024 * 1024, 4096, 1):
            try:
                while True:
                    f.write(b"\0" * block)
            except OSError:
                pass
    wait_for(lambda: m.event("disk_error", after=t0), 60, "the learner's disk error")
    v = m.version()
    time.sleep(6.0)
    assert m.version() == v and procs["learner"].poll() is None     # paused, alive, publishing no version
    assert m.status["state"] == "disk_error"
    filler.unlink()
    wait_for(lambda: m.event("disk_ok", after=t0), 60, "the learner writing again")
    wait_for(lambda: m.version() >= v + 2, 60, "updates once there is room")
    _all_received(system, "probe-disk", probe, 30)
    assert procs["learner"].poll() is None
