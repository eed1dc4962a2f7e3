# The kept policy and the baseline pilot on both dynamics models from the same few starts, then on
# the realistic model alone with a drained pack. The realistic model (BEM rotors, voltage-limited
# motors, battery) fills the battery columns, so its laps appear in the voltage_drops view (the
# nominal model's have NULL voltage and do not); on a fresh pack the thrust command range clips
# before the throttle reaches 1, on a drained one full throttle is reached and throttle_saturation
# shows it. Two to three minutes on 2 cores (eager envs, 4 rollouts per task).
#   python -m platform.submit examples/evaluate_realistic.yaml --storage /tmp/realistic-runs
#   python -m platform.query --storage /tmp/realistic-runs "SELECT model, controller, count(*) AS laps,
#       avg(voltage_drop_v) AS drop_v, min(min_voltage_v) AS min_v FROM voltage_drops GROUP BY ALL"
experiment: realistic-eval
track: split_s
drone: race_4s
jobs:
  - kind: evaluate
    name: models
    controllers:
      - {name: rl, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}
      - {name: baseline, type: baseline}
    models: [nominal, realistic]
    initial_states: {count: 4, seed: 7, noise_m: 0.3}
    delay_s: 0.04
    laps: 1
    max_time_s: 45                  # the baseline pilot's lap takes about 30 s
    rollouts_per_task: 4
  - kind: evaluate
    name: drained
    controllers:
      - {name: rl, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}
    models: [realistic]
    initial_states: {count: 4, seed: 7, noise_m: 0.3}
    delay_s: 0.04
    laps: 1
    max_time_s: 25
    env:
      randomize: {battery_initial_soc: [0.1, 0.3]}   # realistic-only keys: a job of their own
    rollouts_per_task: 4
