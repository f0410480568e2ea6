"""Reward: named components with weights from ``config["reward"]``; each goes into ``info["rewards"]``.

- ``progress``: weight x metres of progress toward the goal this step (negative when moving away);
- ``goal``: weight once, on reaching the goal;
- ``collision``: weight once, on the first contact with any agent or obstacle;
- ``discomfort``: weight x seconds spent with a pedestrian's surface closer than ``discomfort_distance``;
- ``proximity``: weight x seconds x (1 - gap / ``proximity_distance``) while the nearest
  pedestrian's surface is within ``proximity_distance`` (graded: nearer is always worse);
- ``time``: weight x seconds (a small negative weight asks for speed);
- ``forecast_intrusion``: weight x seconds x expected number of agents predicted within
  ``intrusion_radius`` of the robot at the forecast's next step (per agent, the share of its
  samples there; summed over agents): a penalty for standing where pedestrians are predicted.
"""

from __future__ import annotations

import numpy as np


def reward_components(
    cfg: dict,
    dt: float,
    progress_m: float,
    reached_goal: bool,
    first_collision: bool,
    nearest_surface_m: float,
    expected_intrusions: float,
) -> dict[str, float]:
    """The weighted components of one step's reward."""
    return {
        "progress": cfg["progress"] * progress_m,
        "goal": cfg["goal"] if reached_goal else 0.0,
        "collision": cfg["collision"] if first_collision else 0.0,
        "discomfort": cfg["discomfort"] * dt if nearest_surface_m < cfg["discomfort_distance"] else 0.0,
        "proximity": cfg["proximity"]
        * dt
        * max(0.0, 1.0 - max(nearest_surface_m, 0.0) / cfg["proximity_distance"]),
        "time": cfg["time"] * dt,
        "forecast_intrusion": cfg["forecast_intrusion"] * dt * expected_intrusions,
    }


def expected_intrusions(robot_position: np.ndarray, next_positions: np.ndarray, radius: float) -> float:
    """Sum over agents of the share of their samples ((m, S, 2) next-step positions) within ``radius``."""
    if next_positions.size == 0:
        return 0.0
    d = np.linalg.norm(next_positions - robot_position, axis=-1)
    return float((d < radius).mean(axis=1).sum())
