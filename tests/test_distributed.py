"""The distributed system with real processes, real signals and real Zenoh on 127.0.0.1: a router,
a learner and a watchdog running two actors, broken in the ways real clusters break."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from helpers import Monitor, free_port, moddec, print_logs, stop_processes, synthetic_chunk, wait_for

from moddec.common.demos.collect import CollectConfig, collect
from moddec.common.scenarios import get_scenario
from moddec.common.wire.messages import decode, encode, message

LABEL = "crossroad_merge@25"
RUN = "dist-test"
HANG_TIMEOUT = 6.0   # short, so hangs are found fast, yet above the stalls of a busy 2-core host
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    dataset = root / "demos"
    collect([get_scenario(LABEL)], dataset, CollectConfig(episodes=3, keep=2))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--run", RUN, "--router", endpoint]
    learner_args = ["learner", "-s", LABEL, "--steps", "10000000", "--batch", "256", "--dataset", str(dataset),
                    "--out", str(root / "run"), "--checkpoint-every", "5", *common]
    procs = {"router": moddec("router", "--listen", endpoint, log=root / "router.log")}
    wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", port)) == 0, 20, "the router")
    procs["learner"] = moddec(*learner_args, log=root / "learner.log")
    procs["watchdog"] = moddec("watchdog", *common, "--actors", "2", "--hang-timeout", str(HANG_TIMEOUT),
                               "--log-dir", str(root / "logs"), "--actor-arg=-s", f"--actor-arg={LABEL}",
                               "--actor-arg=--chunk-steps=64", "--actor-arg=--debug-commands", log=root / "watchdog.log")
    monitor = Monitor(endpoint, RUN)
    sys_ = {"root": root, "procs": procs, "monitor": monitor, "endpoint": endpoint, "common": common,
            "learner_args": learner_args}
    try:
        wait_for(lambda: monitor.version() >= 2, 120, "the first learner updates")
        yield sys_
    finally:
        monitor.close()
        stop_processes(procs)
        print_logs(root)


def _running(monitor, actor, incarnation=None):
    hb = monitor.heartbeats.get(actor)
    return hb is not None and hb["state"] == "running" and (incarnation is None or hb["incarnation"] != incarnation)


def test_training_progresses_with_two_actors_and_no_restart(system):
    m = system["monitor"]
    wait_for(lambda: _running(m, "actor-0") and _running(m, "actor-1"), 60, "both actors running")
    v = m.version()
    wait_for(lambda: m.version() >= v + 2, 60, "two more updates")
    assert set(m.status["actors"]) == {"actor-0", "actor-1"}
    # no fault injected yet: waiting for the learner's first weights (it infers decisions first) and
    # building the scene took far longer than the hang time-out, and restarted nobody
    watchdog = m.query("watchdog")
    assert {a: s["restarts"] for a, s in watchdog["actors"].items()} == {"actor-0": 0, "actor-1": 0}
    assert [e for _, e in m.events if e["event"] in ("actor_hung", "actor_dead", "actor_restarted")] == []


def test_sigkilled_actor_is_restarted_within_5_s_and_training_goes_on(system):
    m, procs = system["monitor"], system["procs"]
    hb = m.heartbeats["actor-0"]
    os.kill(hb["pid"], signal.SIGKILL)
    t0 = time.monotonic()
    restarted = wait_for(lambda: m.event("actor_restarted", "actor-0", after=t0), 10, "the restart of actor-0")
    assert restarted - t0 < 5.0
    # its first chunk (64 steps here: imports, connecting, weights, scene, 64 steps) comes, and the
    # watchdog lets the new incarnation start without taking it for hung; how fast is a benchmark's
    # figure (moddec bench startup), not this test's
    first = wait_for(lambda: m.heartbeats["actor-0"]["incarnation"] != hb["incarnation"]
                     and m.heartbeats["actor-0"]["chunks_sent"] >= 1 and time.monotonic(), 60, "actor-0's first chunk")
    print(f"SIGKILL to the new incarnation's first chunk: {first - t0:.1f} s")
    assert [e for t, e in m.events if t > restarted and e.get("actor") == "actor-0"
            and e["event"] in ("actor_hung", "actor_dead", "actor_restarted")] == []
    v = m.version()
    wait_for(lambda: m.version() >= v + 2, 60, "updates after the restart")
    assert procs["learner"].poll() is None


def test_a_blocked_simulation_loop_in_a_live_process_is_found_within_the_hang_timeout_and_restarted(system):
    """The case a liveliness token cannot show: the process and its Zenoh session live on (token
    held), only the simulation loop is stuck; the watchdog must see the heartbeats stop."""
    m = system["monitor"]
    wait_for(lambda: _running(m, "actor-0"), 60, "actor-0 running")
    hb = m.heartbeats["actor-0"]
    alive = []
    token_sub = m.session.liveliness().declare_subscriber(m.keys.alive("actor-0"), lambda s: alive.append((time.monotonic(), s.kind)))
    m.session.put(m.keys.control("actor-0"), encode(message("command", RUN, command="hang", target="actor-0", time=0.0)))
    t0 = time.monotonic()
    hung = wait_for(lambda: m.event("actor_hung", "actor-0", after=t0), HANG_TIMEOUT + 10, "the hang of actor-0")
    assert hung - t0 < HANG_TIMEOUT + 2.0 + 1.0   # the hang time-out plus 2 s, from the last heartbeat (<= 1 s before)
    # the token lived on until the watchdog killed the process
    assert all(t >= hung for t, kind in alive if kind == zenoh.SampleKind.DELETE)
    token_sub.undeclare()
    wait_for(lambda: m.event("actor_restarted", "actor-0", after=t0), 10, "the restart of actor-0")
    wait_for(lambda: _running(m, "actor-0", hb["incarnation"]), 60, "actor-0's new incarnation running")


def test_sigstopped_actor_is_found_by_heartbeat_progress_and_restarted(system):
    m = system["monitor"]
    hb = m.heartbeats["actor-1"]
    os.kill(hb["pid"], signal.SIGSTOP)  # the process keeps its Zenoh session (and token) for a while
    t0 = time.monotonic()
    hung = wait_for(lambda: m.event("actor_hung", "actor-1", after=t0), HANG_TIMEOUT + 10, "the hang of actor-1")
    assert hung - t0 < HANG_TIMEOUT + 3.0
    wait_for(lambda: m.event("actor_restarted", "actor-1", after=t0), 10, "the restart of actor-1")
    wait_for(lambda: _running(m, "actor-1", hb["incarnation"]), 60, "actor-1's new incarnation running")
    with pytest.raises(ProcessLookupError):
        for _ in range(50):  # the stopped process was killed, not left behind
            os.kill(hb["pid"], 0)
            time.sleep(0.1)


def test_garbage_on_the_trajectory_keys_is_counted_while_training_goes_on(system):
    m = system["monitor"]
    before = dict(m.status["rejected"])
    v = m.version()
    bad = {"malformed": [b"\xc1garbage", b"\x85\xa1v"], "oversized": [b"\x00" * (17 * 1024 * 1024)],
           "wrong_version": [encode({"v": 99, "type": "traj_chunk"})], "invalid": [encode(message("traj_chunk", RUN))]}
    _send_and_see_rejected(m, before, bad)
    wait_for(lambda: m.version() >= v + 2, 60, "updates after the garbage")


def _send_and_see_rejected(m, before: dict, payloads_by_reason: dict) -> None:
    """Put the payloads on an intruder's trajectory key; wait until the learner counts each under its reason."""
    pub = m.session.declare_publisher(m.keys.traj("intruder"), congestion_control=zenoh.CongestionControl.BLOCK)
    for payloads in payloads_by_reason.values():
        for p in payloads:
            pub.put(p)

    def counted():
        got = m.status["rejected"]
        return all(got.get(r, 0) - before.get(r, 0) >= len(p) for r, p in payloads_by_reason.items())

    wait_for(counted, 30, f"rejections {list(payloads_by_reason)} in the learner status")
    pub.undeclare()


