# Random search over PPO settings; the sweep seed makes the 8 draws the same at every submission.
experiment: ppo-random
jobs:
  - kind: train
    name: ppo-rs
    total_steps: 20_000_000
    sweep:
      method: random
      num_samples: 8
      seed: 42
      parameters:
        ppo.learning_rate: {distribution: log_uniform, low: 1.0e-4, high: 3.0e-3}
        ppo.epochs: {distribution: int_uniform, low: 1, high: 4}
        policy.init_log_std: {distribution: uniform, low: -2.5, high: -1.0}
        ppo.gamma: {values: [0.99, 0.995]}
      metric: {name: eval_success_rate, goal: maximize}
