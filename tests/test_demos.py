"""Demonstration datasets: exact MCAP round trips, crash safety (SIGKILL mid-write, salvage),
readability by MCAP's own reader, Foxglove-schema conformance, the collection protocol, and clear
refusals of corrupt, foreign or other-layout data."""

import json
import os
import signal
import subprocess
import sys
import time

import jsonschema
import msgpack
import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import Writer

from moddec.common.demos.collect import CollectConfig, collect, record_episode, rejection
from moddec.common.demos.dataset import INDEX, Dataset
from moddec.common.demos.drivers import make_driver
from moddec.common.demos.format import STEP, decode_step, encode_step, read_episode
from moddec.common.proto import schema
from moddec.common.recording.mcap_file import RecordingError, salvage
from moddec.common.scenarios import get_scenario
from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import DecisionSpace
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.cli import main


def _short(label, time_limit=6.0):
    return get_scenario(label).model_copy(update={"time_limit": time_limit})


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """One recorded expert episode and the arrays seen while recording it."""
    path = tmp_path_factory.mktemp("ep") / "ep.mcap"
    scene = Scene(_short("roundabout_merge@25"), visuals=False)
    seen = {"obs": [], "u": []}
    driver = make_driver("expert")
    real_act = driver.act

    def spy(sc, obs):
        u = real_act(sc, obs)
        seen["obs"].append(np.array(obs))
        seen["u"].append(u)
        return u

    driver.act = spy
    try:
        metrics, kept = record_episode(scene, driver, 7, path, keep_only_success=False)
    finally:
        scene.close()
    return kept, metrics, seen


def test_episode_round_trips_exactly(episode):
    path, metrics, seen = episode
    ep = read_episode(path)
    assert len(ep) == metrics.ticks == len(seen["u"])
    assert np.array_equal(ep.obs, np.array(seen["obs"], dtype=np.float32))
    assert np.array_equal(ep.control, np.array(seen["u"], dtype=np.float64))
    assert ep.obs.shape == (len(ep), LAYOUT.size)
    assert np.allclose(np.diff(ep.time), 0.05)
    assert ep.meta["seed"] == "7" and ep.meta["label"] == "roundabout_merge@25" and ep.meta["driver"] == "expert"
    assert json.loads(ep.meta["style"])["desired_speed"] > 0
    assert ep.outcome["reason"] == metrics.reason == "timeout"
    assert ep.oracle is None


def test_file_is_valid_for_mcaps_reader_with_crcs_and_summary(episode):
    path, metrics, _ = episode
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/demo/step", "/scene", "/map", "/ego/trail", "/plot"}
        counts = summary.statistics.channel_message_counts
        step_id = topics["/demo/step"].id
        assert counts[step_id] == metrics.ticks
        assert sum(1 for _ in reader.iter_messages(topics=["/demo/step"])) == metrics.ticks
        assert topics["/scene"].message_encoding == "json"
        assert summary.schemas[topics["/scene"].schema_id].name == "foxglove.SceneUpdate"
        assert summary.schemas[topics["/demo/step"].schema_id].encoding == "jsonschema"


def test_messages_conform_to_the_schemas_registered_with_them(episode):
    path, _, _ = episode
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        checked = set()
        for sch, channel, message in reader.iter_messages():
            if channel.topic in checked and channel.topic != "/map":
                continue
            validator = jsonschema.Draft202012Validator(json.loads(sch.data))
            data = json.loads(message.data) if channel.message_encoding == "json" else msgpack.unpackb(message.data)
            validator.validate(data)
            checked.add(channel.topic)
    assert checked == {"/demo/step", "/scene", "/map", "/ego/trail", "/plot"}


