"""The floor every other part stands on: road network, simulation, the modular stack (decision, planning,
control), demonstrations, recording, models and the wire. It imports nothing from ``moddec.actor``,
``moddec.learner`` or the command line (tests/test_layers.py)."""
