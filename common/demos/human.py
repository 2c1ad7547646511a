"""A person drives: keyboard (arrow keys in the PyBullet window) or any gamepad or steering wheel
through SDL (pygame), with a configurable axis mapping and a Logitech G29 preset.

Input devices are read through small event sources so tests can inject key states and joystick
events without a display. Every episode is recorded like any other demonstration; an episode the
driver quits is kept as far as it went (salvaged from its ``.partial`` file).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pydantic import Field

from moddec.common.config import Frozen
from moddec.common.recording.mcap_file import salvage
from moddec.common.sim.bullet import p
from moddec.common.sim.scene import Scene

# PyBullet's keyboard codes and state flags (pybullet.B3G_*, KEY_IS_DOWN, KEY_WAS_TRIGGERED)
KEY_LEFT, KEY_RIGHT, KEY_UP, KEY_DOWN = 65295, 65296, 65297, 65298
KEY_IS_DOWN, KEY_WAS_TRIGGERED = 1, 2
KEY_QUIT, KEY_RESET = ord("q"), ord("r")


class QuitDriving(Exception):
    """The person asked to stop."""


@dataclass(frozen=True)
class DriverInput:
    steer: float      # [-1, 1], > 0 left
    throttle: float   # [0, 1]
    brake: float      # [0, 1]
    quit: bool = False

    def control(self) -> tuple[float, float]:
        clip = lambda v, lo, hi: min(max(v, lo), hi)  # noqa: E731
        return clip(self.steer, -1.0, 1.0), clip(self.throttle - self.brake, -1.0, 1.0)


class KeyboardInput:
    """Arrow keys as a person uses them: holding a key ramps the wheel or pedal, releasing returns
    it (the wheel to the centre, the pedals to rest). ``events`` returns PyBullet-style key states."""

    name = "keyboard"

    def __init__(self, events: Callable[[], dict[int, int]], tick: float = 0.05, steer_rate: float = 1.5,
                 centre_rate: float = 3.0, pedal_rate: float = 2.5) -> None:
        self.events, self.tick = events, tick
        self.steer_rate, self.centre_rate, self.pedal_rate = steer_rate, centre_rate, pedal_rate
        self.steer = self.throttle = self.brake = 0.0

    def poll(self) -> DriverInput:
        keys = self.events()
        down = lambda k: bool(keys.get(k, 0) & KEY_IS_DOWN)  # noqa: E731
        dt = self.tick
        if down(KEY_LEFT) != down(KEY_RIGHT):
            self.steer += (1 if down(KEY_LEFT) else -1) * self.steer_rate * dt
        else:
            self.steer -= max(-self.centre_rate * dt, min(self.centre_rate * dt, self.steer))
        self.steer = min(max(self.steer, -1.0), 1.0)
        self.throttle = min(1.0, self.throttle + self.pedal_rate * dt) if down(KEY_UP) else max(0.0, self.throttle - 2 * self.pedal_rate * dt)
        self.brake = min(1.0, self.brake + self.pedal_rate * dt) if down(KEY_DOWN) else max(0.0, self.brake - 2 * self.pedal_rate * dt)
        quit_ = bool(keys.get(KEY_QUIT, 0) & (KEY_IS_DOWN | KEY_WAS_TRIGGERED))
        return DriverInput(self.steer, self.throttle, self.brake, quit_)


class AxisMapping(Frozen):
    """Which joystick axis is what. A pedal axis is read from its ``released`` to its ``pressed``
    raw value (SDL reports -1..1; many wheels report 1 when released and -1 when pressed)."""

    name: str = "custom"
    steer_axis: int = Field(0, ge=0)
    steer_gain: float = Field(1.0, gt=0.0, description="steer command per unit of axis (a 900-degree wheel wants > 1)")
    steer_invert: bool = False
    steer_deadzone: float = Field(0.03, ge=0.0, lt=0.5)
    throttle_axis: int = Field(5, ge=0)
    throttle_released: float = -1.0
    throttle_pressed: float = 1.0
    brake_axis: int = Field(4, ge=0)
    brake_released: float = -1.0
    brake_pressed: float = 1.0
    quit_button: int = Field(7, ge=0)


MAPPINGS: dict[str, AxisMapping] = {
    # an SDL game controller: left stick steers, right trigger throttles, left trigger brakes
    "gamepad": AxisMapping(name="gamepad"),
    # Logitech G29 as SDL sees it: wheel on axis 0, throttle on 2 and brake on 3, pedals at +1 when
    # released; the wheel turns 900 degrees, so a little wheel goes a long way on a car's 70-degree rack
    "g29": AxisMapping(name="g29", steer_axis=0, steer_gain=2.5, throttle_axis=2,
                       throttle_released=1.0, throttle_pressed=-1.0, brake_axis=3, brake_released=1.0,
                       brake_pressed=-1.0, quit_button=9),
}


def get_mapping(name: str) -> AxisMapping:
    if name not in MAPPINGS:
        raise ValueError(f"unknown joystick mapping {name!r}; valid: {', '.join(MAPPINGS)}")
    return MAPPINGS[name]


def pygame_events():
    """The pending SDL events (initialises pygame's joystick system on first use)."""
    import pygame

    if not pygame.get_init():
        pygame.init()
        pygame.joystick.init()
        for i in range(pygame.joystick.get_count()):
            pygame.joystick.Joystick(i).init()
    return pygame.event.get()


class JoystickInput:
    """Gamepad or wheel through SDL. ``events`` returns pygame events; only axis and button
    events are used, so a test can feed synthetic ones."""

    name = "joystick"

    def __init__(self, mapping: AxisMapping, events: Callable[[], list] = pygame_events) -> None:
        import pygame

        self.mapping, self.events = mapping, events
        self._axis_motion, self._button_down = pygame.JOYAXISMOTION, pygame.JOYBUTTONDOWN
        self.axes: dict[int, float] = {mapping.throttle_axis: mapping.throttle_released,
                                       mapping.brake_axis: mapping.brake_released, mapping.steer_axis: 0.0}
        self._quit = False

    def _pedal(self, axis: int, released: float, pressed: float) -> float:
        raw = self.axes.get(axis, released)
        return min(max((raw - released) / (pressed - released), 0.0), 1.0)

    def poll(self) -> DriverInput:
        for ev in self.events():
            if ev.type == self._axis_motion:
                self.axes[ev.axis] = float(ev.value)
            elif ev.type == self._button_down and ev.button == self.mapping.quit_button:
                self._quit = True
        m = self.mapping
        raw = self.axes.get(m.steer_axis, 0.0)
        raw = 0.0 if abs(raw) < m.steer_deadzone else raw
        # SDL: stick/wheel right is positive; moddec: steer > 0 is left
        steer = (raw if m.steer_invert else -raw) * m.steer_gain
        return DriverInput(steer, self._pedal(m.throttle_axis, m.throttle_released, m.throttle_pressed),
                           self._pedal(m.brake_axis, m.brake_released, m.brake_pressed), self._quit)


class HumanDriver:
    """A person behind an input device, as a control-level demonstration driver."""

    kind = "human"
    decision = None

    def __init__(self, device) -> None:
        self.device = device

    def reset(self, scene: Scene, seed: int | None) -> None:
        pass

    def act(self, scene: Scene, obs=None) -> tuple[float, float]:
        inp = self.device.poll()
        if inp.quit:
            raise QuitDriving()
        return inp.control()

    def describe(self) -> dict[str, str]:
        mapping = getattr(self.device, "mapping", None)
        return {"input": self.device.name, **({"mapping": json.dumps(mapping.model_dump())} if mapping else {})}


def follow_camera(scene: Scene) -> None:
    """Keep the GUI camera behind the ego."""
    st = scene.state
    p.resetDebugVisualizerCamera(cameraDistance=12.0, cameraYaw=math.degrees(st.yaw) - 90.0, cameraPitch=-25.0,
                                 cameraTargetPosition=[st.x, st.y, 0.5], physicsClientId=scene.client)


def drive_session(scene: Scene, driver: HumanDriver, out_dir: Path, episodes: int, seed: int = 0,
                  realtime: bool = True, on_tick: Callable[[Scene], None] | None = None) -> list[dict]:
    """Drive ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...), recording each one; returns
    one summary per episode. Quitting ends the session and keeps the episode as far as it went."""
    # The recorder comes in only here, when episodes are recorded: it writes the stack's observation
    # layout and can drive the oracle, and a person's driving must not depend on the stack
    # (tests/test_experts.py imports this module and checks that no stack module came with it).
    from moddec.common.demos.collect import episode_name, record_episode

    tick = scene.sim.tick
    results = []
    last_tick: float | None = None

    def pace(sc: Scene) -> None:
        nonlocal last_tick
        if on_tick is not None:
            on_tick(sc)
        if realtime:
            if last_tick is not None:
                time.sleep(max(0.0, tick - (time.perf_counter() - last_tick)))
            last_tick = time.perf_counter()

    for k in range(episodes):
        path = Path(out_dir) / scene.config.label / episode_name(seed + k)
        try:
            metrics, kept = record_episode(scene, driver, seed + k, path, keep_only_success=False, on_tick=pace)
            results.append({"seed": seed + k, "file": str(kept), "reason": metrics.reason, "time": metrics.time_taken})
        except QuitDriving:
            partial = path.with_name(path.name + ".partial")
            if partial.exists():
                saved, n = salvage(partial, path)
                partial.unlink()
                results.append({"seed": seed + k, "file": str(saved), "reason": "quit", "messages": n})
            break
    return results
