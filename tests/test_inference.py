"""Decision inference (inverting g_s on demonstrations), the warm start built on it, and the
safety masks: real episodes, real planner and controller."""

import json
import shutil
import warnings

import numpy as np
import pytest

from moddec.common.demos.collect import record_episode
from moddec.common.demos.dataset import Dataset, write_index
from moddec.common.demos.drivers import make_driver
from moddec.common.demos.format import read_episode
from moddec.common.demos.inference import (InferenceConfig, agreement_with_planted, changes_ahead, infer_dataset,
                                           infer_episode)
from moddec.common.config import SimConfig
from moddec.common.recording.mcap_file import RecordingError
from moddec.common.scenarios import expand_scenarios, get_scenario
from moddec.common.sim.perception import lane_neighbours
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import DecisionSpace, compute_masks
from moddec.common.stack.observation import LAYOUT
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack.rollout import generate_traj
from moddec.learner.trainer import Trainer, TrainConfig

LABEL = "two_lane_following"


@pytest.fixture(scope="module")
def oracle_dataset(tmp_path_factory):
    """One 10 s oracle episode: the rule-based stack drove it, its decisions are the planted ones."""
    root = tmp_path_factory.mktemp("oracle")
    cfg = get_scenario(LABEL).model_copy(update={"time_limit": 10.0})
    scene = Scene(cfg, visuals=False)
    try:
        metrics, path = record_episode(scene, make_driver("oracle"), 3, root / LABEL / "ep_000003.mcap",
                                       keep_only_success=False)
    finally:
        scene.close()
    write_index(root, [cfg], [{"label": LABEL, "attempted": 1, "rejected": [], "rejected_by_reason": {},
                               "kept": [{"file": path.name, "seed": 3, "ticks": metrics.ticks}]}], {"driver": "oracle"})
    return root


@pytest.mark.slow
def test_inference_recovers_the_planted_lateral_and_speed_decisions(oracle_dataset):
    ep = read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True)
    labels = infer_episode(ep, InferenceConfig(stride=1))
    assert len(labels) == len(ep)
    agree = agreement_with_planted(labels)
    # the goal distance barely shows in the controls (two goals on the same lane plan nearly the same first
    # ticks); lane and speed do
    assert agree["lateral"] == 1.0 and agree["speed"] >= 0.95, agree
    assert (labels.error < 1e-2).mean() > 0.95  # the best decision reproduces the driver's control
    assert all(labels.masks[k][np.arange(len(labels)), labels.decision[:, k]].all() for k in range(3))


def test_planning_candidates_together_gives_the_labels_of_planning_each_alone_with_osqp(oracle_dataset):
    """Shared paths and the exact vectorised speed solve against each candidate planned alone with
    OSQP: the same decisions, fit errors within the solver's tolerance, the same planted agreement."""
    ep = read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True)
    together, alone = (infer_episode(ep, InferenceConfig(stride=2, plan_together=r)) for r in (True, False))
    assert np.array_equal(together.decision, alone.decision)
    np.testing.assert_allclose(together.error, alone.error, rtol=0.0, atol=1e-9)
    assert agreement_with_planted(together) == agreement_with_planted(alone)


@pytest.mark.slow
def test_bench_infer_prints_the_speed_up_and_the_labels_against_each_candidate_alone(oracle_dataset):
    from click.testing import CliRunner

    from moddec.cli import main
    res = CliRunner().invoke(main, ["bench", "infer", str(oracle_dataset), "-n", "1"])
    assert res.exit_code == 0, res.output
    speed, same = res.output.strip().splitlines()[-2:]
    n = len(infer_episode(read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True), InferenceConfig()))
    assert speed.startswith("speed-up ") and f"labels identical: {n} of {n};" in speed, res.output
    assert same.startswith("at the same states: ") and "labels identical" in same, res.output


def test_a_replay_reproduces_its_recording_exactly(oracle_dataset):
    """The replay applies the recorded controls as they were recorded (float64): every checked
    observation equals the recorded one to the bit, so no tolerance is needed and no episode
    leaves its recording part-way (float32 controls drifted a long replay off it)."""
    ep = read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True)
    assert ep.control.dtype == np.float64
    with warnings.catch_warnings():
        warnings.simplefilter("error")               # a ReplayDriftWarning fails the test
        labels = infer_episode(ep, InferenceConfig(stride=4, replay_tolerance=0.0))
    assert len(labels) >= len(ep) // 4


def test_a_replay_that_diverges_from_the_recording_is_refused(oracle_dataset):
    ep = read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True)
    ep.meta["seed"] = "4"  # another episode's traffic: the observations differ at once
    with pytest.raises(RecordingError, match=r"replay diverged from the recording at tick [01] "):
        infer_episode(ep, InferenceConfig(stride=1))


