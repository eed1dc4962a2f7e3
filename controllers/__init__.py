"""Everything that turns observations into commands: rl/ (PPO), oc/ (planner, MPC, MPCC), baselines."""
