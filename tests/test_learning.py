"""Learning from scratch: a tiny PPO learns a near goal; saved runs (with their normalisation) act
identically after reloading; success is reported the SB3 way; the goal curriculum cuts episodes."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from agents.curriculum import GoalCurriculum
from agents.evaluation import run_episodes
from agents.sb3_policy import SB3Policy
from agents.train import NORMALIZATION_FILE, train
from agents.train_config import TrainConfig
from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode, write_manifest

# the eval env: the training run's own observation frame and guidance (TRAIN_ENV_DEFAULTS), which
# SB3Policy.reset checks
KINEMATICS = {
    "predictor": "none",
    "observation": {"type": "kinematics", "frame": "goal"},
    "guidance": {"type": "path"},
    "episode": {"protocol": "random"},
}
SMALL_NET = {"features_dim": 32, "robot_dim": 16, "agent_dim": 16, "obstacle_dim": 16, "net_arch": [32]}


def _near_goal_episode() -> Episode:
    """A plaza episode 3 m long in free space, 10 s to do it."""
    env = DiLongCrowdEnv(config=KINEMATICS)
    env.reset(seed=0)
    e = env.sample_episode(np.random.default_rng(0))
    start, goal = np.array(e.start), np.array(e.goal)
    near = start + 3.0 * (goal - start) / np.linalg.norm(goal - start)
    episode = dataclasses.replace(e, goal=(float(near[0]), float(near[1])), time_limit=10.0)
    env.check_episode(episode)
    return episode


def _tiny_run(tmp_path: Path, steps: int, **overrides) -> tuple[Path, Episode]:
    episode = _near_goal_episode()
    manifest = write_manifest(tmp_path / "one.json", [episode])
    config = TrainConfig(
        forecast="none", n_envs=4, n_steps=64, batch_size=64, n_epochs=5, total_steps=steps,
        learning_rate=1e-3, train_episodes=str(manifest), eval_episodes=str(manifest),
        allow_eval_overlap=True, eval_freq=0, checkpoint_freq=0, out=str(tmp_path / "run"), seed=0,
        env_config={"episode": {"protocol": "random"}}, **SMALL_NET, **overrides,
    )  # fmt: skip
    return train(config, progress=False), episode


def test_tiny_ppo_learns_to_reach_a_near_goal(tmp_path: Path) -> None:
    run, episode = _tiny_run(tmp_path, 8000)
    env = DiLongCrowdEnv(config=KINEMATICS)
    record = run_episodes(env, SB3Policy.from_path(run), [episode], progress=False)[0]
    assert record["success"] and not record["collision"]
    curve = (run / "logs" / "episodes.csv").read_text().splitlines()
    assert curve[0].startswith("timesteps,env,return,length,success") and len(curve) > 50


def test_normalised_run_reloads_with_identical_actions(tmp_path: Path) -> None:
    run, episode = _tiny_run(tmp_path, 512, normalize_reward=True, normalize_obs_keys=["robot"])
    assert (run / NORMALIZATION_FILE).is_file()
    env = DiLongCrowdEnv(config=KINEMATICS)
    obs, _ = env.reset(seed=1, options={"episode": episode})
    a, b = SB3Policy.from_path(run), SB3Policy.from_path(run)
    assert a.normalization is not None
    a.reset(env)
    for _ in range(10):
        act = a.act(obs, env)
        np.testing.assert_array_equal(act, b.act(obs, env))
        obs, *_ = env.step(act)
    # without its statistics the policy would act on raw observations: that is refused, by file
    (run / NORMALIZATION_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"vecnormalize\.pkl is missing"):
        SB3Policy.from_path(run)


def test_statistics_of_another_run_are_refused(tmp_path: Path) -> None:
    robot, _ = _tiny_run(tmp_path / "a", 256, normalize_obs_keys=["robot"])
    rays, _ = _tiny_run(tmp_path / "b", 256, normalize_obs_keys=["robot", "obstacles"])
    for name in (NORMALIZATION_FILE, NORMALIZATION_FILE + ".sha256"):  # intact, but of another run
        shutil.copy(robot / name, rays / name)
    with pytest.raises(ValueError, match="saved for other observations"):
        SB3Policy.from_path(rays)


def test_unknown_or_ill_typed_hyperparameters_are_named() -> None:
    with pytest.raises(ValueError, match="unknown TrainConfig keys \\['learnin_rate'\\]"):
        TrainConfig.from_dict({"learnin_rate": 1e-3})
    with pytest.raises(ValueError, match=r"TrainConfig\.n_steps must be of type int"):
        TrainConfig.from_dict({"n_steps": "many"})
    with pytest.raises(ValueError, match="normalize_obs_keys may name"):
        TrainConfig(normalize_obs_keys=["agents_mask"])


def test_is_success_is_on_final_steps_only() -> None:
    env = DiLongCrowdEnv(config={**KINEMATICS, "episode": {"protocol": "random", "max_time": 6.0}})
    env.reset(seed=0)
    done, steps = False, 0
    while not done:
        _, _, terminated, truncated, info = env.step(env.goal_action())
        done = terminated or truncated
        steps += 1
        assert ("is_success" in info) == done
    assert info["is_success"] == info["success"] and steps > 1


def test_goal_curriculum_starts_near_and_ends_with_whole_tracks() -> None:
    env = DiLongCrowdEnv(config={"predictor": "none", "observation": {"type": "kinematics"}})
    wrapped = GoalCurriculum(env, start_seconds=5.0, steps=1000, n_envs=10)
    wrapped.reset(seed=0)
    first = env.episode
    track = next(e for e in env.replace_episodes(first.scene) if e.replaced_agent == first.replaced_agent)
    assert first.time_limit <= 2 * 5.0 + 1e-9 < track.time_limit  # the goal is 5 s of its track ahead
    replay = env.episode_state.assets.replay
    i = replay.index_of(first.replaced_agent)
    pos, _ = replay.positions_at(np.array([i]), np.array([first.start_time + 5.0]))
    np.testing.assert_allclose(first.goal, pos[0, 0])
    wrapped.local_steps = 100  # x 10 envs = the whole schedule
    assert wrapped.horizon() is None
    wrapped.reset(seed=0)
    assert env.episode in env.replace_episodes(env.episode.scene)  # a whole track again
