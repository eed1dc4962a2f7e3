"""PPO for drone racing: config, policy, training loop, evaluation, checkpoints and export.

Import the submodules (``controllers.rl.config``, ``.ppo``, ...): this package imports nothing, so
reading a training config does not pull in torchrl.
"""
