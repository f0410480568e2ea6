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
  samples there; summed over agents): a penalty for standing where pedestrians are predicted;
- ``collision_course``: weight x seconds x (1 - t / ``collision_course_horizon``) for the agent
  met soonest, at time t, closer than the two radii plus ``collision_course_margin`` if it and the
  robot kept their velocities (a time-to-collision cost): it rises as a collision nears and falls
  the moment the robot turns off the course, so stepping aside pays at once instead of only
  through the collision it avoids seconds later.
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
    collision_course: float = 0.0,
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
        "collision_course": cfg["collision_course"] * dt * collision_course,
    }


def expected_intrusions(robot_position: np.ndarray, next_positions: np.ndarray, radius: float) -> float:
    """Sum over agents of the share of their samples ((m, S, 2) next-step positions) within ``radius``."""
    if next_positions.size == 0:
        return 0.0
    d = np.linalg.norm(next_positions - robot_position, axis=-1)
    return float((d < radius).mean(axis=1).sum())


def collision_course(
    robot_position: np.ndarray,
    robot_velocity: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    clearances: np.ndarray,
    horizon: float,
) -> float:
    """1 - t / horizon for the soonest agent to come within its clearance at constant velocities.

    ``positions`` and ``velocities`` are (n, 2) in m and m/s, ``clearances`` (n,) the centre
    distance that counts as a collision course (radii plus a margin); 0 when no agent comes that
    close within ``horizon`` seconds, 1 for one already that close.
    """
    if len(positions) == 0:
        return 0.0
    rel = positions - robot_position
    vel = velocities - robot_velocity
    # first time |rel + vel t| = clearance: the smaller root of |vel|^2 t^2 + 2 rel.vel t + c = 0
    a = np.einsum("ij,ij->i", vel, vel)
    b = np.einsum("ij,ij->i", rel, vel)
    c = np.einsum("ij,ij->i", rel, rel) - clearances**2
    inside = c <= 0.0
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where((disc >= 0.0) & (a > 1e-12), (-b - np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
    t = np.where(inside, 0.0, np.where(t >= 0.0, t, np.inf))
    soonest = float(t.min())
    return max(0.0, 1.0 - soonest / horizon) if np.isfinite(soonest) else 0.0
