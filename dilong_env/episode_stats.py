"""Per-episode navigation measures: success, time, path, proximity shares, jerk, contacts.

Distances to pedestrians are centre to centre (as the proxemics thresholds are defined between
people): intimate space < 0.45 m, personal space < 1.2 m (Hall, 1966).
"""

from __future__ import annotations

import math

import numpy as np

INTIMATE_M = 0.45
PERSONAL_M = 1.2


class EpisodeStats:
    """Accumulates one episode's measures step by step."""

    def __init__(self, start: np.ndarray, goal: np.ndarray, dt: float):
        self.start = np.asarray(start, np.float64)
        self.goal = np.asarray(goal, np.float64)
        self.dt = dt
        self.time = 0.0
        self.path_length = 0.0
        self.min_distance = np.inf
        self.intimate_time = 0.0
        self.personal_time = 0.0
        self.velocities: list[np.ndarray] = [np.zeros(2)]
        self.contacts: list[dict] = []
        self._last = self.start.copy()

    def update(self, position: np.ndarray, velocity: np.ndarray, nearest_pedestrian: float) -> None:
        """Add one step; ``nearest_pedestrian`` = centre distance to the closest pedestrian (inf if none)."""
        self.time += self.dt
        self.path_length += math.hypot(*(position - self._last))
        self._last = np.asarray(position, np.float64).copy()
        self.velocities.append(np.asarray(velocity, np.float64).copy())
        self.min_distance = min(self.min_distance, nearest_pedestrian)
        if nearest_pedestrian < INTIMATE_M:
            self.intimate_time += self.dt
        if nearest_pedestrian < PERSONAL_M:
            self.personal_time += self.dt

    def add_contact(
        self, kind: str, other_id: int, impulse: float, relative_speed: float, time: float
    ) -> None:
        self.contacts.append(
            {
                "kind": kind,
                "other_id": int(other_id),
                "impulse": float(impulse),
                "relative_speed": float(relative_speed),
                "time": float(time),
            }
        )

    def jerk(self) -> float:
        """Mean norm of the third derivative of position (m/s^3), from velocities at the step rate."""
        v = np.asarray(self.velocities)
        if len(v) < 3:
            return 0.0
        jerk = np.diff(v, n=2, axis=0) / self.dt**2
        return float(np.linalg.norm(jerk, axis=1).mean())

    def summary(self, success: bool, collision: bool, timeout: bool) -> dict:
        straight = float(np.linalg.norm(self.goal - self.start))
        return {
            "success": bool(success),
            "collision": bool(collision),
            "timeout": bool(timeout),
            "time": self.time,
            "time_to_goal": self.time if success else None,
            "path_length": self.path_length,
            "path_length_ratio": self.path_length / straight if straight > 1e-9 else None,
            "min_distance": None if not np.isfinite(self.min_distance) else float(self.min_distance),
            "intimate_share": self.intimate_time / self.time if self.time else 0.0,
            "personal_share": self.personal_time / self.time if self.time else 0.0,
            "jerk": self.jerk(),
            "contacts": list(self.contacts),
            "max_impact_speed": max((c["relative_speed"] for c in self.contacts), default=0.0),
            "max_impulse": max((c["impulse"] for c in self.contacts), default=0.0),
        }