def test_step_decoder_names_what_is_wrong():
    good = encode_step(0, 0.0, np.zeros(LAYOUT.size, np.float32), (0.1, 0.2), (1, 2, 3), 4.0)
    assert decode_step(good, LAYOUT.size)["tick"] == 0
    with pytest.raises(ValueError, match=f"expected {LAYOUT.size}"):
        decode_step(encode_step(0, 0.0, np.zeros(5, np.float32), (0, 0), (0, 0, 0), 0.0), LAYOUT.size)
    with pytest.raises(ValueError, match="NaN"):
        decode_step(encode_step(0, 0.0, np.zeros(LAYOUT.size), (np.nan, 0), (0, 0, 0), 0.0), LAYOUT.size)
    msg = msgpack.unpackb(good)
    msg["v"] = 9
    with pytest.raises(ValueError, match="schema version 9"):
        decode_step(msgpack.packb(msg), LAYOUT.size)
    with pytest.raises(ValueError, match="malformed"):
        decode_step(b"\xc1\xc1", LAYOUT.size)


def test_corrupt_foreign_and_other_layout_files_are_refused(tmp_path, episode):
    path, _, _ = episode
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_episode(text)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RecordingError, match="truncated or corrupt.*salvage"):
        read_episode(cut)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    with pytest.raises(RecordingError, match="not a moddec demonstration"):
        read_episode(foreign)
    with pytest.raises(RecordingError, match=rf"layout version '{LAYOUT_VERSION}', but this moddec uses version 'x'"):
        read_episode(path, expected_layout="x")
    with pytest.raises(RecordingError, match="not an oracle episode"):
        read_episode(path, oracle=True)


_KILL_SCRIPT = """
import sys
from pathlib import Path
from moddec.common.demos.collect import record_episode
from moddec.common.demos.drivers import make_driver
from moddec.common.scenarios import get_scenario
from moddec.common.sim.scene import Scene
scene = Scene(get_scenario('empty_town'), visuals=False)
record_episode(scene, make_driver('expert'), 0, Path(sys.argv[1]), keep_only_success=False)
"""


def test_writer_killed_mid_episode_is_salvaged_up_to_its_last_complete_chunk(tmp_path):
    final = tmp_path / "ep.mcap"
    partial = tmp_path / "ep.mcap.partial"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(final)])
    try:
        deadline = time.time() + 60
        while time.time() < deadline and (not partial.exists() or partial.stat().st_size < 200_000):
            time.sleep(0.05)
        assert partial.exists(), "the writer never got going"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not final.exists(), "an unfinished file must not carry the final name"
    with pytest.raises(RecordingError, match="truncated"):
        read_episode(partial)
    out, n = salvage(partial)
    assert out == final and n > 0
    ep = read_episode(out)
    assert len(ep) > 100 and ep.outcome is None  # cut short: no outcome record
    assert ep.meta["label"] == "empty_town" and ep.meta["format"] == "moddec-demo"
    with open(out, "rb") as fh:
        assert make_reader(fh, validate_crcs=True).get_summary().statistics.message_count == n
    # what was lost is at most the chunk in flight: the last step salvaged is recent
    assert partial.stat().st_size - out.stat().st_size < 3 * 64 * 1024


@pytest.mark.slow
def test_collection_keeps_the_first_successes_in_seed_order_whatever_the_worker_count(tmp_path):
    variants = [_short("crossroad_merge@25", 40.0)]
    one = collect(variants, tmp_path / "one", CollectConfig(episodes=6, keep=3, workers=1))
    two = collect(variants, tmp_path / "two", CollectConfig(episodes=6, keep=3, workers=2))
    v1, v2 = one["variants"]["crossroad_merge@25"], two["variants"]["crossroad_merge@25"]
    assert [f["seed"] for f in v1["files"]] == [f["seed"] for f in v2["files"]]
    assert one["content_hash"] == two["content_hash"]
    assert v1["attempted"] == v1["episodes"] + len(v1["rejected"])
    # 40 s is too short for some seeds: those are rejected and say why
    for r in v1["rejected"]:
        assert r["reason"].startswith(("no success", "collision", "rule violation"))
    files = sorted(p.name for p in (tmp_path / "two" / "crossroad_merge@25").iterdir())
    assert files == sorted(f["name"] for f in v2["files"]), "surplus or rejected files left behind"
    ds = Dataset(tmp_path / "two")
    ds.verify()
    arrays = ds.arrays()
    assert arrays.obs.shape[0] == sum(f["ticks"] for f in v2["files"]) == arrays.control.shape[0]


