"""Controllers: the layers wired for one kind of run, separate from loops and backends.

A stack is `step(k, t, y) → commands` for the one loop (`runtime.loop`): it reads what the
backend measures, runs the layers due at base tick k (rates from `loop.Rates`) and returns
the commands. Stacks never import a backend; `TruthEstimator` (debug) is handed one.

  planar.PlannerStack     the planner alone on the planar pair
  srb_pair.SrbPairStack   planner → pair MPC on the interconnected SRB plant
  single.SingleRobotStack one robot: estimator → MPC → whole-body QP, velocity commands
  team.TeamStack          robots on rods (the pair, or N): estimators → planner → MPC → WBCs
"""
