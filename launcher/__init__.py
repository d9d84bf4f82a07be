"""`hp-run`: the whole system on one machine (the planner as the Zenoh router, agent workers
as one training group or as independent learners), started and supervised by one command."""
