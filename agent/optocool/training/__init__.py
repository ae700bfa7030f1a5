"""Training: the shared trainer parts (run folder, seeding, checkpoints, logging), the algorithms that
plug into them (REINFORCE, PPO; their table and the rollout buffers are :mod:`optocool.algorithms` and
:mod:`optocool.buffers`) and a trained run as a controller (:func:`optocool.training.checkpoint.learned_controller`)."""
