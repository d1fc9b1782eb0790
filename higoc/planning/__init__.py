"""The high level: the CEM sub-goal planner and the agents the evaluation protocol runs."""
