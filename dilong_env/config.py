"""The env's configuration: a documented default dict, merged with user overrides and validated.

As in highway-env, ``DiLongCrowdEnv.default_config()`` returns the dict below; ``gymnasium.make(
"DiLongCrowd-v0", config={...})`` and ``reset(options={"config": {...}})`` merge overrides into
it. Unknown keys and values of the wrong type or range are rejected with the key's full path;
``predictor_kwargs`` a predictor's constructor does not take are rejected by `build_predictor`,
naming the key and the arguments it accepts.
"""

from __future__ import annotations

import copy
import inspect
import re
from collections.abc import Mapping
from typing import Any

#: Units: metres, seconds, radians; speeds in m/s, accelerations in m/s^2.
DEFAULT_CONFIG: dict[str, Any] = {
    # Scene id ("synthetic:plaza", "sdd:gates/video2", "ind:07"), a glob ("sdd:gates/*") or a list of
    # them; each episode samples one scene with the env's RNG.
    "scene": "synthetic:plaza",
    "data_root": None,  # folder of the datasets; None = $DILONG_DATA_ROOT
    "mode": "replay",  # "replay": pedestrians follow the recording; "reactive": they avoid the robot
    "physics_hz": 20.0,  # pymunk steps per second
    "policy_hz": 5.0,  # env steps (actions) per second; physics_hz must be a multiple
    "robot": {
        "radius": 0.3,  # m
        "preferred_speed": 1.2,  # m/s, used by the scripted policies and the time limit
    },
    "action": {
        "type": "holonomic",  # "holonomic": (vx, vy); "unicycle": (v, omega); both in [-1, 1]
        "max_speed": 1.5,  # m/s
        "max_acceleration": 2.0,  # m/s^2 (speed change limit per step)
        "max_angular_speed": 2.0,  # rad/s (unicycle)
        "allow_reverse": False,  # unicycle: may v be negative
    },
    "observation": {
        "type": "forecast",  # "forecast" (default) or "kinematics" (no forecasts)
        "n_agents": 8,  # N nearest agents observed (zero-padded and masked)
        "samples": 5,  # S forecast samples per agent in the observation
        "horizon_steps": 30,  # H forecast steps in the observation (<= predictor's K_f)
        "frame": "world",  # "world": world axes centred on the robot; "robot": rotated by heading;
        # "goal": x toward the observed goal (the waypoint with path guidance), as CrowdNav's rotate()
        "max_distance": 20.0,  # m, agents farther than this are not observed
        "n_rays": 32,  # range-scan rays to static obstacles and walls (0: no "obstacles" key)
        "ray_range": 5.0,  # m, the scan's reach (ranges are capped here)
    },
    "guidance": {
        "type": "direct",  # "direct": the observation's goal offset is the goal; "path": a waypoint on
        # the shortest free-space path to it (dilong_env.guidance), and progress is path distance
        "cell_size": 0.25,  # m, grid of the path search
        "lookahead": 2.0,  # m toward the farthest path point in sight: the observed waypoint
        "sight": 8.0,  # m along the path within which that point is sought
        "inflation": 1.0,  # m: the path keeps this far from obstacles where it can (a costmap's inflation)
        "inflation_cost": 3.0,  # extra cost per metre of path right at an obstacle, falling to 0 at inflation
    },
    "predictor": "cv",  # "none", "cv", "cv-sampled", "linear", "oracle", "dilong"
    "predictor_kwargs": {},  # extra constructor arguments (e.g. {"checkpoint": "..."} for dilong)
    "forecast": {
        "setting": "long",  # "long": 1 fps, 5 observed + 30 predicted; "short": 2.5 fps, 8 + 12
        "interval": 1.0,  # s between forecast updates
        "samples": 20,  # S drawn from the predictor (the observation keeps the first S_obs)
        "cache": True,  # replay mode: reuse forecasts across episodes, cached on disk
        "cache_dir": None,  # None = $DILONG_CACHE_DIR or ~/.cache/dilong
        "seed": 0,  # seed of cached forecasts (they must not depend on the episode)
    },
    "reactive": {
        "trigger_distance": 2.5,  # m, a pedestrian starts avoiding the robot this close
        "release_distance": 4.0,  # m, and may rejoin its recording beyond this
    },
    "episode": {
        "protocol": "replace",  # "replace": the robot takes a recorded pedestrian's place; "random"
        "min_track_duration": 10.0,  # s, shortest pedestrian track the robot may replace
        "min_displacement": 5.0,  # m, shortest start-goal distance
        "goal_radius": 0.5,  # m, success when the robot centre is this close to the goal
        "time_limit_factor": 2.0,  # truncation at factor x the replaced pedestrian's own time
        "max_time": 120.0,  # s, cap of the time limit (and the limit of "random" episodes)
        "terminate_on_collision": True,  # end the episode at the first collision
    },
    "reward": {
        "progress": 1.0,  # per metre of progress toward the goal
        "goal": 10.0,  # on reaching the goal
        "collision": -10.0,  # on the first contact with an agent or obstacle
        "discomfort": -0.5,  # per second spent closer than discomfort_distance to a pedestrian
        "discomfort_distance": 0.5,  # m, surface-to-surface
        # per second x (1 - gap / proximity_distance) while the nearest pedestrian's surface is
        # closer than proximity_distance: a penalty that grows as the gap shrinks (CrowdNav's
        # discomfort shape), so being nearer is always worse; 0 = off
        "proximity": 0.0,
        "proximity_distance": 1.0,  # m, surface-to-surface
        "time": -0.05,  # per second
        "forecast_intrusion": 0.0,  # per second times the share of forecast samples within intrusion_radius
        "intrusion_radius": 0.6,  # m, around the robot, at the forecast's next step
        # per second x (1 - t / collision_course_horizon) for the agent met soonest (t) within the
        # radii plus collision_course_margin at constant velocities: a time-to-collision cost; 0 = off
        "collision_course": 0.0,
        "collision_course_horizon": 2.0,  # s
        "collision_course_margin": 0.1,  # m, added to the two radii
    },
    "render": {"width": 800, "tail_seconds": 3.0},
}

