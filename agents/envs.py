"""The envs of a training run: env configs, the evaluation manifest, wrappers and the vec env.

`make_env_config` turns a `TrainConfig` and scene ids into a full env config; `build_vec_env`
stacks copies of `DiLongCrowd-v0` (in this process, or several a worker process: `agents.vec_env`;
under ``VecMonitor``), optionally replaying a fixed episode manifest in order (`ManifestEpisodes`)
or wrapping a residual planner (`agents.residual.ResidualAction`).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor

from agents.curriculum import GoalCurriculum
from agents.residual import ResidualAction
from agents.train_config import FORECASTS, TRAIN_ENV_DEFAULTS, TrainConfig
from agents.vec_env import BatchedSubprocVecEnv
from dilong_env import ENV_ID
from dilong_env.config import DEFAULT_CONFIG, merge_config, validate_config
from dilong_env.episodes import Episode, read_manifest
from predictors.data import catalog
from predictors.data.root import DataRootLike

ENV_NAME = f"dilong_env:{ENV_ID}"


# --------------------------------------------------------------------------- scenes and env configs
def _dataset(scenes: list[str]) -> str:
    """The one dataset training scenes come from (their ids' prefix)."""
    datasets = {s.split(":", 1)[0] for s in scenes}
    if len(datasets) != 1:
        raise ValueError(f"training scenes mix datasets {sorted(datasets)}; pass eval_scenes explicitly")
    return datasets.pop()


def default_test_scenes(scenes: list[str], data_root: DataRootLike = None) -> list[str]:
    """The held-apart test scenes, where results are reported, for training scenes of one dataset."""
    return catalog.scene_split(_dataset(scenes), data_root)[1]


def default_eval_scenes(scenes: list[str], data_root: DataRootLike = None) -> list[str]:
    """The scenes a run is evaluated on while it trains, which also pick its ``best/`` model.

    The dataset's validation scenes (`catalog.validation_scenes`: ``plaza-4`` for the embedded
    plaza), so that choice is not made on the test scenes; where the default split has none (SDD,
    inD) its test scenes (`default_test_scenes`), which `agents.train` then warns about.
    """
    return catalog.validation_scenes(_dataset(scenes)) or default_test_scenes(scenes, data_root)


def make_env_config(config: TrainConfig, scenes: list[str]) -> dict[str, Any]:
    """The full, validated env config of a run for the given scenes."""
    predictor, obs_type = FORECASTS[config.forecast]
    owned = {
        "scene": list(scenes),
        "data_root": config.data_root,
        "predictor": predictor,
        "observation": {"type": obs_type},
    }
    defaults = merge_config(DEFAULT_CONFIG, TRAIN_ENV_DEFAULTS)
    env_config = merge_config(merge_config(defaults, config.env_config), owned)
    if predictor == "dilong" and not env_config["predictor_kwargs"].get("checkpoint"):
        # pin the shipped default by name: the run's config then still names the weights the
        # policy learnt on after the package ships another default
        from predictors.dilong.serving import resolve_checkpoint
        from predictors.protocol import SETTINGS

        shipped = resolve_checkpoint(None, SETTINGS[env_config["forecast"]["setting"]].fps)
        env_config["predictor_kwargs"] = {**env_config["predictor_kwargs"], "checkpoint": shipped.stem}
    validate_config(env_config)
    return env_config


def forecast_checkpoint(env_config: dict[str, Any]) -> str | None:
    """The Di-Long checkpoint a run's env config forecast with (None without Di-Long forecasts):
    the one it names, or, for a run from before training pinned it, the shipped default of then."""
    from predictors.dilong.serving import FIRST_DEFAULT

    if env_config.get("predictor") != "dilong":
        return None
    return (env_config.get("predictor_kwargs") or {}).get("checkpoint") or FIRST_DEFAULT


def _episode_env(env_config: dict[str, Any]) -> gym.Env:
    """The env of ``env_config`` without forecasts, to sample or check episodes with: the predictor
    does not affect where episodes start, so no forecasts are built."""
    from dilong_env.env import DiLongCrowdEnv

    return DiLongCrowdEnv(
        config=merge_config(env_config, {"predictor": "none", "observation": {"type": "kinematics"}})
    )


def generate_eval_episodes(env_config: dict[str, Any], n: int, seed: int) -> list[Episode]:
    """``n`` episodes drawn with ``seed`` from the env config's scenes and episode protocol."""
    env = _episode_env(env_config)
    rng = np.random.default_rng(seed)
    episodes = [dataclasses.replace(env.sample_episode(rng), seed=seed) for _ in range(n)]
    env.close()
    return episodes


def check_training_scenes(env_config: dict[str, Any]) -> None:
    """Refuse training scenes where the replace protocol has no episode to sample, naming them.

    The env finds that out only when it first samples such a scene, which in a run over many
    scenes is at some random reset hours in; checked here it costs a scene load each at the start.
    """
    if env_config["episode"]["protocol"] != "replace":
        return
    env = _episode_env(env_config)
    empty = []
    try:
        for scene in env.scene_ids:
            try:
                env.replace_episodes(scene)
            except ValueError:
                empty.append(scene)
    finally:
        env.close()
    if empty:
        raise ValueError(
            f"training scenes {empty} have no pedestrian track of at least "
            f"{env_config['episode']['min_track_duration']:g} s and "
            f"{env_config['episode']['min_displacement']:g} m for the robot to replace; leave them "
            "out of --scenes, or train with episode.protocol 'random'"
        )


# --------------------------------------------------------------------------- env wrappers
class ManifestEpisodes(gym.Wrapper):
    """Replays a fixed list of episodes in order on each reset, cycling; an explicit episode option wins."""

    def __init__(self, env: gym.Env, episodes: list[Episode] | list[dict] | str | Path):
        super().__init__(env)
        if isinstance(episodes, str | Path):
            episodes = read_manifest(episodes)
        self.episodes = [e if isinstance(e, Episode) else Episode.from_dict(e) for e in episodes]
        if not self.episodes:
            raise ValueError("ManifestEpisodes needs at least one episode")
        self.cursor = 0  # index of the episode the next reset plays

    def rewind(self) -> None:
        """Start again from the first episode at the next reset."""
        self.cursor = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        options = dict(options or {})
        if options.get("episode") is None:
            options["episode"] = self.episodes[self.cursor]
            self.cursor = (self.cursor + 1) % len(self.episodes)
        return self.env.reset(seed=seed, options=options)


def build_vec_env(
    env_config: dict[str, Any],
    n_envs: int = 1,
    start_method: str = "forkserver",
    workers: int = 1,
    episodes: list[Episode] | None = None,
    residual: str | None = None,
    residual_scale: float = 1.0,
    curriculum: tuple[float, int] | tuple[float, int, int] | None = None,
) -> VecEnv:
    """``VecMonitor`` over ``n_envs`` copies of the env, stepped in ``workers`` processes.

    ``workers == 1`` keeps every env in this process (``DummyVecEnv``); more spread them over
    that many subprocesses, several envs each (`agents.vec_env.BatchedSubprocVecEnv`).

    ``episodes`` replays a manifest in order (`ManifestEpisodes`); ``residual`` names the planner
    whose action the policy's action corrects (`agents.residual.ResidualAction`); ``curriculum``
    = (start seconds, steps[, steps already done]) cuts sampled goals short at first
    (`agents.curriculum.GoalCurriculum`).
    """
    if episodes is None and residual is None and curriculum is None:
        # gym.make by reference keeps the worker's pickle small and free of this module
        fns = [functools.partial(gym.make, ENV_NAME, config=env_config) for _ in range(n_envs)]
    else:
        make = functools.partial(
            _wrapped_env, env_config, episodes, residual, residual_scale, curriculum, n_envs
        )
        fns = [make] * n_envs
    if workers > 1:
        venv: VecEnv = BatchedSubprocVecEnv(fns, min(workers, n_envs), start_method=start_method)
    else:
        venv = DummyVecEnv(fns)
    return VecMonitor(venv)


def _wrapped_env(
    env_config: dict[str, Any],
    episodes: list[Episode] | None,
    residual: str | None,
    residual_scale: float,
    curriculum: tuple[float, int] | tuple[float, int, int] | None = None,
    n_envs: int = 1,
) -> gym.Env:
    env = gym.make(ENV_NAME, config=env_config)
    if curriculum is not None:
        start, steps, *done = curriculum
        env = GoalCurriculum(env, start, steps, n_envs, *done)
    if episodes is not None:
        env = ManifestEpisodes(env, episodes)
    if residual is not None:
        env = ResidualAction(env, residual, residual_scale)
    return env
