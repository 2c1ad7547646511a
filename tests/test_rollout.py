"""GENERATE-TRAJ: masks are enforced, held decisions, what a Rollout records, determinism, bad input."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moddec.common.scenarios import get_scenario
from moddec.common.sim.episode import EpisodeLoop, EpisodeObserver
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import KEEP, DecisionMasks, DecisionSpace, check_decision, compute_masks
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.observation import LAYOUT, LocalMapObserver, validate_observation
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack.rollout import StackDriver, generate_traj
from moddec.common.stack.rule_based import RuleBasedAgent

SPACE = DecisionSpace()
SCENARIOS = ("overtake", "two_lane_following", "crossroad_merge@21", "roundabout_merge@25", "empty_town")


class RandomAgent:
    """Uniform over the *allowed* choices of each head; remembers what it proposed."""

    def __init__(self, salt: int = 0) -> None:
        self.salt = salt

    def reset(self, scene) -> None:
        self.rng = np.random.default_rng([scene.seed, self.salt])
        self.proposed: list[AgentOutput] = []

    def act(self, obs, masks, scene) -> AgentOutput:
        picks, logp = [], []
        for m in masks.heads():
            allowed = np.flatnonzero(m)
            picks.append(int(self.rng.choice(allowed)))
            logp.append(-math.log(len(allowed)))
        out = AgentOutput(tuple(picks), tuple(logp))
        self.proposed.append(out)
        return out


class MaskBreaker(RandomAgent):
    """Legal until ``at`` ticks have passed, then proposes a masked choice as soon as one exists."""

    def __init__(self, at: int) -> None:
        super().__init__(1)
        self.at = at

    def reset(self, scene) -> None:
        super().reset(scene)
        self.ticks = 0

    def act(self, obs, masks, scene) -> AgentOutput:
        self.ticks += 1
        out = super().act(obs, masks, scene)
        if self.ticks <= self.at:
            return out
        for h, m in enumerate(masks.heads()):
            banned = np.flatnonzero(~m)
            if len(banned):
                d = list(out.decision)
                d[h] = int(banned[0])
                self.broke_at = scene.time
                return AgentOutput(tuple(d))
        return out


class Scripted:
    def __init__(self, fn) -> None:
        self.fn = fn

    def reset(self, scene) -> None:
        pass

    def act(self, obs, masks, scene):
        return self.fn(masks)


@pytest.fixture(scope="module")
def scenes():
    made: dict[str, Scene] = {}

    def get(name: str, time_limit: float = 6.0) -> Scene:
        key = f"{name}/{time_limit}"
        if key not in made:
            made[key] = Scene(get_scenario(name).model_copy(update={"time_limit": time_limit}), visuals=False)
        return made[key]

    yield get
    for s in made.values():
        s.close()


def _check_masks_and_holds(r, agent: RandomAgent, hold: int) -> None:
    T = len(r)
    for t in range(T):  # every executed decision is allowed under the masks of its own tick
        check_decision(SPACE, r.decision[t], _masks(r, t))
    decided = np.flatnonzero(r.decided)
    assert len(decided) == len(agent.proposed)  # the agent was asked exactly at the decided ticks
    for t, out in zip(decided, agent.proposed):
        assert tuple(r.decision[t]) == out.decision
        assert np.array_equal(r.log_prob[t], np.float32(out.log_prob))  # copied from the agent
    for t in range(1, T):
        if t % hold == 0:
            assert r.decided[t]
        elif r.decided[t]:  # off schedule only because the held decision became masked
            with pytest.raises(ValueError, match="masked"):
                check_decision(SPACE, r.decision[t - 1], _masks(r, t))
        else:
            assert np.array_equal(r.decision[t], r.decision[t - 1]) and np.array_equal(r.log_prob[t], r.log_prob[t - 1])
    assert r.decided[0]


def _masks(r, t):
    return DecisionMasks(r.mask_lateral[t], r.mask_distance[t], r.mask_speed[t])


@pytest.mark.slow
@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(SCENARIOS), seed=st.integers(0, 10_000), hold=st.sampled_from([1, 2, 3, 5]))
def test_random_legal_agent_never_executes_a_masked_decision(scenes, name, seed, hold):
    agent = RandomAgent()
    r = generate_traj(scenes(name), agent, seed, hold=hold)
    assert len(r) >= 1
    _check_masks_and_holds(r, agent, hold)


def test_masks_change_while_driving_and_a_masked_hold_is_replaced(scenes):
    """Hold a left change for 50 ticks from the middle of three lanes: once in the fast lane the solid
    centre line masks 'left', and the held decision is replaced at once, off the 50-tick schedule."""
    agent = Scripted(lambda m: AgentOutput((0 if m.lateral[0] else KEEP, 1, 3)))
    r = generate_traj(scenes("overtake", 8.0), agent, 0, hold=50)
    left = r.mask_lateral[:, 0]
    assert left[0] and not left.all()
    t = int(np.argmin(left))  # first tick where 'left' is masked
    assert t % 50 != 0 and r.decided[t] and r.decision[t - 1, 0] == 0 and r.decision[t, 0] == KEEP
    assert r.decided.sum() == len(range(0, len(r), 50)) + 1


@pytest.mark.parametrize("name,at", [("crossroad_merge@21", 0), ("two_lane_following", 25)])
def test_a_masked_proposal_is_refused_before_the_car_moves(scenes, name, at):
    scene = scenes(name)
    agent = MaskBreaker(at)
    with pytest.raises(ValueError, match="is masked"):
        generate_traj(scene, agent, 3)
    assert scene.time == pytest.approx(agent.broke_at)  # no step was taken with it


@pytest.mark.parametrize("decision,message", [
    ((1, 4, 0), "distance index 4 out of range"),
    ((-1, 0, 0), "lateral index -1 out of range"),
    ((1, 0, 6), "speed index 6 out of range"),
    ((1, 0), "three integers"),
    ((1, float("nan"), 0), "three integers"),
    ("keep", "three integers"),
])
def test_bad_decisions_from_an_agent_are_clear_errors(scenes, decision, message):
    with pytest.raises(ValueError, match=message):
        generate_traj(scenes("overtake"), Scripted(lambda m: AgentOutput(decision)), 0)


def test_bad_log_prob_and_bad_hold_are_refused(scenes):
    with pytest.raises(ValueError, match="log_prob"):
        generate_traj(scenes("overtake"), Scripted(lambda m: AgentOutput((1, 1, 3), (0.0, 0.0))), 0)
    with pytest.raises(ValueError, match="hold"):
        generate_traj(scenes("overtake"), RandomAgent(), 0, hold=0)


class BadObserver(LocalMapObserver):
    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind

    def observe(self, scene):
        obs = super().observe(scene)
        if self.kind == "short":
            return obs[:-1]
        obs[LAYOUT.index("ego.yaw_rate")] = np.nan
        return obs


def test_bad_observations_stop_the_episode_with_a_clear_error(scenes):
    with pytest.raises(ValueError, match=rf"shape \({LAYOUT.size},\)"):
        generate_traj(scenes("overtake"), RandomAgent(), 0, observer=BadObserver("short"))
    with pytest.raises(ValueError, match="ego.yaw_rate"):
        generate_traj(scenes("overtake"), RandomAgent(), 0, observer=BadObserver("nan"))


def test_validate_observation_and_check_decision_directly(scenes):
    scene = scenes("overtake")
    scene.reset(0)
    obs = LocalMapObserver().observe(scene)
    assert validate_observation(obs) is obs
    with pytest.raises(ValueError, match="shape"):
        validate_observation(obs.reshape(1, -1))
    bad = obs.copy()
    bad[LAYOUT.index("route.goal_distance")] = np.inf
    with pytest.raises(ValueError, match="route.goal_distance"):
        validate_observation(bad)
    masks = compute_masks(SPACE, scene)
    with pytest.raises(ValueError, match="speed index 7 out of range"):
        check_decision(SPACE, (1, 0, 7), masks)


def test_a_fractional_decision_index_is_refused(scenes):
    scene = scenes("overtake")
    scene.reset(0)
    with pytest.raises(ValueError):
        check_decision(SPACE, (0.9, 1, 3), compute_masks(SPACE, scene))


def test_rollout_records(scenes):
    scene = scenes("crossroad_merge@25", 12.0)
    agent = RandomAgent()
    r = generate_traj(scene, agent, 5, hold=4)
    T = len(r)
    assert T == r.metrics.ticks
    shapes = {"obs": (T, LAYOUT.size), "decision": (T, 3), "log_prob": (T, 3), "decided": (T,),
              "mask_lateral": (T, 3), "mask_distance": (T, len(SPACE.goal_distances)),
              "mask_speed": (T, SPACE.sizes[2]), "control": (T, 2), "path": (T + 1, 2)}
    dtypes = {"obs": np.float32, "decision": np.int64, "log_prob": np.float32, "decided": np.bool_,
              "mask_lateral": np.bool_, "mask_distance": np.bool_, "mask_speed": np.bool_, "control": np.float32}
    for name, shape in shapes.items():
        assert getattr(r, name).shape == shape, name
    for name, dtype in dtypes.items():
        assert getattr(r, name).dtype == dtype, name
    assert np.all(np.abs(r.control) <= 1.0) and np.all(np.isfinite(r.obs))
    assert r.termination == r.metrics.reason == scene.done.value
    assert r.metrics.time_taken == pytest.approx(T * scene.sim.tick)
    assert r.metrics.scenario == "crossroad_merge@25" and r.metrics.seed == 5
    assert np.allclose(r.path[-1], (scene.state.x, scene.state.y))
    assert r.metrics.distance == pytest.approx(np.hypot(*np.diff(r.path, axis=0).T).sum())
    assert np.allclose(r.obs[0], LocalMapObserver().observe(_fresh(scene, 5)))
    assert np.array_equal(r.decided[::4], np.ones(len(r.decided[::4]), bool))
    assert r.planner_fallbacks == 0


def _fresh(scene, seed):
    scene.reset(seed)
    return scene


@pytest.mark.slow
def test_same_seed_same_rollout(scenes):
    scene = scenes("crossroad_merge@25", 12.0)
    driver, agent = ModularDriver(), RuleBasedAgent()
    a = generate_traj(scene, agent, 2, driver=driver)
    generate_traj(scene, agent, 7, driver=driver)  # a different episode in between
    b = generate_traj(scene, agent, 2, driver=driver)
    other = Scene(scene.config, visuals=False)
    try:
        c = generate_traj(other, RuleBasedAgent(), 2)  # a fresh scene, driver and agent
    finally:
        other.close()
    d = generate_traj(scene, RandomAgent(), 2, driver=driver)
    fields = ("obs", "decision", "log_prob", "decided", "mask_lateral", "mask_distance", "mask_speed", "control", "path")
    for r in (b, c):
        for f in fields:
            assert np.array_equal(getattr(a, f), getattr(r, f)), f
        assert r.metrics == a.metrics
    assert not np.array_equal(a.control, d.control)


class _Events(EpisodeObserver):
    """Every hook call, in order."""

    def __init__(self) -> None:
        self.log: list[tuple] = []

    def on_reset(self, scene, seed) -> None:
        self.log.append(("reset", seed, scene.time))

    def on_control(self, scene, index, obs, control) -> None:
        self.log.append(("control", index, scene.time, obs, control))

    def on_tick(self, scene, tick) -> None:
        self.log.append(("tick", tick.index, scene.time, tick))

    def on_end(self, scene, metrics) -> None:
        self.log.append(("end", metrics))


def test_the_episode_loop_calls_its_hooks_in_order_and_hands_on_the_observation(scenes):
    scene = scenes("crossroad_merge@25", 3.0)
    events, stack = _Events(), StackDriver(RuleBasedAgent())
    loop = EpisodeLoop(scene, stack, [events], observation=LocalMapObserver())
    metrics = loop.run(4)
    log = events.log
    assert log[0] == ("reset", 4, 0.0) and log[-1] == ("end", metrics) and metrics == loop.metrics
    ticks = log[1:-1]
    assert len(ticks) == 2 * metrics.ticks == 2 * loop.index
    for i in range(metrics.ticks):
        control, tick = ticks[2 * i], ticks[2 * i + 1]
        assert control[:2] == ("control", i) and tick[:2] == ("tick", i)
        assert control[2] < tick[2]  # on_control before the step, on_tick after it
        t = tick[3]
        assert t.control == control[4] and control[3] is t.obs
        if i:
            assert np.array_equal(t.obs, ticks[2 * i - 1][3].next_obs)  # one observation per tick, handed on
        assert (t.report.termination is not None) == (i == metrics.ticks - 1)
    assert stack.last.control == ticks[-1][3].control
    again = generate_traj(scene, RuleBasedAgent(), 4)  # GENERATE-TRAJ is the same loop
    assert again.metrics == metrics
    assert np.array_equal(again.control, np.array([e[3].control for e in ticks[1::2]], dtype=np.float32))


def test_a_committed_decision_holds_until_its_goal_is_driven(scenes):
    scene = scenes("empty_town", 20.0)   # no traffic: nothing voids the decision but its goal and junctions
    s_at = []
    agent = Scripted(lambda masks: AgentOutput((KEEP, 0, 3)))   # 10 m at 30 km/h

    def on_tick(sc):
        s_at.append((sc.route_pos.s, sc.route.lanes[sc.route_pos.index].junction is not None))

    r = generate_traj(scene, agent, 0, commit=10_000, on_tick=on_tick)
    s, junction = np.array(s_at)[:, 0], np.array(s_at)[:, 1].astype(bool)
    ticks = np.flatnonzero(r.decided)
    assert ticks[0] == 0 and len(ticks) > 3
    for a, b in zip(ticks[:-1], ticks[1:]):
        driven = s[b] - s[a]   # (s before tick t is s_at[t])
        voided = junction[b] != junction[a] or not _masks(r, b).speed[3]   # (or 30 km/h masked: a lower limit)
        assert driven >= 10.0 or voided, (a, b, driven)
        assert driven < 10.0 + 1.0 or voided   # and no longer than the first tick past its goal
    uncommitted = generate_traj(scene, agent, 0, hold=1)
    assert uncommitted.decided.all()


def test_commitment_ends_at_the_hold_limit_and_on_a_new_car_ahead():
    from moddec.common.stack.modular import Target
    from moddec.common.stack.rollout import Situation, commitment_over
    goal = Target(0.0, 20.0, 5.0)
    taken = Situation(100.0, 3, False)
    assert not commitment_over(taken, Situation(119.0, 3, False), goal)
    assert commitment_over(taken, Situation(120.0, 3, False), goal)      # its goal driven
    assert commitment_over(taken, Situation(101.0, 4, False), goal)      # another car ahead
    assert commitment_over(taken, Situation(101.0, None, False), goal)   # the car ahead gone
    assert commitment_over(Situation(100.0, None, False), Situation(101.0, 2, False), goal)  # a car ahead now
    assert commitment_over(taken, Situation(101.0, 3, True), goal)       # into a junction


def test_a_commitment_lasts_commit_ticks_at_most(scenes):
    scene = scenes("crossroad_merge@25", 8.0)
    r = generate_traj(scene, Scripted(lambda masks: AgentOutput((KEEP, 3, 0))), 0, commit=7)  # stop in 40 m
    gaps = np.diff(np.flatnonzero(r.decided))
    assert len(gaps) and gaps.max() <= 7 and (gaps == 7).any()


def test_a_schedule_is_a_hold_or_a_commitment_and_bad_ones_are_refused():
    from moddec.common.stack.rollout import check_schedule
    check_schedule(1, 0), check_schedule(4, 0), check_schedule(1, 20)
    for hold, commit, message in [(0, 0, "hold must be >= 1"), (1, -1, "commit must be >= 0"),
                                  (4, 20, "two schedules")]:
        with pytest.raises(ValueError, match=message):
            StackDriver(RuleBasedAgent(), hold=hold, commit=commit)


def _fixed_policy(p_stop: float, go: int, p_keep: float | None = None):
    """A real ActingPolicy whose network answers the same for every observation (zero weights):
    the stop ``p_stop`` and ``go`` the rest; lateral "keep" ``p_keep`` and "left" the rest (None:
    "left" only); the goal distance its first class; before the masks."""
    from moddec.common.algorithms import ALGORITHMS
    from moddec.common.models.acting import ActingPolicy
    from moddec.common.models.mlp import NetConfig
    from moddec.common.models.normalizer import RunningNorm
    lbm, net, sizes = ALGORITHMS["lbm"], NetConfig(), DecisionSpace().sizes
    params = {k: np.zeros(shape, dtype=np.float32) for k, shape in lbm.param_shapes(LAYOUT.size, sizes, net).items()}
    logits = np.full(sum(sizes), -30.0)
    logits[0] = logits[sizes[0]] = 0.0
    if p_keep is not None:
        logits[0], logits[1] = math.log(1.0 - p_keep), math.log(p_keep)
    speed = np.full(sizes[2], -30.0)
    speed[0], speed[go] = math.log(p_stop), math.log(1.0 - p_stop)
    logits[sizes[0] + sizes[1]:] = speed
    params[f"net.{2 * len(net.hidden)}.bias"] = logits.astype(np.float32)   # the output layer's
    return ActingPolicy(lbm, params, sizes, net, RunningNorm(LAYOUT.size))


def test_greedy_goes_at_the_median_of_the_sampling_policys_wait():
    """Stop at 0.6 at every decision: the most likely decision is to wait forever, sampling has
    gone with probability 1 - 0.6**n after n decisions, so the greedy policy goes at the second
    decision (0.36 < 1/2), with the most likely allowed go class, and a new wait starts afresh."""
    from moddec.common.collector import PolicyAgent
    from moddec.common.models.acting import greedy_wait
    space = DecisionSpace()
    stop = space.stop_index
    assert stop == 0 and DecisionSpace(target_speeds=(10.0, 20.0)).stop_index is None
    masks = DecisionMasks(np.array([False, True, False]), np.ones(4, bool), np.ones(space.sizes[2], bool))
    agent = PolicyAgent(_fixed_policy(0.6, go=2), deterministic=True, waits=((2, stop),))
    agent.reset(None)
    speeds = [agent.act(np.zeros(LAYOUT.size), masks, None).decision[2] for _ in range(5)]
    assert speeds == [0, 2, 0, 2, 0]
    out = agent.act(np.zeros(LAYOUT.size), masks, None)
    assert out.decision[2] == 2 and out.log_prob[2] == pytest.approx(math.log(0.4))
    # where the masks allow no go class the wait does not advance; a decision to go ends it
    only_stop = masks.speed.copy()
    only_stop[1:] = False
    logp = np.log(np.array([0.6, 0.4, 1e-12, 1e-12, 1e-12, 1e-12]))
    assert greedy_wait(logp, only_stop, stop, 0.7) == (None, 0.7)
    assert greedy_wait(logp, masks.speed, stop, 1.0) == (None, pytest.approx(0.6))
    assert greedy_wait(logp, masks.speed, stop, 0.6) == (1, 1.0)
    # sampling and the literal most likely decision are unchanged
    assert PolicyAgent(_fixed_policy(0.6, go=2), deterministic=True).act(np.zeros(LAYOUT.size), masks, None).decision[2] == 0
    assert [PolicyAgent(_fixed_policy(0.4, go=3), deterministic=True, waits=((2, stop),)).act(np.zeros(LAYOUT.size), masks, None).decision[2]
            for _ in range(2)] == [3, 3]


def test_greedy_changes_lanes_at_the_median_of_the_sampling_policys_wait():
    """Keep at 0.6 at every decision where a change is allowed: the greedy policy pulls out at the
    second decision, as at a stop; where no change is allowed it keeps and the wait stands still;
    the stop and the lane wait apart (DecisionSpace.waits)."""
    from moddec.common.collector import PolicyAgent
    space = DecisionSpace()
    assert space.waits == ((0, 1), (2, space.stop_index))
    left_allowed = DecisionMasks(np.ones(3, bool), np.ones(4, bool), np.ones(space.sizes[2], bool))
    keep_only = DecisionMasks(np.array([False, True, False]), np.ones(4, bool), np.ones(space.sizes[2], bool))
    agent = PolicyAgent(_fixed_policy(0.01, go=2, p_keep=0.6), deterministic=True, waits=space.waits)
    agent.reset(None)
    act = lambda masks: agent.act(np.zeros(LAYOUT.size), masks, None).decision  # noqa: E731
    lateral = [act(m)[0] for m in (left_allowed, keep_only, keep_only, left_allowed, left_allowed)]
    assert lateral == [1, 1, 1, 0, 1]
    assert act(left_allowed)[2] == 2                 # the speed head goes as it would (stop at 0.01)


class _ReadsObservation(RuleBasedAgent):
    """The rule-based decisions, but an agent that reads the observation: it keeps every one it is given."""

    reads_observation = True

    def reset(self, scene) -> None:
        super().reset(scene)
        self.seen: list[np.ndarray] = []

    def act(self, obs, masks, scene):
        self.seen.append(np.array(obs))
        return super().act(obs, masks, scene)


class _CountingObserver(LocalMapObserver):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def observe(self, scene):
        self.calls += 1
        return super().observe(scene)


@pytest.mark.parametrize("name", ["crossroad_turn_left@26", "overtake"])
def test_a_stack_without_a_record_observes_only_to_decide_and_drives_the_same_episode(scenes, name):
    """Evaluation keeps no record: the observation is made only when a decision is due (never for
    the rule-based module, which reads the scene), and the episode is the one GENERATE-TRAJ drives,
    to the bit, with the same observations at every decision."""
    from moddec.common.sim.episode import run_episode
    scene = scenes(name, 15.0)
    for agent, commit in ((RuleBasedAgent(), 0), (_ReadsObservation(), 20)):
        recorded = generate_traj(scene, agent, 3, commit=commit)
        seen_recorded = list(getattr(agent, "seen", []))
        observer = _CountingObserver()
        stack = StackDriver(agent, observer=observer, commit=commit, record=False)
        metrics, path = run_episode(scene, stack, 3)
        assert metrics == recorded.metrics and np.array_equal(path, recorded.path)
        decisions = int(recorded.decided.sum())
        if agent.reads_observation:
            assert observer.calls == decisions < len(recorded) // 5
            assert len(agent.seen) == len(seen_recorded) == decisions
            assert all(np.array_equal(a, b) for a, b in zip(agent.seen, seen_recorded))
        else:
            assert observer.calls == 0 and stack.last.obs is None
