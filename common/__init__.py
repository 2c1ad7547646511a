"""Shared by actor and learner: simulation, road network, (later) planning, control, models, messages."""
