"""Residual policies: a learned correction on a planner's action, in training and in evaluation."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from agents.envs import ENV_NAME
from agents.planners import make_policy
from agents.residual import ResidualAction, ResidualController, compose_action
from agents.sb3_policy import SB3Policy
from agents.train import train
from agents.train_config import TrainConfig

FAST_ENV = {"forecast": {"cache": False}, "episode": {"max_time": 12.0}}
TINY = {"features_dim": 16, "robot_dim": 8, "agent_dim": 8, "forecast_dim": 8, "net_arch": [16]}


def test_compose_action_adds_the_scaled_residual_and_clips() -> None:
    np.testing.assert_allclose(compose_action([0.5, -0.2], [0.2, 0.4], 0.5), [0.6, 0.0], atol=1e-7)
    # the residual is clipped to [-1, 1] before scaling, the sum to the action space
    np.testing.assert_allclose(compose_action([0.9, -0.9], [3.0, -3.0], 0.5), [1.0, -1.0])
    np.testing.assert_allclose(compose_action([0.0, 0.0], [3.0, -3.0], 0.5), [0.5, -0.5])
    assert compose_action([0.0, 0.0], [0.0, 0.0], 1.0).dtype == np.float32


def test_zero_residual_drives_exactly_like_the_planner() -> None:
    plain = gym.make(ENV_NAME, config=FAST_ENV)
    wrapped = ResidualAction(gym.make(ENV_NAME, config=FAST_ENV), "social-force", scale=0.5)
    planner = make_policy("social-force")
    obs_a, _ = plain.reset(seed=3)
    obs_b, _ = wrapped.reset(seed=3)
    planner.reset(plain.unwrapped)
    for _ in range(40):
        obs_a, r_a, term_a, trunc_a, _ = plain.step(planner.act(obs_a, plain.unwrapped))
        obs_b, r_b, term_b, trunc_b, _ = wrapped.step(np.zeros(2, np.float32))
        for key in obs_a:
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        assert (r_a, term_a, trunc_a) == (r_b, term_b, trunc_b)
        if term_a or trunc_a:
            break
    assert wrapped.action_space == plain.action_space


def test_residual_moves_the_robot_off_the_planner() -> None:
    env = ResidualAction(gym.make(ENV_NAME, config=FAST_ENV), "goal", scale=1.0)
    obs, _ = env.reset(seed=0)
    base = env.controller.base_action(obs)
    env.step(-np.sign(base).astype(np.float32))  # the opposite corner of the action box
    velocity = env.unwrapped.episode_state.robot_vel
    assert float(velocity @ base) < 0.0  # it now moves against the planner's direction


def test_residual_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown residual base planner 'astar'"):
        ResidualController("astar")
    with pytest.raises(ValueError, match="scale must be positive"):
        ResidualController("goal", scale=0.0)
    with pytest.raises(RuntimeError, match="reset"):
        ResidualController("goal").action({}, np.zeros(2))
    with pytest.raises(ValueError, match="residual must be None or one of"):
        TrainConfig(residual="astar")
    with pytest.raises(ValueError, match="residual_scale must be positive"):
        TrainConfig(residual="goal", residual_scale=-1.0)
    with pytest.raises(ValueError, match="cannot be combined"):
        TrainConfig(residual="goal", bc_teacher="social-force")


def test_trained_residual_policy_evaluates_with_its_planner(tmp_path) -> None:
    from agents.evaluation import run_episodes
    from dilong_env.episodes import read_manifest

    config = TrainConfig(
        forecast="none", residual="goal", residual_scale=0.5, n_eval_episodes=1, eval_freq=64,
        checkpoint_freq=0, total_steps=64, n_steps=64, batch_size=32, n_epochs=1,
        env_config=FAST_ENV, out=str(tmp_path / "run"), **TINY,
    )  # fmt: skip
    run = train(config, progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    assert saved["config"]["residual"] == "goal" and saved["config"]["residual_scale"] == 0.5
    policy = SB3Policy.from_path(run)
    assert policy.residual is not None and policy.residual.base_name == "goal"
    env = gym.make(ENV_NAME, config=saved["eval_env_config"])
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    goal = make_policy("goal")
    goal.reset(env.unwrapped)
    raw, _ = policy.model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy.act(obs, env), compose_action(goal.act(obs, env.unwrapped), raw, 0.5))
    records = run_episodes(env, policy, read_manifest(run / "eval_episodes.json"), progress=False)
    assert records[0]["steps"] > 0
