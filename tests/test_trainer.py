"""The trainer end to end on real demonstrations: checkpoints that reproduce actions, resume,
clear refusals of corrupt checkpoints and poisoned training, and the CLI."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from moddec.common.demos.collect import CollectConfig, collect
from moddec.common.scenarios import get_scenario
from moddec.learner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from moddec.learner.trainer import Trainer, TrainConfig
from moddec.cli import main

LABEL = "crossroad_merge@25"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect([get_scenario(LABEL)], root, CollectConfig(episodes=3, keep=2))
    return root


def _trainer(dataset, tmp_path, algo="lbm", steps=512, **kw):
    cfg = TrainConfig(scenarios=(LABEL,), algo=algo, steps=steps, batch=256, envs=2, dataset=str(dataset),
                      out=str(tmp_path / algo), bc_epochs=2, **kw)
    return Trainer(cfg).prepare()


@pytest.mark.slow
def test_constructing_a_trainer_is_cheap_and_prepare_does_the_work(dataset, tmp_path):
    missing = TrainConfig(scenarios=(LABEL,), dataset=str(tmp_path / "nowhere"), out=str(tmp_path / "run"))
    t = Trainer(missing)  # nothing is read, collected or built yet
    assert not (tmp_path / "run").exists() and t.learner is None and t.collectors == []
    with pytest.raises(RuntimeError, match="prepare"):
        t.learn(None, [])
    with pytest.raises(ValueError, match="does not exist"):
        t.prepare()
    events = []
    cfg = TrainConfig(scenarios=(LABEL,), algo="e2e", batch=256, envs=2, dataset=str(dataset), out=str(tmp_path / "e2e"))
    t = Trainer(cfg, on_progress=events.append)
    try:
        assert t.prepare() is t and t.prepare() is t  # once
        assert t.learner.algorithm.name == "e2e" and len(t.collectors) == 2
        assert events == []  # the dataset was given: nothing to collect; e2e has no warm start
    finally:
        t.close()
    with pytest.raises(ValueError, match="unknown algorithm 'ppo'; valid: lbm, e2e, bc"):
        TrainConfig(algo="ppo")


def _fresh_checkpoint(dataset, tmp_path, algo):
    """A checkpoint of an untrained learner (for tests of what reads checkpoints)."""
    t = _trainer(dataset, tmp_path, algo)
    try:
        return t.checkpoint()
    finally:
        t.close()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["lbm", "e2e", "bc"])
def test_save_load_gives_identical_actions(dataset, tmp_path, algo):
    t = _trainer(dataset, tmp_path, algo)
    try:
        t.train(tensorboard=False)
    finally:
        t.close()
    learner, extra = load_checkpoint(tmp_path / algo / "checkpoint.pt")
    assert extra["iteration"] == t.iteration and extra["dataset_hash"] == t.dataset.content_hash
    obs = t.expert_obs[:50]
    masks = [np.ones((50, k), bool) for k in learner.head_sizes] if algo == "lbm" else None
    a, lp = t.learner.act(obs, masks, deterministic=True)
    b, lq = learner.act(obs, masks, deterministic=True)
    assert np.array_equal(a, b) and np.allclose(lp, lq)
    assert (tmp_path / algo / "learning_curve.png").exists() and (tmp_path / algo / "metrics.csv").exists()


@pytest.mark.slow
def test_resume_continues_counts_and_state(dataset, tmp_path):
    t = _trainer(dataset, tmp_path, steps=512)
    try:
        t.train(tensorboard=False)
    finally:
        t.close()
    cfg = TrainConfig(scenarios=(LABEL,), steps=1024, batch=256, envs=2, dataset=str(dataset), out=str(tmp_path / "lbm"))
    csv_path = tmp_path / "lbm" / "metrics.csv"
    with open(csv_path, "a") as fh:   # a row written after the checkpoint, before a crash
        fh.write(csv_path.read_text().splitlines()[-1].replace("2,512,", "3,768,", 1) + "\n")
    r = Trainer(cfg, resume=tmp_path / "lbm" / "checkpoint.pt").prepare()
    try:
        assert r.iteration == 2 and r.env_steps == 512 and len(r.history) == 2
        # the checkpoint keeps the count, metrics.csv the rows: the same numbers, and the row past it is gone
        assert "history" not in load_checkpoint(tmp_path / "lbm" / "checkpoint.pt")[1]
        assert json.dumps(r.history) == json.dumps(t.history)
        assert len(csv_path.read_text().splitlines()) == 3
        assert [c.episode for c in r.collectors] == [c.episode + 1 for c in t.collectors]  # next unused seeds
        for p, q in zip(r.learner.policy.parameters(), t.learner.policy.parameters()):
            assert torch.equal(p, q)
        r.train(tensorboard=False)
        assert r.iteration == 4 and r.env_steps == 1024
    finally:
        r.close()


def test_corrupt_and_foreign_checkpoints_are_refused(dataset, tmp_path):
    path = _fresh_checkpoint(dataset, tmp_path, "bc")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)
    path.write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a moddec checkpoint"):
        load_checkpoint(other)


def test_nan_in_training_stops_without_a_poisoned_checkpoint(dataset, tmp_path):
    t = _trainer(dataset, tmp_path, "lbm")
    try:
        with torch.no_grad():
            next(t.learner.policy.parameters()).fill_(float("nan"))
        with pytest.raises((FloatingPointError, ValueError)):
            t.train(tensorboard=False)
        with pytest.raises(CheckpointError, match="NaN"):
            save_checkpoint(tmp_path / "poisoned.pt", t.learner, {})
        assert not (tmp_path / "lbm" / "checkpoint.pt").exists()
        assert not (tmp_path / "poisoned.pt").exists()
    finally:
        t.close()


def test_train_cli_and_its_errors(dataset, tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["train", "-s", LABEL, "--algo", "bc", "--epochs", "2", "--dataset", str(dataset),
                             "--out", str(tmp_path / "cli")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "cli" / "checkpoint.pt").exists()
    r = runner.invoke(main, ["evaluate", "-a", "bc", "--checkpoint", str(tmp_path / "cli" / "checkpoint.pt"),
                             "-s", LABEL, "-n", "1", "-j", "1", "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    assert "crossroad_merge@25" in r.output
    r = runner.invoke(main, ["evaluate", "-a", "lbm", "--checkpoint", str(tmp_path / "cli" / "checkpoint.pt"), "-s", LABEL])
    assert r.exit_code == 2 and "holds a bc policy" in r.output
    r = runner.invoke(main, ["train", "-s", LABEL, "--window", "0", "--dataset", str(dataset)])
    assert r.exit_code == 2 and "--window must be at least 1" in r.output
    r = runner.invoke(main, ["train", "-s", "nowhere"])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = runner.invoke(main, ["train", "-s", "overtake", "--dataset", str(dataset)])
    assert r.exit_code == 2 and "no demonstrations for overtake" in r.output


def test_recovery_reports_agreement_per_head_against_the_planted_decisions(dataset, tmp_path):
    oracle = tmp_path / "oracle"
    cfg = get_scenario(LABEL).model_copy(update={"time_limit": 8.0})
    # an 8 s episode cannot succeed, so it is recorded directly rather than through the protocol
    from moddec.common.demos.collect import record_episode
    from moddec.common.demos.dataset import write_index
    from moddec.common.demos.drivers import make_driver
    from moddec.common.sim.scene import Scene

    scene = Scene(cfg, visuals=False)
    try:
        metrics, path = record_episode(scene, make_driver("oracle"), 0, oracle / LABEL / "ep_000000.mcap", keep_only_success=False)
    finally:
        scene.close()
    write_index(oracle, [cfg], [{"label": LABEL, "attempted": 1, "rejected": [], "rejected_by_reason": {},
                                 "kept": [{"file": path.name, "seed": 0, "ticks": metrics.ticks}]}], {"driver": "oracle"})
    ckpt = _fresh_checkpoint(dataset, tmp_path, "lbm")
    r = CliRunner().invoke(main, ["recovery", "--checkpoint", str(ckpt), "--dataset", str(oracle)])
    assert r.exit_code == 0, r.output
    assert f"{metrics.ticks} held-out states" in r.output
    for head in ("lateral", "distance", "speed"):
        assert head in r.output
    r = CliRunner().invoke(main, ["recovery", "--checkpoint", str(ckpt), "--dataset", str(dataset)])
    assert r.exit_code == 2 and "not an oracle episode" in r.output


@pytest.mark.slow
def test_report_compares_agents_on_the_same_seeds(dataset, tmp_path):
    ckpt = _fresh_checkpoint(dataset, tmp_path, "bc")
    out = tmp_path / "report"
    r = CliRunner().invoke(main, ["report", "-s", LABEL, "--bc", f"{LABEL}={ckpt}", "-n", "1", "-j", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    table = (out / "comparison.md").read_text()
    assert "| bc | rule-based | expert |" in table and "collision %" in table
    assert (out / "comparison.png").exists() and (out / "trajectories_crossroad_merge_25.png").exists()
    r = CliRunner().invoke(main, ["report", "-s", LABEL, "--bc", f"overtake={ckpt}", "-n", "1"])
    assert r.exit_code == 2 and "no checkpoint given for crossroad_merge@25" in r.output


@pytest.mark.slow
def test_held_out_evaluation_is_logged_and_leaves_training_untouched(dataset, tmp_path):
    rows = {}
    for every in (0, 1):
        t = _trainer(dataset, tmp_path / f"eval{every}", steps=512, eval_every=every, eval_episodes=1)
        try:
            rows[every] = t.train(tensorboard=False)
        finally:
            t.close()
    with_eval = rows[1]
    assert all(0.0 <= r["eval_success_rate"] <= 1.0 and 0.0 <= r["eval_collision_rate"] <= 1.0 for r in with_eval)
    for a, b in zip(rows[0], with_eval):  # evaluation samples with its own RNG: training is the same run
        assert a["reward_mean"] == b["reward_mean"] and a["disc_loss"] == b["disc_loss"]
    header = (tmp_path / "eval1" / "lbm" / "metrics.csv").read_text().splitlines()[0]
    assert "eval_success_rate" in header


def test_a_hold_period_trains_the_policy_on_decision_ticks_only(dataset, tmp_path):
    t = _trainer(dataset, tmp_path, hold=5, commit=0)
    try:
        seg = t.collectors[0].collect(50)
        decided = seg.batch.decided
        assert decided is not None and decided[0] and 10 <= decided.sum() <= 15  # every 5th tick (+ forced by masks)
        assert np.isfinite(t.step()["policy_loss"])
        _, extra = load_checkpoint(t.checkpoint())
        assert extra["hold"] == 5  # evaluation decides as often as training did
    finally:
        t.close()


@pytest.mark.slow
def test_compare_trains_both_learners_then_reports_and_reuses_finished_runs(dataset, tmp_path):
    out = tmp_path / "compare"
    args = ["compare", "-s", LABEL, "--steps", "512", "--warm-start", "2", "-n", "1", "--eval-every", "1",
            "--eval-episodes", "1", "-j", "1", "--dataset", str(dataset), "--out", str(out)]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    for algo in ("lbm", "e2e"):
        assert (out / f"{algo}_crossroad_merge_25" / "checkpoint.pt").exists()
    assert (out / "lbm_crossroad_merge_25" / "warm_start.json").exists()
    table = (out / "comparison.md").read_text()
    assert "| lbm | e2e | rule-based | expert |" in table
    efficiency = (out / "sample_efficiency.md").read_text()
    assert "steps to reach it" in efficiency and "| crossroad_merge@25 | 100 |" in efficiency  # the expert succeeds
    assert (out / "sample_efficiency_crossroad_merge@25.png").exists() and (out / "comparison.png").exists()
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0 and again.output.count("trained already") == 2


def test_sample_efficiency_is_the_first_evaluation_at_the_target(tmp_path):
    from moddec.learner.trainer import sample_efficiency

    csv = tmp_path / "metrics.csv"
    csv.write_text("iteration,env_steps,eval_success_rate\n1,512,nan\n2,1024,0.5\n3,1536,\n4,2048,1.0\n5,2560,0.8\n")
    assert sample_efficiency(csv, 1.0) == 2048
    assert sample_efficiency(csv, 0.5) == 1024
    assert sample_efficiency(csv, 0.99) == 2048
    csv.write_text("iteration,env_steps,eval_success_rate\n1,512,0.2\n")
    assert sample_efficiency(csv, 1.0) is None


def test_the_anchor_halves_down_to_its_floor():
    cfg = TrainConfig(anchor=2.0, anchor_halflife=25, anchor_floor=0.25)
    assert [cfg.anchor_weight(i) for i in (0, 25, 50, 100, 1000)] == pytest.approx([2.0, 1.0, 0.5, 0.5, 0.5])
    faded = TrainConfig(anchor=2.0, anchor_halflife=25, anchor_floor=0.0)
    assert faded.anchor_weight(100) == pytest.approx(2.0 / 16)
    with pytest.raises(ValueError, match="anchor_floor"):
        TrainConfig(anchor_floor=1.5)


def test_zero_steps_is_the_warm_start_alone_and_only_where_there_is_one():
    assert TrainConfig(algo="lbm", steps=0).uses_inferred_decisions       # the warm start, then no GAIL update
    for kwargs in ({"algo": "lbm", "steps": 0, "warm_start": 0}, {"algo": "e2e", "steps": 0}, {"algo": "lbm", "steps": 100}):
        with pytest.raises(ValueError, match="at least one batch"):
            TrainConfig(**kwargs)


@pytest.mark.slow
def test_e2e_can_start_from_behaviour_cloning_of_the_same_demonstrations(dataset, tmp_path):
    fresh = _trainer(dataset, tmp_path / "fresh", "e2e")
    warm = _trainer(dataset, tmp_path / "warm", "e2e", bc_warm_start=20)
    try:
        def mse(t) -> float:
            obs = torch.as_tensor(t.learner.norm(t.expert_obs), dtype=torch.float32)
            with torch.no_grad():
                return float(((t.learner.policy.distribution(obs).mean - torch.as_tensor(t.expert_u)) ** 2).mean())
        stats = json.loads((tmp_path / "warm" / "e2e" / "warm_start.json").read_text())
        assert stats["epochs"] == 20 and stats["pretrain_mse"] == pytest.approx(mse(warm), rel=1e-5)
        assert mse(warm) < 0.5 * mse(fresh)                       # it now drives roughly like the drivers
        assert not (tmp_path / "fresh" / "e2e" / "warm_start.json").exists()
        assert warm.cfg.summary()["bc_warm_start"] == 20 and "bc_warm_start" not in fresh.cfg.summary()
    finally:
        fresh.close()
        warm.close()
    for algo in ("lbm", "bc"):
        with pytest.raises(ValueError, match="bc_warm_start is E2E's warm start"):
            TrainConfig(algo=algo, bc_warm_start=3)


@pytest.mark.slow
def test_lbm_can_train_without_the_safety_masks_and_is_evaluated_without_them(dataset, tmp_path):
    from moddec.common.models.checkpoint import load_policy
    from moddec.learner.service import LearnerServiceConfig

    t = _trainer(dataset, tmp_path, "lbm", safety_masks=False, warm_start=0)
    try:
        assert all(c.stack.driver.space.safety is False for c in t.collectors)
        assert t.cfg.summary()["safety_masks"] is False
        path = t.checkpoint()
    finally:
        t.close()
    _, extra = load_policy(path)
    assert extra["safety_masks"] is False              # evaluation builds its stack from this
    default = _trainer(dataset, tmp_path / "default", "lbm", warm_start=0)
    try:
        assert all(c.stack.driver.space.safety for c in default.collectors) and "safety_masks" not in default.cfg.summary()
    finally:
        default.close()
    with pytest.raises(ValueError, match="no-safety-masks is for single-process training"):
        LearnerServiceConfig(train=TrainConfig(safety_masks=False))


def test_junction_safety_is_part_of_the_safety_masks_and_off_only_in_single_process_training():
    from moddec.learner.service import LearnerServiceConfig

    assert TrainConfig().summary()["junction_safety"] is True
    for off in (TrainConfig(junction_safety=False), TrainConfig(safety_masks=False)):   # a run without it: as before
        assert "junction_safety" not in off.summary()
    LearnerServiceConfig(train=TrainConfig())
    with pytest.raises(ValueError, match="single-process"):
        LearnerServiceConfig(train=TrainConfig(junction_safety=False))
