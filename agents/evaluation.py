"""Run a policy over a fixed episode manifest and aggregate the navigation measures with bootstrap CIs.

`run_episodes` gives one JSON-ready record per episode (the env's end-of-episode summary plus
steps, return and, in reactive mode, the perturbation of the crowd); `aggregate` turns records
into rates (Wilson intervals) and means (seeded BCa bootstrap intervals over episodes);
`write_episode_results` stores both atomically. `resolve_manifest` and `eval_env_config` are how
``dilong agent eval`` (and the navigation benchmark) find a manifest and build the env for it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from agents.intervals import mean_interval, wilson_interval
from dilong_env.episodes import Episode, validate_manifest
from predictors.atomic import atomic_write_json, atomic_write_text

#: End-of-episode keys of the env's step info that every record carries.
SUMMARY_KEYS: tuple[str, ...] = (
    "success",
    "collision",
    "timeout",
    "time",
    "time_to_goal",
    "path_length",
    "path_length_ratio",
    "min_distance",
    "intimate_share",
    "personal_share",
    "jerk",
    "contacts",
)
#: Extra summary keys copied when the env reports them.
OPTIONAL_SUMMARY_KEYS: tuple[str, ...] = ("max_impact_speed", "max_impulse")

#: Aggregated key -> (record key, which episodes): rates over all episodes, some means over successes.
_RATES = {"success_rate": "success", "collision_rate": "collision", "timeout_rate": "timeout"}
_MEANS_OVER_SUCCESSES = {"time_to_goal": "time_to_goal", "path_length": "path_length"}
_MEANS = ("min_distance", "intimate_share", "personal_share", "jerk")


def _jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays turned into plain Python (non-finite floats -> None)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def resolve_manifest(spec: str | Path) -> Path:
    """``spec`` as a manifest path, or, where no such file exists, the shipped manifest of that name."""
    from dilong_env.manifests import MANIFESTS, manifest_path

    if not Path(spec).exists() and str(spec) in MANIFESTS:
        return manifest_path(str(spec))
    return Path(spec)


def eval_env_config(
    episodes: Sequence[Episode],
    forecast: str,
    data_root: str | None = None,
    mode: str = "replay",
    checkpoint: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    trained_policy: str | Path | None = None,
) -> dict[str, Any]:
    """The env config that evaluates a policy on ``episodes`` with ``forecast`` forecasts.

    Scenes are those of the episodes; ``forecast="none"`` gives the kinematics observation (no
    predictor); ``checkpoint`` is the Di-Long checkpoint of ``forecast="dilong"``; ``overrides``
    are merged over the defaults; ``trained_policy`` (an SB3 .zip or run folder) adds the
    observation and action overrides its training run used, so the env matches the model, and,
    for Di-Long forecasts without a ``checkpoint`` given, the checkpoint it trained with.
    """
    from dilong_env.config import DEFAULT_CONFIG, merge_config

    if trained_policy is not None and forecast == "dilong" and not checkpoint:
        from agents.sb3_policy import trained_forecast_checkpoint

        checkpoint = trained_forecast_checkpoint(trained_policy)

    scenes = sorted({e.scene for e in episodes})
    config: dict[str, Any] = {"scene": scenes, "data_root": data_root, "mode": mode}
    if forecast == "none":
        config |= {"predictor": "none", "observation": {"type": "kinematics"}}
    else:
        config["predictor"] = forecast
    if checkpoint:
        config["predictor_kwargs"] = {"checkpoint": str(checkpoint)}
    config = merge_config(merge_config(DEFAULT_CONFIG, config), overrides or {})
    if trained_policy is not None:
        # a trained policy sees observations shaped as in training: take its run's env overrides
        from agents.sb3_policy import trained_env_overrides

        config = merge_config(config, trained_env_overrides(trained_policy))
    return config


def run_episodes(
    env: Any, policy: Any, episodes: Sequence[Episode], seed: int = 0, progress: bool = True
) -> list[dict[str, Any]]:
    """Run ``policy`` on each episode (``reset(seed=seed + i, options={"episode": e})``); one record each.

    A record holds ``scene``, ``index`` (position in ``episodes``), ``policy``, the `SUMMARY_KEYS`
    of the final step info, ``steps``, ``return`` (sum of rewards) and, in reactive mode,
    ``perturbation``.
    """
    # every episode checked against its scene before the first runs: a bad manifest fails now,
    # naming the episode, not midway through an evaluation
    validate_manifest(episodes, env)
    records = []
    name = getattr(policy, "name", type(policy).__name__)
    for i, episode in enumerate(tqdm(episodes, desc=f"episodes ({name})", disable=not progress, unit="ep")):
        obs, info = env.reset(seed=seed + i, options={"episode": episode})
        policy.reset(env)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy.act(obs, env))
            total += float(reward)
            steps += 1
            done = terminated or truncated
        record: dict[str, Any] = {"scene": episode.scene, "index": i, "policy": name}
        record.update({k: info.get(k) for k in SUMMARY_KEYS})
        record.update({k: info[k] for k in OPTIONAL_SUMMARY_KEYS if k in info})
        record["steps"] = steps
        record["return"] = total
        if "perturbation" in info:
            record["perturbation"] = info["perturbation"]
        records.append(_jsonable(record))
    return records


def _rate(flags: list[bool], level: float) -> tuple[float | None, list[float] | None]:
    if not flags:
        return None, None
    return float(np.mean(flags)), wilson_interval(int(sum(flags)), len(flags), level)


def _mean(
    values: list[float], n_boot: int, seed: int, level: float
) -> tuple[float | None, list[float] | None]:
    if not values:
        return None, None
    return float(np.mean(values)), mean_interval(values, level, seed, n_boot)


def aggregate(
    records: Sequence[dict[str, Any]], n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """Rates and means over episodes, each with ``<key>_ci`` = [lo, hi] (95 %; `agents.intervals`).

    Rates (``success_rate``, ``collision_rate``, ``timeout_rate``) are over all episodes;
    ``time_to_goal`` and ``path_length`` are means over successful episodes; ``min_distance``,
    ``intimate_share``, ``personal_share`` and ``jerk`` over the episodes where they are defined.
    Rates get Wilson score intervals; means a BCa bootstrap over the episodes that enter them,
    seeded by ``seed`` (same records, same seed, same intervals). A statistic without episodes is None, as
    is its interval. Reactive records add ``perturbation``: the mean of each perturbation measure.
    """
    out: dict[str, Any] = {"n_episodes": len(records)}
    for key, field in _RATES.items():
        out[key], out[f"{key}_ci"] = _rate([bool(r[field]) for r in records], level)
    successes = [r for r in records if r.get("success")]
    for key, field in _MEANS_OVER_SUCCESSES.items():
        values = [float(r[field]) for r in successes if r.get(field) is not None]
        out[key], out[f"{key}_ci"] = _mean(values, n_boot, seed, level)
    for key in _MEANS:
        values = [float(r[key]) for r in records if r.get(key) is not None]
        out[key], out[f"{key}_ci"] = _mean(values, n_boot, seed, level)
    perturbed = [r["perturbation"] for r in records if r.get("perturbation")]
    if perturbed:
        keys = sorted({k for p in perturbed for k in p})
        means = {}
        for k in keys:
            values = [float(p[k]) for p in perturbed if p.get(k) is not None]
            means[k] = float(np.mean(values)) if values else None
        out["perturbation"] = means
    return out


def write_episode_results(
    records: Sequence[dict[str, Any]],
    aggregate: dict[str, Any],
    jsonl_path: str | Path,
    json_path: str | Path,
) -> tuple[Path, Path]:
    """Write the records as JSON lines and the aggregate as JSON, each file atomically."""
    lines = "".join(json.dumps(_jsonable(r)) + "\n" for r in records)
    return atomic_write_text(jsonl_path, lines), atomic_write_json(json_path, _jsonable(aggregate))
