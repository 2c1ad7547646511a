"""Rollout actors: each runs a PyBullet scene through the planner and controller with the latest weights and
publishes trajectory chunks; the watchdog starts them and restarts the dead and the hung."""
