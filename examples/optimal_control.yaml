# One YAML plans, then evaluates: the time-optimal planner, the tracking MPC (TT), the contouring MPC
# (CC), the kept PPO policy (RL) and the scripted baseline, all from the same 10 seeded race starts.
#
# Before the job's tasks start, its plan-ahead step plans the reference of split_s with race_4s
# once (a Ray task; cached as <storage>/references/<key>.npz, and reused by every later run with
# the same inputs); tt and cc share it (same planner params). On the 2-core machine the plan takes
# about 1-2 minutes; each MPC step (one real-time iteration, the node function compiled with gcc
# and cached under ~/.cache/racing/casadi: jit) costs 2-5 ms of CPU per env, so a task of 5 two-lap
# races takes about half a minute: python -m platform.submit examples/optimal_control.yaml
#
# Then how close each lap came to the limit (reference_laps: first lap from hover, periodic lap):
#   python -m platform.query "SELECT controller, reference_lap, count(*) AS laps, min(limit_ratio) AS best,
#     median(limit_ratio) AS median FROM lap_time_to_limit GROUP BY ALL ORDER BY controller, reference_lap"
experiment: optimal-control
track: split_s
drone: race_4s
jobs:
  - kind: evaluate
    name: tt-cc-rl
    controllers:
      - {name: tt, type: mpc, params: {horizon_nodes: 20, node_dt_s: 0.05, jit: true, planner: {thrust_fraction: 0.9}}}
      - {name: cc, type: mpcc, params: {rho_progress_per_mps: 1.0, jit: true, planner: {thrust_fraction: 0.9}}}
      - {name: rl, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}
      - {name: baseline, type: baseline}
    models: [nominal]
    initial_states: {count: 10, seed: 7, noise_m: 0.3}   # the same 10 starts for every controller
    delay_s: 0.04
    laps: 2
    max_time_s: 70   # the baseline needs ~31 s a lap
    rollouts_per_task: 5
