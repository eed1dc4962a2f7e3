# A training sweep: PPO over domain-randomisation ranges and reward coefficients.
#   python -m platform.submit examples/train_sweep.yaml --dry-run     # see the 12 trials first
experiment: dr-sweep
track: split_s
drone: race_4s
jobs:
  - kind: train
    name: ppo-dr
    total_steps: 30_000_000         # env steps per trial
    seeds: [0, 1]                   # a repeat axis: every parameter set runs once per seed
    config:                         # overrides of controllers/rl/config.py TrainConfig
      ppo: {learning_rate: 1.0e-3}
      env: {physics: {delay_s: 0.04}}
    checkpoint_every: 10            # iterations between checkpoints (resume continues from them)
    resources: {cpus: 2}            # per trial
    sweep:
      method: grid                  # grid | random
      parameters:                   # dotted keys: TrainConfig fields, or env fields without "env."
        reward.bodyrate_coef: {values: [0.005, 0.01, 0.02]}
        randomize.thrust_scale: {values: [[0.9, 1.1], [0.8, 1.2]]}
      metric: {name: eval_success_rate, goal: maximize}
      early_stop: {kind: asha, grace_iterations: 50, reduction_factor: 3}
      budget: {max_concurrent_trials: 4, time_s: 7200}
