"""The actor's outbox: what is kept until the learner acknowledges it, what is published again,
the memory and spool bounds, and recovery of a killed predecessor's spool (real files)."""

from moddec.actor.outbox import Outbox, OutboxConfig
from moddec.common.wire.messages import Ack, WireError, ack_message, decode_acks, encode

import pytest


def _box(tmp_path, training="t1", **kw):
    return Outbox(OutboxConfig(**{"resend_grace_s": 2.0, **kw}), tmp_path / "spool", training)


def test_a_chunk_is_spooled_before_it_is_sent_and_forgotten_once_durable(tmp_path):
    box = _box(tmp_path)
    for seq in range(3):
        box.add("0.a", seq, bytes([seq]) * 100, t=0.0)
    assert sorted(p.name for p in (tmp_path / "spool" / "t1" / "0.a").iterdir()) == \
        ["000000000.chunk", "000000001.chunk", "000000002.chunk"]
    # received up to 2 but durable only up to 0: 1 and 2 stay (a learner crash would lose them)
    assert box.acknowledge("t1", False, {"0.a": Ack(2, 0)}, t=5.0) == []
    assert len(box) == 2 and box.delivered()
    assert box.acknowledge("t1", False, {"0.a": Ack(2, 2)}, t=6.0) == []
    assert len(box) == 0 and list((tmp_path / "spool" / "t1" / "0.a").iterdir()) == []
    assert box.counts() == {"unacked": 0, "resent": 0, "dropped": 0, "abandoned": 0}


def test_what_the_learner_has_not_received_is_sent_again_after_the_grace_with_back_off(tmp_path):
    box = _box(tmp_path)
    box.add("0.a", 0, b"zero", t=0.0)
    box.add("0.a", 1, b"one", t=0.0)
    assert box.acknowledge("t1", False, {"0.a": Ack(0, -1)}, t=1.0) == []          # within the grace: in flight
    assert box.acknowledge("t1", False, {"0.a": Ack(0, -1)}, t=2.5) == [b"one"]    # missing: published again
    assert box.acknowledge("t1", False, {"0.a": Ack(0, -1)}, t=5.0) == []          # back-off: 2 s x 2 after the resend
    assert box.acknowledge("t1", False, {"0.a": Ack(0, -1)}, t=6.6) == [b"one"]
    assert box.acknowledge("t1", False, {}, t=20.0) == [b"zero", b"one"]           # a learner that lost everything
    assert box.resent == 4 and not box.delivered()
    assert box.acknowledge("other", False, {}, t=99.0) == []                          # acks of another training


def test_memory_and_spool_are_bounded_and_what_is_dropped_is_counted(tmp_path):
    box = _box(tmp_path, memory_bytes=250, disk_bytes=350)
    for seq in range(5):
        box.add("0.a", seq, bytes(100), t=0.0)
    # the spool keeps the newest 3 (300 bytes), memory the newest 2; the oldest two are dropped
    assert box.dropped == 2 and len(box) == 3 and box.memory == 200 and box.disk == 300
    resent = box.acknowledge("t1", False, {}, t=10.0)
    assert len(resent) == 3                                   # the oldest kept one is read back from the spool
    no_spool = Outbox(OutboxConfig(memory_bytes=250), None, "t1")
    for seq in range(5):
        no_spool.add("0.a", seq, bytes(100), t=0.0)
    assert no_spool.dropped == 3 and len(no_spool) == 2


def test_a_restarted_actor_resends_its_predecessors_spool_and_abandons_other_trainings(tmp_path):
    old = _box(tmp_path)
    for seq in range(3):
        old.add("0.a", seq, b"chunk%d" % seq, t=0.0)
    stranger = _box(tmp_path, training="t0")
    stranger.add("0.z", 0, b"x", t=0.0)
    (tmp_path / "spool" / "t1" / "0.a" / "000000003.tmp").write_bytes(b"torn")    # killed mid-write
    new = _box(tmp_path)
    assert new.recover() == 3 and new.abandoned == 1
    assert not (tmp_path / "spool" / "t0").exists() and not list((tmp_path / "spool" / "t1").glob("*/*.tmp"))
    # the learner has 0 durably and 1 in memory: only 2 is published again, at the first acknowledgement
    assert new.acknowledge("t1", False, {"0.a": Ack(1, 0)}, t=0.5) == [b"chunk2"]
    assert len(new) == 2


def test_after_the_final_acknowledgement_what_is_left_is_abandoned(tmp_path):
    box = _box(tmp_path)
    box.add("0.a", 0, b"a", t=0.0)
    box.add("0.a", 1, b"b", t=9.0)
    box.acknowledge("t1", True, {"0.a": Ack(0, 0)}, t=10.0)
    assert len(box) == 1 and box.final and not box.hopeless()    # 1 was sent 1 s ago: it may still arrive
    box.acknowledge("t1", True, {"0.a": Ack(0, 0)}, t=11.5)       # published again at 11.5 (grace over)
    box.acknowledge("t1", True, {"0.a": Ack(0, 0)}, t=14.0)
    assert box.hopeless() and box.abandon() == 1 and box.abandoned == 1


def test_acks_are_read_only_when_well_formed_and_of_this_run():
    good = encode(ack_message("r", "t1", {("a0", "0.x"): Ack(3, 1), ("a1", "0.y"): Ack(0, 0)}, False))
    assert decode_acks(good, "r", "a0") == ("t1", False, {"0.x": Ack(3, 1)})
    with pytest.raises(WireError, match="run"):
        decode_acks(good, "other", "a0")
    bad = encode({"v": 1, "type": "ack", "run": "r", "training": "t1", "final": False, "streams": [["a0", "0.x", "3"]],
                  "time": 0.0})
    with pytest.raises(WireError, match="not \\[actor, incarnation, received, durable\\]"):
        decode_acks(bad, "r", "a0")
