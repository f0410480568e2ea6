"""`GoalCurriculum`: training episodes whose goals start near and move out to the full task.

Early in training a policy from scratch almost never reaches a goal 30 m away through a crowd,
so it sees no success to learn from. The wrapper cuts each sampled replace-protocol episode to
the first ``seconds`` of its pedestrian's track (`DiLongCrowdEnv.shortened_episode`: the goal is
where that pedestrian was then, a point it reached) and lets ``seconds`` grow linearly from
``start_seconds`` to the whole track over ``steps`` env steps of the run. Evaluation episodes
(manifests) are never cut. The run's progress is counted per env and scaled by the number of
envs stepped together, so every worker follows the same schedule without talking to the others;
``done_steps`` are run steps already taken before this env was made (a resumed run).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class GoalCurriculum(gym.Wrapper):
    """Cut sampled episodes to a goal horizon that grows from ``start_seconds`` over ``steps`` run steps."""

    def __init__(self, env: gym.Env, start_seconds: float, steps: int, n_envs: int = 1, done_steps: int = 0):
        super().__init__(env)
        if start_seconds <= 0 or steps < 1 or n_envs < 1 or done_steps < 0:
            raise ValueError(
                f"curriculum needs start_seconds > 0, steps >= 1, n_envs >= 1 and done_steps >= 0, got "
                f"{start_seconds}, {steps}, {n_envs}, {done_steps}"
            )
        self.start_seconds = float(start_seconds)
        self.steps = int(steps)
        self.n_envs = int(n_envs)
        self.done_steps = int(done_steps)
        self.local_steps = 0

    @property
    def progress(self) -> float:
        """The share of the schedule done, in [0, 1] (run steps ~ this env's steps x n_envs)."""
        return min(1.0, (self.done_steps + self.local_steps * self.n_envs) / self.steps)

    def horizon(self) -> float | None:
        """The goal horizon in seconds now; None once the schedule is done (whole tracks)."""
        if self.progress >= 1.0:
            return None
        max_time = self.env.unwrapped.config["episode"]["max_time"]
        return self.start_seconds + self.progress * (max_time - self.start_seconds)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        options = dict(options or {})
        horizon = self.horizon()
        if options.get("episode") is None and horizon is not None:
            base = self.env.unwrapped
            if seed is not None:
                base.reset(seed=seed)  # seed the env's generator before it samples the episode
                seed = None
            options["episode"] = base.shortened_episode(base.sample_episode(), horizon)
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.local_steps += 1
        return self.env.step(action)
