"""The learner: GAIL's discriminator and policy updates (PPO or TRPO), behaviour cloning, checkpoints, the
single-process trainer, and the distributed learner service that takes chunks and broadcasts weights."""
