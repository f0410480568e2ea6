"""Behaviour cloning from a planner: demonstrations, the fit, and its place in training."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from agents.envs import ENV_NAME, build_vec_env, make_env_config
from agents.pretrain import _discounted, _mean_and_value, clone, collect_demonstrations, imitate
from agents.train import build_model
from agents.train_config import TrainConfig

FAST_ENV = {"forecast": {"cache": False}, "episode": {"max_time": 12.0}}
TINY = {"features_dim": 16, "robot_dim": 8, "agent_dim": 8, "forecast_dim": 8, "net_arch": [16]}


def _env(config: TrainConfig) -> gym.Env:
    return gym.make(ENV_NAME, config=make_env_config(config, ["synthetic:plaza"]))


def test_discounted_returns() -> None:
    out = _discounted(np.array([1.0, 0.0, 2.0]), 0.5)
    np.testing.assert_allclose(out, [1.0 + 0.25 * 2.0, 1.0, 2.0])


def test_demonstrations_are_whole_planner_episodes() -> None:
    config = TrainConfig(forecast="none", env_config=FAST_ENV, **TINY)
    env = _env(config)
    demos = collect_demonstrations(env, "goal", steps=30, gamma=0.9, seed=0, progress=False)
    env.close()
    assert len(demos) >= 30 and demos.episodes >= 1
    assert demos.actions.shape == (len(demos), 2) and np.abs(demos.actions).max() <= 1.0
    assert all(v.shape[0] == len(demos) for v in demos.observations.values())
    assert set(demos.observations) == set(env.observation_space.spaces)
    # the goal planner heads straight for the goal: its action points along the goal offset
    goal = demos.observations["robot"][:, :2]
    norms = np.linalg.norm(goal, axis=1) * np.linalg.norm(demos.actions, axis=1)
    cos = (goal * demos.actions).sum(1) / norms
    assert np.median(cos) > 0.99
    with pytest.raises(ValueError, match="unknown demonstration planner"):
        collect_demonstrations(env, "orca", steps=10, gamma=0.9, seed=0, progress=False)


def test_cloning_fits_the_planner_and_keeps_the_exploration_noise() -> None:
    config = TrainConfig(forecast="none", env_config=FAST_ENV, log_std_init=-1.0, learning_rate=3e-3, **TINY)
    env = _env(config)
    demos = collect_demonstrations(env, "goal", steps=200, gamma=config.gamma, seed=0, progress=False)
    env.close()
    venv = build_vec_env(make_env_config(config, ["synthetic:plaza"]))
    model = build_model(config, venv)
    obs = {k: th.as_tensor(v) for k, v in demos.observations.items()}

    def errors() -> tuple[float, float]:
        with th.no_grad():
            mean, value = _mean_and_value(model, obs)
        actions, returns = th.as_tensor(demos.actions), th.as_tensor(demos.returns)
        return float(((mean - actions) ** 2).mean()), float(((value - returns) ** 2).mean())

    before = errors()
    log_std = model.policy.log_std.detach().clone()
    losses = clone(model, demos, epochs=30, batch_size=64, seed=0, progress=False)
    after = errors()
    venv.close()
    assert after[0] < 0.25 * before[0], (before, after)
    assert after[1] < before[1]
    assert losses["action_mse"] == pytest.approx(after[0], rel=0.5)
    assert th.equal(model.policy.log_std, log_std)  # exploration noise untouched
    assert th.allclose(log_std, th.full_like(log_std, -1.0))


def test_bc_teacher_is_validated() -> None:
    with pytest.raises(ValueError, match="bc_teacher"):
        TrainConfig(bc_teacher="orca")
    with pytest.raises(ValueError, match="bc_steps"):
        TrainConfig(bc_teacher="goal", bc_steps=0)


def test_dagger_rounds_aggregate_learner_driven_states() -> None:
    config = TrainConfig(forecast="none", env_config=FAST_ENV, log_std_init=-1.0, **TINY)
    env = _env(config)
    venv = build_vec_env(make_env_config(config, ["synthetic:plaza"]))
    model = build_model(config, venv)

    demos, log = imitate(
        model, env, "goal", steps=40, rounds=2, epochs=2, batch_size=32, seed=0, progress=False
    )
    env.close()
    venv.close()
    assert [entry["round"] for entry in log] == [0, 1, 2]
    assert len(demos) >= 3 * 40
    assert all({"driver_success_rate", "action_mse", "value_mse"} <= set(entry) for entry in log)


def test_training_with_imitation_records_it(tmp_path) -> None:
    from agents.train import train

    config = TrainConfig(
        forecast="none", env_config=FAST_ENV, total_steps=64, n_steps=32, batch_size=16, n_epochs=1,
        eval_freq=0, checkpoint_freq=0, out=str(tmp_path), bc_teacher="goal", bc_steps=30, bc_epochs=2,
        **TINY,
    )  # fmt: skip
    out = train(config, progress=False)
    import json

    stats = json.loads((out / "train_stats.json").read_text())["behaviour_cloning"]
    assert stats["teacher"] == "goal" and stats["env_steps"] >= 30 and stats["rounds"][0]["round"] == 0
