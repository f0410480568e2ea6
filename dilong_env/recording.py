"""Run one episode with a simple scripted policy and write it as a video (``dilong env video``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode
from dilong_env.rendering import VideoWriter, save_png

POLICIES = ("goal", "random")


def record_episode(
    env: DiLongCrowdEnv,
    out: str | Path,
    policy: str = "goal",
    seed: int = 0,
    episode: Episode | None = None,
    max_steps: int | None = None,
    still: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Roll out ``policy`` ("goal": straight to the goal; "random") and write frames to ``out``.

    Returns the final step's info (the episode summary). ``still`` also saves the middle frame
    as a PNG (the README's picture).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected one of {POLICIES}")
    if env.render_mode != "rgb_array":
        raise ValueError("record_episode needs an env made with render_mode='rgb_array'")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed, options={"episode": episode} if episode is not None else None)
    limit = max_steps or int(np.ceil(env.episode.time_limit / env.dt)) + 1
    frames_seen = 0
    first = env.render()
    info: dict = {}
    middle = None
    with VideoWriter(out, env.metadata["render_fps"], (first.shape[1], first.shape[0])) as video:
        video.write(first)
        for _ in tqdm(range(limit), desc="recording", unit="step", disable=not progress):
            action = env.goal_action() if policy == "goal" else rng.uniform(-1, 1, 2).astype(np.float32)
            _, _, term, trunc, info = env.step(action)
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
