"""`moddec bench learner`: re-stamped recorded chunks are new, valid chunks to the learner, and the
benchmark runs end to end (router, learner and synthetic-actor processes on loopback) with
numbers that agree with each other."""

import msgpack
import pytest

from moddec.bench_learner import RUN, Replay, Restamper, intake_profile, record_chunks, run_learner_bench
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.messages import decode_chunk
from moddec.learner.intake import ChunkIntake, IntakeConfig
from tests.helpers import free_port


@pytest.fixture(scope="module")
def recorded():
    payloads, rate = record_chunks("crossroad_merge@25", 3, 32)
    assert rate > 0
    return payloads


def test_restamped_chunks_are_the_recording_with_new_stamps_and_distinct_to_the_intake(recorded):
    replays = [Replay([Restamper(p) for p in recorded], f"syn-{i}", "1.ab") for i in range(3)]
    intake = ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, "lbm", RUN))
    for _ in range(2 * len(recorded)):   # twice through the recording: sequence numbers and episodes go on
        for r in replays:
            payload = r.next(version=4)
            chunk = decode_chunk(payload, LAYOUT.size, LAYOUT_VERSION)
            assert (chunk.id.actor, chunk.id.incarnation, chunk.policy_version) == (r.actor, "1.ab", 4)
            original = msgpack.unpackb(recorded[chunk.id.seq % len(recorded)], raw=False)
            stamped = msgpack.unpackb(payload, raw=False)
            assert {k: v for k, v in stamped.items() if k not in ("actor", "incarnation", "seq", "episode",
                                                                   "policy_version")} == \
                   {k: v for k, v in original.items() if k not in ("actor", "incarnation", "seq", "episode",
                                                                    "policy_version")}
            assert intake.offer(payload, 4, f"moddec/{RUN}/traj/{r.actor}") is not None
    assert not intake.rejected and intake.steps_received == 3 * 2 * len(recorded) * 32
    assert intake.offer(replays[0].stampers[0].stamp("syn-0", "1.ab", 0, 0, 4), 4, f"moddec/{RUN}/traj/syn-0") is None
    assert intake.rejected == {"duplicate": 1}


def test_the_intake_profile_takes_every_restamped_chunk(recorded):
    r = intake_profile(recorded, actors=4, chunks=200, batch=128, backlog=16)
    assert r["decode_us"] > 0 and r["offer_us"] >= r["decode_us"] * 0.5 and r["steps_per_s"] > 0


def test_the_benchmark_runs_end_to_end_and_its_numbers_agree(tmp_path):
    lines = []
    result = run_learner_bench("crossroad_merge@25", [1, 2], seconds=2.5, warmup=1.0, procs=2, chunk_steps=64, batch=128,
                               port=free_port(), chunks=3, echo=lines.append, keep=tmp_path)
    text = "\n".join(lines)
    assert "reference: one actor collects" in text and "the intake in one thread" in text
    assert "one learner serves" in text or "fell behind" in text
    rate, rows = result["reference_steps_per_s"], result["rows"]
    assert rate > 0 and [r["actors"] for r in rows] == [1, 2]
    for r in rows:
        assert r["offered"] == pytest.approx(r["actors"] * rate)
        assert r["received"] >= r["validated"] > 0, r
        assert r["trained"] == r["batched"], r     # every batch taken is trained on, nothing in between
        assert not r["refused"], r                # re-stamped chunks are neither duplicates nor invalid
        assert r["sent"] > 0 and r["cpu"]["learner"] > 0
    # two actors offer twice what one does, and a learner that keeps up receives about that
    assert rows[1]["received"] > 1.3 * rows[0]["received"]


def test_a_learner_too_busy_to_report_is_not_counted_as_keeping_up():
    """Two statuses from the same moment (the learner sent none during the window): the rates are
    over the bench's own clock, not over a zero-length window, and the row does not keep up."""
    from moddec.bench_learner import keeps_up, level_row, saturation
    status = {"time": 100.0, "rejected": {}, "actors": {"syn-0": {"chunks": 10}}, "steps_received": 1280,
              "used_steps": 1024, "env_steps": 1024, "pending_steps": 0}
    # the bench's window is 103-108 s; the learner's last status is from 100 s, before it began
    sends = {"sends": [[101.0 + 0.1 * k, 0] for k in range(70)], "arrivals": [], "behind_s": 0.0}   # 101-107.9 s
    busy = level_row(8, 300.0, 128, status, dict(status), [{"time": 104.0, "update_s": 2.2, "version": 3}], [sends],
                     {"learner": 4.9, "router": 0.1, "actors": 0.5}, (103.0, 108.0))
    assert busy["learner_silent"] and busy["validated"] == 0.0 and busy["seconds"] == 5.0
    assert busy["sent"] == 50 * 128 / 5.0 and not keeps_up(busy)     # the sends in 103-108 s only
    assert busy["updates"] == 1 and busy["update_ms"] == 2200.0
    later = {**status, "time": 105.0, "actors": {"syn-0": {"chunks": 22}}, "steps_received": 1280 + 12 * 128,
             "used_steps": 1024 + 12 * 128, "env_steps": 1024 + 12 * 128}
    fine = level_row(1, 300.0, 128, status, later, [], [sends], {"learner": 0.5, "router": 0.1, "actors": 0.1},
                     (100.0, 105.0))
    assert not fine["learner_silent"] and fine["validated"] == fine["trained"] == 12 * 128 / 5.0 and keeps_up(fine)
    assert saturation([fine, busy]) is fine
    # validated in full, but trained on a third of it (the rest went stale): it does not serve them
    stale = level_row(1, 300.0, 128, status, {**later, "used_steps": 1024 + 4 * 128, "env_steps": 1024 + 4 * 128},
                      [{"time": 102.0, "update_s": 0.2, "version": 4, "steps": 512}], [sends],
                      {"learner": 0.5, "router": 0.1, "actors": 0.1}, (100.0, 105.0))
    assert stale["validated"] == fine["validated"] and stale["update_steps_max"] == 512 and not keeps_up(stale)
    assert saturation([fine, stale, busy]) is fine
