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
    eval/evaluations.npz, best/best_model.zip
    checkpoints/         model_<N>_steps.zip (+ VecNormalize statistics, state .json, sidecars)

A run is resumable (``train(config, resume=True)``, ``dilong agent train --resume``): it goes on
from its newest complete checkpoint, or from its final model with a larger ``total_steps`` (more
budget for a finished run), with its own settings (only `RESUMABLE_FIELDS` may change). The
episode log, the evaluations and the best model continue from the checkpoint; the curriculum
takes up its schedule there; learn() seconds add up. Unlike Di-Long's training a resumed run is
not bitwise the uninterrupted one: the episodes in flight at the checkpoint start afresh, with
the envs seeded by (seed, checkpoint steps). A folder that holds a run is never trained into
again without ``resume``.

Default train / eval split (`predictors.data.catalog.scene_split`): the embedded scene trains on
``synthetic:plaza`` and is evaluated while it trains (which picks ``best/``) on the validation seed
``synthetic:plaza-4``, neither it nor the test seed ``synthetic:plaza-5`` that results are reported
on (`catalog.validation_scenes`); SDD trains on the TrajNet training videos present under the data
root and is evaluated on its test videos (`predictors.data.splits.SDD_TEST_VIDEOS`), inD on
recordings 07+ and on 00-06: their default splits have no validation videos, so training warns
that best/ is picked on test. Evaluation scenes never overlap the training scenes unless
``allow_eval_overlap`` is set.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from agents.bounded_policy import BoundedMeanPolicy
from agents.callbacks import (
    CHECKPOINT_MODEL,
    CHECKPOINT_NORMALIZATION,
    EpisodeLogCallback,
    ForecastGateCallback,
    ManifestEvalCallback,
    RunCheckpointCallback,
    ThreadSplitCallback,
    TqdmCallback,
    read_episode_log,
)
from agents.envs import (
    ENV_NAME,
    build_vec_env,
    check_training_scenes,
    default_eval_scenes,
    default_test_scenes,
    forecast_checkpoint,
    generate_eval_episodes,
    make_env_config,
)
from agents.features import CrowdFeaturesExtractor
from agents.train_config import ALGOS, TrainConfig
from dilong_env.config import DEFAULT_CONFIG
from dilong_env.episodes import Episode, read_manifest, write_manifest
from predictors.atomic import atomic_path, atomic_write_json
from predictors.data import catalog
from predictors.data.root import DataRoot
from predictors.integrity import verify_sidecar, write_sidecar
from predictors.protocol import SETTINGS

log = logging.getLogger(__name__)

#: The VecNormalize statistics of a run, beside its model.zip (applied when the policy is loaded).
NORMALIZATION_FILE = "vecnormalize.pkl"
#: TrainConfig fields a resumed run may change: how long it trains and how it is run and logged.
RESUMABLE_FIELDS = (
    "total_steps", "workers", "start_method", "eval_freq", "checkpoint_freq", "device",
    "torch_threads", "verbose", "data_root", "out",
)  # fmt: skip


@dataclass(frozen=True)
class Checkpoint:
    """Where a run can go on from: a model after ``steps`` env steps and what it had spent."""

    steps: int
    model: Path
    normalization: Path | None  # VecNormalize statistics, when the run normalises
    learn_seconds: float
    eval_seconds: float


def latest_checkpoint(out: str | Path) -> Checkpoint | None:
    """A run folder's newest complete checkpoint: its final model when it finished (train_stats.json
    written), else the newest ``checkpoints/model_<N>_steps.json``; None if it has neither."""
    out = Path(out)
    found: list[Checkpoint] = []
    stats = out / "train_stats.json"
    if stats.is_file() and (out / "model.zip").is_file():
        data = json.loads(stats.read_text())
        found.append(Checkpoint(
            int(data["total_timesteps"]), out / "model.zip", _existing(out / NORMALIZATION_FILE),
            float(data["learn_seconds"]), float(data.get("eval_seconds", 0.0)),
        ))  # fmt: skip
    for state in (out / "checkpoints").glob("model_*_steps.json"):
        verify_sidecar(state, required=True)
        data = json.loads(state.read_text())
        steps = int(data["timesteps"])
        found.append(Checkpoint(
            steps, state.parent / CHECKPOINT_MODEL.format(steps),
            _existing(state.parent / CHECKPOINT_NORMALIZATION.format(steps)),
            float(data["learn_seconds"]), float(data.get("eval_seconds", 0.0)),
        ))  # fmt: skip
    return max(found, key=lambda c: c.steps, default=None)


