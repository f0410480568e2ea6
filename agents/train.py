"""Train SB3 PPO / SAC agents on `DiLongCrowd-v0`: `build_model`, `train` and its run folder.

``train(TrainConfig(...))`` (`agents.train_config`) builds the vectorised training env
(`agents.envs.build_vec_env`: ``n_envs`` envs in this process or over ``workers`` worker
processes, under ``VecMonitor``, optionally ``VecNormalize``), a ``MultiInputPolicy`` on top of
`agents.features.CrowdFeaturesExtractor`, an ``EvalCallback`` that replays a fixed episode
manifest of held-apart scenes in order (`agents.callbacks.ManifestEvalCallback` over
`agents.envs.ManifestEpisodes`), and a ``CheckpointCallback``; `agents.sb3_policy` loads the
result and runs it through the planners' evaluator. A run folder holds::

    model.zip            the final model (written atomically, with model.zip.sha256)
    vecnormalize.pkl     VecNormalize statistics, when the run normalises (with its .sha256)
    train_config.json    the TrainConfig, the resolved env configs and library versions
    eval_episodes.json   the evaluation manifest used (replayable with `read_manifest`)
    train_stats.json     timesteps, wall time of learn() and env steps/s
    logs/progress.csv    SB3's logger (plus TensorBoard event files when tensorboard is installed)
    logs/episodes.csv    one row per finished training episode (`agents.callbacks.EpisodeLogCallback`)
    eval/evaluations.npz, best/best_model.zip, checkpoints/model_<steps>_steps.zip

Default train / eval split (`predictors.data.catalog.scene_split`): the embedded scene trains on
``synthetic:plaza`` and evaluates on ``synthetic:plaza-5`` (another seed of the generator, i.e.
another "video"); SDD trains on the TrajNet training videos present under the data root and
evaluates on its test videos (`predictors.data.splits.SDD_TEST_VIDEOS`); inD on recordings 07+ and
tests on 00-06. Evaluation scenes never overlap the training scenes unless ``allow_eval_overlap`` is set.
"""

from __future__ import annotations

import importlib.util
import logging
import platform
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from agents.callbacks import EpisodeLogCallback, ManifestEvalCallback, ThreadSplitCallback, TqdmCallback
from agents.envs import ENV_NAME, build_vec_env, default_eval_scenes, generate_eval_episodes, make_env_config
from agents.features import CrowdFeaturesExtractor
from agents.train_config import TrainConfig
from dilong_env.episodes import Episode, read_manifest, write_manifest
from predictors.atomic import atomic_path, atomic_write_json
from predictors.data import catalog
from predictors.data.root import DataRoot
from predictors.integrity import write_sidecar

log = logging.getLogger(__name__)

#: The VecNormalize statistics of a run, beside its model.zip (applied when the policy is loaded).
NORMALIZATION_FILE = "vecnormalize.pkl"


def build_model(config: TrainConfig, env: VecEnv) -> BaseAlgorithm:
    """The SB3 model of a config on ``env`` (MultiInputPolicy with `CrowdFeaturesExtractor`)."""
    policy_kwargs = {
        "features_extractor_class": CrowdFeaturesExtractor,
        "features_extractor_kwargs": {
            "features_dim": config.features_dim,
            "robot_dim": config.robot_dim,
            "agent_dim": config.agent_dim,
            "forecast_dim": config.forecast_dim,
            "obstacle_dim": config.obstacle_dim,
            "joint": config.joint_features,
        },
        "net_arch": list(config.net_arch),
        "log_std_init": config.log_std_init,
    }
    common = {
        "learning_rate": config.learning_rate,
        "gamma": config.gamma,
        "batch_size": config.batch_size,
        "policy_kwargs": policy_kwargs,
        "seed": config.seed,
        "device": config.device,
        "verbose": config.verbose,
    }
    if config.algo == "ppo":
        policy_kwargs["share_features_extractor"] = config.share_features_extractor
        return PPO(
            "MultiInputPolicy",
            env,
            n_steps=config.n_steps,
            n_epochs=config.n_epochs,
            gae_lambda=config.gae_lambda,
            ent_coef=config.ent_coef,
            clip_range=config.clip_range,
            **common,
        )
    return SAC(
        "MultiInputPolicy",
        env,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        **common,
    )


