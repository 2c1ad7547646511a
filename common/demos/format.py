"""One demonstration episode as one MCAP file: writing it tick by tick, reading it back as arrays.

Channels: ``/demo/step`` (msgpack, ``proto/demo_step.v1.schema.json``) holds what learning reads —
the observation the control was applied in, the control, ego pose, speed and time; ``/scene``,
``/map``, ``/ego/trail`` and ``/plot`` are JSON for Foxglove; ``/oracle/decision`` exists only in
oracle episodes and is read only when asked for. Metadata ``moddec.episode`` (written first) says
how to re-create the episode; ``moddec.outcome`` (written last) how it ended.
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import msgpack
import numpy as np

from moddec.common.recording import foxglove
from moddec.common.recording.mcap_file import ChannelSpec, McapFileWriter, RecordingError, read_all
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION

STEP = ChannelSpec("/demo/step", "msgpack", "moddec.DemoStep", "demo_step.v1.schema.json")
ORACLE = ChannelSpec("/oracle/decision", "msgpack", "moddec.OracleDecision", "oracle_decision.v1.schema.json")
FORMAT, FORMAT_VERSION, STEP_VERSION, ORACLE_VERSION = "moddec-demo", "1", 1, 1
EPISODE_META, OUTCOME_META = "moddec.episode", "moddec.outcome"
STEP_KEYS = {"v", "tick", "t", "obs", "u", "pose", "speed"}


@lru_cache(maxsize=1)
def moddec_version() -> str:
    """The package version, plus the git commit when running from a checkout (``0.1.0+g1a2b3c4``,
    ``.dirty`` with uncommitted changes), so an episode names the exact code that recorded it."""
    try:
        base = version("moddec")
    except PackageNotFoundError:
        base = "unknown"
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return base
    return f"{base}+g{commit}" + (".dirty" if dirty else "")


def encode_step(tick: int, t: float, obs: np.ndarray, u, pose, speed: float) -> bytes:
    return msgpack.packb({"v": STEP_VERSION, "tick": int(tick), "t": float(t),
                          "obs": np.ascontiguousarray(obs, dtype="<f4").tobytes(),
                          "u": [float(u[0]), float(u[1])], "pose": [float(v) for v in pose], "speed": float(speed)})


def decode_step(data: bytes, obs_size: int) -> dict:
    """A step message as a dict with ``obs`` as float32, or a ``ValueError`` naming what is wrong."""
    try:
        msg = msgpack.unpackb(data)
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        raise ValueError(f"malformed step message ({e})") from None
    if not isinstance(msg, dict) or set(msg) != STEP_KEYS:
        raise ValueError(f"step message fields {sorted(msg) if isinstance(msg, dict) else type(msg).__name__} != {sorted(STEP_KEYS)}")
    if msg["v"] != STEP_VERSION:
        raise ValueError(f"step message schema version {msg['v']!r}, this moddec reads {STEP_VERSION}")
    if not isinstance(msg["obs"], bytes) or len(msg["obs"]) != 4 * obs_size:
        raise ValueError(f"step observation has {len(msg['obs']) // 4 if isinstance(msg['obs'], bytes) else '?'} floats, expected {obs_size}")
    msg["obs"] = np.frombuffer(msg["obs"], dtype="<f4")
    if len(msg["u"]) != 2 or len(msg["pose"]) != 3:
        raise ValueError("step control must have 2 values and pose 3")
    if not (np.all(np.isfinite(msg["obs"])) and all(math.isfinite(v) for v in (*msg["u"], *msg["pose"], msg["speed"], msg["t"]))):
        raise ValueError(f"step {msg['tick']} contains NaN or infinity")
    return msg


class EpisodeRecorder:
    """Streams one episode into ``path`` (as ``path.partial`` until ``finish``)."""

    def __init__(self, path: Path, scene, meta: dict[str, str], oracle: bool = False, trail_every: int = 10) -> None:
        channels = [STEP, foxglove.SCENE, foxglove.MAP, foxglove.TRAIL, foxglove.PLOT] + ([ORACLE] if oracle else [])
        self.file = McapFileWriter(path, channels)
        self.scene = scene
        self.tick = scene.sim.tick
        self.trail_every = trail_every
        full = {"format": FORMAT, "format_version": FORMAT_VERSION, "moddec_version": moddec_version(),
                "layout_version": LAYOUT_VERSION, "obs_size": str(LAYOUT.size), "tick": repr(self.tick), **meta}
        self.file.metadata(EPISODE_META, full)
        self.file.write(foxglove.MAP.topic, 0, foxglove.map_update(scene.network))
        self._trail: list[tuple[float, float, float]] = []
        self._prev_speed: float | None = None

    def step(self, tick: int, obs: np.ndarray, u, decision: tuple | None = None) -> None:
        """Record tick ``tick``: the observation ``obs`` the control ``u`` is about to be applied in."""
        sc, st = self.scene, self.scene.state
        t = sc.time
        ns = int(round(t * 1e9))
        self.file.write(STEP.topic, ns, encode_step(tick, t, obs, u, (st.x, st.y, st.yaw), st.speed))
        act = sc.traffic.active
        zombies = np.column_stack([sc.traffic_xy[act], sc.traffic_yaw[act], sc.traffic.length[act], sc.traffic.width[act]])
        m = sc.ego.model
        self.file.write(foxglove.SCENE.topic, ns, foxglove.vehicles_update(t, (st.x, st.y, st.yaw, m.length, m.width), zombies))
        accel = 0.0 if self._prev_speed is None else (st.speed - self._prev_speed) / self.tick
        self._prev_speed = st.speed
        self.file.write(foxglove.PLOT.topic, ns, foxglove.plot_message(t, st.speed, accel, float(u[0]), float(u[1])))
        if tick % self.trail_every == 0:
            self._trail.append((st.x, st.y, st.yaw))
            self.file.write(foxglove.TRAIL.topic, ns, foxglove.trail_message(t, self._trail))
        if decision is not None:
            d, decided, masks = decision
            self.file.write(ORACLE.topic, ns, msgpack.packb({"v": ORACLE_VERSION, "tick": int(tick), "decision": [int(x) for x in d],
                                                             "decided": bool(decided), "masks": masks}))

    def finish(self, metrics, keep: bool = True) -> Path | None:
        """Write the outcome and close: kept under its final name, or deleted."""
        if keep:
            self.file.metadata(OUTCOME_META, {"reason": metrics.reason, "metrics": json.dumps(metrics.as_dict())})
        return self.file.finish(keep=keep)

    def abandon(self) -> None:
        self.file.abandon()


@dataclass
class Episode:
    path: Path
    meta: dict[str, str]
    outcome: dict | None      # None: the episode was cut short (a salvaged file)
    time: np.ndarray          # (T,)
    obs: np.ndarray           # (T, obs_size) float32
    control: np.ndarray       # (T, 2) float64, as recorded: steer, throttle_brake (a replay applies them exactly)
    pose: np.ndarray          # (T, 3) x, y, yaw
    speed: np.ndarray         # (T,)
    oracle: np.ndarray | None = field(default=None)  # (T, 3) planted decisions, oracle episodes when asked
    oracle_masks: list[np.ndarray] | None = field(default=None)  # per head (T, size) bool

    def __len__(self) -> int:
        return len(self.control)

    @property
    def label(self) -> str:
        return self.meta.get("label", "")


def check_layout(meta: dict[str, str], where: str, expected: str = LAYOUT_VERSION) -> None:
    got = meta.get("layout_version")
    if got != expected:
        raise RecordingError(f"{where}: recorded with observation layout version {got!r}, but this moddec uses "
                             f"version {expected!r}; re-collect the demonstrations (`moddec demos collect`)")


def read_episode(path: Path, oracle: bool = False, expected_layout: str = LAYOUT_VERSION) -> Episode:
    """The episode's arrays; a foreign, truncated or other-layout file is refused with the reason."""
    topics = {STEP.topic} | ({ORACLE.topic} if oracle else set())
    contents = read_all(path, topics)
    meta = contents.metadata.get(EPISODE_META)
    if meta is None or meta.get("format") != FORMAT:
        raise RecordingError(f"{path}: not a moddec demonstration (no '{EPISODE_META}' metadata of format {FORMAT})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise RecordingError(f"{path}: demonstration format version {meta.get('format_version')!r}, this moddec reads {FORMAT_VERSION!r}")
    check_layout(meta, str(path), expected_layout)
    size = int(meta["obs_size"])
    steps, decisions = [], []
    for schema, channel, message in contents.messages:
        if channel.topic == STEP.topic:
            try:
                steps.append(decode_step(message.data, size))
            except ValueError as e:
                raise RecordingError(f"{path}: {e}") from None
        elif channel.topic == ORACLE.topic:
            decisions.append(msgpack.unpackb(message.data))
    ticks = [s["tick"] for s in steps]
    if ticks != list(range(len(steps))):
        raise RecordingError(f"{path}: step ticks are not 0..{len(steps) - 1} in order (missing or repeated steps)")
    outcome = contents.metadata.get(OUTCOME_META)
    if outcome is not None:
        outcome = {"reason": outcome["reason"], "metrics": json.loads(outcome["metrics"])}
    n = len(steps)
    ep = Episode(Path(path), meta, outcome,
                 np.array([s["t"] for s in steps], dtype=np.float64),
                 np.stack([s["obs"] for s in steps]) if n else np.zeros((0, size), np.float32),
                 np.array([s["u"] for s in steps], dtype=np.float64).reshape(n, 2),
                 np.array([s["pose"] for s in steps], dtype=np.float64).reshape(n, 3),
                 np.array([s["speed"] for s in steps], dtype=np.float64))
    if oracle:
        if meta.get("driver") != "oracle":
            raise RecordingError(f"{path}: not an oracle episode (driver {meta.get('driver')!r}), it has no planted decisions")
        by_tick = {d["tick"]: d for d in decisions}
        if sorted(by_tick) != list(range(n)):
            raise RecordingError(f"{path}: oracle decisions do not cover every step")
        ep.oracle = np.array([by_tick[i]["decision"] for i in range(n)], dtype=np.int64).reshape(n, 3)
        ep.oracle_masks = [np.array([by_tick[i]["masks"][k] for i in range(n)], dtype=bool) for k in range(3)]
    return ep
