"""Messages that Foxglove Studio shows without plugins: JSON under Foxglove's schema names.

``SceneUpdate`` cubes for the vehicles and line strips for the lanes, ``PosesInFrame`` for the ego
trail, and a flat JSON object per tick for the Plot panel. Everything is in the map frame ``map``.
"""

from __future__ import annotations

import json
import math

import numpy as np

from moddec.common.recording.mcap_file import ChannelSpec

FRAME = "map"
SCENE = ChannelSpec("/scene", "json", "foxglove.SceneUpdate", "foxglove/SceneUpdate.schema.json")
MAP = ChannelSpec("/map", "json", "foxglove.SceneUpdate", "foxglove/SceneUpdate.schema.json")
TRAIL = ChannelSpec("/ego/trail", "json", "foxglove.PosesInFrame", "foxglove/PosesInFrame.schema.json")
PLOT = ChannelSpec("/plot", "json", "moddec.PlotSample", "plot_sample.v1.schema.json")
EGO_COLOUR = {"r": 0.2, "g": 0.45, "b": 0.9, "a": 1.0}
ZOMBIE_COLOUR = {"r": 0.85, "g": 0.25, "b": 0.2, "a": 1.0}
LANE_COLOUR = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
JUNCTION_COLOUR = {"r": 0.8, "g": 0.8, "b": 0.8, "a": 0.6}
_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def stamp(t: float) -> dict:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def pose(x: float, y: float, yaw: float, z: float = 0.0) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _entity(t: float, ident: str, cubes=(), lines=()) -> dict:
    return {"timestamp": stamp(t), "frame_id": FRAME, "id": ident, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": list(cubes), "spheres": [],
            "cylinders": [], "lines": list(lines), "triangles": [], "texts": [], "models": []}


def _cube(x, y, yaw, length, width, height, colour) -> dict:
    return {"pose": pose(x, y, yaw, height / 2), "size": {"x": float(length), "y": float(width), "z": float(height)},
            "color": colour}


def vehicles_update(t: float, ego: tuple, zombies: np.ndarray) -> bytes:
    """``ego`` = (x, y, yaw, length, width); ``zombies`` rows of (x, y, yaw, length, width)."""
    cubes = [_cube(*ego, 1.5, EGO_COLOUR)] + [_cube(*row, 1.5, ZOMBIE_COLOUR) for row in np.asarray(zombies).reshape(-1, 5)]
    return json.dumps({"deletions": [], "entities": [_entity(t, "vehicles", cubes=cubes)]}).encode()


def map_update(network, step: float = 2.0) -> bytes:
    """Every lane's centre line as a line strip (junction lanes paler), once per file."""
    lines = []
    for lane in network.lanes:
        pts = lane.geometry.position(lane.geometry.sample(step))
        lines.append({"type": 0, "pose": _IDENTITY, "thickness": 0.15, "scale_invariant": False,
                      "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in pts],
                      "color": JUNCTION_COLOUR if lane.junction else LANE_COLOUR, "colors": [], "indices": []})
    return json.dumps({"deletions": [], "entities": [_entity(0.0, "lanes", lines=lines)]}).encode()


def trail_message(t: float, poses_xyyaw: list[tuple[float, float, float]]) -> bytes:
    return json.dumps({"timestamp": stamp(t), "frame_id": FRAME,
                       "poses": [pose(x, y, yaw) for x, y, yaw in poses_xyyaw]}).encode()


def plot_message(t: float, speed: float, accel: float, steer: float, throttle_brake: float) -> bytes:
    return json.dumps({"t": round(t, 4), "speed": speed, "accel": accel, "steer": steer,
                       "throttle_brake": throttle_brake}).encode()