def test_a_replay_that_leaves_the_recording_late_labels_the_part_before_and_warns(oracle_dataset):
    """A recording made by other code (an observation changed meaning part-way) replays faithfully up
    to where the difference shows: the part before it is labelled, and the user is told."""
    from moddec.common.demos.inference import ReplayDriftWarning
    ep = read_episode(next((oracle_dataset / LABEL).glob("*.mcap")), oracle=True)
    whole = infer_episode(ep, InferenceConfig(stride=4))
    ep.obs[100:, LAYOUT.index("ego.speed")] += 1.0   # from tick 100 on the recording says otherwise
    with pytest.warns(ReplayDriftWarning, match=r"left the recording at tick 100 of \d+"):
        part = infer_episode(ep, InferenceConfig(stride=4))
    assert len(part) == 25 < len(whole)               # ticks 0, 4, ..., 96
    assert np.array_equal(part.decision, whole.decision[:25])


@pytest.mark.slow
def test_inferred_labels_are_cached_with_the_dataset(oracle_dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(oracle_dataset, root)
    ds = Dataset(root)
    cfg = InferenceConfig(stride=5)
    first = infer_dataset(ds, cfg=cfg, workers=1)
    cached = list((root / "inferred").glob("*.npz"))
    assert len(cached) == 1
    episodes = ds.files()
    saved = {p: p.read_bytes() for p in episodes}
    for p in episodes:
        p.unlink()  # inferring again would need them: the cache is what answers
    again = infer_dataset(ds, cfg=cfg, workers=1)
    assert np.array_equal(first.decision, again.decision) and np.array_equal(first.planted, again.planted)
    for p, data in saved.items():
        p.write_bytes(data)
    cached[0].write_bytes(b"not an npz")  # an unreadable cache is inferred again, not an error
    assert np.array_equal(infer_dataset(ds, cfg=cfg, workers=1).decision, first.decision)
    infer_dataset(ds, cfg=InferenceConfig(stride=7), workers=1)  # other settings: another cache entry
    assert len(list((root / "inferred").glob("*.npz"))) == 2


@pytest.mark.slow
def test_warm_start_pretrains_the_policy_towards_the_inferred_decisions(oracle_dataset, tmp_path):
    cfg = TrainConfig(scenarios=(LABEL,), steps=512, batch=256, envs=2, dataset=str(oracle_dataset),
                      out=str(tmp_path / "ws"), warm_start=300, infer=InferenceConfig(stride=1))
    events = []
    trainer = Trainer(cfg, on_progress=events.append).prepare()
    try:
        stats = json.loads((tmp_path / "ws" / "warm_start.json").read_text())
        labels = infer_dataset(trainer.dataset, cfg=cfg.infer, workers=1)
        greedy, _ = trainer.learner.act(labels.obs, labels.masks, deterministic=True)
    finally:
        trainer.close()
    assert stats["labels"] == len(labels)
    last = {e.stage: e for e in events}  # the preparation's steps reported their progress, in order
    assert list(last) == ["inferring decisions", "warm start"]
    assert last["warm start"].done == last["warm start"].total == 300
    assert last["inferring decisions"].done == last["inferring decisions"].total > 0
    speed_agreement = (greedy[:, 2] == labels.decision[:, 2]).mean()
    majority = np.bincount(labels.decision[:, 2]).max() / len(labels)
    assert speed_agreement == pytest.approx(stats["pretrain_agreement"][2])
    assert speed_agreement > majority  # it learned more than the most frequent class


@pytest.mark.slow
def test_the_anchor_keeps_fitting_the_inferred_decisions_during_gail(oracle_dataset, tmp_path):
    cfg = TrainConfig(scenarios=(LABEL,), steps=768, batch=256, envs=2, dataset=str(oracle_dataset),
                      out=str(tmp_path / "anchor"), warm_start=1, anchor=1.0, anchor_halflife=1,
                      infer=InferenceConfig(stride=2))
    trainer = Trainer(cfg)
    try:
        history = trainer.train(tensorboard=False)
    finally:
        trainer.close()
    nll = [row["anchor_nll"] for row in history]
    assert len(nll) == 3 and all(np.isfinite(nll))
    assert nll[-1] < nll[0]  # still pulled towards the labels (one warm-start epoch left plenty to fit)


class Fastest:
    """Always the fastest allowed fixed speed: what a policy that learned nothing about gaps might do."""

    def reset(self, scene):
        pass

    def act(self, obs, masks, scene):
        return AgentOutput((1, 1, int(np.flatnonzero(masks.speed[:len(DecisionSpace().target_speeds)]).max())))


@pytest.mark.slow
def test_safety_masks_keep_even_a_reckless_policy_off_the_car_ahead():
    cfg = get_scenario("single_lane_following").model_copy(update={"time_limit": 40.0})
    capped = []

    def watch(scene):
        if not compute_masks(DecisionSpace(), scene).speed[len(DecisionSpace().target_speeds) - 1]:
            lane, offset = scene.route.lane_at(scene.route_pos)
            capped.append(lane_neighbours(scene, offset, lane.width)[0])

    scene = Scene(cfg, visuals=False)
    try:
        safe = generate_traj(scene, Fastest(), seed=1, on_tick=watch)
        reckless = generate_traj(scene, Fastest(), seed=1, driver=ModularDriver(space=DecisionSpace(safety=False)))
    finally:
        scene.close()
    assert reckless.metrics.as_dict()["collision"]  # without the masks this policy crashes ...
    assert not safe.metrics.as_dict()["collision"], safe.metrics  # ... with them it does not
    assert capped and all(leader is not None for leader in capped)  # capped only behind a car


@pytest.mark.slow
def test_a_driver_setting_off_from_a_stop_line_is_labelled_going_once_their_reaction_is_allowed_for(tmp_path):
    """The scripted expert waits at the roundabout's entry and sets off after its reaction delay: the
    ticks just before the car moves are labelled "speed 0" when the pedal is compared at the same tick,
    and a moving speed when it is compared ``DRIVER_REACTION`` later (the default)."""
    variant = {v.label: v for v in expand_scenarios(["roundabout_merge"])}["roundabout_merge@21"]
    scene = Scene(variant, visuals=False)
    try:
        paths = [record_episode(scene, make_driver("expert"), seed, tmp_path / f"ep_{seed}.mcap",
                                keep_only_success=False)[1] for seed in range(4)]
    finally:
        scene.close()
    speed = LAYOUT.index("ego.speed")
    setting_off = {}
    for reaction in (0.0, None):
        classes = []
        for path in paths:
            ep = read_episode(path)
            labels = infer_episode(ep, InferenceConfig(reaction=reaction))
            tick = {row.tobytes(): t for t, row in enumerate(ep.obs)}
            for row, decision in zip(labels.obs, labels.decision):
                t = tick[row.tobytes()]
                moves = np.flatnonzero(ep.obs[t:, speed] > 0.4)
                if ep.obs[t, speed] < 0.1 and len(moves) and moves[0] * SimConfig().tick <= 0.4:  # sets off within 0.4 s
                    classes.append(int(decision[2]))
        setting_off[reaction] = classes
    assert len(setting_off[None]) >= 3, setting_off
    assert all(c != 0 for c in setting_off[None]), setting_off
    assert any(c == 0 for c in setting_off[0.0]), setting_off


def test_a_keep_label_takes_the_lane_change_begun_within_the_lookahead():
    """Labels 0.2 s apart, a lookahead of 1 s (5 labels): the four "keep"s before a driver's
    pull-out become the pull-out, where the masks allow it; earlier ones and the labels after stay."""
    left, keep, right = 0, 1, 2
    lateral = [keep] * 8 + [left] * 3 + [keep] * 3 + [right]
    decisions = [(lat, 2, 3) for lat in lateral]
    allowed = (np.ones(3, bool), np.ones(4, bool), np.ones(6, bool))
    no_left = (np.array([False, True, True]), np.ones(4, bool), np.ones(6, bool))
    masks = [allowed] * len(lateral)
    masks[5] = no_left
    out = changes_ahead(decisions, masks, 5, head=0, stay=keep)
    assert [d[0] for d in out] == [keep] * 4 + [left, keep, left, left] + [left] * 3 + [right] * 3 + [right]
    assert all(d[1:] == (2, 3) for d in out)
    assert changes_ahead(decisions, masks, 1, head=0, stay=keep) == decisions
    with pytest.raises(ValueError, match="lane_change_lookahead"):
        InferenceConfig(lane_change_lookahead=-1.0)


def test_a_standing_stop_label_takes_the_setting_off_begun_within_the_lookahead():
    """A driver standing at a line: its stop labels within 1 s (5 labels) before it sets off become
    the setting-off, where the ego stands and the masks allow it; a stop while rolling stays."""
    stop, ten, twenty = 0, 1, 2
    speed = [stop] * 8 + [ten, twenty, twenty] + [stop] * 2 + [ten]
    standing = [True] * 9 + [False] * 2 + [False, True, True]
    decisions = [(1, 0, v) for v in speed]
    allowed = (np.ones(3, bool), np.ones(4, bool), np.ones(6, bool))
    masks = [allowed] * len(speed)
    masks[5] = (np.ones(3, bool), np.ones(4, bool), np.array([True, False, True, True, True, True]))
    out = changes_ahead(decisions, masks, 5, head=2, stay=stop, where=standing)
    assert [d[2] for d in out] == [stop] * 4 + [ten, stop, ten, ten] + [ten, twenty, twenty] + [stop, ten, ten]
    assert all(d[:2] == (1, 0) for d in out)
    with pytest.raises(ValueError, match="set_off_lookahead"):
        InferenceConfig(set_off_lookahead=-1.0)