def _schedule(keep: int, workers: int, accept, episodes: int = 1000) -> tuple[int, int, list[int]]:
    """Blocks handed out by collection's scheduler to ``workers`` workers, each taking a tick per
    episode, when seed i is accepted iff accept(i): (seeds run, accepted, the block sizes)."""
    from moddec.common.demos.collect import _Variant

    cfg = CollectConfig(episodes=episodes, keep=keep, workers=workers)
    v = _Variant(config=None, rows=[])
    running, sizes, clock = [], [], 0
    while True:
        while len(running) < workers and (block := v.next_block(cfg)) is not None:
            running.append((clock + len(block), block))
            sizes.append(len(block))
        if not running:
            return v.issued, v.accepted, sizes
        running.sort()
        clock, block = running.pop(0)
        v.absorb([{"seed": s, "rejected": None if accept(s) else "no success (stall)"} for s in block])


def test_collection_runs_no_surplus_block_and_its_workers_finish_together():
    run, accepted, sizes = _schedule(30, 2, lambda s: True)
    assert (run, accepted) == (30, 30) and max(sizes) <= 10    # every episode run is kept
    run, accepted, _ = _schedule(30, 2, lambda s: s % 4 != 3)   # a quarter rejected
    assert accepted >= 30 and run <= 40 + 2
    run, accepted, _ = _schedule(100, 2, lambda s: s % 2 == 0, episodes=150)
    assert accepted == 75 and run == 150                        # attempts run out first: every seed tried
    run, accepted, _ = _schedule(5, 1, lambda s: s >= 12)        # nothing accepted at first
    assert accepted >= 5 and run <= 17 + 10


def test_rejection_reasons():
    m = EpisodeMetrics("x", 0, "sedan", None)
    for reason, success, collision, expected in (("success", True, False, None), ("collision", False, True, "collision"),
                                                 ("timeout", False, False, "no success (timeout)"),
                                                 ("legal_violation", False, False, "rule violation (legal_violation)")):
        m.reason, m.success, m.collision = reason, success, collision
        assert rejection(m) == expected


def test_dataset_is_refused_when_modified_or_recorded_with_another_layout(tmp_path):
    collect([_short("overtake", 5.0)], tmp_path, CollectConfig(episodes=1, keep=1))
    # a 5 s overtake cannot succeed: nothing kept, reason recorded
    index = json.loads((tmp_path / INDEX).read_text())
    assert index["variants"]["overtake"]["episodes"] == 0
    assert index["variants"]["overtake"]["rejected_by_reason"] == {"no success (timeout)": 1}
    with pytest.raises(RecordingError, match=f"layout version '{LAYOUT_VERSION}', but this moddec uses version '0'"):
        Dataset(tmp_path, expected_layout="0")
    with pytest.raises(RecordingError, match="no episodes"):
        Dataset(tmp_path).arrays()


def test_oracle_records_its_planted_decisions_in_a_separate_channel(tmp_path):
    scene = Scene(_short("two_lane_following", 4.0), visuals=False)
    try:
        _, path = record_episode(scene, make_driver("oracle"), 0, tmp_path / "o.mcap", keep_only_success=False)
    finally:
        scene.close()
    plain = read_episode(path)
    assert plain.oracle is None  # what the learner reads has no decisions in it
    ep = read_episode(path, oracle=True)
    assert ep.oracle.shape == (len(ep), 3) and (ep.oracle >= 0).all()
    assert [m.shape for m in ep.oracle_masks] == [(len(ep), 3), (len(ep), 4), (len(ep), DecisionSpace().sizes[2])]
    rows = np.arange(len(ep))
    assert all(ep.oracle_masks[k][rows, ep.oracle[:, k]].all() for k in range(3))  # planted decisions were allowed
    assert json.loads(ep.meta["decision_space"])["goal_distances"] == [10.0, 20.0, 30.0, 40.0]
    with open(path, "rb") as fh:
        assert "/oracle/decision" in {c.topic for c in make_reader(fh).get_summary().channels.values()}


