"""Optimal control: time-optimal planner, trajectory-tracking MPC and contouring MPC (CasADi)."""
