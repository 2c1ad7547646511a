"""Draws docs/figures/architecture.png: moddec's two loops.

Top: one 20 Hz tick of the modular stack (simulation -> observation -> decision -> plan -> control -> step).
Bottom: the distributed system (actors -> wire -> learner -> weights -> actors, with watchdog and recorder).

    .venv/bin/python docs/figures/architecture.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = Path(__file__).with_suffix(".png")

LEARNED = "#f6c667"   # the one learned part
PROGRAM = "#9ecae1"   # transparent programs
WORLD = "#c7e9c0"     # the simulator
WIRE = "#dadaeb"      # Zenoh
SERVICE = "#fdd0a2"   # processes of the distributed system


def box(ax, x, y, w, h, title, body, colour):
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.02,rounding_size=0.08",
                                fc=colour, ec="#333333", lw=1.2))
    ax.text(x, y + h / 2 - 0.15, title, ha="center", va="top", fontsize=11, weight="bold")
    ax.text(x, y - 0.1, body, ha="center", va="center", fontsize=7.8, linespacing=1.35)


def arrow(ax, a, b, label="", rad=0.0, offset=(0.0, 0.12), colour="#333333", style="-|>", lw=1.4):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle=style, mutation_scale=14, lw=lw, color=colour,
                                 connectionstyle=f"arc3,rad={rad}", shrinkA=2, shrinkB=2))
    if label:
        mx, my = (a[0] + b[0]) / 2 + offset[0], (a[1] + b[1]) / 2 + offset[1]
        ax.text(mx, my, label, ha="center", va="bottom", fontsize=8, style="italic", color="#222222")


fig, (top, bottom) = plt.subplots(2, 1, figsize=(13, 9.4), gridspec_kw={"height_ratios": [3.9, 5.2]})
for ax in (top, bottom):
    ax.set_xlim(0, 13)
    ax.set_aspect("equal")
    ax.axis("off")

# ---- one tick of the modular stack -------------------------------------------------------------------
top.set_ylim(0.0, 3.9)
top.set_title("One tick (0.05 s): the modular stack drives the simulation", fontsize=13, weight="bold", loc="left")
W, H, Y = 1.62, 1.6, 2.35
xs = [0.95 + 2.22 * i for i in range(6)]
stages = [
    ("simulation", "PyBullet scene\nego car (physics)\nzombie traffic\n(IDM)\noutcome checks", WORLD),
    ("observation", "270 floats, ego frame\nlanes 4x16x3\n6 vehicles x 11\nego 6, route 6", PROGRAM),
    ("decision", "the learned policy\nlateral {L, keep, R}\ngoal {10..40 m}\nspeed {0..40 km/h}\nmasks: legal + RSS", LEARNED),
    ("plan", "cubic Bezier to\nthe goal point on\nthe target lane\n+ OSQP speed QP", PROGRAM),
    ("control", "PID steering\n(cross-track,\nheading, curvature)\nPID throttle\nand brake", PROGRAM),
    ("step", "u = (steer,\nthrottle_brake)\nin [-1, 1]\n3 physics sub-steps", WORLD),
]
for x, (title, body, colour) in zip(xs, stages):
    box(top, x, Y, W, H, title, body, colour)
labels = ["state", "s", "d", "path,\nspeeds", "u"]
for i, lab in enumerate(labels):
    arrow(top, (xs[i] + W / 2, Y), (xs[i + 1] - W / 2, Y), lab, offset=(0, 0.06))
arrow(top, (xs[-1], Y - H / 2), (xs[0], Y - H / 2), "next tick", rad=-0.14, offset=(0, -0.95))
top.text(6.5, 3.5, "only the decision is learned; path, speed profile and controls are programs of the decision",
         ha="center", fontsize=9.5, color="#444444")
for i, (c, lab) in enumerate([(LEARNED, "learned"), (PROGRAM, "transparent program"), (WORLD, "simulator")]):
    top.add_patch(FancyBboxPatch((0.35 + 2.6 * i, 0.12), 0.32, 0.22, boxstyle="round,pad=0.01", fc=c, ec="#333333"))
    top.text(0.8 + 2.6 * i, 0.23, lab, va="center", fontsize=8.5)

# ---- the distributed system --------------------------------------------------------------------------
bottom.set_ylim(0, 5.2)
bottom.set_title("Training: actors, wire, learner over Eclipse Zenoh (one router)", fontsize=13, weight="bold",
                 loc="left")
# actors
for k, dy in enumerate((0.45, 0.0, -0.45)):
    box(bottom, 1.9 + 0.12 * k, 2.75 + dy, 2.7, 1.3, "" if k < 2 else "actors (N)", "" if k < 2 else
        "PyBullet scene + the stack\nwith the latest weights\n(GENERATE-TRAJ)", SERVICE)
# wire
box(bottom, 6.5, 2.75, 2.5, 2.5, "wire (router)", "Zenoh key expressions\nmoddec/<run>/...\n\ntraj/<actor>  (chunks)\n"
    "weights  (push + query)\nheartbeat/<actor>\nstatus, events, updates\nalive/* (liveliness)", WIRE)
# learner
box(bottom, 11.1, 2.75, 2.7, 2.0, "learner", "intake: validate, de-duplicate,\ndrop stale chunks\n512-step batches\n"
    "discriminator D(s, u) + PPO\ncheckpoint, then publish", SERVICE)
arrow(bottom, (3.4, 3.25), (5.25, 3.25), "trajectory chunks (s, d, log p, masks, u)", offset=(0.25, 0.32))
arrow(bottom, (7.75, 3.25), (9.75, 3.25), "chunks", offset=(0, 0.05))
arrow(bottom, (9.75, 2.2), (7.75, 2.2), "weights vN", offset=(0, 0.05))
arrow(bottom, (5.25, 2.2), (3.4, 2.2), "weights vN (actors stamp chunks with N)", offset=(0, -0.45))
# watchdog and recorder
box(bottom, 3.6, 0.72, 2.9, 1.1, "watchdog", "restarts dead and hung actors\n(liveliness + heartbeats)", SERVICE)
box(bottom, 9.4, 0.72, 2.9, 1.1, "recorder", "every message into rotating MCAP\n(Foxglove, moddec replay)", SERVICE)
arrow(bottom, (5.6, 1.5), (5.05, 1.1), "")
bottom.text(5.7, 1.12, "heartbeats,\nliveliness", fontsize=8, style="italic", ha="left")
arrow(bottom, (7.4, 1.5), (7.95, 1.1), "")
bottom.text(7.3, 1.12, "every\nstream", fontsize=8, style="italic", ha="right")
arrow(bottom, (2.5, 1.28), (2.0, 2.08), "", colour="#8c2d04")
bottom.text(2.1, 1.3, "start /\nrestart", fontsize=8, style="italic", ha="right", color="#8c2d04")
# demonstrations into the learner
box(bottom, 11.1, 4.6, 2.7, 0.85, "demonstrations", "\nMCAP dataset: drivers' controls", WORLD)
arrow(bottom, (11.1, 4.17), (11.1, 3.75), "")
bottom.text(11.25, 3.93, "expert (s, u)", fontsize=8, ha="left", va="center", style="italic")

fig.tight_layout()
fig.savefig(OUT, dpi=110)
print(f"wrote {OUT}")