@pytest.mark.slow
def test_cli_collect_stats_and_salvage(tmp_path):
    runner = CliRunner()
    out = tmp_path / "ds"
    r = runner.invoke(main, ["demos", "collect", "-s", "crossroad_merge@21", "-n", "2", "-k", "1", "-j", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "crossroad_merge@21" in r.output and "|acc|" in r.output
    r = runner.invoke(main, ["demos", "stats", str(out)])
    assert r.exit_code == 0, r.output
    assert (out / "trajectories.png").stat().st_size > 10_000 and (out / "comfort.png").exists()
    assert json.loads((out / "stats.json").read_text())[0]["collision_rate"] == 0.0
    # tamper with a file: stats refuses, naming it
    victim = next((out / "crossroad_merge@21").glob("*.mcap"))
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    r = runner.invoke(main, ["demos", "stats", str(out)])
    assert r.exit_code == 2 and "differs from the index" in r.output
    r = runner.invoke(main, ["demos", "collect"])
    assert r.exit_code == 2 and "--scenario" in r.output
    r = runner.invoke(main, ["demos", "collect", "-s", "nowhere"])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = runner.invoke(main, ["demos", "collect", "-s", "overtake", "-n", "1", "-k", "5"])
    assert r.exit_code == 2 and "keep" in r.output


def test_schemas_in_proto_are_valid_json_schema():
    for name in ("demo_step.v1.schema.json", "oracle_decision.v1.schema.json", "episode_metadata.v1.schema.json",
                 "plot_sample.v1.schema.json", "foxglove/SceneUpdate.schema.json", "foxglove/PosesInFrame.schema.json"):
        jsonschema.Draft202012Validator.check_schema(schema(name))
    assert STEP.schema_file == "demo_step.v1.schema.json"


@pytest.mark.slow
def test_ensure_dataset_collects_once_then_reuses_and_rebuilds_when_tampered(tmp_path):
    from moddec.common.demos.collect import ensure_dataset

    variants = [_short("crossroad_merge@25", 40.0)]
    cfg = CollectConfig(episodes=2, keep=1)
    first = ensure_dataset(variants, tmp_path, cfg)
    stamp = (tmp_path / INDEX).stat().st_mtime_ns
    again = ensure_dataset(variants, tmp_path, cfg)
    assert again.content_hash == first.content_hash and (tmp_path / INDEX).stat().st_mtime_ns == stamp
    victim = first.files()[0]
    victim.write_bytes(victim.read_bytes() + b"x")
    rebuilt = ensure_dataset(variants, tmp_path, cfg)
    assert (tmp_path / INDEX).stat().st_mtime_ns != stamp
    rebuilt.verify()


@pytest.mark.slow
def test_a_new_sub_environment_is_added_to_the_dataset_without_dropping_the_others(tmp_path):
    from moddec.common.demos.collect import ensure_dataset

    cfg = CollectConfig(episodes=2, keep=1)
    first = ensure_dataset([_short("crossroad_merge@25", 40.0)], tmp_path, cfg)
    kept = {f: f.stat().st_mtime_ns for f in first.files()}
    both = ensure_dataset([_short("crossroad_merge@25", 40.0), _short("crossroad_merge@21", 40.0)], tmp_path, cfg)
    assert set(both.labels) == {"crossroad_merge@25", "crossroad_merge@21"}
    assert set(kept) <= set(both.files())
    assert all(f.stat().st_mtime_ns == t for f, t in kept.items())  # the first one was not collected again
    both.verify()
    other = CollectConfig(episodes=2, keep=1, seed=50)  # collected another way: nothing is kept
    assert ensure_dataset([_short("crossroad_merge@21", 40.0)], tmp_path, other).labels == ["crossroad_merge@21"]
