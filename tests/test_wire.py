"""The wire format and the learner's intake: exact round trips of real chunks and weights, every
message valid against its schema in proto/, and every kind of bad input refused and counted."""

import dataclasses

import msgpack
import numpy as np
import pytest
from jsonschema import Draft202012Validator

from moddec.common.batch import concat_batches
from moddec.common.collector import Collector
from moddec.common.models.acting import module_params
from moddec.common.proto import schema
from moddec.common.scenarios import get_scenario
from moddec.common.stack.decision import DecisionSpace
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.keys import Keys
from moddec.common.wire.messages import (MAX_MESSAGE_BYTES, ChunkId, TrajChunk, WireError, decode, decode_chunk, encode,
                                  encode_chunk, message, pack_array, policy_from_weights, weights_message)
from moddec.learner.algo import Learner, LearnerConfig
from moddec.learner.intake import ChunkIntake, IntakeConfig
from moddec.actor.service import STATES

RUN = "t"


def _learner(algo="lbm"):
    return Learner(LAYOUT.size, DecisionSpace().sizes, LearnerConfig(algo=algo), seed=3)


def _weights(learner, version=0):
    return weights_message(RUN, version, learner.cfg.algo, module_params(learner.policy), learner.norm, learner.cfg.net,
                           learner.obs_size, learner.head_sizes, LAYOUT_VERSION)


@pytest.fixture(scope="module", params=["lbm", "e2e"])
def segments(request):
    """Real segments collected through the modular stack (lbm) or directly (e2e)."""
    learner = _learner(request.param)
    c = Collector(get_scenario("crossroad_merge@25"), learner, seed=11)
    try:
        return request.param, [c.collect(48) for _ in range(4)]
    finally:
        c.close()


def _chunk(algo, segment, seq, version=0, actor="a0", incarnation="0.x"):
    return TrajChunk(RUN, ChunkId(actor, incarnation, seq), 0, version, algo, "crossroad_merge@25", LAYOUT_VERSION,
                     segment.batch, segment.episodes)


def test_chunk_round_trip_is_exact(segments):
    algo, segs = segments
    payload = encode_chunk(_chunk(algo, segs[0], 5, version=2))
    got = decode_chunk(payload, LAYOUT.size, LAYOUT_VERSION)
    b, g = segs[0].batch, got.batch
    assert got.id == ChunkId("a0", "0.x", 5) and got.policy_version == 2 and got.algo == algo
    for name in ("obs", "actions", "log_prob", "controls", "segment_start", "dones", "terminated"):
        assert np.array_equal(getattr(b, name), getattr(g, name)), name
    done = b.dones
    assert np.array_equal(b.final_obs[done], g.final_obs[done]) and g.reasons == b.reasons
    if algo == "lbm":
        assert all(np.array_equal(x, y) for x, y in zip(b.masks, g.masks))


def test_a_held_lbm_chunk_carries_its_decision_ticks_and_an_e2e_chunk_may_not():
    learner = _learner("lbm")
    c = Collector(get_scenario("single_lane_following"), learner, seed=3, hold=3)
    try:
        seg = c.collect(40)
    finally:
        c.close()
    assert seg.batch.decided is not None and 0 < seg.batch.decided.sum() < 40
    msg = msgpack.unpackb(encode_chunk(_chunk("lbm", seg, 0)), raw=False)
    _validate("traj_chunk", msg)
    got = decode_chunk(encode(msg), LAYOUT.size, LAYOUT_VERSION)
    assert np.array_equal(got.batch.decided, seg.batch.decided)
    msg["decided"] = pack_array(np.ones(39, bool), "|u1")          # one flag short
    with pytest.raises(WireError, match="decided"):
        decode_chunk(encode(msg), LAYOUT.size, LAYOUT_VERSION)
    mixed = concat_batches([seg.batch, dataclasses.replace(seg.batch, decided=None)])  # no hold: decided everywhere
    assert mixed.decided[:40].tolist() == seg.batch.decided.tolist() and mixed.decided[40:].all()


def test_decision_ticks_are_taken_from_lbm_chunks_and_refused_on_e2e_ones(segments):
    algo, segs = segments
    msg = msgpack.unpackb(encode_chunk(_chunk(algo, segs[0], 0)), raw=False)
    n = len(segs[0].batch.obs)
    msg["decided"] = pack_array(np.arange(n) % 2 == 0, "|u1")
    if algo == "e2e":  # no decisions to hold
        with pytest.raises(WireError, match="decision ticks"):
            decode_chunk(encode(msg), LAYOUT.size, LAYOUT_VERSION)
    else:
        got = decode_chunk(encode(msg), LAYOUT.size, LAYOUT_VERSION)
        assert got.batch.decided.tolist() == (np.arange(n) % 2 == 0).tolist()


