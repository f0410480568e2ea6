"""Saved SB3 runs: load a trained model and run it through the planners' evaluator.

A model is given by its run folder (``<run>/model.zip``) or a ``.zip`` (the final model,
``best/best_model.zip`` or a checkpoint); the run's ``train_config.json`` beside it (or one folder
up) names the algorithm, forecast and residual planner. `SB3Policy` adapts a loaded model to the
planners' ``reset(env)`` / ``act(obs, env)`` interface; `trained_env_overrides` gives the
observation, action and guidance settings an evaluation env must share with training.

A run trained with observation normalisation keeps its VecNormalize statistics beside the
model (``vecnormalize.pkl``; ``best/vecnormalize.pkl``; ``checkpoints/model_vecnormalize_<N>_steps.pkl``)
and the policy applies them to every observation, so a loaded policy acts exactly as it did in
training. A model or statistics file with a ``.sha256`` sidecar is checked against it on load.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from agents.residual import ResidualController
from agents.train_config import ALGOS
from predictors.integrity import verify_sidecar

#: The file of a model's VecNormalize statistics, by the model's file name (else ``vecnormalize.pkl``).
CHECKPOINT_PREFIX = "model_"


def _model_path(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / "model.zip"
    if not path.is_file():
        raise FileNotFoundError(f"no SB3 model at {path} (expected a run folder or a .zip)")
    return path


def _run_config(model_path: Path) -> dict[str, Any] | None:
    """train_config.json of a model's run (its folder, or the parent for best/ and checkpoints/).

    A file that is not a run's config (damaged, another shape, an unknown algorithm) is refused
    with one sentence naming it: its settings decide how the model is loaded and evaluated.
    """
    for folder in (model_path.parent, model_path.parent.parent):
        candidate = folder / "train_config.json"
        if candidate.is_file():
            return _checked_run_config(candidate)
    return None


def _checked_run_config(path: Path) -> dict[str, Any]:
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, OSError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(
            f"{path} is not readable JSON ({reason}); it should be the run's saved config"
        ) from None
    config = run.get("config") if isinstance(run, dict) else None
    if not isinstance(config, dict):
        raise ValueError(f"{path} holds no 'config' object: it is not the train_config.json of a run")
    algo = config.get("algo")
    if algo not in ALGOS:
        raise ValueError(f"{path}: config.algo is {algo!r}, expected one of {sorted(ALGOS)}")
    for key, kind in (("forecast", str), ("env_config", dict), ("residual_scale", (int, float))):
        if (
            key in config
            and not isinstance(config[key], kind)
            and not (key == "residual" and config[key] is None)
        ):
            raise ValueError(f"{path}: config.{key} is {config[key]!r}, of the wrong type")
    residual = config.get("residual")
    if residual is not None and not isinstance(residual, str):
        raise ValueError(f"{path}: config.residual is {residual!r}, expected a planner name or null")
    keys = config.get("normalize_obs_keys", [])
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise ValueError(f"{path}: config.normalize_obs_keys is {keys!r}, expected a list of key names")
    return run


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


#: The env settings a trained policy's inputs and outputs mean something in: an eval env must share
#: them (the observation layout and frame, the action type and limits, the guidance, the step rate).
TRAINED_ENV_SECTIONS = ("observation", "action", "guidance")
TRAINED_ENV_KEYS = ("policy_hz",)


def trained_env_overrides(path: str | Path) -> dict[str, Any]:
    """The observation, action and guidance overrides a trained model's run used (so eval envs match it)."""
    run = _run_config(_model_path(path)) or {}
    # the full env config the run trained in (its env_config over TRAIN_ENV_DEFAULTS); runs that
    # predate it recorded only their own overrides
    trained = run.get("env_config") or run.get("config", {}).get("env_config", {})
    return {k: v for k, v in trained.items() if k in (*TRAINED_ENV_SECTIONS, *TRAINED_ENV_KEYS)}


def trained_forecast_checkpoint(path: str | Path) -> str | None:
    """The Di-Long checkpoint (a path or shipped name) a model's run forecast with
    (`agents.envs.forecast_checkpoint`); None if it had no Di-Long forecasts or recorded no env.

    Training pins the shipped default by name (`agents.envs.make_env_config`), so an evaluation
    keeps showing a policy the forecasts it learnt on after the package's default changes.
    """
    from agents.envs import forecast_checkpoint

    run = _run_config(_model_path(path)) or {}
    return forecast_checkpoint(run.get("env_config") or {})


