"""The paper's scenarios as typed data (its "Configurations of Scenarios" table).

Speeds in the configuration are km/h, as the paper writes them; the simulator converts to m/s.
A scenario with several ``speed_envs`` has one sub-environment per zombie target speed
(e.g. Roundabout Merge at 21, 25 or 35 km/h); ``Scenario.variant(speed)`` selects one. An
``unseen_speeds`` entry (Crossroad Merge at 15 km/h) is a speed to drive a trained policy at that
is no sub-environment: nothing is demonstrated or trained there.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from moddec.common.config import Frozen


class ZombieGroup(Frozen):
    """Cars sharing one path. Car k starts ``first_s - k * spacing`` along the path; its target speed
    is the sub-environment speed (or ``speed``) plus ``speed_offsets[k]`` plus N(0, speed_std)."""

    path: tuple[str, ...] = Field(min_length=1, description="waypoint lane ids; the path is the shortest lane chain through them")
    count: int = Field(1, ge=0, le=100)
    first_s: float = Field(0.0, ge=0.0, description="start of the first (leading) car along the path, m")
    spacing: float = Field(20.0, gt=0.0, description="distance between consecutive cars at spawn, m")
    start_speed: float = Field(10.0, ge=0.0, le=150.0, description="km/h")
    speed: float | None = Field(None, gt=0.0, le=150.0, description="target km/h; None: the sub-environment speed")
    speed_std: float = Field(1.0, ge=0.0, le=20.0, description="km/h, drawn per episode per car")
    speed_offsets: tuple[float, ...] = Field((), description="km/h added to car k's target")
    continuous: bool = Field(False, description="respawn at the path start whenever the entry is clear")
    spawn_gap: float = Field(25.0, gt=0.0, description="m of free entry needed to spawn (continuous)")
    spawn_jitter: float = Field(0.0, ge=0.0, description="m of uniform noise on each car's start")
    spawn_headway: float = Field(0.0, ge=0.0, description="s at the target speed added to spawn_gap (continuous)")
    spawn_headway_jitter: float = Field(0.0, ge=0.0, description="s of uniform noise on spawn_headway")


class ScenarioConfig(Frozen):
    name: str = Field(pattern=r"^[a-z0-9_]+$")
    title: str
    map: str
    ego_route: tuple[str, ...] = Field((), description="waypoint lane ids (shortest chain through them); empty: a random route")
    random_route_length: float = Field(1500.0, gt=50.0, description="m, for random routes")
    ego_start_s: float = Field(10.0, ge=0.0, description="ego start along its route, m")
    ego_start_speed: float = Field(25.2, ge=0.0, le=150.0, description="km/h")
    zombies: tuple[ZombieGroup, ...] = ()
    speed_envs: tuple[float, ...] = Field((), description="zombie target speeds (km/h), one sub-environment each")
    unseen_speeds: tuple[float, ...] = Field((), description="zombie target speeds (km/h) a policy may be driven at "
                                             "that are no sub-environment (no demonstrations, no training): the "
                                             "paper's unseen speeds")
    speed: float | None = Field(None, description="the selected sub-environment's speed, km/h")
    goal_length: float = Field(15.0, gt=0.0, description="the goal region: the last metres of the route")
    time_limit: float = Field(60.0, gt=0.0, description="s")
    stall_time: float = Field(20.0, gt=0.0, description="s below stall_speed before the episode ends")
    stall_speed: float = Field(0.5, ge=0.0, description="m/s")
    capacity: int = Field(16, ge=1, le=256, description="zombie pool size")
    expected_heading_change: float = Field(0.0, description="deg, documentation of the paper's table")

    @model_validator(mode="after")
    def _speed_is_a_sub_environment(self) -> "ScenarioConfig":
        if self.speed is not None and not self.speed_envs:
            raise ValueError(f"speed {self.speed} km/h needs speed sub-environments (speed_envs): without them "
                             "the zombies keep their own speeds")
        if self.unseen_speeds and not self.speed_envs:
            raise ValueError(f"unseen speeds {list(self.unseen_speeds)} need speed sub-environments (speed_envs) "
                             "to be unseen beside")
        if self.speed is not None and self.speed not in self.speed_envs + self.unseen_speeds:
            raise ValueError(f"speed {self.speed} is not one of the sub-environments {list(self.speed_envs)}"
                             + (f" or the unseen speeds {list(self.unseen_speeds)}" if self.unseen_speeds else ""))
        if set(self.unseen_speeds) & set(self.speed_envs):
            raise ValueError(f"unseen speeds {list(self.unseen_speeds)} must not be sub-environments {list(self.speed_envs)}")
        return self

    @property
    def variants(self) -> tuple[float | None, ...]:
        return self.speed_envs or (None,)

    def variant(self, speed: float | None) -> "ScenarioConfig":
        if speed is None:
            return self
        if not self.speed_envs:
            raise ValueError(f"{self.name} has no speed sub-environments: its zombies keep their own speeds; "
                             f"name it without @SPEED")
        if speed not in self.speed_envs + self.unseen_speeds:
            unseen = f", or unseen (evaluation only): {list(self.unseen_speeds)}" if self.unseen_speeds else ""
            raise ValueError(f"{self.name}: speed {speed} km/h is not a sub-environment; valid: "
                             f"{list(self.speed_envs)}{unseen}")
        return self.model_copy(update={"speed": speed})

    @property
    def label(self) -> str:
        return self.name if self.speed is None else f"{self.name}@{self.speed:g}"


_SINGLE = ("road:f0.0", "road:f0.2")
_TWO_LANE_LEFT = ("road:f0.0", "road:f0.2")
_TWO_LANE_RIGHT = ("road:f1.0", "road:f1.2")
_THREE = {k: (f"road:f{k}.0", f"road:f{k}.2") for k in range(3)}

SCENARIOS: dict[str, ScenarioConfig] = {s.name: s for s in (
    ScenarioConfig(
        name="empty_town", title="Empty Town", map="town_a", ego_start_s=5.0, ego_start_speed=25.2,
        random_route_length=1500.0, time_limit=300.0,
    ),
    ScenarioConfig(
        name="empty_town_b", title="Empty Town (second town)", map="town_b", ego_start_s=5.0,
        ego_start_speed=25.2, random_route_length=1500.0, time_limit=300.0,
    ),
    ScenarioConfig(
        name="single_lane_following", title="Single-Lane Car Following", map="following_single",
        ego_route=_SINGLE, ego_start_s=10.0, ego_start_speed=25.2, expected_heading_change=180.0,
        zombies=(ZombieGroup(path=_SINGLE, count=1, first_s=35.0, start_speed=10.0, speed=15.0),),
        goal_length=20.0, time_limit=150.0,
    ),
    ScenarioConfig(
        name="two_lane_following", title="Two-Lane Car Following", map="following_two_lane",
        ego_route=_TWO_LANE_RIGHT, ego_start_s=10.0, ego_start_speed=32.4,
        zombies=(ZombieGroup(path=_TWO_LANE_LEFT, count=1, first_s=35.0, start_speed=11.0, speed=18.0),
                 ZombieGroup(path=_TWO_LANE_RIGHT, count=1, first_s=35.0, start_speed=11.0, speed=18.0)),
        goal_length=20.0, time_limit=150.0,
    ),
    ScenarioConfig(
        name="crossroad_merge", title="Crossroad Merge", map="crossroad",
        ego_route=("arm270:b0", "arm0:f0"), ego_start_s=60.0,
        ego_start_speed=25.2, expected_heading_change=-90.0,
        zombies=(ZombieGroup(path=("arm180:b0", "arm0:f0"), count=3, first_s=95.0,
                             spacing=20.0, start_speed=10.0, speed_offsets=(0.0, -1.0, -1.0)),),
        speed_envs=(21.0, 25.0), speed=21.0, goal_length=20.0, time_limit=60.0,
        unseen_speeds=(15.0,),   # the paper: the model trained at 25 km/h "also performs well at 15km/h"
    ),
    ScenarioConfig(
        name="roundabout_merge", title="Roundabout Merge", map="roundabout",
        ego_route=("arm0:b0", "arm180:f0"),  # enters at 90 deg after the zombies, 180 deg round
        ego_start_s=70.0, ego_start_speed=25.2,
        zombies=(ZombieGroup(path=("arm270:b0", "arm180:f0"),  # 270 deg counter-clockwise
                             count=4, first_s=110.0, spacing=20.0, start_speed=10.0),),
        speed_envs=(21.0, 25.0, 35.0), speed=35.0, goal_length=20.0, time_limit=80.0,
    ),
    ScenarioConfig(
        name="crossroad_turn_left", title="Crossroad Turn Left", map="crossroad",
        ego_route=("arm270:b0", "arm180:f0"), ego_start_s=70.0,
        ego_start_speed=25.2, expected_heading_change=90.0,
        zombies=(ZombieGroup(path=("arm0:b0", "arm180:f0"), count=8, first_s=110.0,
                             spacing=60.0, start_speed=10.0, continuous=True,
                             spawn_gap=10.0, spawn_jitter=40.0, spawn_headway=5.0, spawn_headway_jitter=8.0),
                 ZombieGroup(path=("arm90:b0", "arm270:f0"), count=8, first_s=110.0,
                             spacing=60.0, start_speed=10.0, continuous=True,
                             spawn_gap=10.0, spawn_jitter=40.0, spawn_headway=5.0, spawn_headway_jitter=8.0)),
        speed_envs=(26.0, 42.0), speed=42.0, capacity=24, goal_length=20.0, time_limit=90.0, stall_time=40.0,
    ),
    ScenarioConfig(
        name="overtake", title="Overtake", map="three_lane",
        ego_route=_THREE[1], ego_start_s=10.0, ego_start_speed=33.48,
        zombies=(ZombieGroup(path=_THREE[1], count=1, first_s=40.0, start_speed=11.0, speed=25.0),
                 ZombieGroup(path=_THREE[0], count=1, first_s=70.0, start_speed=11.0, speed=40.0)),
        goal_length=30.0, time_limit=90.0,
    ),
)}


def get_scenario(name: str) -> ScenarioConfig:
    """A scenario by name, optionally ``name@speed`` for a sub-environment."""
    base, _, speed = name.partition("@")
    if base not in SCENARIOS:
        raise KeyError(f"unknown scenario {base!r}; valid: {', '.join(SCENARIOS)}")
    cfg = SCENARIOS[base]
    if speed:
        try:
            value = float(speed)
        except ValueError:
            raise ValueError(f"bad sub-environment speed {speed!r} in {name!r}") from None
        cfg = cfg.variant(value)
    return cfg


def all_variants() -> list[ScenarioConfig]:
    """Every scenario and speed sub-environment."""
    return [SCENARIOS[n].variant(v) for n in SCENARIOS for v in SCENARIOS[n].variants]


def expand_scenarios(names) -> list[ScenarioConfig]:
    """Each name's sub-environments: NAME@SPEED is one; a bare NAME is all its speeds."""
    out = []
    for name in names:
        sc = get_scenario(name)
        out += [sc] if "@" in name or not sc.speed_envs else [sc.variant(v) for v in sc.speed_envs]
    return out


def unseen_speed_problem(configs, doing: str) -> str | None:
    """What is wrong with demonstrating or training (``doing``) on these scenario configurations:
    an unseen speed is for evaluation only; None when nothing is."""
    for cfg in configs:
        if cfg.speed is not None and cfg.speed in cfg.unseen_speeds:
            subs = ", ".join(f"{cfg.name}@{v:g}" for v in cfg.speed_envs)
            return (f"{cfg.label} is an unseen speed, for evaluation only: nothing is {doing} there "
                    f"(its sub-environments: {subs})")
    return None
