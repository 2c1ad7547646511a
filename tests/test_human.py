"""Human driving without a display: key states injected as PyBullet reports them, joystick events
posted into SDL's real event queue (dummy video driver), whole recorded sessions."""

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import pygame  # noqa: E402

from moddec.common.demos.format import read_episode  # noqa: E402
from moddec.common.demos.human import (KEY_DOWN, KEY_IS_DOWN, KEY_LEFT, KEY_QUIT, KEY_RIGHT, KEY_UP, MAPPINGS,  # noqa: E402
                                HumanDriver, JoystickInput, KeyboardInput, drive_session, get_mapping)
from moddec.common.scenarios import get_scenario  # noqa: E402
from moddec.common.sim.scene import Scene  # noqa: E402


class Keys:
    """A scripted keyboard: ``script[i]`` is the set of keys held at poll i."""

    def __init__(self, script):
        self.script, self.i = script, 0

    def __call__(self):
        held = self.script[min(self.i, len(self.script) - 1)]
        self.i += 1
        return {k: KEY_IS_DOWN for k in held}


def test_keyboard_ramps_steering_and_pedals_and_returns_them_on_release():
    kb = KeyboardInput(Keys([{KEY_LEFT, KEY_UP}] * 10 + [set()] * 10 + [{KEY_RIGHT, KEY_DOWN}] * 40))
    states = [kb.poll() for _ in range(60)]
    assert states[0].steer == pytest.approx(0.075) and states[9].steer == pytest.approx(0.75)
    assert states[9].throttle == pytest.approx(1.0) and states[9].brake == 0.0
    assert states[19].steer == pytest.approx(0.0) and states[19].throttle == 0.0  # released: back to rest
    assert states[59].steer == -1.0 and states[59].brake == 1.0
    assert states[59].control() == (-1.0, -1.0)
    assert not any(s.quit for s in states)
    assert KeyboardInput(Keys([{KEY_QUIT}])).poll().quit


def _post_axis(axis, value):
    pygame.event.post(pygame.event.Event(pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=axis, value=value))


def test_gamepad_events_through_sdl():
    pad = JoystickInput(get_mapping("gamepad"))  # reads the real SDL queue
    pad.poll()
    assert pad.poll().control() == (0.0, 0.0)  # triggers released at -1
    _post_axis(0, 0.5)    # stick right
    _post_axis(5, 0.0)    # right trigger half way
    inp = pad.poll()
    assert inp.steer == pytest.approx(-0.5)  # right is negative steer in moddec
    assert inp.throttle == pytest.approx(0.5) and inp.brake == 0.0
    _post_axis(4, 1.0)    # left trigger fully: brake
    _post_axis(5, -1.0)
    assert pad.poll().control()[1] == pytest.approx(-1.0)
    _post_axis(0, 0.01)   # inside the dead zone
    assert pad.poll().steer == 0.0
    pygame.event.post(pygame.event.Event(pygame.JOYBUTTONDOWN, joy=0, instance_id=0, button=7))
    assert pad.poll().quit


def test_g29_preset_reads_inverted_pedals_and_a_900_degree_wheel():
    g29 = MAPPINGS["g29"]
    events = []
    wheel = JoystickInput(g29, events=lambda: [events.pop(0)] if events else [])
    assert wheel.poll().control() == (0.0, 0.0)  # pedals at +1 = released
    events.append(pygame.event.Event(pygame.JOYAXISMOTION, axis=g29.throttle_axis, value=-1.0))
    events.append(pygame.event.Event(pygame.JOYAXISMOTION, axis=g29.steer_axis, value=-0.2))
    wheel.poll()
    inp = wheel.poll()
    assert inp.throttle == 1.0 and inp.steer == pytest.approx(0.5)  # wheel a little left: half lock left
    with pytest.raises(ValueError, match="unknown joystick mapping 'wheelie'"):
        get_mapping("wheelie")


def test_a_recorded_keyboard_session_and_a_quit_episode_kept_as_far_as_it_went(tmp_path):
    cfg = get_scenario("single_lane_following").model_copy(update={"time_limit": 3.0})
    scene = Scene(cfg, visuals=False)
    try:
        # episode 1 runs to its time limit (braking for half a second, then coasting);
        # episode 2 is quit after 20 ticks
        script = [{KEY_DOWN}] * 10 + [set()] * 70 + [{KEY_QUIT}]
        driver = HumanDriver(KeyboardInput(Keys(script), scene.sim.tick))
        results = drive_session(scene, driver, tmp_path, episodes=3, seed=5, realtime=False)
    finally:
        scene.close()
    assert [r["reason"] for r in results] == ["timeout", "quit"]
    first = read_episode(results[0]["file"])
    assert first.meta["driver"] == "human" and first.meta["input"] == "keyboard" and first.meta["seed"] == "5"
    assert first.outcome["reason"] == "timeout" and len(first) == 60
    assert np.all(first.control[1:10, 1] < -0.1) and np.all(first.control[20:, 1] == 0.0)
    quit_ep = read_episode(results[1]["file"])
    assert quit_ep.outcome is None and len(quit_ep) == 20 and quit_ep.meta["seed"] == "6"
    assert not list(tmp_path.rglob("*.partial"))
