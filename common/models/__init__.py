"""Networks and normalisers shared by actors and the learner (torch, CPU)."""