def test_a_forged_chunk_changes_nothing_in_the_learner_but_its_rejection_counters(system):
    m = system["monitor"]
    wait_for(lambda: m.status.get("state") == "training", 60, "training")
    before, v = dict(m.status["rejected"]), m.version()
    forged = {"future_version": [synthetic_chunk(RUN, "intruder", 0, version=v + 90, algo="lbm")],   # a version never published
              "key_mismatch": [synthetic_chunk(RUN, "actor-1", 10 ** 6, version=v, algo="lbm")]}    # posing as actor-1
    _send_and_see_rejected(m, before, forged)
    wait_for(lambda: m.version() >= v + 2, 60, "updates after the forgeries")
    assert max(ver for _, ver in m.versions) < v + 90             # no jump towards the forged version
    assert "intruder" not in m.status["actors"]
    assert m.status["actors"]["actor-1"]["chunks"] < 10 ** 6 and m.event("version_jump") is None


def test_learner_killed_and_restarted_resumes_and_actors_follow(system):
    """The learner checkpoints every 5 updates here, so a kill loses up to 4: its journal of published
    versions makes the resumed learner continue past them, and chunks collected with them are stale."""
    m, procs, root = system["monitor"], system["procs"], system["root"]
    incarnations = {a: m.heartbeats[a]["incarnation"] for a in ("actor-0", "actor-1")}
    wait_for(lambda: m.version() % 5 != 0, 30, "a version between checkpoints")
    procs["learner"].send_signal(signal.SIGKILL)
    procs["learner"].wait()
    v_before = m.version()
    t0 = time.monotonic()
    procs["learner"] = moddec(*system["learner_args"], log=root / "learner.log")
    wait_for(lambda: m.event("learner_resumed", after=t0), 60, "the learner's resume")
    assert m.event("version_jump", after=t0) is not None   # past the updates lost with the kill
    wait_for(lambda: m.version() >= v_before + 3, 90, "updates after the restart")
    assert all(v > v_before for t, v in m.versions if t > t0)  # never a version below one published before the kill
    assert m.status["rejected"].get("stale", 0) > 0           # chunks collected with the lost versions
    # the actors were not restarted and collect with the new versions
    wait_for(lambda: all(m.heartbeats[a]["policy_version"] > v_before for a in incarnations), 30, "actors on new weights")
    assert {a: m.heartbeats[a]["incarnation"] for a in incarnations} == incarnations