def _existing(path: Path) -> Path | None:
    return path if path.exists() else None


def _previous_run(out: Path, config: TrainConfig, resume: bool) -> Checkpoint | None:
    """The checkpoint ``config`` goes on from (None: start afresh), or why it may not train into ``out``."""
    saved_file = out / "train_config.json"
    previous = latest_checkpoint(out)
    if not saved_file.is_file() or previous is None:
        return None  # nothing to go on from (a run that failed or was killed before its first checkpoint)
    if not resume:
        raise ValueError(
            f"{out} already holds a training run (a model after {previous.steps:,} env steps); pass "
            "--resume (resume=True) to continue it, or a larger --steps with --resume to train it "
            "further, or choose another --out"
        )
    saved = TrainConfig.from_dict(json.loads(saved_file.read_text())["config"]).to_dict()
    new = config.to_dict()
    changed = [k for k in new if k not in RESUMABLE_FIELDS and new[k] != saved[k]]
    if changed:
        diffs = ", ".join(f"{k} {saved[k]!r} (now {new[k]!r})" for k in changed)
        raise ValueError(
            f"--resume: the run in {out} was trained with {diffs}; a resumed run keeps its settings "
            f"and may change only {list(RESUMABLE_FIELDS)}"
        )
    if previous.steps > config.total_steps:
        raise ValueError(
            f"--resume: the run in {out} has already taken {previous.steps:,} env steps, more than "
            f"total_steps={config.total_steps:,}; ask for at least that many"
        )
    return previous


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
            "forecast_conflict": config.forecast_conflict,
            "forecast_zero_init": config.forecast_zero_init,
            "forecast_relative": config.forecast_relative,
            "forecast_gated": config.forecast_from_steps > 0,
            "forecast_dt": SETTINGS[_forecast_setting(config)].dt,
        },
        "net_arch": list(config.net_arch),
        "log_std_init": config.log_std_init,
        # torch uses the multi-tensor Adam only on GPUs by default; on a CPU it halves the step's
        # ~2.5 ms over the policy's 28 small tensors, a few % of PPO's update
        "optimizer_kwargs": {"foreach": True},
    }
    common = {
        "learning_rate": _learning_rate(config),
        "gamma": config.gamma,
        "batch_size": config.batch_size,
        "policy_kwargs": policy_kwargs,
        "seed": config.seed,
        "device": config.device,
        "verbose": config.verbose,
    }
    if config.algo == "ppo":
        policy_kwargs["share_features_extractor"] = config.share_features_extractor
        policy: str | type[BoundedMeanPolicy] = "MultiInputPolicy"
        if config.action_mean_bound is not None:
            policy = BoundedMeanPolicy
            policy_kwargs["action_mean_bound"] = float(config.action_mean_bound)
        return PPO(
            policy,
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


def _learning_rate(config: TrainConfig) -> float | LinearSchedule:
    """The rate SB3 gets: a number, or a schedule of the run's progress (1 at the start, 0 at the end).

    SB3 counts a resumed run's progress against its whole ``total_steps``, so the schedule goes on
    where the checkpoint left it.
    """
    if config.learning_rate_schedule == "linear":
        return LinearSchedule(config.learning_rate, 0.0, 1.0)
    return config.learning_rate


def _forecast_setting(config: TrainConfig) -> str:
    """The forecast setting ("long" / "short") of a run's env: its env_config's, else the default."""
    return config.env_config.get("forecast", {}).get("setting", DEFAULT_CONFIG["forecast"]["setting"])


def _eval_setup(
    config: TrainConfig, train_scenes: list[str], root: DataRoot, resumed_scenes: list[str] | None = None
) -> tuple[list[Episode], list[str], dict]:
    """(episodes, eval scenes, manifest meta) of a run, checked to be held apart from training.

    ``resumed_scenes``: the eval scenes a resumed run recorded, which it keeps where the config
    names none, so its evaluations stay one series when the default changes (runs begun before
    `default_eval_scenes` chose validation scenes were evaluated on the test scenes).
    """
    if config.eval_episodes is not None:
        episodes = read_manifest(config.eval_episodes)
        eval_scenes = sorted({e.scene for e in episodes})
    else:
        patterns = config.eval_scenes or resumed_scenes or default_eval_scenes(train_scenes, root)
        eval_scenes = catalog.expand_scenes(patterns, root)
        defaulted = config.eval_scenes is None and resumed_scenes is None
        if defaulted and eval_scenes == default_test_scenes(train_scenes, root):
            log.warning(
                "evaluating on the test scenes while training, which also pick best/ (this dataset's "
                "default split has no validation scenes): report model.zip, or pass --eval-episodes "
                "a manifest of validation episodes"
            )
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


def train(
    config: TrainConfig, progress: bool = True, resume: bool = False, after_eval: BaseCallback | None = None
) -> Path:
    """Train an agent as ``config`` says; return the run folder (model.zip, configs, stats).

    ``after_eval`` runs after each held-apart evaluation (SB3's ``callback_after_eval``: its
    ``parent`` is the evaluator); returning False from it ends training there, as a pruned
    hyperparameter trial does (`agents.tuning`).

    ``resume`` continues the run already in the folder (see the module docstring), or starts it
    when there is none; without it a folder holding a run is refused. With ``workers > 1`` the
    workers start by forkserver or spawn, which re-import the calling script: call ``train`` under
    ``if __name__ == "__main__":`` there.
    """
    out = config.run_dir
    previous = _previous_run(out, config, resume)
    if previous is not None and previous.steps >= config.total_steps and previous.model == out / "model.zip":
        log.warning("the run in %s has trained %s env steps already: nothing to do", out, previous.steps)
        return out
    done = previous.steps if previous is not None else 0
    out.mkdir(parents=True, exist_ok=True)
    root = DataRoot.resolve(config.data_root)  # the envs get the config's string and resolve it themselves
    train_scenes = catalog.expand_scenes(config.scenes, root)
    # what a resumed run recorded: the eval scenes and the forecast weights it began with
    recorded = json.loads((out / "train_config.json").read_text()) if previous is not None else {}
    episodes, eval_scenes, meta = _eval_setup(config, train_scenes, root, recorded.get("eval_scenes"))
    env_config = make_env_config(config, train_scenes)
    eval_env_config = make_env_config(config, eval_scenes)
    if previous is not None:  # a resumed run forecasts with the weights it began with
        pinned = forecast_checkpoint(recorded.get("env_config") or {})
        for cfg in (env_config, eval_env_config):
            if pinned and cfg["predictor"] == "dilong":
                cfg["predictor_kwargs"] = {**cfg["predictor_kwargs"], "checkpoint": pinned}
    if config.train_episodes is None:
        check_training_scenes(env_config)  # before the folder holds anything of the run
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
            else (config.curriculum_start_seconds, config.curriculum_steps, done)
        )
        train_episodes = read_manifest(config.train_episodes) if config.train_episodes else None
        env = build_vec_env(
            env_config, config.n_envs, config.start_method, config.workers, train_episodes,
            curriculum=curriculum, **residual,
        )  # fmt: skip
        eval_env = build_vec_env(eval_env_config, 1, episodes=episodes, **residual)
        eval_env.seed(config.eval_seed)
        env, eval_env = _normalized(config, env, eval_env)
        if previous is None:
            model = build_model(config, env)
        else:
            env, model = _restored(config, previous, env)
        if previous is not None and (out / "logs" / "progress.csv").is_file():
            # SB3's CSV logger starts its file afresh: the earlier segments' log stays beside it
            os.replace(out / "logs" / "progress.csv", out / "logs" / f"progress_before_resume_at_{done}.csv")
        model.set_logger(configure(str(out / "logs"), formats))
        cloning = _clone(config, env_config, model, progress) if config.bc_teacher and not previous else None
        bar = progress and not rich_bar
        before = (previous.learn_seconds, previous.eval_seconds) if previous is not None else (0.0, 0.0)
        callbacks, evaluator = _callbacks(config, out, done, before, eval_env, len(episodes), bar, after_eval)
        start = time.perf_counter()
        model.learn(
            config.total_steps - done,
            callback=CallbackList(callbacks),
            progress_bar=rich_bar,
            reset_num_timesteps=previous is None,
        )
        wall = before[0] + time.perf_counter() - start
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
    eval_seconds = before[1] + (evaluator.eval_seconds if evaluator is not None else 0.0)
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
            "resumed_from": done or None,  # env steps of the checkpoint this segment went on from
        },
    )
    return out


