"""Train SB3 PPO / SAC agents on `DiLongCrowd-v0` and run them through the planners' evaluator.

``train(TrainConfig(...))`` builds the vectorised training env (``SubprocVecEnv`` for n_envs > 1,
else ``DummyVecEnv``; both under ``VecMonitor``), a ``MultiInputPolicy`` on top of
`agents.features.CrowdFeaturesExtractor`, an ``EvalCallback`` that replays a fixed episode
manifest of held-apart scenes in order (`ManifestEpisodes`), and a ``CheckpointCallback``. A run
folder holds::

    model.zip            the final model (written atomically)
    train_config.json    the TrainConfig, the resolved env configs and library versions
    eval_episodes.json   the evaluation manifest used (replayable with `read_manifest`)
    train_stats.json     timesteps, wall time of learn() and env steps/s
    logs/progress.csv    SB3's logger (plus TensorBoard event files when tensorboard is installed)
    eval/evaluations.npz, best/best_model.zip, checkpoints/model_<steps>_steps.zip

Default train / eval split (`scene_split`): the embedded scene trains on ``synthetic:plaza`` and
evaluates on ``synthetic:plaza-5`` (another seed of the generator, i.e. another "video"); SDD
trains on the TrajNet training videos present under the data root and evaluates on its test
videos (`predictors.data.splits.SDD_TEST_VIDEOS`); inD on recordings 07+ and tests on 00-06.
Evaluation scenes never overlap the training scenes unless ``allow_eval_overlap`` is set.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import logging
import platform
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper, VecMonitor

from agents.features import CrowdFeaturesExtractor
from agents.planners import POLICIES
from agents.residual import ResidualAction, ResidualController
from dilong_env import ENV_ID
from dilong_env.config import DEFAULT_CONFIG, merge_config, validate_config
from dilong_env.episodes import Episode, read_manifest, write_manifest
from predictors.atomic import atomic_path, atomic_write_json
from predictors.data import catalog
from predictors.data.splits import IND_TEST_RECORDINGS, SDD_TEST_VIDEOS, SplitSpec

log = logging.getLogger(__name__)

ENV_NAME = f"dilong_env:{ENV_ID}"
ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC}
#: TrainConfig.forecast -> (env predictor, observation type).
FORECASTS: dict[str, tuple[str, str]] = {
    "none": ("none", "kinematics"),
    "cv": ("cv", "forecast"),
    "cv-sampled": ("cv-sampled", "forecast"),
    "oracle": ("oracle", "forecast"),
    "dilong": ("dilong", "forecast"),
}
#: Env config keys TrainConfig sets itself (so env_config may not override them).
OWNED_KEYS = ("scene", "data_root", "predictor")
#: Held-apart evaluation scene of the embedded dataset (plaza seed 5, the synthetic test "video").
SYNTHETIC_EVAL_SCENE = "synthetic:plaza-5"


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``train_config.json`` in the run folder."""

    algo: str = "ppo"  # "ppo" or "sac"
    forecast: str = "cv"  # "none" (kinematics observation), "cv", "cv-sampled", "oracle", "dilong"
    scenes: list[str] = field(default_factory=lambda: ["synthetic:plaza"])  # scene ids or globs
    eval_scenes: list[str] | None = None  # None = the default held-apart scenes (see `scene_split`)
    eval_episodes: str | None = None  # manifest path; None = generated from eval_scenes
    n_eval_episodes: int = 10  # episodes of a generated eval manifest
    eval_seed: int = 0  # seed of a generated eval manifest (fixed across training seeds)
    eval_freq: int = 20_000  # env steps (all envs together) between evaluations; 0 = none
    checkpoint_freq: int = 50_000  # env steps between checkpoints; 0 = none
    allow_eval_overlap: bool = False  # permit evaluation scenes that are also training scenes
    n_envs: int = 1  # parallel training envs (SubprocVecEnv when > 1)
    start_method: str = "forkserver"  # SubprocVecEnv start method: "forkserver" or "spawn"
    total_steps: int = 200_000  # env steps (PPO rounds up to a whole rollout)
    seed: int = 0
    out: str | None = None  # run folder; None = runs/<algo>-<forecast>-seed<seed>
    features_dim: int = 128  # CrowdFeaturesExtractor output width
    robot_dim: int = 64  # robot-state MLP width
    agent_dim: int = 64  # per-agent encoder width
    forecast_dim: int = 32  # forecast-trajectory MLP width
    obstacle_dim: int = 32  # range-scan MLP width
    net_arch: list[int] = field(default_factory=lambda: [128, 128])  # policy / value (or Q) MLPs
    log_std_init: float = 0.0  # initial log std of the Gaussian policy (in [-1, 1] action units)
    # imitation before RL (agents.pretrain): the planner the policy first imitates (None = none),
    # env steps per round (extra to total_steps), DAgger rounds after plain cloning, fit epochs
    bc_teacher: str | None = None
    bc_steps: int = 10_000
    bc_rounds: int = 0
    bc_epochs: int = 60
    # residual RL (agents.residual): the planner whose action the policy corrects (None = the policy
    # acts alone) and the residual's scale in [-1, 1] action units
    residual: str | None = None
    residual_scale: float = 1.0
    learning_rate: float = 3e-4
    gamma: float = 0.99
    n_steps: int = 512  # PPO: rollout length per env
    batch_size: int = 128  # PPO minibatch / SAC batch
    n_epochs: int = 10  # PPO: epochs per rollout
    buffer_size: int = 50_000  # SAC replay size (a forecast observation is ~10 kB, stored twice)
    learning_starts: int = 1_000  # SAC: random steps before learning
    env_config: dict[str, Any] = field(default_factory=dict)  # overrides of DEFAULT_CONFIG
    data_root: str | None = None  # None = $DILONG_DATA_ROOT (the embedded scene needs none)
    device: str = "auto"
    torch_threads: int | None = 1  # torch CPU threads during train(); None = leave torch's setting
    verbose: int = 0  # SB3 verbosity (1 = stdout logging)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {self.algo!r}")
        if self.forecast not in FORECASTS:
            raise ValueError(f"forecast must be one of {sorted(FORECASTS)}, got {self.forecast!r}")
        if isinstance(self.scenes, str):
            self.scenes = [self.scenes]
        if isinstance(self.eval_scenes, str):
            self.eval_scenes = [self.eval_scenes]
        if not self.scenes:
            raise ValueError("scenes must name at least one scene id or glob")
        if self.start_method not in ("forkserver", "spawn"):
            raise ValueError(f"start_method must be 'forkserver' or 'spawn', got {self.start_method!r}")
        if self.bc_teacher is not None and self.bc_teacher not in POLICIES:
            raise ValueError(f"bc_teacher must be None or one of {sorted(POLICIES)}, got {self.bc_teacher!r}")
        if self.residual is not None and self.residual not in POLICIES:
            raise ValueError(f"residual must be None or one of {sorted(POLICIES)}, got {self.residual!r}")
        if not self.residual_scale > 0:
            raise ValueError(f"residual_scale must be positive, got {self.residual_scale!r}")
        if self.residual is not None and self.bc_teacher is not None:
            raise ValueError(
                "bc_teacher and residual cannot be combined: imitation fits the policy's action, a "
                "residual policy's action is a correction to its planner"
            )
        counts = ("n_envs", "total_steps", "n_eval_episodes", "n_steps", "batch_size", "n_epochs")
        if self.bc_rounds < 0:
            raise ValueError(f"bc_rounds must be at least 0, got {self.bc_rounds}")
        for name in (*counts, "bc_steps", "bc_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be None or at least 1, got {self.torch_threads}")
        clash = sorted(set(OWNED_KEYS) & set(self.env_config))
        if clash:
            raise ValueError(
                f"env_config may not set {clash}: use TrainConfig.scenes, .data_root and .forecast instead"
            )
        obs_type = self.env_config.get("observation", {}).get("type")
        if obs_type is not None and obs_type != FORECASTS[self.forecast][1]:
            raise ValueError(
                f"env_config observation.type {obs_type!r} contradicts forecast {self.forecast!r} "
                f"(which implies {FORECASTS[self.forecast][1]!r})"
            )

    @property
    def run_dir(self) -> Path:
        """The run folder (``out`` or the default name)."""
        return Path(self.out) if self.out else Path("runs") / f"{self.algo}-{self.forecast}-seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ValueError(f"unknown TrainConfig keys {unknown}; known: {sorted(fields)}")
        for name, value in data.items():
            default = fields[name].default
            if value is None or default is dataclasses.MISSING or default is None:
                continue
            # a JSON override of the wrong type must fail here, by name, not deep inside SB3
            number = isinstance(value, int | float) and not isinstance(value, bool)
            expected = type(default)
            ok = {
                bool: isinstance(value, bool),
                int: number and isinstance(value, int),
                float: number,
                str: isinstance(value, str),
            }.get(expected, True)
            if not ok:
                raise ValueError(f"TrainConfig.{name} must be of type {expected.__name__}, got {value!r}")
        return cls(**data)