def _flat(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out |= _flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def env_mismatch(trained_env: dict[str, Any] | None, env_config: dict[str, Any]) -> str | None:
    """The first setting of `TRAINED_ENV_SECTIONS` / `TRAINED_ENV_KEYS` where an env differs from
    the env a policy was trained in, as ``"key: trained X, env Y"``; None when they agree (or the
    run did not record its env)."""
    if not trained_env:
        return None
    picked = {k: trained_env[k] for k in (*TRAINED_ENV_SECTIONS, *TRAINED_ENV_KEYS) if k in trained_env}
    now = _flat({k: env_config.get(k) for k in picked})
    for key, value in _flat(picked).items():
        if key in now and now[key] != value:
            return f"{key}: trained {value!r}, env {now[key]!r}"
    return None


def load_policy(path: str | Path, device: str = "auto") -> BaseAlgorithm:
    """Load a trained model from a run folder or a .zip (the algorithm is read from the run)."""
    model_path = _model_path(path)
    verify_sidecar(model_path, required=False)  # a model from elsewhere has none; zip CRCs still apply
    algo = _algo_of_or_refuse(model_path)
    try:
        return ALGOS[algo].load(model_path, device=device)
    except (
        Exception
    ) as exc:  # SB3 and torch raise many types for a damaged zip (AssertionError, OSError, ...)
        reason = str(exc).splitlines()[0] if str(exc) else ""
        raise ValueError(
            f"{model_path} is not a readable SB3 model ({type(exc).__name__}: {reason}); expected the "
            "model.zip of a `dilong agent train` run"
        ) from None


def _algo_of_or_refuse(model_path: Path) -> str:
    try:
        return _algo_of(model_path)
    except ValueError:
        raise
    except Exception as exc:  # a damaged zip without a run config beside it
        reason = str(exc).splitlines()[0] if str(exc) else ""
        raise ValueError(
            f"{model_path} is not a readable SB3 model ({type(exc).__name__}: {reason})"
        ) from None


def normalization_path(model_path: str | Path) -> Path:
    """Where the VecNormalize statistics of a saved model are (they may not exist)."""
    model_path = _model_path(model_path)
    stem = model_path.stem
    if stem.startswith(CHECKPOINT_PREFIX) and stem.endswith("_steps"):  # CheckpointCallback's names
        return model_path.with_name(f"{CHECKPOINT_PREFIX}vecnormalize_{stem[len(CHECKPOINT_PREFIX) :]}.pkl")
    return model_path.with_name("vecnormalize.pkl")


def load_normalization(model_path: str | Path, model: BaseAlgorithm, run: dict | None) -> VecNormalize | None:
    """The observation statistics a model was trained with (None if its run normalised none).

    A run that normalised observations but whose statistics file is missing, unreadable or made
    for other observations is refused with one sentence naming the file.
    """
    keys = list((run or {}).get("config", {}).get("normalize_obs_keys") or [])
    if not keys:
        return None
    path = normalization_path(model_path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: the run normalised observations {keys}, so its policy cannot act without "
            "the statistics saved beside the model"
        )
    # required: the statistics are a pickle, where one flipped bit is a silently different number;
    # every run that normalises writes vecnormalize.pkl.sha256 beside it
    verify_sidecar(path, required=True)
    try:
        with open(path, "rb") as fh:
            stats = pickle.load(fh)
    except Exception as exc:  # pickle raises many types for a damaged file
        reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        raise ValueError(f"{path} is not readable VecNormalize statistics ({reason})") from None
    if not isinstance(stats, VecNormalize):
        raise ValueError(f"{path} holds a {type(stats).__name__}, not VecNormalize statistics")
    if stats.observation_space != model.observation_space or list(stats.norm_obs_keys or []) != keys:
        raise ValueError(
            f"{path} was saved for other observations than the model's (keys {stats.norm_obs_keys} vs "
            f"{keys}, or other shapes): it belongs to another run"
        )
    return stats


class SB3Policy:
    """Adapter that runs an SB3 model through the planners' evaluator (``reset(env)``, ``act(obs, env)``)."""

    def __init__(
        self,
        model: BaseAlgorithm,
        name: str = "sb3",
        deterministic: bool = True,
        residual: str | None = None,
        residual_scale: float = 1.0,
        normalization: VecNormalize | None = None,
        trained_env: dict[str, Any] | None = None,
    ):
        self.model = model
        self.normalization = normalization
        self.name = name
        #: the full env config of the training run (None if unknown): `reset` refuses an env whose
        #: observation, action or guidance settings differ, which shapes alone would not reveal
        self.trained_env = trained_env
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
        model = load_policy(model_path, device=device)
        return cls(
            model,
            name=name,
            residual=config.get("residual"),
            residual_scale=config.get("residual_scale", 1.0),
            normalization=load_normalization(model_path, model, run),
            trained_env=run.get("env_config") if run else None,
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
        env_config = getattr(getattr(env, "unwrapped", env), "config", None)
        differs = env_mismatch(self.trained_env, env_config) if isinstance(env_config, dict) else None
        if differs:
            raise ValueError(
                f"policy {self.name!r} was trained in another env setting ({differs}); evaluate it with its "
                "training run's observation, action and guidance settings (dilong agent eval applies them)"
            )
        if self.residual is not None:
            self.residual.reset(env)

    def model_input(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """An env observation as the model reads it: only its keys, normalised as in training."""
        seen = {k: obs[k] for k in self.keys}
        if self.normalization is not None:
            seen = self.normalization.normalize_obs(seen)
        return seen

    def act(self, obs: dict[str, np.ndarray], env: gym.Env | None = None) -> np.ndarray:
        """The model's action for one observation (keys the model lacks, e.g. forecasts, are dropped)."""
        action, _ = self.model.predict(self.model_input(obs), deterministic=self.deterministic)
        if self.residual is not None:
            return self.residual.action(obs, action)
        return np.asarray(action, np.float32)