#: Allowed values of string options, by key path.
CHOICES: dict[str, tuple[str, ...]] = {
    "mode": ("replay", "reactive"),
    "action.type": ("holonomic", "unicycle"),
    "observation.type": ("forecast", "kinematics"),
    "observation.frame": ("world", "robot", "goal"),
    "guidance.type": ("direct", "path"),
    "forecast.setting": ("long", "short"),
    "episode.protocol": ("replace", "random"),
}
#: Keys whose value may be None (or of the default's type).
NULLABLE = {"data_root", "forecast.cache_dir"}
#: Keys whose value is free-form (not checked against the default's structure).
FREE_FORM = {"predictor_kwargs", "scene"}


class ConfigError(ValueError):
    """A configuration key is unknown or its value is invalid."""


def merge_config(
    base: Mapping[str, Any], overrides: Mapping[str, Any] | None, path: str = ""
) -> dict[str, Any]:
    """Deep-merge ``overrides`` into a copy of ``base``, rejecting keys ``base`` does not have."""
    out = copy.deepcopy(dict(base))
    for key, value in (overrides or {}).items():
        full = f"{path}{key}"
        if key not in out:
            raise ConfigError(f"unknown config key {full!r}; known keys here: {', '.join(sorted(out))}")
        if isinstance(out[key], dict) and full not in FREE_FORM:
            if not isinstance(value, Mapping):
                raise ConfigError(f"config {full!r} must be a mapping, got {type(value).__name__}")
            out[key] = merge_config(out[key], value, path=f"{full}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def validate_config(config: Mapping[str, Any]) -> None:
    """Check types, ranges and choices against `DEFAULT_CONFIG`; raise `ConfigError` naming the key."""
    _check_types(DEFAULT_CONFIG, config, "")
    for key, choices in CHOICES.items():
        value = _get(config, key)
        if value not in choices:
            raise ConfigError(f"config {key!r} must be one of {choices}, got {value!r}")
    kwargs = config["predictor_kwargs"]
    if not isinstance(kwargs, Mapping) or not all(isinstance(k, str) for k in kwargs):
        raise ConfigError(
            f"config 'predictor_kwargs' must be a mapping of argument names to values, got {kwargs!r}"
        )
    clash = sorted(set(kwargs) & set(SETTING_ARGUMENTS))
    if clash:
        raise ConfigError(f"config 'predictor_kwargs' cannot set {clash}: they come from 'forecast.setting'")
    scene = config["scene"]
    if not (isinstance(scene, str) and scene) and not (
        isinstance(scene, list | tuple) and scene and all(isinstance(s, str) and s for s in scene)
    ):
        raise ConfigError(
            f"config 'scene' must be a scene id, a glob or a non-empty list of them, got {scene!r}"
        )
    positive = [
        "physics_hz",
        "policy_hz",
        "robot.radius",
        "robot.preferred_speed",
        "action.max_speed",
        "action.max_acceleration",
        "action.max_angular_speed",
        "observation.max_distance",
        "guidance.cell_size",
        "guidance.lookahead",
        "guidance.sight",
        "forecast.interval",
        "episode.goal_radius",
        "episode.time_limit_factor",
        "episode.max_time",
        "reward.discomfort_distance",
        "reward.proximity_distance",
        "reward.intrusion_radius",
        "reward.collision_course_horizon",
        "reactive.trigger_distance",
        "reactive.release_distance",
    ]
    for key in positive:
        value = _get(config, key)
        if not value > 0:
            raise ConfigError(f"config {key!r} must be positive, got {value!r}")
    for key in ("guidance.inflation", "guidance.inflation_cost", "reward.collision_course_margin"):
        if _get(config, key) < 0:
            raise ConfigError(f"config {key!r} must be >= 0, got {_get(config, key)!r}")
    if config["observation"]["n_rays"] < 0:
        raise ConfigError(f"config 'observation.n_rays' must be >= 0, got {config['observation']['n_rays']}")
    if not config["observation"]["ray_range"] > 0:
        raise ConfigError(
            f"config 'observation.ray_range' must be positive, got {config['observation']['ray_range']}"
        )
    for key in (
        "observation.n_agents",
        "observation.samples",
        "observation.horizon_steps",
        "forecast.samples",
    ):
        if _get(config, key) < 1:
            raise ConfigError(f"config {key!r} must be at least 1, got {_get(config, key)!r}")
    if config["observation"]["samples"] > config["forecast"]["samples"]:
        raise ConfigError(
            f"config 'observation.samples' ({config['observation']['samples']}) cannot exceed "
            f"'forecast.samples' ({config['forecast']['samples']})"
        )
    ratio = config["physics_hz"] / config["policy_hz"]
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError(
            f"config 'physics_hz' ({config['physics_hz']}) must be a whole multiple of 'policy_hz' "
            f"({config['policy_hz']})"
        )
    if config["reactive"]["release_distance"] < config["reactive"]["trigger_distance"]:
        raise ConfigError("config 'reactive.release_distance' must be >= 'reactive.trigger_distance'")


#: Predictor arguments the env fills from ``forecast.setting`` (not settable in predictor_kwargs).
SETTING_ARGUMENTS = ("fps", "obs_len", "pred_len")
#: Predictors whose registered factory is a lazy ``**kwargs`` wrapper: the class it builds.
_LAZY_PREDICTORS = {"dilong": ("predictors.dilong.serving", "DiLongPredictor")}
#: How Python words a call whose arguments do not fit the signature.
_CALL_MISMATCH = re.compile(
    r"unexpected keyword argument|missing \d+ required|takes \d+ positional|got multiple values|"
    r"takes no arguments|positional-only"
)


def build_predictor(name: str, setting: Any, kwargs: Mapping[str, Any]):
    """``make_predictor(name, setting=setting, **kwargs)``, with arguments that do not fit its
    constructor refused as a `ConfigError` naming ``predictor_kwargs`` and the accepted arguments.
    """
    from predictors.registry import make_predictor

    try:
        return make_predictor(name, setting=setting, **kwargs)
    except TypeError as exc:
        if not _CALL_MISMATCH.search(str(exc)):
            raise  # a TypeError inside the constructor: a bug, not the config's
        accepted = [a for a in predictor_arguments(name) if a not in SETTING_ARGUMENTS]
        raise ConfigError(
            f"config 'predictor_kwargs' {dict(kwargs)!r} does not fit predictor {name!r} ({exc}); "
            f"it accepts: {', '.join(accepted) if accepted else 'no extra arguments'}"
        ) from None


def predictor_arguments(name: str) -> list[str]:
    """Keyword arguments a registered predictor's constructor takes (including fps, obs_len, pred_len)."""
    import importlib

    from predictors import registry

    target = registry._FACTORIES.get(name)  # the registry has no public accessor of factories
    if name in _LAZY_PREDICTORS:
        module, attr = _LAZY_PREDICTORS[name]
        target = getattr(importlib.import_module(module), attr)
    if target is None:
        return []
    try:
        params = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):
        return []
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return [p.name for p in params if p.kind in kinds and p.name != "self"]


def _check_types(reference: Mapping[str, Any], config: Mapping[str, Any], path: str) -> None:
    for key, default in reference.items():
        full = f"{path}{key}"
        if key not in config:
            raise ConfigError(f"config {full!r} is missing")
        value = config[key]
        if full in FREE_FORM:
            continue
        if isinstance(default, dict):
            _check_types(default, value, f"{full}.")
        elif value is None and (full in NULLABLE):
            continue
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"config {full!r} must be true or false, got {value!r}")
        elif isinstance(default, int | float) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"config {full!r} must be a number, got {value!r}")
            if value != value or value in (float("inf"), float("-inf")):
                raise ConfigError(f"config {full!r} must be finite, got {value!r}")
            if isinstance(default, int) and not isinstance(value, int):
                raise ConfigError(f"config {full!r} must be an integer, got {value!r}")
        elif isinstance(default, str) or (default is None and full in NULLABLE):
            if not isinstance(value, str):
                raise ConfigError(f"config {full!r} must be a string, got {value!r}")


def _get(config: Mapping[str, Any], dotted: str) -> Any:
    value: Any = config
    for part in dotted.split("."):
        value = value[part]
    return value
