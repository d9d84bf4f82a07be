"""Pure-numpy pieces shared by the agent workers and the planner service (which never import each other)."""