# --------------------------------------------------------------------------- scenes and env configs
def scene_split(dataset: str, data_root: str | Path | None = None) -> tuple[list[str], list[str]]:
    """Default (train, eval) scene ids of a dataset: plaza / plaza-5, SDD TrajNet train / test, inD."""
    if dataset == "synthetic":
        return ["synthetic:plaza"], [SYNTHETIC_EVAL_SCENE]
    if dataset == "sdd":
        spec = SplitSpec(test=SDD_TEST_VIDEOS, val_fraction=0.0)
    elif dataset == "ind":
        spec = SplitSpec(test=IND_TEST_RECORDINGS, val_fraction=0.0)
    else:
        raise ValueError(f"no default train/eval split for dataset {dataset!r}; pass eval_scenes explicitly")
    ids = catalog.list_scenes(dataset, data_root)
    train, test = spec.select(ids, "train"), spec.select(ids, "test")
    if not train or not test:
        raise ValueError(
            f"{dataset}: the default split needs training and test scenes under the data root; "
            f"found {len(train)} train and {len(test)} test"
        )
    return train, test


def expand_scenes(patterns: list[str], data_root: str | Path | None = None) -> list[str]:
    """Scene ids matched by ids / globs, in order, without duplicates."""
    out: list[str] = []
    for pattern in patterns:
        out += [s for s in catalog.expand_scene_pattern(pattern, data_root) if s not in out]
    return out


