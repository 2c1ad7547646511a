"""The run recorder's files: rotation into several complete MCAP files, a full disk (a real tmpfs that
fills up) stopping it with a clear error while what was written stays salvageable, and a recording
that holds only what the run accepted: intruders' messages go, raw and with their reason, to
/rejected, and every message on a typed channel validates against that channel's own schema."""

import json
import os
import subprocess

import msgpack
import numpy as np
import pytest
from helpers import synthetic_chunk
from jsonschema import Draft202012Validator

from moddec.common.proto import schema as proto_schema
from moddec.common.recording.check import check_recordings
from moddec.common.recording.mcap_file import ChannelSpec, McapFileWriter, read_all, salvage
from moddec.common.recording.recorder import Recorder, RecorderConfig
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import Keys
from moddec.common.wire.messages import decode_chunk, encode, message

RUN = "t"
KEYS = Keys(RUN)


def _status(i, run=RUN):
    return encode(message("learner_status", run, state="training", version=i, updates=i, env_steps=i * 512,
                          steps_received=i * 512, pending_steps=0, rejected={}, actors={}, lag={"mean": 0.0, "max": 0},
                          steps_per_s=1.0, target_steps=10, time=float(i)))


def _chunk(i, steps, actor="a0", run=RUN):
    """A valid end-to-end chunk of ``steps`` random steps (about 2.2 kB each)."""
    return synthetic_chunk(run, actor, i, steps=steps, seed=i)


def _feed(rec, items):
    """(topic, key, payload) items through the recorder's writer thread's loop."""
    for topic, key, payload in items:
        rec.queue.put((topic, key, 1_000 + len(payload), payload))
    rec.queue.put(None)
    rec._drain()


def test_files_rotate_and_each_is_complete(tmp_path):
    rec = Recorder(RecorderConfig(run="t", out=str(tmp_path), rotate_bytes=200_000))
    _feed(rec, [("/traj/chunk", KEYS.traj("a0"), _chunk(i, 46)) for i in range(12)]
          + [("/learner/status", KEYS.status("learner"), _status(1))])
    rec._close()
    files = sorted(tmp_path.glob("*"))
    assert len(files) >= 3 and all(f.suffix == ".mcap" for f in files)
    chunks = [m for f in files for _, c, m in read_all(f).messages if c.topic == "/traj/chunk"]
    assert len(chunks) == 12 and rec.counts["/traj/chunk"] == 12 and rec.counts["/learner/status"] == 1


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_a_full_disk_stops_the_recorder_with_a_clear_error_and_keeps_what_was_written(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(disk)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        rec = Recorder(RecorderConfig(run="t", out=str(disk)))
        _feed(rec, [("/traj/chunk", KEYS.traj("a0"), _chunk(i, 37)) for i in range(40)])
        assert rec.error is not None and "No space left on device" in rec.error and "salvage" in rec.error
        partial = next(disk.glob("*.partial"))
        out, kept = salvage(partial, tmp_path / "salvaged.mcap")
        assert 0 < kept < 40 and len(read_all(out).messages) == kept
    finally:
        subprocess.run(["umount", str(disk)])


def test_a_recording_holds_only_accepted_messages_and_the_rest_raw_with_its_reason(tmp_path):
    rec = Recorder(RecorderConfig(run=RUN, out=str(tmp_path)))
    good = [("/traj/chunk", KEYS.traj("a0"), _chunk(0, 8)), ("/traj/chunk", KEYS.traj("a1"), _chunk(1, 8, actor="a1")),
            ("/learner/status", KEYS.status("learner"), _status(1))]
    garbage = np.random.default_rng(5).bytes(300)
    intruders = {
        "malformed": ("/traj/chunk", KEYS.traj("intruder"), garbage),
        "key_mismatch": ("/traj/chunk", KEYS.traj("intruder"), _chunk(2, 8, actor="a1")),   # claims to be a1
        "other_run": ("/traj/chunk", KEYS.traj("a0"), _chunk(3, 8, run="elsewhere")),
        "invalid": ("/learner/status", KEYS.status("learner"),                             # a field of the wrong type
                    encode({**msgpack.unpackb(_status(2), raw=False), "version": "nine"})),
        "wrong_type": ("/heartbeat", KEYS.heartbeat("a0"), _status(3)),
    }
    _feed(rec, good[:2] + list(intruders.values()) + good[2:])
    st = rec.status()    # what `moddec status recorder` shows
    Draft202012Validator(proto_schema("recorder_status.v1.schema.json")).validate(st)
    assert st["state"] == "recording" and st["messages"]["/rejected"] == len(intruders) and st["files"] == 1
    rec._close()
    (path,) = tmp_path.glob("*.mcap")
    contents = read_all(path)
    by_topic: dict[str, list] = {}
    for schema, channel, msg in contents.messages:
        by_topic.setdefault(channel.topic, []).append((schema, channel, msg))
    assert len(by_topic["/traj/chunk"]) == 2 and len(by_topic["/learner/status"]) == 1
    assert "/heartbeat" not in by_topic
    # every message on a typed channel validates against the schema that channel registered
    for topic, items in by_topic.items():
        for schema, channel, msg in items:
            doc = json.loads(msg.data) if channel.message_encoding == "json" else msgpack.unpackb(msg.data, raw=False)
            Draft202012Validator(json.loads(schema.data)).validate(doc)
    for _, _, msg in by_topic["/traj/chunk"]:
        decode_chunk(msg.data, LAYOUT.size, LAYOUT_VERSION)
    rejected = [msgpack.unpackb(m.data, raw=False) for _, _, m in by_topic["/rejected"]]
    assert sorted(r["reason"] for r in rejected) == sorted(intruders)
    for r in rejected:   # kept exactly as they arrived, with the key and the channel they were meant for
        topic, key, payload = intruders[r["reason"]]
        assert (r["channel"], r["key"], r["payload"]) == (topic, key, payload)
    assert dict(rec.rejected) == {reason: 1 for reason in intruders}
    assert rec.counts["/rejected"] == len(intruders)
    # the same, as `moddec recording check` sees it with nothing but the file
    check = check_recordings([tmp_path])
    assert check.ok and check.messages["/rejected"] == len(intruders) and check.messages["/traj/chunk"] == 2


def test_the_recording_check_names_a_message_its_channel_schema_refuses(tmp_path):
    with McapFileWriter(tmp_path / "bad.mcap", [ChannelSpec("/heartbeat", "json", "moddec.Heartbeat",
                                                            "heartbeat.v1.schema.json")]) as w:
        w.write("/heartbeat", 1, json.dumps({"v": 1, "type": "heartbeat", "run": "r"}).encode())   # fields missing
        w.write("/heartbeat", 2, b"not json")
    check = check_recordings([tmp_path])
    assert not check.ok and [(c, t) for _, c, t, _ in check.invalid] == [("/heartbeat", 1), ("/heartbeat", 2)]
    assert "required property" in check.invalid[0][3]
