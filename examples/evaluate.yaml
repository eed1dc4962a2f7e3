# A Monte-Carlo evaluation: controllers x dynamics models x delays x 100 initial states.
# A policy can come from a checkpoint file (or {from_job: NAME} of a training job in the same spec).
experiment: mc-eval
track: split_s
drone: race_4s
jobs:
  - kind: evaluate
    name: mc-table
    controllers:
      - {name: rl, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}
      - {name: baseline, type: baseline}
    models: [nominal]
    initial_states: {count: 100, seed: 7, noise_m: 0.3}   # the same 100 starts for every controller
    delay_s: [0.02, 0.04]           # a list is an axis of the evaluation
    laps: 2
    max_time_s: 80
    env:                            # further RacingConfig overrides
      randomize: {thrust_scale: [0.95, 1.05]}
    rollouts_per_task: 50           # rollouts flown together by one Ray task