def default_eval_scenes(scenes: list[str], data_root: str | Path | None = None) -> list[str]:
    """The held-apart evaluation scenes for training scenes of one dataset (see `scene_split`)."""
    datasets = {s.split(":", 1)[0] for s in scenes}
    if len(datasets) != 1:
        raise ValueError(f"training scenes mix datasets {sorted(datasets)}; pass eval_scenes explicitly")
    return scene_split(datasets.pop(), data_root)[1]


def make_env_config(config: TrainConfig, scenes: list[str]) -> dict[str, Any]:
    """The full, validated env config of a run for the given scenes."""
    predictor, obs_type = FORECASTS[config.forecast]
    owned = {
        "scene": list(scenes),
        "data_root": config.data_root,
        "predictor": predictor,
        "observation": {"type": obs_type},
    }
    env_config = merge_config(merge_config(DEFAULT_CONFIG, config.env_config), owned)
    validate_config(env_config)
    return env_config


def generate_eval_episodes(env_config: dict[str, Any], n: int, seed: int) -> list[Episode]:
    """``n`` episodes drawn with ``seed`` from the env config's scenes and episode protocol."""
    from dilong_env.env import DiLongCrowdEnv

    # the predictor does not affect where episodes start, so skip building forecasts
    cfg = merge_config(env_config, {"predictor": "none", "observation": {"type": "kinematics"}})
    env = DiLongCrowdEnv(config=cfg)
    rng = np.random.default_rng(seed)
    episodes = [dataclasses.replace(env.sample_episode(rng), seed=seed) for _ in range(n)]
    env.close()
    return episodes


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


