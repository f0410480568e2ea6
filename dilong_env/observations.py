"""Observation types, chosen by ``config["observation"]["type"]``; flat Dicts of Boxes for SB3.

``forecast`` (default) keys, all float32, metres and m/s. SB3 accepts only flat vectors (or
images) in a Dict space, so every key is 1-D; the logical shape below is recovered with
``obs[key].reshape(observation_shapes(config)[key])`` (C-order):

- ``robot`` (7,): goal offset (x, y), goal distance, velocity (x, y), cos and sin of the heading;
  with path guidance (`dilong_env.guidance`) the offset is the path's next waypoint and the
  distance is what is left of the path, so a waypoint nearer than that is not the goal;
- ``agents`` (N, 4 + C): per observed agent, offset (x, y) from the robot, velocity (x, y) and a
  one-hot of its class (C = 6: Pedestrian, Biker, Skater, Cart, Car, Bus);
- ``agents_mask`` (N,): 1 for a real agent, 0 for padding (padded rows are all zero);
- ``obstacles`` (R,): a range scan, metres from the robot's surface to the nearest static
  obstacle or wall along R directions evenly spaced from the frame's x axis, capped at
  ``ray_range`` (absent when ``n_rays`` is 0);
- ``forecast`` (N, S, H, 2): S forecast samples of H future positions of each observed agent,
  as offsets from the robot's current position;
- ``forecast_weights`` (N, S): sample weights (uniform when the predictor gives none).

The N nearest agents within ``max_distance`` are observed, nearest first. With ``frame:
"robot"`` every vector is rotated into the robot's heading frame (x forward, y to the right in
the y-down world); with ``"goal"`` into the frame whose x axis points at the observed goal (the
path's waypoint with path guidance), CrowdNav's robot-centric rotation: the goal offset is then
(d, 0) and the heading is relative to the goal direction, so "drive at the goal" is one constant
action whatever the scene's geometry; with ``"world"`` the axes are the scene's. Holonomic
actions are read in the same frame (`frame_angle` gives its angle). ``kinematics`` is the same
without the two forecast keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from predictors.data.scene import AGENT_CLASSES

POSITION_BOUND = 500.0  # m; every offset is clipped to this so observations stay in the space
SPEED_BOUND = 50.0  # m/s
N_CLASSES = len(AGENT_CLASSES)


@dataclass
class ObservationInputs:
    """What an observation type needs at one step (world frame, metres)."""

    robot_position: np.ndarray  # (2,)
    robot_velocity: np.ndarray  # (2,)
    robot_heading: float
    goal: np.ndarray  # (2,)
    agent_positions: np.ndarray  # (n, 2), n <= N, nearest first
    agent_velocities: np.ndarray  # (n, 2)
    agent_classes: np.ndarray  # (n,) int index into AGENT_CLASSES
    forecasts: np.ndarray | None  # (n, S, H, 2) absolute positions
    forecast_weights: np.ndarray | None  # (n, S)
    ranges: np.ndarray | None = None  # (R,) range scan, m
    goal_distance: float | None = None  # m left to the goal (path guidance); None = |goal - robot|
    frame_angle: float = 0.0  # rad, world angle of the observation frame's x axis (`frame_angle`)


def frame_angle(frame: str, heading: float, robot_position: np.ndarray, goal: np.ndarray) -> float:
    """World angle (rad) of the x axis of an observation ``frame``: 0 for "world", the heading for
    "robot", the direction from the robot to the observed goal for "goal" (0 when they coincide)."""
    if frame == "robot":
        return float(heading)
    if frame == "goal":
        dx, dy = float(goal[0] - robot_position[0]), float(goal[1] - robot_position[1])
        return float(np.arctan2(dy, dx)) if dx * dx + dy * dy > 1e-18 else 0.0
    return 0.0


class KinematicsObservation:
    """Robot state and the N nearest agents, without forecasts."""

    def __init__(self, cfg: dict):
        self.n_agents = int(cfg["n_agents"])
        self.frame = cfg["frame"]
        self.n_rays = int(cfg["n_rays"])
        self.ray_range = float(cfg["ray_range"])

    def _rotation(self, heading: float) -> np.ndarray:
        if self.frame == "world":
            return np.eye(2)
        c, s = np.cos(heading), np.sin(heading)
        return np.array([[c, s], [-s, c]])  # world -> robot frame (row vectors: v @ R.T)

    def space_dict(self) -> dict[str, spaces.Box]:
        n = self.n_agents
        robot_high = np.array(
            [POSITION_BOUND, POSITION_BOUND, POSITION_BOUND, SPEED_BOUND, SPEED_BOUND, 1, 1], np.float32
        )
        robot_low = -robot_high.copy()
        robot_low[2] = 0.0
        agent_high = np.concatenate([[POSITION_BOUND] * 2, [SPEED_BOUND] * 2, np.ones(N_CLASSES)]).astype(
            np.float32
        )
        agent_low = np.concatenate([-agent_high[:4], np.zeros(N_CLASSES)]).astype(np.float32)
        return {
            "robot": spaces.Box(robot_low, robot_high, dtype=np.float32),
            "agents": spaces.Box(np.tile(agent_low, (n, 1)), np.tile(agent_high, (n, 1)), dtype=np.float32),
            "agents_mask": spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32),
            **(
                {"obstacles": spaces.Box(0.0, self.ray_range, shape=(self.n_rays,), dtype=np.float32)}
                if self.n_rays
                else {}
            ),
        }

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Logical (unflattened) shape of each key."""
        return {k: b.shape for k, b in self.space_dict().items()}

    @property
    def space(self) -> spaces.Dict:
        flat = {}
        for key, box in self.space_dict().items():
            flat[key] = spaces.Box(box.low.reshape(-1), box.high.reshape(-1), dtype=np.float32)
        return spaces.Dict(flat)

    def build(self, x: ObservationInputs) -> dict[str, np.ndarray]:
        """The observation (flat arrays, see the module docstring)."""
        return {k: v.reshape(-1) for k, v in self._build(x).items()}

    def _to_frame(self, v: np.ndarray, angle: float) -> np.ndarray:
        """World vectors (..., 2) in the observation frame, whose x axis is at world ``angle``
        (a no-op for the world frame)."""
        if self.frame == "world":
            return v
        return v @ self._rotation(angle).T

    def _build(self, x: ObservationInputs) -> dict[str, np.ndarray]:
        # np.minimum/np.maximum rather than np.clip: a fraction of its call overhead at these sizes
        angle = x.frame_angle
        goal = self._to_frame(x.goal - x.robot_position, angle)
        vel = self._to_frame(x.robot_velocity, angle)
        heading = (x.robot_heading - angle + np.pi) % (2 * np.pi) - np.pi if self.frame == "goal" else 0.0
        if self.frame == "world":
            heading = x.robot_heading
        robot = np.empty(7, np.float32)
        robot[0:2] = goal
        robot[2] = (
            np.sqrt(goal[0] * goal[0] + goal[1] * goal[1]) if x.goal_distance is None else x.goal_distance
        )
        robot[3:5] = vel
        robot[5] = np.cos(heading)
        robot[6] = np.sin(heading)
        np.minimum(np.maximum(robot[:3], -POSITION_BOUND, out=robot[:3]), POSITION_BOUND, out=robot[:3])
        np.minimum(np.maximum(robot[3:5], -SPEED_BOUND, out=robot[3:5]), SPEED_BOUND, out=robot[3:5])
        n = len(x.agent_positions)
        agents = np.zeros((self.n_agents, 4 + N_CLASSES), np.float32)
        mask = np.zeros(self.n_agents, np.float32)
        if n:
            agents[:n, 0:2] = self._to_frame(x.agent_positions - x.robot_position, angle)
            agents[:n, 2:4] = self._to_frame(x.agent_velocities, angle)
            np.minimum(
                np.maximum(agents[:n, 0:2], -POSITION_BOUND, out=agents[:n, 0:2]),
                POSITION_BOUND,
                out=agents[:n, 0:2],
            )
            np.minimum(
                np.maximum(agents[:n, 2:4], -SPEED_BOUND, out=agents[:n, 2:4]),
                SPEED_BOUND,
                out=agents[:n, 2:4],
            )
            agents[np.arange(n), 4 + x.agent_classes] = 1.0
            mask[:n] = 1.0
        out = {"robot": robot, "agents": agents, "agents_mask": mask}
        if self.n_rays:
            ranges = np.zeros(self.n_rays, np.float32) if x.ranges is None else x.ranges
            out["obstacles"] = np.minimum(np.maximum(ranges, 0.0), self.ray_range).astype(np.float32)
        return out


