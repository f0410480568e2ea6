"""Residual policies: a learned correction added to a planner's action (residual RL).

The executed action is ``clip(base(obs) + scale * residual, -1, 1)``, where ``base`` is one of
the classical planners (`agents.planners.POLICIES`) acting on the same observation and
``residual`` is what the learned policy outputs in [-1, 1]^2. A policy that outputs zero
therefore drives exactly like its planner, and reinforcement learning only has to learn where
to depart from it. Silver et al. (2018, "Residual Policy Learning") and Johannink et al. (2019,
"Residual Reinforcement Learning for Robot Control") start RL this way for the reason that
applies here: from scratch, PPO on SDD replays reaches no goal within the CPU budgets of this
project, while driving straight at the goal already reaches about half of them.

`ResidualAction` wraps an env for training (SB3 sees the residual action space, [-1, 1]^2);
`ResidualController` does the same composition for a policy acting through the evaluator.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.planners import POLICIES, Policy, make_policy


def compose_action(base: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    """``clip(base + scale * residual, -1, 1)`` as float32 (residual clipped to [-1, 1] first)."""
    r = np.clip(np.asarray(residual, np.float64), -1.0, 1.0)
    return np.clip(np.asarray(base, np.float64) + scale * r, -1.0, 1.0).astype(np.float32)


class ResidualController:
    """A planner plus a residual: ``reset(env)`` after each env reset, then ``action(obs, residual)``."""

    def __init__(self, base: str, scale: float = 1.0):
        if base not in POLICIES:
            raise ValueError(f"unknown residual base planner {base!r}; expected one of {sorted(POLICIES)}")
        if not scale > 0:
            raise ValueError(f"residual scale must be positive, got {scale!r}")
        self.base_name = base
        self.scale = float(scale)
        self.base: Policy = make_policy(base)
        self._env: Any = None

    def reset(self, env: gym.Env) -> None:
        """Read the planner's constants from ``env`` (its unwrapped `DiLongCrowdEnv`)."""
        self._env = env.unwrapped
        self.base.reset(self._env)

    def base_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The planner's action for ``obs``."""
        if self._env is None:
            raise RuntimeError("ResidualController: call reset(env) before acting")
        return np.asarray(self.base.act(obs, self._env), np.float64)

    def action(self, obs: dict[str, np.ndarray], residual: np.ndarray) -> np.ndarray:
        """The env action: the planner's action for ``obs`` plus ``scale`` x ``residual``."""
        return compose_action(self.base_action(obs), residual, self.scale)


class ResidualAction(gym.Wrapper):
    """An env whose actions are residuals on a planner's action (the action space stays [-1, 1]^2)."""

    def __init__(self, env: gym.Env, base: str, scale: float = 1.0):
        super().__init__(env)
        self.controller = ResidualController(base, scale)
        self._obs: dict[str, np.ndarray] | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset(self.env)
        self._obs = obs
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        if self._obs is None:
            raise RuntimeError("ResidualAction: call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(self.controller.action(self._obs, action))
        self._obs = obs
        return obs, reward, terminated, truncated, info
