"""Navigation agents: classical planners, SB3-trained policies, and their shared evaluator."""
