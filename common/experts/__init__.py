"""Demonstration drivers that act at control level only (steer, throttle_brake).

They never pass through moddec's decision space, planner or controller: demonstrations must be
independent of the stack that learns from them (tests/test_experts.py checks the imports).
"""
