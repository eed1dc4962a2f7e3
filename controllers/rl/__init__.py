"""PPO for drone racing: config, policy, training loop, evaluation, checkpoints and export."""

from controllers.rl.config import TrainConfig
from controllers.rl.evaluate import evaluate, summarize

__all__ = ["TrainConfig", "evaluate", "summarize"]
