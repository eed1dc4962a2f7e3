"""Adapters of the batched RacingEnv to gymnasium and torchrl."""
