"""PyBullet client handling: every scene owns its own client, so several scenes live in one process."""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile

from moddec.common.config import SimConfig

BANNER = b"pybullet build time:"


def _import_pybullet():
    """``import pybullet`` without its banner. The C extension prints "pybullet build time: ..."
    when it loads, to the process's file descriptors (past ``sys.stdout``), so every command's
    output would begin with it. The import runs with descriptors 1 and 2 pointed at a temporary
    file; C's buffers are flushed before they are put back, and whatever else the import wrote
    is passed on to stderr. Every module of moddec imports PyBullet through this one."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    libc.fflush(None)
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            import pybullet
        finally:
            libc.fflush(None)
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
        tmp.seek(0)
        rest = b"".join(line for line in tmp.read().splitlines(keepends=True) if not line.startswith(BANNER))
    if rest:
        os.write(2, rest)
    return pybullet


p = _import_pybullet()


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
