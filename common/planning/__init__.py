"""The paper's local planner (Appendix A): a cubic Bezier path to a goal on the target lane, continued
along that lane, plus a piecewise-quartic speed profile from a small QP (OSQP)."""

from moddec.common.planning.path import BezierPathBuilder, LaneLine, Path, PathConfig, bezier_path
from moddec.common.planning.planner import Planner, PlannerConfig, Trajectory
from moddec.common.planning.speed_qp import SpeedProfile, SpeedQP, SpeedQPConfig, fit_targets, timing

__all__ = ["BezierPathBuilder", "LaneLine", "Path", "PathConfig", "bezier_path",
           "Planner", "PlannerConfig", "Trajectory",
           "SpeedProfile", "SpeedQP", "SpeedQPConfig", "fit_targets", "timing"]
