"""PPO ``learn()`` env steps/s: one env, many envs in this process, many envs over worker processes."""

from __future__ import annotations

import time
from typing import Any


def learn_throughput(
    env_config: dict[str, Any], n_envs: int, workers: int, rollouts: int, threads: int, start_method: str
) -> dict[str, Any]:
    """Steps/s of ``rollouts`` PPO rollouts and updates (after one untimed), with the time split.

    The model is `agents.train.build_model` on the run's vec env (`agents.envs.build_vec_env`):
    the same code ``dilong agent train`` runs, without evaluation or checkpoints.
    """
    import torch

    from agents.callbacks import ThreadSplitCallback
    from agents.envs import build_vec_env
    from agents.train import build_model
    from agents.train_config import TrainConfig

    torch.set_num_threads(threads)
    n_steps = max(16, 2048 // n_envs)
    config = TrainConfig(
        forecast="cv", n_envs=n_envs, workers=workers, n_steps=n_steps, batch_size=256, eval_freq=0
    )
    venv = build_vec_env(env_config, n_envs, start_method, workers)
    try:
        model = build_model(config, venv)
        # with worker processes the policy runs on one thread while they step, on all for the update
        split = ThreadSplitCallback(collect=1 if workers > 1 else threads, update=threads)
        model.learn(n_steps * n_envs, callback=split)  # first rollout: forecast cache, warm caches
        collect = {"s": 0.0}

        def timed(fn):
            def wrapper(*args, **kwargs):
                t = time.perf_counter()
                out = fn(*args, **kwargs)
                collect["s"] += time.perf_counter() - t
                return out

            return wrapper

        model.collect_rollouts = timed(model.collect_rollouts)
        steps = rollouts * n_steps * n_envs
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False, callback=split)
        wall = time.perf_counter() - start
    finally:
        venv.close()
    return {
        "envs": n_envs,
        "workers": workers,
        "n_steps": n_steps,
        "torch_threads": threads,
        "steps": steps,
        "steps_per_s": steps / wall,
        "collect_share": collect["s"] / wall,
    }
