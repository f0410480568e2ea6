"""Action types: how a normalised action in [-1, 1]^2 becomes the robot's velocity command.

Both apply the configured speed and acceleration limits, so the physics only ever sees
feasible commands. An action must be a real numeric array (integer or float) of the action
space's shape (2,) and finite: complex, string, boolean or object arrays, other shapes and NaN or
infinite values are refused with a ValueError, never cast (a complex action would lose its
imaginary part) or passed on to pymunk.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

#: Shape of every action (both action types' spaces are [-1, 1]^2).
ACTION_SHAPE = (2,)


def _checked(action: np.ndarray) -> np.ndarray:
    """``action`` as float64 clipped to [-1, 1]; a one-sentence ValueError for anything else."""
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError):  # ragged nesting and the like
        raise ValueError(
            f"action must be a real numeric array of shape {ACTION_SHAPE}, got {type(action).__name__} "
            f"{_short(action)}"
        ) from None
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"action must be a real numeric array (integers or floats) of shape {ACTION_SHAPE}, got "
            f"dtype {raw.dtype} {_short(action)}"
        )
    if raw.shape != ACTION_SHAPE:
        raise ValueError(f"action must have shape {ACTION_SHAPE}, got {raw.shape}")
    a = raw.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _ActionType:
    """Shared limits and the action space ([-1, 1]^2) of both action types."""

    def __init__(self, cfg: dict):
        self.max_speed = float(cfg["max_speed"])
        self.max_accel = float(cfg["max_acceleration"])

    @property
    def space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=ACTION_SHAPE, dtype=np.float32)


class HolonomicAction(_ActionType):
    """(vx, vy) in [-1, 1]^2, scaled by ``max_speed`` (norm capped).

    In the observation's frame: world axes with ``frame="world"``, the robot's heading frame
    (x forward) with ``frame="robot"``, x toward the observed goal with ``frame="goal"``, so a
    policy never needs a quantity it cannot observe.
    """

    def __init__(self, cfg: dict, frame: str = "world"):
        super().__init__(cfg)
        self.frame = frame

    def _angle(self, heading: float, frame_angle: float | None) -> float:
        """World angle of the action frame's x axis (see `dilong_env.observations.frame_angle`)."""
        if frame_angle is not None:
            return float(frame_angle)
        if self.frame == "goal":
            raise ValueError("a holonomic action in the goal frame needs the frame's angle (frame_angle)")
        return float(heading)

    def command(
        self,
        action: np.ndarray,
        velocity: np.ndarray,
        heading: float,
        dt: float,
        frame_angle: float | None = None,
    ) -> tuple[np.ndarray, float]:
        """(new world velocity, new heading): heading follows the motion direction.

        ``frame_angle`` is the world angle of the observation frame's x axis (None: the heading,
        which is what the robot frame needs; the goal frame must pass it).
        """
        target = _checked(action) * self.max_speed
        if self.frame != "world":
            angle = self._angle(heading, frame_angle)
            c, s = np.cos(angle), np.sin(angle)
            target = np.array([c * target[0] - s * target[1], s * target[0] + c * target[1]])
        speed = float(np.hypot(*target))
        if speed > self.max_speed:
            target *= self.max_speed / speed
        dv = target - velocity
        max_dv = self.max_accel * dt
        norm = float(np.hypot(*dv))
        if norm > max_dv:
            dv *= max_dv / norm
        v = velocity + dv
        new_heading = float(np.arctan2(v[1], v[0])) if np.hypot(*v) > 1e-3 else heading
        return v, new_heading

    def scripted(
        self, direction: np.ndarray, speed: float, heading: float, frame_angle: float | None = None
    ) -> np.ndarray:
        """The action that asks for ``speed`` m/s along the world ``direction``."""
        d = np.asarray(direction, dtype=np.float64)
        n = float(np.hypot(*d))
        if n < 1e-9:
            return np.zeros(2, np.float32)
        if self.frame != "world":
            angle = self._angle(heading, frame_angle)
            c, s = np.cos(angle), np.sin(angle)
            d = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        return (d / n * min(speed, self.max_speed) / self.max_speed).astype(np.float32)


class UnicycleAction(_ActionType):
    """(v, omega) in [-1, 1]^2: forward speed x ``max_speed``, turn rate x ``max_angular_speed``."""

    def __init__(self, cfg: dict):
        super().__init__(cfg)
        self.max_omega = float(cfg["max_angular_speed"])
        self.allow_reverse = bool(cfg["allow_reverse"])

    def command(
        self,
        action: np.ndarray,
        velocity: np.ndarray,
        heading: float,
        dt: float,
        frame_angle: float | None = None,
    ) -> tuple[np.ndarray, float]:
        """(new world velocity, new heading); ``frame_angle`` is unused: (v, omega) is relative to the
        heading in every observation frame."""
        a = _checked(action)
        current = float(np.dot(velocity, [np.cos(heading), np.sin(heading)]))
        low = -self.max_speed if self.allow_reverse else 0.0
        target = float(np.clip(a[0] * self.max_speed, low, self.max_speed))
        v = current + float(np.clip(target - current, -self.max_accel * dt, self.max_accel * dt))
        new_heading = float((heading + a[1] * self.max_omega * dt + np.pi) % (2 * np.pi) - np.pi)
        return v * np.array([np.cos(new_heading), np.sin(new_heading)]), new_heading

    def scripted(
        self, direction: np.ndarray, speed: float, heading: float, frame_angle: float | None = None
    ) -> np.ndarray:
        """Turn toward ``direction`` (proportional, saturated) and drive at ``speed`` when roughly aligned."""
        d = np.asarray(direction, dtype=np.float64)
        if float(np.hypot(*d)) < 1e-9:
            return np.zeros(2, np.float32)
        err = float((np.arctan2(d[1], d[0]) - heading + np.pi) % (2 * np.pi) - np.pi)
        omega = np.clip(err / (self.max_omega * 0.5), -1.0, 1.0)
        forward = min(speed, self.max_speed) / self.max_speed * max(0.0, np.cos(err))
        return np.array([forward, omega], np.float32)


def make_action_type(cfg: dict, frame: str = "world") -> HolonomicAction | UnicycleAction:
    if cfg["type"] == "holonomic":
        return HolonomicAction(cfg, frame)
    if cfg["type"] == "unicycle":
        return UnicycleAction(cfg)
    raise ValueError(f"unknown action type {cfg['type']!r}; expected 'holonomic' or 'unicycle'")
