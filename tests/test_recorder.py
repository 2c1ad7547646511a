"""The run recorder's files: rotation into several complete MCAP files, and a full disk (a real
tmpfs that fills up) stopping it with a clear error while what was written stays salvageable."""

import os
import subprocess

import msgpack
import numpy as np
import pytest

from moddec.common.recording.mcap_file import read_all, salvage
from moddec.common.recording.recorder import Recorder, RecorderConfig
from moddec.common.wire.messages import encode, message


def _status(i):
    return encode(message("learner_status", "t", state="training", version=i, updates=i, env_steps=i * 512,
                          steps_received=i * 512, pending_steps=0, rejected={}, actors={}, lag={"mean": 0.0, "max": 0},
                          steps_per_s=1.0, target_steps=10, time=float(i)))


def _chunkish(i, size):
    # the recorder keeps raw chunks as published: any bytes will do for its file handling
    return msgpack.packb({"i": i, "noise": np.random.default_rng(i).bytes(size)})


def _feed(rec, items):
    for topic, as_json, payload in items:
        rec.queue.put((topic, as_json, 1_000 + len(payload), payload))
    rec.queue.put(None)
    rec._drain()


def test_files_rotate_and_each_is_complete(tmp_path):
    rec = Recorder(RecorderConfig(run="t", out=str(tmp_path), rotate_bytes=200_000))
    _feed(rec, [("/traj/chunk", False, _chunkish(i, 50_000)) for i in range(12)] + [("/learner/status", True, _status(1))])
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
        _feed(rec, [("/traj/chunk", False, _chunkish(i, 40_000)) for i in range(40)])
        assert rec.error is not None and "No space left on device" in rec.error and "salvage" in rec.error
        partial = next(disk.glob("*.partial"))
        out, kept = salvage(partial, tmp_path / "salvaged.mcap")
        assert 0 < kept < 40 and len(read_all(out).messages) == kept
    finally:
        subprocess.run(["umount", str(disk)])
