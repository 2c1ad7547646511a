"""The learner: discriminator and decision-policy updates, weight broadcast (to come)."""
