"""The Hindsight Planner service: a seq2seq subgoal planner trained from episodes and queried over Zenoh."""