class ForecastObservation(KinematicsObservation):
    """Kinematics plus S forecast samples of H steps for each observed agent."""

    def __init__(self, cfg: dict):
        super().__init__(cfg)
        self.samples = int(cfg["samples"])
        self.horizon = int(cfg["horizon_steps"])

    def space_dict(self) -> dict[str, spaces.Box]:
        out = super().space_dict()
        n, s, h = self.n_agents, self.samples, self.horizon
        out["forecast"] = spaces.Box(-POSITION_BOUND, POSITION_BOUND, shape=(n, s, h, 2), dtype=np.float32)
        out["forecast_weights"] = spaces.Box(0.0, 1.0, shape=(n, s), dtype=np.float32)
        return out

    def _build(self, x: ObservationInputs) -> dict[str, np.ndarray]:
        out = super()._build(x)
        fc = np.zeros((self.n_agents, self.samples, self.horizon, 2), np.float32)
        w = np.zeros((self.n_agents, self.samples), np.float32)
        n = len(x.agent_positions)
        if n and x.forecasts is not None:
            view = fc[:n]
            view[...] = self._to_frame(
                x.forecasts[:, : self.samples, : self.horizon] - x.robot_position, x.frame_angle
            )
            np.minimum(np.maximum(view, -POSITION_BOUND, out=view), POSITION_BOUND, out=view)
            if x.forecast_weights is not None:
                ws = x.forecast_weights[:, : self.samples]
                w[:n] = ws / np.maximum(ws.sum(axis=1, keepdims=True), 1e-12)
            else:
                w[:n] = 1.0 / self.samples
        out["forecast"] = fc
        out["forecast_weights"] = w
        return out


def observation_shapes(observation_cfg: dict) -> dict[str, tuple[int, ...]]:
    """Logical shapes of the observation keys for an ``observation`` config section."""
    return make_observation_type(observation_cfg).shapes()


def make_observation_type(cfg: dict) -> KinematicsObservation:
    if cfg["type"] == "forecast":
        return ForecastObservation(cfg)
    if cfg["type"] == "kinematics":
        return KinematicsObservation(cfg)
    raise ValueError(f"unknown observation type {cfg['type']!r}; expected 'forecast' or 'kinematics'")