def _restored(config: TrainConfig, previous: Checkpoint, env: VecEnv) -> tuple[VecEnv, BaseAlgorithm]:
    """The training env (with the checkpoint's VecNormalize statistics) and the checkpoint's model.

    Both files are checked against their sidecars first. The model's generators and the envs
    are seeded by (seed, checkpoint steps), so a resumed segment is reproducible from its checkpoint.
    """
    verify_sidecar(previous.model, required=True)
    if isinstance(env, VecNormalize):
        if previous.normalization is None:
            raise ValueError(
                f"--resume: {previous.model} has no VecNormalize statistics beside it, but the run "
                "normalises; its checkpoint is incomplete"
            )
        verify_sidecar(previous.normalization, required=True)
        env = VecNormalize.load(str(previous.normalization), env.venv)
        env.training = True
    model = ALGOS[config.algo].load(previous.model, env=env, device=config.device)
    if int(model.num_timesteps) != previous.steps:
        raise ValueError(
            f"--resume: {previous.model} holds a model after {model.num_timesteps:,} env steps, not the "
            f"{previous.steps:,} its checkpoint records"
        )
    model.set_random_seed(config.seed + previous.steps)
    return env, model


def _callbacks(
    config: TrainConfig,
    out: Path,
    done: int,
    seconds_before: tuple[float, float],
    eval_env: VecEnv,
    n_eval_episodes: int,
    tqdm_bar: bool,
    after_eval: BaseCallback | None = None,
) -> tuple[list[BaseCallback], ManifestEvalCallback | None]:
    """A run's callbacks (episode log, thread split, evaluation, checkpoints, progress bar) and its
    evaluator; a run resumed after ``done`` env steps continues its log, evaluations and the
    (learn(), evaluation) ``seconds_before`` spent."""
    episode_file = out / "logs" / "episodes.csv"
    rows = read_episode_log(episode_file, done) if done and episode_file.is_file() else None
    episode_log = EpisodeLogCallback(str(episode_file), rows=rows)
    callbacks: list[BaseCallback] = [episode_log]
    if config.forecast_from_steps:
        callbacks.append(ForecastGateCallback(config.forecast_from_steps))
    if config.workers > 1:
        # the workers own the cores while they step; the update may use torch_threads of them
        callbacks.append(ThreadSplitCallback(collect=1, update=th.get_num_threads()))
    evaluator = None
    if config.eval_freq > 0:
        evaluator = ManifestEvalCallback(
            eval_env,
            n_eval_episodes=n_eval_episodes,
            eval_freq=max(1, config.eval_freq // config.n_envs),
            log_path=str(out / "eval"),
            best_model_save_path=str(out / "best"),
            callback_after_eval=after_eval,
            deterministic=True,
            verbose=config.verbose,
        )
        if done and (out / "eval" / "evaluations.npz").is_file():
            evaluator.restore(out / "eval" / "evaluations.npz", done)
        callbacks.append(evaluator)
    if config.checkpoint_freq > 0:
        callbacks.append(
            RunCheckpointCallback(
                max(1, config.checkpoint_freq // config.n_envs),
                out / "checkpoints",
                seconds_before=seconds_before,
                episode_log=episode_log,
                evaluator=evaluator,
            )
        )
    if tqdm_bar:
        callbacks.append(TqdmCallback())
    return callbacks, evaluator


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