def _eval_setup(
    config: TrainConfig, train_scenes: list[str], root: DataRoot
) -> tuple[list[Episode], list[str], dict]:
    """(episodes, eval scenes, manifest meta) of a run, checked to be held apart from training."""
    if config.eval_episodes is not None:
        episodes = read_manifest(config.eval_episodes)
        eval_scenes = sorted({e.scene for e in episodes})
    else:
        patterns = config.eval_scenes or default_eval_scenes(train_scenes, root)
        eval_scenes = catalog.expand_scenes(patterns, root)
    overlap = sorted(set(eval_scenes) & set(train_scenes))
    if overlap and not config.allow_eval_overlap:
        raise ValueError(
            f"evaluation scenes {overlap} are also training scenes; choose held-apart eval scenes "
            "or set allow_eval_overlap=True"
        )
    if config.eval_episodes is not None:
        meta = {"source": str(config.eval_episodes)}
    else:
        episodes = generate_eval_episodes(
            make_env_config(config, eval_scenes), config.n_eval_episodes, config.eval_seed
        )
        meta = {"scenes": eval_scenes, "seed": config.eval_seed, "n": config.n_eval_episodes}
    return episodes, eval_scenes, meta


def train(config: TrainConfig, progress: bool = True) -> Path:
    """Train an agent as ``config`` says; return the run folder (model.zip, configs, stats).

    With ``n_envs > 1`` the workers start by forkserver or spawn, which re-import the calling
    script: call ``train`` under ``if __name__ == "__main__":`` there.
    """
    out = config.run_dir
    out.mkdir(parents=True, exist_ok=True)
    root = DataRoot.resolve(config.data_root)  # the envs get the config's string and resolve it themselves
    train_scenes = catalog.expand_scenes(config.scenes, root)
    episodes, eval_scenes, meta = _eval_setup(config, train_scenes, root)
    env_config = make_env_config(config, train_scenes)
    eval_env_config = make_env_config(config, eval_scenes)
    manifest = write_manifest(out / "eval_episodes.json", episodes, meta=meta)
    atomic_write_json(
        out / "train_config.json",
        {
            "config": config.to_dict(),
            "train_scenes": train_scenes,
            "eval_scenes": eval_scenes,
            "eval_manifest": manifest.name,
            "env_config": env_config,
            "eval_env_config": eval_env_config,
            "versions": _versions(),
        },
    )
    tensorboard = _has_module("tensorboard")
    formats = ["csv", *(["tensorboard"] if tensorboard else []), *(["stdout"] if config.verbose else [])]
    if not tensorboard:
        log.warning("tensorboard is not installed: training logs go to %s only", out / "logs/progress.csv")
    rich_bar = progress and _has_module("rich") and _has_module("tqdm")

    threads = th.get_num_threads()
    env = eval_env = None
    try:
        if config.torch_threads is not None:
            # small nets and batch-1 inference: more threads only add sync cost, and on a shared or
            # oversubscribed CPU spinning OpenMP threads cut throughput severalfold
            th.set_num_threads(config.torch_threads)
        residual = {"residual": config.residual, "residual_scale": config.residual_scale}
        curriculum = (
            None
            if config.curriculum_start_seconds is None
            else (config.curriculum_start_seconds, config.curriculum_steps)
        )
        train_episodes = read_manifest(config.train_episodes) if config.train_episodes else None
        env = build_vec_env(
            env_config, config.n_envs, config.start_method, config.workers, train_episodes,
            curriculum=curriculum, **residual,
        )  # fmt: skip
        eval_env = build_vec_env(eval_env_config, 1, episodes=episodes, **residual)
        eval_env.seed(config.eval_seed)
        env, eval_env = _normalized(config, env, eval_env)
        model = build_model(config, env)
        model.set_logger(configure(str(out / "logs"), formats))
        cloning = _clone(config, env_config, model, progress) if config.bc_teacher else None
        callbacks: list[BaseCallback] = [EpisodeLogCallback(str(out / "logs" / "episodes.csv"))]
        if config.workers > 1:
            # the workers own the cores while they step; the update may use torch_threads of them
            callbacks.append(ThreadSplitCallback(collect=1, update=th.get_num_threads()))
        evaluator = None
        if config.eval_freq > 0:
            evaluator = ManifestEvalCallback(
                eval_env,
                n_eval_episodes=len(episodes),
                eval_freq=max(1, config.eval_freq // config.n_envs),
                log_path=str(out / "eval"),
                best_model_save_path=str(out / "best"),
                deterministic=True,
                verbose=config.verbose,
            )
            callbacks.append(evaluator)
        if config.checkpoint_freq > 0:
            callbacks.append(
                CheckpointCallback(
                    max(1, config.checkpoint_freq // config.n_envs),
                    str(out / "checkpoints"),
                    "model",
                    save_vecnormalize=True,
                )
            )
        if progress and not rich_bar:
            callbacks.append(TqdmCallback())
        start = time.perf_counter()
        model.learn(config.total_steps, callback=CallbackList(callbacks), progress_bar=rich_bar)
        wall = time.perf_counter() - start
        torch_threads = th.get_num_threads()
    finally:
        th.set_num_threads(threads)
        for venv in (env, eval_env):
            if venv is not None:
                venv.close()
    with atomic_path(out / "model.zip", suffix=".zip") as tmp:
        model.save(tmp)
    write_sidecar(out / "model.zip")  # model.zip.sha256: checked whenever the policy is loaded
    if isinstance(env, VecNormalize):
        with atomic_path(out / NORMALIZATION_FILE) as tmp:
            env.save(str(tmp))
        write_sidecar(out / NORMALIZATION_FILE)
    eval_seconds = evaluator.eval_seconds if evaluator is not None else 0.0
    steps = int(model.num_timesteps)
    atomic_write_json(
        out / "train_stats.json",
        {
            "total_timesteps": steps,
            "learn_seconds": wall,
            "env_steps_per_second": steps / wall,
            "eval_seconds": eval_seconds,
            "env_steps_per_second_excluding_eval": steps / max(wall - eval_seconds, 1e-9),
            "n_envs": config.n_envs,
            "vec_env": (
                f"BatchedSubprocVecEnv({config.workers} workers, {config.start_method})"
                if config.workers > 1
                else "DummyVecEnv"
            ),
            "device": str(model.device),
            "torch_threads": torch_threads,
            "tensorboard": tensorboard,
            "behaviour_cloning": cloning,
        },
    )
    return out


def _clone(config: TrainConfig, env_config: dict[str, Any], model: BaseAlgorithm, progress: bool) -> dict:
    """Imitation of ``config.bc_teacher`` on the training scenes; its stats for train_stats."""
    from agents.pretrain import imitate

    start = time.perf_counter()
    env = gym.make(ENV_NAME, config=env_config)
    try:
        demos, rounds = imitate(
            model, env, config.bc_teacher, config.bc_steps, config.bc_rounds, config.bc_epochs,
            config.batch_size, seed=config.seed + 1, progress=progress,
        )  # fmt: skip
    finally:
        env.close()
    return {
        "teacher": config.bc_teacher,
        "env_steps": len(demos),
        "episodes": demos.episodes,
        "rounds": rounds,
        "seconds": time.perf_counter() - start,
    }


def _normalized(config: TrainConfig, env: VecEnv, eval_env: VecEnv) -> tuple[VecEnv, VecEnv]:
    """The training and eval envs under VecNormalize when the config asks for it (else as they are).

    The eval env normalises observations with the training statistics (``EvalCallback`` copies
    them before each evaluation) and never updates them or scales its rewards.
    """
    keys = list(config.normalize_obs_keys)
    if not keys and not config.normalize_reward:
        return env, eval_env
    common = {"norm_obs": bool(keys), "norm_obs_keys": keys or None, "gamma": config.gamma}
    env = VecNormalize(env, norm_reward=config.normalize_reward, **common)
    eval_env = VecNormalize(eval_env, training=False, norm_reward=False, **common)
    return env, eval_env


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
    }


def _has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None
