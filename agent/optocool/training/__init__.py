"""Training: the shared trainer parts (run folder, seeding, rollout buffers, checkpoints, logging)
and the algorithms that plug into them (REINFORCE, PPO)."""
