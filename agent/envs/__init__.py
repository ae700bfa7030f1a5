"""Environments for RL libraries: Gymnasium (single and vector) over the batched FMU."""