def _validate(kind, msg):
    # jsonschema knows no bytes type: the schema leaves raw byte fields untyped, as msgpack bin
    Draft202012Validator(schema(f"{kind}.v1.schema.json")).validate(msgpack.unpackb(encode(msg), raw=False))


def test_every_message_matches_its_schema(segments):
    algo, segs = segments
    _validate("traj_chunk", msgpack.unpackb(encode_chunk(_chunk(algo, segs[0], 0)), raw=False))
    _validate("weights", _weights(_learner(algo)))
    for state in STATES:
        _validate("heartbeat", message("heartbeat", RUN, actor="a0", incarnation="0.x", pid=1, state=state, sim_steps=9,
                                       chunks_sent=1, last_seq=0, episodes=0, policy_version=0, time=1.0))
    _validate("command", message("command", RUN, command="stop", target="actors", time=1.0))
    _validate("watchdog_status", message("watchdog_status", RUN, actors={"a0": {"restarts": 1, "state": "running",
              "sim_steps": 5, "circuit_open": False, "finished": False, "state_s": 1.5}}, events=2, time=1.0))
    _validate("event", message("event", RUN, source="watchdog", event="actor_dead", actor="a0", detail="", time=1.0))
    _validate("update", message("update", RUN, version=1, chunks=[["a0", "0.x", 0]], steps=48, checksum="0" * 64,
                                stats={"x": 1.0}, time=1.0))


def test_weights_round_trip_acts_identically():
    learner = _learner()
    learner.norm.update(np.random.default_rng(0).standard_normal((100, LAYOUT.size)))
    policy = policy_from_weights(decode(encode(_weights(learner, 7)), "weights"), LAYOUT_VERSION)
    obs = np.random.default_rng(1).standard_normal((20, LAYOUT.size)).astype(np.float32)
    masks = [np.ones((20, k), bool) for k in learner.head_sizes]
    assert policy.version == 7
    assert np.array_equal(learner.act(obs, masks, True)[0], policy.act(obs, masks, True)[0])


def test_weights_with_a_flipped_byte_are_refused():
    msg = _weights(_learner())
    name = sorted(msg["tensors"])[0]
    data = bytearray(msg["tensors"][name]["data"])
    data[3] ^= 0x40
    msg["tensors"][name]["data"] = bytes(data)
    with pytest.raises(WireError, match="checksum") as e:
        policy_from_weights(decode(encode(msg), "weights"), LAYOUT_VERSION)
    assert e.value.reason == "checksum"


def _intake(algo, max_lag=3):
    return ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, algo, RUN, max_lag=max_lag))


def _tamper(payload, **changes):
    msg = msgpack.unpackb(payload, raw=False)
    msg.update(changes)
    return msgpack.packb(msg, use_bin_type=True)


