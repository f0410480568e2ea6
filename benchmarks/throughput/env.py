"""Timing the env: steps/s of one process (with the time split per step phase) and of a SubprocVecEnv.

Random actions; resets are timed apart from steps. Which cases run, and their targets, are the
benchmark's (`benchmarks.throughput`); this module only measures.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from benchmarks.machine import peak_rss_mb


def env_config(
    scene: str,
    data_root: str | None,
    predictor: str,
    cached: bool,
    cache_dir: str,
    predictor_kwargs: dict[str, Any] | None = None,
    mode: str = "replay",
) -> dict:
    """The env config of one case: ``predictor`` online or (``cached``) from the forecast cache,
    pedestrians replayed or (``mode="reactive"``) avoiding the robot."""
    config: dict[str, Any] = {
        "scene": scene,
        "data_root": data_root,
        "mode": mode,
        "predictor": predictor,
        "forecast": {"cache": cached, "cache_dir": cache_dir},
        "episode": {"terminate_on_collision": False, "min_track_duration": 5.0},
    }
    if predictor_kwargs:
        config["predictor_kwargs"] = predictor_kwargs
    return config


def single_process(config: dict, steps: int, seed: int = 0, warmup: int = 200) -> dict:
    """Steps/s (resets excluded), mean agents present, and microseconds per step phase.

    The first reset (which fills the forecast cache of a cached config) is timed apart, then
    ``min(warmup, steps)`` untimed steps, then ``steps`` timed ones.
    """
    from dilong_env.env import DiLongCrowdEnv

    env = DiLongCrowdEnv(config=config)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    first_reset = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
    for a in actions[: min(warmup, steps)]:  # warm-up
        *_, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    env.timings = {}
    step_time = reset_time = 0.0
    agents = 0
    resets = 0
    for a in actions:
        t = time.perf_counter()
        _, _, term, trunc, info = env.step(a)
        step_time += time.perf_counter() - t
        agents += info["n_agents"]
        if term or trunc:
            t = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - t
            resets += 1
    split = {k: v / steps * 1e6 for k, v in env.timings.items()}
    return {
        "steps_per_s": steps / step_time,
        "us_per_step": step_time / steps * 1e6,
        "mean_agents_present": agents / steps,
        "first_reset_s": first_reset,
        "mean_reset_ms": reset_time / max(resets, 1) * 1e3,
        "split_us_per_step": split,
    }


def _make(config: dict):
    import gymnasium as gym

    import dilong_env  # noqa: F401  (registers the id in the subprocess)

    return gym.make("dilong_env:DiLongCrowd-v0", config=config)


def vec_env_stats(
    config: dict, n_envs: int, steps: int, start_method: str = "forkserver", warmup: int = 50
) -> dict:
    """A SubprocVecEnv with ``n_envs`` workers (random actions, auto-reset): total steps/s etc.

    ``steps`` env steps in all (``steps // n_envs`` vector steps, at least one) after ``warmup``
    untimed vector steps. ``worker_peak_rss_mb``: the largest worker's peak RSS (None off Linux).
    """
    from functools import partial

    from stable_baselines3.common.vec_env import SubprocVecEnv

    t0 = time.perf_counter()
    venv = SubprocVecEnv([partial(_make, config) for _ in range(n_envs)], start_method=start_method)
    try:
        venv.seed(0)
        venv.reset()
        start_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        for _ in range(warmup):
            venv.step(rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32))
        vector_steps = max(steps // n_envs, 1)
        t = time.perf_counter()
        for _ in range(vector_steps):
            venv.step(rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32))
        seconds = time.perf_counter() - t
        rss = [peak_rss_mb(p.pid) for p in getattr(venv, "processes", [])]
        rss = [r for r in rss if r is not None]
    finally:
        venv.close()
    return {
        "envs": n_envs,
        "steps": vector_steps * n_envs,
        "steps_per_s": vector_steps * n_envs / seconds,
        "start_s": start_s,
        "worker_peak_rss_mb": max(rss) if rss else None,
    }
