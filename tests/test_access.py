"""Authentication and access control for a run that spans hosts, on loopback: a real ``moddec
router`` with the files ``write_access_files`` makes; a client without credentials (or with a wrong
password) is refused, and an actor with valid credentials cannot publish on another actor's key,
forge weights or answer weight queries, while the legitimate traffic flows."""

import json
import subprocess
import sys
import time

import pytest
from helpers import free_port, wait_for

from moddec.common.wire.access import grants, router_access, write_access_files
from moddec.common.wire.keys import Keys
from moddec.common.wire.session import RouterUnreachable, SessionConfig, open_session

RUN = "acl"
KEYS = Keys(RUN)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    d = tmp_path_factory.mktemp("access")
    paths = write_access_files(d, RUN, ("actor-0", "actor-1"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "moddec", "router", "--listen", endpoint, "--zenoh-config",
                             str(paths["router"])], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        yield endpoint, paths
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _session(endpoint, config_file=None, timeout=20):
    return open_session(SessionConfig(connect=(endpoint,), config_file=config_file and str(config_file),
                                      connect_timeout_s=timeout))


def test_the_files_are_secrets_and_every_user_has_its_own_password(router):
    _, paths = router
    assert all(p.stat().st_mode & 0o077 == 0 for p in paths.values())
    lines = paths["users"].read_text().splitlines()
    users = dict(line.split(":", 1) for line in lines)
    assert set(users) == {"actor-0", "actor-1", "learner", "watchdog", "recorder", "operator"}
    assert len(set(users.values())) == len(users)
    client = json.loads(paths["actor-1"].read_text())
    assert client["transport"]["auth"]["usrpwd"] == {"user": "actor-1", "password": users["actor-1"]}


@pytest.mark.slow
def test_a_client_without_credentials_or_with_a_wrong_password_is_refused(router, tmp_path):
    endpoint, paths = router
    with pytest.raises(RouterUnreachable):
        _session(endpoint, timeout=3)
    wrong = json.loads(paths["actor-0"].read_text())
    wrong["transport"]["auth"]["usrpwd"]["password"] += "x"
    (tmp_path / "wrong.json5").write_text(json.dumps(wrong))
    with pytest.raises(RouterUnreachable):
        _session(endpoint, tmp_path / "wrong.json5", timeout=3)


def test_an_actor_publishes_only_under_its_own_key_and_cannot_forge_the_learners(router):
    endpoint, paths = router
    learner, a0, a1 = (_session(endpoint, paths[u]) for u in ("learner", "actor-0", "actor-1"))
    try:
        chunks, weights, replies = [], [], []
        learner.declare_subscriber(KEYS.traj(), lambda s: chunks.append((str(s.key_expr), s.payload.to_bytes())))
        a0.declare_subscriber(KEYS.weights, lambda s: weights.append(s.payload.to_bytes()))
        # actor-1 tries to serve weights: its queryable must never be asked
        a1.declare_queryable(KEYS.weights, lambda q: q.reply(q.key_expr, b"forged by actor-1"))
        learner.declare_queryable(KEYS.weights, lambda q: q.reply(q.key_expr, b"the learner's"))
        time.sleep(0.5)
        a0.put(KEYS.traj("actor-0"), b"actor-0's own")
        a1.put(KEYS.traj("actor-0"), b"actor-1 posing as actor-0")
        a1.put(KEYS.traj("actor-1"), b"actor-1's own")
        a1.put(KEYS.weights, b"weights forged by actor-1")
        learner.put(KEYS.weights, b"weights v1")
        wait_for(lambda: len(chunks) >= 2 and weights, 10, "the legitimate messages")
        for reply in a0.get(KEYS.weights, timeout=5):
            replies.append(reply.ok.payload.to_bytes())
        time.sleep(0.5)   # anything denied would have arrived by now
        assert sorted(chunks) == [(KEYS.traj("actor-0"), b"actor-0's own"), (KEYS.traj("actor-1"), b"actor-1's own")]
        assert weights == [b"weights v1"]
        assert replies == [b"the learner's"]
    finally:
        for s in (learner, a0, a1):
            s.close()


def test_grants_refuse_an_actor_named_like_a_service_and_rules_name_every_user():
    with pytest.raises(ValueError, match="taken by services"):
        grants(RUN, ("learner",))
    acl = router_access(RUN, grants(RUN, ("a",)))
    assert acl["default_permission"] == "deny"
    assert {p["id"] for p in acl["policies"]} >= {"everyone", "user-a", "user-learner", "user-watchdog", "user-operator"}


@pytest.mark.slow
def test_a_run_whose_every_process_logs_in_as_itself_trains_under_the_access_rules(tmp_path):
    from helpers import Monitor

    from moddec.common.demos.collect import CollectConfig, collect
    from moddec.common.scenarios import get_scenario

    run, label = "aclrun", "crossroad_merge@25"
    paths = write_access_files(tmp_path / "access", run, ("actor-0", "actor-1"))
    collect([get_scenario(label)], tmp_path / "demos", CollectConfig(episodes=3, keep=2))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--run", run, "--router", endpoint]
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(name, *args):
        with open(logs / f"{name}.log", "ab") as out:
            return subprocess.Popen([sys.executable, "-m", "moddec", *args], stdout=out, stderr=subprocess.STDOUT)

    procs = [start("router", "router", "--listen", endpoint, "--zenoh-config", str(paths["router"]))]
    try:
        procs.append(start("learner", "learner", "-s", label, "--algo", "e2e", "--steps", "100000", "--batch", "256",
                           "--dataset", str(tmp_path / "demos"), "--out", str(tmp_path / "run"), *common,
                           "--zenoh-config", str(paths["learner"])))
        procs.append(start("watchdog", "watchdog", *common, "--actors", "2", "--log-dir", str(logs),
                           "--zenoh-config", str(paths["watchdog"]),
                           "--actor-zenoh-config", str(tmp_path / "access" / "{actor}.json5"),
                           "--actor-arg=-s", f"--actor-arg={label}", "--actor-arg=--chunk-steps=64"))
        m = Monitor(endpoint, run, config_file=str(paths["recorder"]))   # a reader: the recorder's rights
        try:
            wait_for(lambda: m.version() >= 3, 180, "three updates from two actors under the access rules")
            assert set(m.status["actors"]) == {"actor-0", "actor-1"}
            assert m.status["rejected"] == {}
            assert {hb["state"] for hb in m.heartbeats.values()} == {"running"}
            assert m.event("actor_restarted") is None
        finally:
            m.close()
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in sorted(logs.glob("*.log")):
            print(f"==== {f.name}\n" + f.read_text()[-2000:])