class VecSuccessInfo(VecEnvWrapper):
    """Copies the env's final ``success`` into ``is_success``, which SB3 logs as the success rate."""

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "success" in info:
                info["is_success"] = bool(info["success"])
        return obs, rewards, dones, infos


def make_vec_env(
    env_config: dict[str, Any],
    n_envs: int = 1,
    start_method: str = "forkserver",
    episodes: list[Episode] | None = None,
    residual: str | None = None,
    residual_scale: float = 1.0,
) -> VecEnv:
    """``VecMonitor`` over ``n_envs`` copies of the env (subprocesses when n_envs > 1).

    ``episodes`` replays a manifest in order (`ManifestEpisodes`); ``residual`` names the planner
    whose action the policy's action corrects (`agents.residual.ResidualAction`).
    """
    if episodes is None and residual is None:
        # gym.make by reference keeps the worker's pickle small and free of this module
        fns = [functools.partial(gym.make, ENV_NAME, config=env_config) for _ in range(n_envs)]
    else:
        make = functools.partial(_wrapped_env, env_config, episodes, residual, residual_scale)
        fns = [make] * n_envs
    venv = SubprocVecEnv(fns, start_method=start_method) if n_envs > 1 else DummyVecEnv(fns)
    return VecMonitor(VecSuccessInfo(venv))


def _wrapped_env(
    env_config: dict[str, Any], episodes: list[Episode] | None, residual: str | None, residual_scale: float
) -> gym.Env:
    env = gym.make(ENV_NAME, config=env_config)
    if episodes is not None:
        env = ManifestEpisodes(env, episodes)
    if residual is not None:
        env = ResidualAction(env, residual, residual_scale)
    return env


# --------------------------------------------------------------------------- callbacks
class ManifestEvalCallback(EvalCallback):
    """``EvalCallback`` that rewinds the eval manifest before each evaluation and times it."""

    eval_seconds: float = 0.0

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return super()._on_step()
        self.eval_env.env_method("rewind")
        start = time.perf_counter()
        result = super()._on_step()
        self.eval_seconds += time.perf_counter() - start
        return result