def test_every_step_published_while_the_learner_is_up_is_received(system):
    m = system["monitor"]
    probe = moddec("actor", *system["common"], "--actor-id", "probe", "--index", "7", "-s", LABEL,
                   "--chunk-steps", "64", "--max-chunks", "20", log=system["root"] / "probe.log")
    assert probe.wait(timeout=180) == 0
    sent = m.heartbeats["probe"]["chunks_sent"]
    assert sent == 20
    wait_for(lambda: m.status["actors"].get("probe", {}).get("chunks") == sent, 10, "the learner's count for the probe")
    assert m.status["actors"]["probe"]["steps"] == 20 * 64


def test_stop_command_ends_actors_cleanly(system):
    m = system["monitor"]
    m.session.put(m.keys.control("actors"), encode(message("command", RUN, command="stop", target="actors", time=0.0)))
    t0 = time.monotonic()
    wait_for(lambda: m.event("actor_finished", "actor-0", after=t0) and m.event("actor_finished", "actor-1", after=t0),
             30, "both actors finishing")
    assert m.event("actor_restarted", after=t0) is None


def test_finish_command_ends_training_with_a_final_acknowledgement(system):
    """`moddec send finish learner`: done now, as if the step target were reached; the learner
    checkpoints, acknowledges what it holds as final and exits cleanly."""
    m, procs = system["monitor"], system["procs"]
    acks = []
    sub = m.session.declare_subscriber(m.keys.acks, lambda s: acks.append(decode(s.payload.to_bytes(), "ack")))
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "moddec", "send", "finish", "learner", *system["common"]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert procs["learner"].wait(timeout=90) == 0
    assert m.event("learner_done", after=t0) is not None and m.status["state"] == "done"
    assert acks and acks[-1]["final"] and m.status["pending_steps"] == 0
    sub.undeclare()


def _orphans(marker: str) -> list[str]:
    out = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if marker in cmd and "pytest" not in cmd:
                out.append(f"{pid}: {cmd}")
    return out


def test_single_host_mode_runs_to_completion(tmp_path):
    dataset = tmp_path / "demos"
    collect([get_scenario(LABEL)], dataset, CollectConfig(episodes=3, keep=2))
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "moddec", "train", "--actors", "2", "-s", LABEL, "--steps", "1024",
                        "--batch", "256", "--chunk-steps", "64", "--dataset", str(dataset), "--out", str(out),
                        "--port", str(free_port()), "--run", "complete"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "done:" in r.stdout, r.stdout + r.stderr
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 4 and (out / "learning_curve.png").exists()
    watchdog_log = (out / "logs" / "watchdog.log").read_text()
    assert "actor_started actor-1" in watchdog_log
    assert not any(e in watchdog_log for e in ("actor_hung", "actor_dead", "actor_restarted")), watchdog_log
    assert _orphans(str(out)) == []


