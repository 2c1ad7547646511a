"""Rollout actors: run PyBullet scenes with the planner and controller and publish trajectories (to come)."""
