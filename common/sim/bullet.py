"""PyBullet client handling: every scene owns its own client, so several scenes live in one process."""

from __future__ import annotations

import os

import pybullet as p

from moddec.common.config import SimConfig


def connect(gui: bool = False) -> int:
    """Open a physics client. GUI needs a display; DIRECT runs anywhere (TinyRenderer still works)."""
    if gui and not os.environ.get("DISPLAY"):
        raise RuntimeError("the PyBullet GUI needs a display (DISPLAY is not set); run without --gui")
    client = p.connect(p.GUI if gui else p.DIRECT)
    if client < 0:
        raise RuntimeError("could not open a PyBullet client")
    if gui:
        p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=client)
    return client


def configure(client: int, sim: SimConfig) -> None:
    """Fixed time step, gravity and a solver tuned for one articulated car on a plane."""
    p.setGravity(0.0, 0.0, -sim.gravity, physicsClientId=client)
    p.setPhysicsEngineParameter(
        fixedTimeStep=sim.physics_dt,
        numSubSteps=0,
        numSolverIterations=10,
        deterministicOverlappingPairs=1,
        physicsClientId=client,
    )


def disconnect(client: int) -> None:
    try:
        p.disconnect(physicsClientId=client)
    except p.error:
        pass  # already gone (e.g. the GUI window was closed)