def test_single_host_mode_stops_cleanly_on_ctrl_c_and_its_recording_replays(tmp_path):
    dataset = tmp_path / "demos"
    collect([get_scenario(LABEL)], dataset, CollectConfig(episodes=3, keep=2))
    port, out = free_port(), tmp_path / "run"
    args = ["train", "--actors", "2", "-s", LABEL, "--steps", "1000000", "--batch", "256", "--chunk-steps", "64",
            "--dataset", str(dataset), "--out", str(out), "--port", str(port), "--run", "ctrlc"]
    launcher = subprocess.Popen([sys.executable, "-m", "moddec", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: (out / "metrics.csv").exists() and len((out / "metrics.csv").read_text().splitlines()) > 3,
                 180, "three updates")
        # the recorder answers its status: what it has written so far, by channel
        st = subprocess.run([sys.executable, "-m", "moddec", "status", "recorder", "--run", "ctrlc", "--router",
                             f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
        assert st.returncode == 0, st.stdout + st.stderr
        recorder = json.loads(st.stdout)
        assert recorder["state"] == "recording" and recorder["messages"]["/traj/chunk"] > 0 and recorder["error"] is None
    finally:
        launcher.send_signal(signal.SIGINT)
        output = launcher.communicate(timeout=90)[0].decode()
    print(output)
    assert launcher.returncode == 130 and "stopping (Ctrl-C)" in output
    assert _orphans(str(out)) == [] and _orphans(f"127.0.0.1:{port}") == []
    recordings = sorted((out / "recordings").glob("*"))
    assert recordings and all(p.suffix == ".mcap" for p in recordings), recordings  # finished, none left .partial
    replay = subprocess.run([sys.executable, "-m", "moddec", "replay", str(out / "recordings"), "-s", LABEL, "--steps",
                             "1000000", "--batch", "256", "--dataset", str(dataset), "--out", str(tmp_path / "replay")],
                            capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "reproduced the recorded weights exactly" in replay.stdout



class _Sample:
    def __init__(self, msg: dict) -> None:
        self.payload = type("Payload", (), {"to_bytes": staticmethod(lambda: encode(msg))})


class _IdleBackend:
    def start(self, slot): pass

    def exit_code(self, slot): return None

    def kill(self, slot): pass

    def close(self): pass


def test_start_up_states_have_their_own_clocks_and_only_running_is_judged_by_progress(monkeypatch):
    from moddec.actor import watchdog as wd

    clock = [100.0]
    monkeypatch.setattr(wd.time, "monotonic", lambda: clock[0])
    dog = wd.Watchdog(wd.WatchdogConfig(hang_timeout_s=3.0, scene_timeout_s=20.0, weights_timeout_s=None),
                      _IdleBackend(), [wd.Slot("a", 0)])
    slot = dog.slots["a"]
    dog._start(slot, clock[0])

    def beat(state, steps, after, incarnation="0.x"):
        clock[0] += after
        dog._on_heartbeat(_Sample(message("heartbeat", "default", actor="a", incarnation=incarnation, pid=1, state=state,
                                          sim_steps=steps, chunks_sent=0, last_seq=-1, episodes=0, policy_version=-1,
                                          time=0.0)))
        return dog.problem(slot, clock[0], None)

    def silent(seconds):
        clock[0] += seconds
        return dog.problem(slot, clock[0], None)

    assert beat("starting", 0, 30.0) is None                  # imports and connecting: within the start grace
    assert [beat("waiting_weights", 0, 1.0) for _ in range(300)] == [None] * 300  # the learner collects for 5 minutes
    assert beat("building_scene", 0, 1.0) is None
    assert silent(15.0) is None                                # no heartbeat while building: its own time-out
    assert beat("running", 0, 0.0) is None                     # the progress clock starts here
    assert [beat("running", 20 * i, 1.0) for i in range(1, 10)] == [None] * 9
    assert beat("running", 180, 2.0) is None
    assert "no simulation progress" in beat("running", 180, 1.5)   # a stuck loop that still beats
    # a new incarnation starts afresh; silence while running is a hang, while building the scene not yet
    assert beat("building_scene", 0, 0.0, incarnation="1.y") is None
    assert silent(19.0) is None and "no heartbeat" in silent(2.0)
    assert beat("running", 0, 0.0, incarnation="2.z") is None and "no heartbeat" in silent(3.5)
    # an explicit limit on waiting for weights
    dog.cfg = wd.WatchdogConfig(hang_timeout_s=3.0, weights_timeout_s=60.0)
    assert beat("waiting_weights", 0, 0.0, incarnation="3.w") is None
    assert [beat("waiting_weights", 0, 1.0, "3.w") for _ in range(59)] == [None] * 59
    assert "no weights" in beat("waiting_weights", 0, 2.0, "3.w")
