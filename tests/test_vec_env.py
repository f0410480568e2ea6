"""BatchedSubprocVecEnv: several envs per worker process, identical to a DummyVecEnv of the same envs."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv
from test_env import _assert_same

from agents.vec_env import BatchedSubprocVecEnv

CONFIG = {"predictor": "cv", "forecast": {"cache": False}, "episode": {"max_time": 8.0}}


def _fns(n: int) -> list:
    return [functools.partial(gym.make, "dilong_env:DiLongCrowd-v0", config=CONFIG) for _ in range(n)]


def _rollout(venv, steps: int) -> list:
    venv.seed(3)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    out = [obs]
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(actions)
        out.append((obs, rewards, dones, [sorted(i) for i in infos]))
    return out


def test_three_workers_step_five_envs_exactly_as_one_process() -> None:
    batched = BatchedSubprocVecEnv(_fns(5), n_workers=3, start_method="fork")
    try:
        dummy = DummyVecEnv(_fns(5))
        # 8 s episodes at 5 Hz end within the rollout, so auto-resets are compared too
        steps = 45
        _assert_same(_rollout(batched, steps), _rollout(dummy, steps))
        assert batched.get_attr("dt") == [0.2] * 5
        assert batched.env_method("goal_action", indices=[1, 4])[0].shape == (2,)
        assert batched.env_is_wrapped(gym.Wrapper) == dummy.env_is_wrapped(gym.Wrapper)
        batched.set_attr("timings", {}, indices=[2])
        assert batched.get_attr("timings") == [None, None, {}, None, None]
    finally:
        batched.close()


def test_more_workers_than_envs_is_refused() -> None:
    with pytest.raises(ValueError, match="n_workers must be between 1 and the number of envs"):
        BatchedSubprocVecEnv(_fns(2), n_workers=3, start_method="fork")
