"""Run one episode with a simple scripted policy and write it as a video (``dilong env video``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode
from dilong_env.rendering import VideoWriter, save_png

#: Built-in scripted policies by name (any object with ``act``/``reset`` works too).
SCRIPTED_POLICIES = ("goal", "random")


def record_episode(
    env: DiLongCrowdEnv,
    out: str | Path,
    policy: str | Any = "goal",
    seed: int = 0,
    episode: Episode | None = None,
    max_steps: int | None = None,
    still: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Roll out ``policy`` and write frames to ``out``.

    ``policy`` is "goal" (straight to the goal), "random", or any object with ``reset(env)`` and
    ``act(obs, env)`` (the planners of `agents.planners`, trained SB3 policies).

    Returns the final step's info (the episode summary). ``still`` also saves the middle frame
    as a PNG (the README's picture).
    """
    if isinstance(policy, str) and policy not in SCRIPTED_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected one of {SCRIPTED_POLICIES} or a policy object")
    if env.render_mode != "rgb_array":
        raise ValueError("record_episode needs an env made with render_mode='rgb_array'")
    whole = isinstance(max_steps, int) and not isinstance(max_steps, bool)
    if max_steps is not None and not (whole and max_steps >= 1):
        raise ValueError(f"max_steps must be a whole number of steps, at least 1, got {max_steps!r}")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed, options={"episode": episode} if episode is not None else None)
    if not isinstance(policy, str):
        policy.reset(env)
    limit = max_steps if max_steps is not None else int(np.ceil(env.episode.time_limit / env.dt)) + 1
    frames_seen = 0
    first = env.render()
    info: dict = {}
    middle = None
    with VideoWriter(out, env.metadata["render_fps"], (first.shape[1], first.shape[0])) as video:
        video.write(first)
        for _ in tqdm(range(limit), desc="recording", unit="step", disable=not progress):
            if not isinstance(policy, str):
                action = policy.act(obs, env)
            elif policy == "goal":
                action = env.goal_action()
            else:
                action = rng.uniform(-1, 1, 2).astype(np.float32)
            obs, _, term, trunc, info = env.step(action)
            frame = env.render()
            video.write(frame)
            frames_seen += 1
            if frames_seen == limit // 2 or middle is None:
                middle = frame
            if term or trunc:
                break
    if still is not None and middle is not None:
        save_png(still, middle)
    return {k: v for k, v in info.items() if k != "rewards"} | {
        "frames": frames_seen + 1,
        "path": str(video.path),
    }
