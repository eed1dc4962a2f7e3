# The seeds table of issue 20 through the platform: PPO trained from scratch on split_s with five
# seeds, 30 minutes of wall clock each (the 30-minute recipe, BENCHMARKS.md "The 30-minute recipe of
# one epoch on every seed" with the discount of "Gamma 0.98 on every split_s seed": the defaults of
# controllers/rl/config.py, race_4s, nominal model, 40 ms delay, with domain randomisation of
# thrust -20..+10 %, drag 0.5-2.0x, the delay over 20-60 ms and a translational lift of
# 0-2.5e-3 s^2/m^2, a body-rate penalty of 0.001 instead of the
# study's 0.01, the passage refund, an entropy bonus of 0.005 on the action noise, one epoch of
# 32 minibatches an iteration and a discount of 0.98 instead of 0.99 (kept laps 1.0615-1.084 x on
# the five seeds in 24 minutes against 1.066-1.093 x in 30; the kept policy
# examples/policies/split_s_race_4s.pt is seed 0's of gamma 0.99: set ppo.gamma to 0.99 for that
# recipe); the learning rate decays over 150 M env steps and wall_budget_s stops a trial after
# 1,800 s, as `benchmarks.train_to_lap --max-steps 150000000 --budget-s 1800` does;
# evaluated during training on the nominal parameters), then each seed's best-evaluated policy flown
# from the same 200 noisy race starts on the nominal and the realistic model at 20, 40 and 60 ms of
# delay, and the time-optimal reference planned once (the tracking MPC from one start) so that every
# lap can be set against the limit. One trial at a time on 2 cores (cpus: 2 each): about 5 x 30
# minutes of training on the 2-core machine, then a few minutes of evaluation. A better evaluation
# that passes 95 % becomes a trial's best policy only if it also passes 95 % at 20 and at 60 ms
# (eval.kept_delays_s, = train_to_lap --kept-delays-s; without it two seeds kept policies that
# crashed at 20 ms). The seeds' time to 95 % is in the same results (the query at the end).
# The earlier 10-minute recipe (40 M steps, 2 epochs of 16 minibatches, no entropy bonus, the lift
# over [0, 0.0015]; BENCHMARKS.md "Translational lift in the randomisation": 95 % in 137-197 s,
# 1.16-1.20 x, robust on all five seeds): drop wall_budget_s, the ppo block and set total_steps to
# 40_000_000 and the lift range to [0.0, 0.0015].
#   python -m platform.submit examples/ppo_seeds.yaml
#   python -m platform.submit examples/ppo_seeds.yaml --set track=marv_like   # the same on marv_like
#
# Success of each seed's policy per model and delay (2-lap races; the delay is in the task's run id):
#   python -m platform.query "SELECT controller, model, regexp_extract(run_id, '-d([0-9]+)-', 1)::INT AS delay_ms,
#     avg(success::INT) AS success, count(*) AS rollouts FROM rollouts
#     WHERE experiment_id LIKE 'ppo-seeds-%' AND kind = 'evaluate' GROUP BY ALL ORDER BY ALL"
# Each lap against the planned limit (1.0 is the time-optimal lap; the issue's target 1.05):
#   python -m platform.query "SELECT controller, model, reference_lap, median(limit_ratio) AS median_ratio,
#     count(*) AS laps FROM lap_time_to_limit WHERE controller LIKE 'seed%' GROUP BY ALL ORDER BY ALL"
# Time to 95 % per seed (trial ppo-00K is seed K): each trial's evaluations during training, as Ray
# Tune wrote them (a JSON line per iteration under the storage root's tune/; DuckDB reads them):
#   .venv/bin/python -c "import duckdb; duckdb.sql(\"SELECT regexp_extract(filename, '(ppo-[0-9]+)/result', 1)
#     AS trial, min(elapsed_s) FILTER (WHERE eval_success_rate >= 0.95) AS time_to_95pct_s,
#     min(eval_mean_lap_time_s) FILTER (WHERE eval_success_rate >= 0.95) AS best_lap_s
#     FROM read_json_auto('runs/tune/ppo-seeds-*/*/result.json', filename = true) GROUP BY ALL ORDER BY ALL\").show()"
experiment: ppo-seeds
track: split_s
drone: race_4s
jobs:
  - kind: train
    name: ppo
    total_steps: 150_000_000        # the learning rate's decay spans these; wall_budget_s ends a trial first here
    seeds: [0, 1, 2, 3, 4]
    config:                         # = train_to_lap --set env.randomize.thrust_scale=[0.8, 1.1] ...
      wall_budget_s: 1800           # = train_to_lap --budget-s 1800: the issue's 30 minutes a seed
      env:
        reward: {bodyrate_coef: 0.001, passage_refund: true}
        randomize: {thrust_scale: [0.8, 1.1], drag_scale: [0.5, 2.0], delay_s: [0.02, 0.06],
                    translational_lift_s2pm2: [0.0, 0.0025]}
      ppo: {epochs: 1, minibatches: 32, entropy_coef: 0.005, entropy_of: gaussian, gamma: 0.98}
      eval: {kept_delays_s: [0.02, 0.06]}
    resources: {cpus: 2}
  - kind: evaluate
    name: seeds
    controllers:
      - {name: seed0, policy: {from_job: ppo, seed: 0}}
      - {name: seed1, policy: {from_job: ppo, seed: 1}}
      - {name: seed2, policy: {from_job: ppo, seed: 2}}
      - {name: seed3, policy: {from_job: ppo, seed: 3}}
      - {name: seed4, policy: {from_job: ppo, seed: 4}}
    models: [nominal, realistic]
    delay_s: [0.02, 0.04, 0.06]
    initial_states: {count: 200, seed: 99, noise_m: 0.3}
    laps: 2
    max_time_s: 30
    rollouts_per_task: 100
  - kind: evaluate
    name: limit                     # plans the time-optimal reference (reference_laps), flies it once
    controllers:
      - {name: tt, type: mpc, params: {horizon_nodes: 20, node_dt_s: 0.05, jit: true}}
    models: [nominal]
    initial_states: {count: 1, seed: 99, noise_m: 0.0}
    delay_s: 0.04
    laps: 2
    rollouts_per_task: 1
