"""Controllers: physics-guided substructuring, prediction models, the LCP and
Lemke, the local MPC, the state estimator, the baselines (CMPC, LS, PSO) and
the agent process (docs/design.md sections 4, 5, 7, 8)."""