class TqdmCallback(BaseCallback):
    """A plain tqdm progress bar (SB3's own bar needs ``rich``)."""

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.pbar = tqdm(total=total, unit="step", desc="train", dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


def _has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


# --------------------------------------------------------------------------- training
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
        return PPO("MultiInputPolicy", env, n_steps=config.n_steps, n_epochs=config.n_epochs, **common)
    return SAC(
        "MultiInputPolicy",
        env,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        **common,
    )


def _eval_setup(config: TrainConfig, train_scenes: list[str]) -> tuple[list[Episode], list[str], dict]:
    """(episodes, eval scenes, manifest meta) of a run, checked to be held apart from training."""
    if config.eval_episodes is not None:
        episodes = read_manifest(config.eval_episodes)
        eval_scenes = sorted({e.scene for e in episodes})
    else:
        patterns = config.eval_scenes or default_eval_scenes(train_scenes, config.data_root)
        eval_scenes = expand_scenes(patterns, config.data_root)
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
    train_scenes = expand_scenes(config.scenes, config.data_root)
    episodes, eval_scenes, meta = _eval_setup(config, train_scenes)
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
        env = make_vec_env(env_config, config.n_envs, config.start_method, **residual)
        eval_env = make_vec_env(eval_env_config, 1, episodes=episodes, **residual)
        eval_env.seed(config.eval_seed)
        model = build_model(config, env)
        model.set_logger(configure(str(out / "logs"), formats))
        cloning = _clone(config, env_config, model, progress) if config.bc_teacher else None
        callbacks: list[BaseCallback] = []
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
                    max(1, config.checkpoint_freq // config.n_envs), str(out / "checkpoints"), "model"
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
            "vec_env": f"SubprocVecEnv({config.start_method})" if config.n_envs > 1 else "DummyVecEnv",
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


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
    }


# --------------------------------------------------------------------------- loading and acting
def _model_path(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / "model.zip"
    if not path.is_file():
        raise FileNotFoundError(f"no SB3 model at {path} (expected a run folder or a .zip)")
    return path


def _run_config(model_path: Path) -> dict[str, Any] | None:
    """train_config.json of a model's run (its folder, or the parent for best/ and checkpoints/)."""
    for folder in (model_path.parent, model_path.parent.parent):
        candidate = folder / "train_config.json"
        if candidate.is_file():
            return json.loads(candidate.read_text())
    return None


def _algo_of(model_path: Path) -> str:
    run = _run_config(model_path)
    if run is not None:
        return run["config"]["algo"]
    with zipfile.ZipFile(model_path) as zf:
        data = json.loads(zf.read("data"))
    module = data.get("policy_class", {}).get("__module__", "")
    return "sac" if ".sac." in module else "ppo"


def trained_run_config(path: str | Path) -> dict[str, Any] | None:
    """The training `TrainConfig` (as saved) of a model given by run folder or .zip; None if not saved."""
    run = _run_config(_model_path(path))
    return None if run is None else run.get("config")


def trained_env_overrides(path: str | Path) -> dict[str, Any]:
    """The observation, action and guidance overrides a trained model's run used (so eval envs match it)."""
    run = _run_config(_model_path(path)) or {}
    trained = run.get("config", {}).get("env_config", {})
    return {k: v for k, v in trained.items() if k in ("observation", "action", "guidance")}


def load_policy(path: str | Path, device: str = "auto") -> BaseAlgorithm:
    """Load a trained model from a run folder or a .zip (the algorithm is read from the run)."""
    model_path = _model_path(path)
    return ALGOS[_algo_of(model_path)].load(model_path, device=device)


class SB3Policy:
    """Adapter that runs an SB3 model through the planners' evaluator (``reset(env)``, ``act(obs, env)``)."""

    def __init__(
        self,
        model: BaseAlgorithm,
        name: str = "sb3",
        deterministic: bool = True,
        residual: str | None = None,
        residual_scale: float = 1.0,
    ):
        self.model = model
        self.name = name
        self.deterministic = deterministic
        self.keys = list(model.observation_space.spaces)
        # a residual policy's output is a correction to this planner's action (agents.residual)
        self.residual = None if residual is None else ResidualController(residual, residual_scale)

    @classmethod
    def from_path(cls, path: str | Path, name: str | None = None, device: str = "auto") -> SB3Policy:
        """Load a run folder or .zip; the name defaults to ``<algo>-<forecast>`` of its run."""
        model_path = _model_path(path)
        run = _run_config(model_path)
        config = run["config"] if run else {}
        if name is None:
            name = f"{config['algo']}-{config['forecast']}" if run else model_path.stem
        return cls(
            load_policy(model_path, device=device),
            name=name,
            residual=config.get("residual"),
            residual_scale=config.get("residual_scale", 1.0),
        )

    def reset(self, env: gym.Env) -> None:
        """Check that ``env`` gives the observation keys and shapes the model was trained on."""
        space = env.observation_space.spaces
        wrong = [
            k for k in self.keys if k not in space or space[k].shape != self.model.observation_space[k].shape
        ]
        if wrong:
            expected = {k: self.model.observation_space[k].shape for k in wrong}
            given = {k: space[k].shape for k in space}
            raise ValueError(f"policy {self.name!r} expects observation shapes {expected}; env gives {given}")
        if self.residual is not None:
            self.residual.reset(env)

    def act(self, obs: dict[str, np.ndarray], env: gym.Env | None = None) -> np.ndarray:
        """The model's action for one observation (keys the model lacks, e.g. forecasts, are dropped)."""
        action, _ = self.model.predict({k: obs[k] for k in self.keys}, deterministic=self.deterministic)
        if self.residual is not None:
            return self.residual.action(obs, action)
        return np.asarray(action, np.float32)