def test_bad_messages_are_rejected_and_counted_by_reason(segments):
    algo, segs = segments
    good = encode_chunk(_chunk(algo, segs[0], 0))
    nan = msgpack.unpackb(good, raw=False)
    controls = np.frombuffer(nan["controls"]["data"], "<f4").copy()
    controls[3] = np.nan
    nan["controls"]["data"] = controls.tobytes()
    short = msgpack.unpackb(good, raw=False)
    short["obs"]["data"] = short["obs"]["data"][:-4]
    intake = _intake(algo)
    bad = {
        "malformed": [b"\x00garbage\xff" * 10, good[: len(good) // 2], msgpack.packb([1, 2, 3])],
        "oversized": [b"\x00" * (MAX_MESSAGE_BYTES + 1)],
        "wrong_version": [_tamper(good, v=2), _tamper(good, layout_version="0")],
        "wrong_type": [encode(message("heartbeat", RUN))],
        "non_finite": [msgpack.packb(nan, use_bin_type=True)],
        "invalid": [msgpack.packb(short, use_bin_type=True), _tamper(good, seq=-1)],
        "other_run": [_tamper(good, run="someone-else")],
    }
    for reason, payloads in bad.items():
        for p in payloads:
            assert intake.offer(p, version=0) is None, reason
        assert intake.rejected[reason] == len(payloads), (reason, dict(intake.rejected))
    assert intake.offer(good, version=0) is not None  # and the intake still works


def test_wrong_version_error_names_both_versions(segments):
    algo, segs = segments
    with pytest.raises(WireError, match="version 2; this moddec reads version 1"):
        decode_chunk(_tamper(encode_chunk(_chunk(algo, segs[0], 0)), v=2), LAYOUT.size, LAYOUT_VERSION)


def test_duplicated_and_reordered_chunks_are_used_exactly_once(segments):
    algo, segs = segments
    payloads = [encode_chunk(_chunk(algo, s, i)) for i, s in enumerate(segs)]
    arrival = [payloads[2], payloads[0], payloads[2], payloads[3], payloads[1], payloads[0], payloads[3]]
    intake = _intake(algo)
    for p in arrival:
        intake.offer(p, version=0)
    assert intake.rejected["duplicate"] == 3
    used = intake.take(4 * 48, version=0)
    assert sorted(c.id.seq for c in used) == [0, 1, 2, 3] and intake.pending_steps == 0
    assert intake.steps_received == 4 * 48


def test_stale_and_future_versions_are_dropped(segments):
    algo, segs = segments
    intake = _intake(algo, max_lag=2)
    assert intake.offer(encode_chunk(_chunk(algo, segs[0], 0, version=1)), version=5) is None
    assert intake.offer(encode_chunk(_chunk(algo, segs[1], 1, version=9)), version=5) is None
    assert intake.offer(encode_chunk(_chunk(algo, segs[2], 2, version=4)), version=5) is not None
    assert intake.rejected["stale"] == 1 and intake.rejected["future_version"] == 1
    # a version the learner never published is not even counted as received
    assert intake.steps_received == len(segs[0].batch.obs) + len(segs[2].batch.obs)
    # a pending chunk that goes stale while waiting for a batch is dropped when batches are taken
    assert intake.take(10_000, version=9) is None and intake.rejected["stale"] == 2 and intake.pending_steps == 0


def test_a_departed_actors_unfinished_episode_is_discarded(segments):
    algo, segs = segments
    intake = _intake(algo)

    def offer(seg, seq, episode, ended=(), actor="a0"):
        c = _chunk(algo, seg, seq, actor=actor)
        c.episode, c.episodes = episode, list(ended)
        return intake.offer(encode_chunk(c), 0)

    offer(segs[0], 0, episode=0)                             # inside episode 0
    offer(segs[1], 1, episode=0, ended=[{"success": True}])  # episode 0 ends, episode 1 begins
    offer(segs[2], 2, episode=1)                             # inside episode 1, which never ends
    offer(segs[3], 0, episode=0, actor="a1")
    assert intake.forget("a0") == 2 * 48
    assert sorted((c.id.actor, c.id.seq) for c in intake.take(2 * 48, 0)) == [("a0", 0), ("a1", 0)]
    assert intake.rejected["unfinished_episode"] == 2


def test_keys_refuse_names_that_would_break_key_expressions():
    assert Keys("run-1").traj("actor-0") == "moddec/run-1/traj/actor-0"
    with pytest.raises(ValueError, match="may contain only"):
        Keys("a/b")


def test_crafted_shapes_and_fields_are_refused_not_raised(segments):
    algo, segs = segments
    good = msgpack.unpackb(encode_chunk(_chunk(algo, segs[0], 0)), raw=False)
    wrap = dict(good, head_sizes=[1, 2 ** 62 - 1], masks={"dtype": "|u1", "shape": [4, 2 ** 62], "data": b""})
    huge = dict(good, policy_version=2 ** 64 - 1)
    odd = dict(good, episodes="nope", reasons=[[10 ** 9, "x"]])
    for msg in (wrap, huge, odd):
        with pytest.raises(WireError):
            decode_chunk(msgpack.packb(msg, use_bin_type=True), LAYOUT.size, LAYOUT_VERSION)


def test_weights_with_malformed_fields_are_refused_not_raised():
    for change in ({"head_sizes": 5}, {"norm": {}}, {"net": {"hidden": "x"}}, {"tensors": []}, {"obs_size": -3}):
        msg = dict(_weights(_learner()), **change)
        with pytest.raises(WireError):
            policy_from_weights(decode(encode(msg), "weights"), LAYOUT_VERSION)


def test_a_chunk_naming_another_actor_than_its_key_changes_nothing_but_the_rejection_count(segments):
    algo, segs = segments
    intake = _intake(algo)
    keys = Keys(RUN)
    forged = encode_chunk(_chunk(algo, segs[0], 0, actor="actor-1"))
    assert intake.offer(forged, version=0, key=keys.traj("intruder")) is None
    assert intake.rejected == {"key_mismatch": 1}
    assert intake.steps_received == 0 and "actor-1" not in intake.actors and intake.pending_steps == 0
    # the same bytes on actor-1's own key are actor-1's chunk
    assert intake.offer(forged, version=0, key=keys.traj("actor-1")) is not None
    assert intake.actors["actor-1"].chunks == 1


def test_the_learner_status_names_its_phase_from_the_start_and_matches_its_schema(tmp_path):
    """Before it is prepared (no demonstrations yet, nothing collected) the learner's status already
    validates: state starting, version -1 and the phase; each preparation stage it is told about
    becomes the phase, with its count and an estimate of the time left."""
    from moddec.learner.service import LearnerService, LearnerServiceConfig
    from moddec.learner.trainer import TrainConfig

    svc = LearnerService(LearnerServiceConfig(train=TrainConfig(out=str(tmp_path / "run"), envs=0), run=RUN))
    st = svc.status()
    _validate("learner_status", st)
    assert st["state"] == "starting" and st["version"] == -1 and st["phase"]["name"] == "preparing"
    assert not (tmp_path / "run").exists()   # constructing the service did none of the slow work

    class Stage:
        def __init__(self, stage, done, total):
            self.stage, self.done, self.total, self.detail = stage, done, total, ""

    svc.stages(Stage("demonstrations", 0, 200))
    svc.stages.bars["demonstrations"].started -= 10.0       # 10 s in ...
    svc.stages(Stage("demonstrations", 50, 200))            # ... a quarter done: about 30 s left
    st = svc.status()
    _validate("learner_status", st)
    phase = st["phase"]
    assert (phase["name"], phase["done"], phase["total"], phase["unit"]) == ("collecting_demonstrations", 50, 200, "episode")
    assert 25.0 < phase["eta_s"] < 35.0
    svc.stages(Stage("demonstrations", 200, 200))
    svc.stages(Stage("warm start", 3, 20))
    assert svc.status()["phase"]["name"] == "pre_training" and svc.status()["phase"]["unit"] == "epoch"


def test_what_a_stream_of_messages_can_make_grow_is_capped(segments):
    algo, segs = segments
    payload = lambda seg, seq, actor="a0", inc="0.x": encode_chunk(_chunk(algo, seg, seq, actor=actor, incarnation=inc))  # noqa: E731
    intake = ChunkIntake(IntakeConfig(LAYOUT.size, LAYOUT_VERSION, algo, RUN, max_streams=2, max_seq_ahead=10,
                                      max_pending_steps=2 * 48))
    assert intake.offer(payload(segs[0], 11), version=0) is None            # too far past the contiguous mark
    assert intake.rejected["seq_jump"] == 1
    assert intake.offer(payload(segs[0], 0), version=0) is not None
    assert intake.offer(payload(segs[1], 0, actor="a1"), version=0) is not None
    assert intake.offer(payload(segs[2], 0, actor="a2"), version=0) is None   # a third stream: over max_streams
    assert intake.rejected["capacity"] == 1
    intake.take(2 * 48, version=0)
    # a new incarnation of a0 replaces its old one's window instead of needing a new place
    assert intake.offer(payload(segs[2], 0, inc="1.y"), version=0) is not None
    assert intake.offer(payload(segs[3], 1, inc="1.y"), version=0) is not None
    assert intake.offer(payload(segs[1], 2, inc="1.y"), version=0) is None    # the backlog is full (2 chunks)
    assert intake.rejected["backlog"] == 1
    assert intake.acknowledged() == {("a0", "1.y"): 1, ("a1", "0.x"): 0}


def test_acknowledged_is_the_highest_contiguous_sequence_received(segments):
    algo, segs = segments
    intake = _intake(algo)
    for seq in (1, 0, 3):
        intake.offer(encode_chunk(_chunk(algo, segs[seq % 4], seq)), version=0)
    assert intake.acknowledged() == {("a0", "0.x"): 1}      # 2 is missing
    intake.offer(encode_chunk(_chunk(algo, segs[2], 2)), version=0)
    assert intake.acknowledged() == {("a0", "0.x"): 3}


def test_done_with_is_used_stale_or_surplus_and_a_restored_intake_takes_back_what_was_pending(segments):
    """The acknowledgement a learner may make durable: used, stale, surplus; never merely pending."""
    algo, segs = segments
    intake = _intake(algo, max_lag=1)
    intake.offer(encode_chunk(_chunk(algo, segs[0], 0, version=0)), version=5)   # stale at once: done with
    intake.offer(encode_chunk(_chunk(algo, segs[1], 1, version=5)), version=5)
    intake.offer(encode_chunk(_chunk(algo, segs[2], 2, version=5)), version=5)
    assert intake.acknowledged() == {("a0", "0.x"): 2} and intake.settled() == {("a0", "0.x"): 0}
    assert [c.id.seq for c in intake.take(48, version=5)] == [1]                 # used: done with
    assert intake.settled() == {("a0", "0.x"): 1} and intake.used_steps == 48
    state = intake.state()                                                        # what a checkpoint keeps
    assert state["steps_received"] == 2 * 48 and state["actors"]["a0"]["chunks"] == 2   # chunk 2 is still pending
    # a learner restarted from that checkpoint: chunk 2 was lost with the crash and is accepted again
    again = _intake(algo, max_lag=1)
    again.restore(state)
    assert again.acknowledged() == {("a0", "0.x"): 1} and again.rejected["stale"] == 1
    assert again.offer(encode_chunk(_chunk(algo, segs[1], 1, version=5)), version=5) is None   # used before the crash
    assert again.rejected["duplicate"] == 1
    assert again.offer(encode_chunk(_chunk(algo, segs[2], 2, version=5)), version=5) is not None
    assert again.steps_received == 3 * 48
    # training ends: pending and later chunks are surplus, all done with
    assert again.close() == 48
    again.offer(encode_chunk(_chunk(algo, segs[3], 3, version=5)), version=5)
    assert again.settled() == {("a0", "0.x"): 3} and again.surplus_steps == 2 * 48 and again.pending_steps == 0
    # every step received is accounted for: used, discarded (by reason), surplus or pending
    assert again.steps_received == again.used_steps + sum(again.discarded_steps.values()) + again.surplus_steps \
        + again.pending_steps and again.discarded_steps == {"stale": 48}


def test_a_step_that_took_a_masked_decision_is_refused_in_every_head(segments):
    algo, segs = segments
    if algo != "lbm":
        pytest.skip("only decisions have masks")
    good = msgpack.unpackb(encode_chunk(_chunk(algo, segs[0], 0)), raw=False)
    sizes, n = good["head_sizes"], good["obs"]["shape"][0]
    actions = np.frombuffer(good["actions"]["data"], "<i4").reshape(n, len(sizes))
    offsets = np.cumsum([0, *sizes])
    for k in range(len(sizes)):
        masks = np.frombuffer(good["masks"]["data"], "|u1").reshape(n, -1).copy()
        masks[n - 1, offsets[k] + actions[n - 1, k]] = 0   # the last step's decision in head k, now forbidden
        bad = dict(good, masks=dict(good["masks"], data=masks.tobytes()))
        with pytest.raises(WireError, match="masked decision"):
            decode_chunk(msgpack.packb(bad, use_bin_type=True), LAYOUT.size, LAYOUT_VERSION)
    assert decode_chunk(msgpack.packb(good, use_bin_type=True), LAYOUT.size, LAYOUT_VERSION).batch.masks[0].shape == (n, sizes[0])


def test_a_chunk_that_arrives_stale_between_two_takes_of_one_version_is_still_dropped(segments):
    """The intake re-checks its whole backlog only when the version moves; a chunk offered with an
    older version than the one batches are taken at is checked at the next take all the same."""
    algo, segs = segments
    intake = _intake(algo, max_lag=2)
    assert intake.offer(encode_chunk(_chunk(algo, segs[0], 0, version=5)), version=5) is not None
    assert intake.take(10_000, version=5) is None                  # swept at version 5
    # offered while the reader still saw version 4: fresh then (4 - 2 <= 2), stale at 5
    assert intake.offer(encode_chunk(_chunk(algo, segs[1], 1, version=2)), version=4) is not None
    assert intake.pending_steps == 2 * 48
    assert intake.take(10_000, version=5) is None
    assert intake.rejected["stale"] == 1 and intake.pending_steps == 48 and intake.discarded_steps == {"stale": 48}
    used = intake.take(48, version=5)
    assert [c.id.seq for c in used] == [0] and intake.pending_steps == 0


def test_a_take_with_room_for_more_takes_what_is_waiting_up_to_its_limit(segments):
    algo, segs = segments
    intake = _intake(algo)
    for seq in range(8):   # 8 chunks of 48 steps waiting
        assert intake.offer(encode_chunk(_chunk(algo, segs[seq % 4], seq)), version=0) is not None
    assert [c.id.seq for c in intake.take(96, version=0)] == [0, 1]                  # at least 96: the usual take
    assert [c.id.seq for c in intake.take(96, version=0, max_steps=200)] == [2, 3, 4, 5]   # 192 <= 200 < 240
    assert intake.take(300, version=0, max_steps=400) is None                       # 96 waiting: not enough
    assert [c.id.seq for c in intake.take(96, version=0, max_steps=1000)] == [6, 7]
    assert intake.pending_steps == 0 and intake.used_steps == 8 * 48
