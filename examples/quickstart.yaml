# The `make demo` experiment: two short PPO smoke runs that differ in the body-rate penalty (far
# too short to race: they show the loop, the logs and the table), then the better of them, the
# policy the training benchmark kept (examples/policies, it races split_s) and the scripted
# baseline, flown from the same 20 noisy race starts.
# About 3-5 minutes on 2 CPU cores with the embedded Ray:
#   python -m platform.submit examples/quickstart.yaml
experiment: quickstart
track: split_s
drone: race_4s
jobs:
  - kind: train
    name: ppo
    total_steps: 1_000_000          # env steps per trial: far too few to race, enough to see the loop
    config:
      ppo: {num_envs: 2048, rollout_steps: 16, compile_env: false}   # no ~60-75 s compile for a short run
      eval: {every_iterations: 10, num_starts: 20}
      logging: {blocks: every_k, every_k: 16}
    resources: {cpus: 1}
    sweep:
      method: grid
      parameters:
        reward.bodyrate_coef: {values: [0.005, 0.01]}
      metric: {name: eval_mean_gates_passed, goal: maximize}
  - kind: evaluate
    name: table
    controllers:
      - {name: ppo-smoke-run, policy: {from_job: ppo, select: best}}   # 1 M steps: it does not race yet
      - {name: kept-policy, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}   # 30 minutes of training (105 M env steps), 1.066 x the optimal lap
      - {name: baseline, type: baseline}
    models: [nominal]
    initial_states: {count: 20, seed: 7, noise_m: 0.3}
    delay_s: 0.04
    laps: 1
    max_time_s: 45
    rollouts_per_task: 10
