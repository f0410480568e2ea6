"""Property-based fuzzing of `DiLongCrowdEnv` (Hypothesis): configs, actions, determinism, check_env.

Every observation lies in the observation space and is finite, rewards and info numbers are finite,
invalid actions (NaN, inf, wrong shapes or dtypes) are refused with a ValueError that changes
nothing, the same seed and actions give the same episode in a fresh env, and invalid configs are
refused naming the key. The oracles and generators are `benchmarks.fuzz`'s (its long profile runs
them at scale). Profiles: ``DILONG_FUZZ=ci`` (default: a few examples, short episodes) or
``DILONG_FUZZ=long``; no example database is written (``database=None``).
"""

from __future__ import annotations

import copy
import math
import os
import random
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks import fuzz
from dilong_env.config import CHOICES, DEFAULT_CONFIG, FREE_FORM, NULLABLE, ConfigError
from dilong_env.env import DiLongCrowdEnv

_COMMON = {"deadline": None, "database": None, "suppress_health_check": list(HealthCheck), "print_blob": True}
settings.register_profile("dilong-ci", max_examples=6, derandomize=True, **_COMMON)
settings.register_profile("dilong-long", max_examples=200, **_COMMON)
LONG = os.environ.get("DILONG_FUZZ") == "long"
PROFILE = settings.get_profile("dilong-long" if LONG else "dilong-ci")
FEW = settings(PROFILE, max_examples=PROFILE.max_examples if LONG else 3)
MANY = settings(PROFILE, max_examples=PROFILE.max_examples * 3 if LONG else 30)

# --------------------------------------------------------------------------- strategies
choices = st.fixed_dictionaries({k: st.sampled_from(v) for k, v in fuzz.ENV_GRID.items()})
sizes = st.fixed_dictionaries(
    {
        "n_agents": st.integers(1, 10),
        "samples": st.integers(1, 4),
        "horizon": st.integers(1, 30),
        "forecast_samples": st.integers(1, 6),
        "n_rays": st.sampled_from((0, 1, 8, 32)),
        "max_time": st.sampled_from((2.0, 4.0)),
        "allow_reverse": st.booleans(),
        "terminate_on_collision": st.booleans(),
        "interval": st.sampled_from((0.5, 1.0, 2.0)),
    }
)
finite = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)
dtypes = st.sampled_from((np.float16, np.float32, np.float64, np.int8, np.int64, np.uint8))
good_actions = st.one_of(
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)).map(lambda t: np.array(t, np.float32)),
    st.tuples(finite, finite).map(np.array),
    st.sampled_from(fuzz.ODD_ACTIONS),
)
non_finite = st.sampled_from((math.nan, math.inf, -math.inf))
bad_actions = st.one_of(
    st.sampled_from(fuzz.BAD_ACTIONS),
    st.tuples(non_finite, st.floats(-10, 10), st.sampled_from((np.float16, np.float32, np.float64))).map(
        lambda t: np.array([t[0], t[1]], t[2])
    ),
    st.tuples(st.sampled_from(((), (1,), (3,), (2, 2), (1, 2), (0,))), dtypes).map(lambda t: np.zeros(*t)),
)
actions = st.lists(st.one_of(good_actions, good_actions, good_actions, bad_actions), min_size=1, max_size=20)
seeds = st.integers(0, 2**31 - 1)


def _check_episode(config: dict, seed: int, acts: list) -> None:
    """The env's contract on one episode, and the same episode again from the valid actions alone."""
    prints, problem = fuzz.rollout(DiLongCrowdEnv(config=config), seed, acts)
    assert problem is None, problem
    clean = [a for a in acts if fuzz.action_is_valid(a)]
    again, problem = fuzz.rollout(DiLongCrowdEnv(config=config), seed, clean)
    assert problem is None, problem
    assert again == prints, "refused actions changed the episode, or the same seed gave another one"


# --------------------------------------------------------------------------- 1. the embedded plaza
@PROFILE
@given(choice=choices, size=sizes, acts=actions, seed=seeds)
def test_plaza_steps_stay_in_space_finite_and_replay_identically(
    choice: dict, size: dict, acts: list, seed: int
) -> None:
    _check_episode(fuzz.env_config(choice, size), seed, acts)


@FEW
@given(choice=choices, size=sizes, acts=actions, seed=seeds)
def test_sdd_steps_stay_in_space_finite_and_replay_identically(
    data_root: Path, choice: dict, size: dict, acts: list, seed: int
) -> None:
    scene = "sdd:hyang/video8" if choice["protocol"] == "replace" else "sdd:hyang/video9"
    _check_episode(fuzz.env_config({**choice, "scene": scene, "data_root": data_root}, size), seed, acts)


@PROFILE
@given(choice=choices, size=sizes, seed=seeds, bad=st.lists(bad_actions, min_size=1, max_size=4))
def test_bad_actions_are_value_errors_that_change_nothing(
    choice: dict, size: dict, seed: int, bad: list
) -> None:
    env = DiLongCrowdEnv(config=fuzz.env_config(choice, size))
    env.reset(seed=seed)
    for action in bad:
        with pytest.raises(ValueError, match="action"):
            env.step(action)
    mine = env.step(np.array([0.3, -0.2]))
    other = DiLongCrowdEnv(config=fuzz.env_config(choice, size))
    other.reset(seed=seed)
    assert fuzz.fingerprint(mine) == fuzz.fingerprint(other.step(np.array([0.3, -0.2])))


def test_the_same_env_replays_an_episode_after_others() -> None:
    env = DiLongCrowdEnv(config=fuzz.env_config({k: v[0] for k, v in fuzz.ENV_GRID.items()}))
    acts = fuzz.random_actions(random.Random(3), 15)
    first, problem = fuzz.rollout(env, 11, acts)
    assert problem is None, problem
    fuzz.rollout(env, 12, acts)
    again, problem = fuzz.rollout(env, 11, acts)
    assert problem is None and again == first


# --------------------------------------------------------------------------- 2. check_env
GRID_POINTS = [
    ("replay", "cv", "holonomic", "forecast", "world", "direct", "long", "replace"),
    ("reactive", "cv-sampled", "unicycle", "forecast", "robot", "path", "short", "random"),
    ("replay", "none", "unicycle", "kinematics", "world", "direct", "long", "random"),
]


@pytest.mark.parametrize("point", GRID_POINTS, ids=lambda p: "-".join(p[:4]))
def test_gymnasium_check_env_passes_without_warnings(point: tuple[str, ...]) -> None:
    from gymnasium.utils.env_checker import check_env

    choice = dict(zip(fuzz.ENV_GRID, point, strict=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(DiLongCrowdEnv(config=fuzz.env_config(choice, {"n_rays": 4})), skip_render_check=True)


# --------------------------------------------------------------------------- 3. invalid configs
def _leaves(node: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for key, value in node.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and path not in FREE_FORM:
            out += _leaves(value, f"{path}.")
        else:
            out.append((path, value))
    return out


LEAVES = _leaves(DEFAULT_CONFIG)
#: Huge integers would make the env allocate observation boxes of that size: not drawn.
WRONG_VALUES = st.one_of(
    st.sampled_from([v for v in fuzz.ODD_VALUES if not (isinstance(v, int) and abs(v) > 100)]),
    st.text(max_size=4),
    st.integers(-3, 3),
    st.floats(allow_nan=True, allow_infinity=True, width=32),
)


def _definitely_invalid(path: str, default: Any, value: Any) -> bool:
    """Whether `validate_config` must refuse ``value`` at ``path`` (by type, finiteness or choice)."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if path in FREE_FORM:
        return path == "scene" and not (isinstance(value, str) and value) and not isinstance(value, list)
    if isinstance(default, bool):
        return not isinstance(value, bool)
    if isinstance(default, int | float):
        if (
            not number
            or not math.isfinite(value)
            or (isinstance(default, int) and not isinstance(value, int))
        ):
            return True
        return False
    if value is None:
        return path not in NULLABLE
    if isinstance(default, str) or path in NULLABLE:
        return not isinstance(value, str) or (path in CHOICES and value not in CHOICES[path])
    return False


def _set(config: dict, path: str, value: Any) -> dict:
    out = copy.deepcopy(config)
    node = out
    *parents, leaf = path.split(".")
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value
    return out


@MANY
@given(leaf=st.sampled_from(LEAVES), value=WRONG_VALUES)
def test_wrong_config_values_are_refused_naming_the_key(leaf: tuple[str, Any], value: Any) -> None:
    path, default = leaf
    config = _set({"forecast": {"cache": False}}, path, value)
    try:
        DiLongCrowdEnv(config=config)
    except fuzz.cli_errors() as exc:
        assert "\n" not in str(exc)
        if isinstance(exc, ConfigError) and path != "predictor_kwargs":
            assert path.split(".")[-1] in str(exc), f"{exc} does not name {path}"
        return
    assert not _definitely_invalid(path, default, value), f"config {path}={value!r} was accepted"


@MANY
@given(
    where=st.sampled_from(["", "robot.", "observation.", "episode.", "reward."]),
    key=st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8),
)
def test_unknown_config_keys_are_refused_naming_them(where: str, key: str) -> None:
    known = {p for p, _ in LEAVES} | {p.split(".")[0] for p, _ in LEAVES}
    if f"{where}{key}" in known:
        return
    with pytest.raises(ConfigError, match=key):
        DiLongCrowdEnv(config=_set({}, f"{where}{key}", 1))


# --------------------------------------------------------------------------- 4. bugs found
@pytest.mark.parametrize(
    "bad",
    [{"predictor": "bogus"}, {"observation": {"horizon_steps": 31}}, {"predictor_kwargs": {"zzz": 1}}],
    ids=["unknown-predictor", "horizon-past-the-predictor", "predictor-kwargs"],
)
def test_a_refused_reset_config_leaves_the_env_as_it_was(bad: dict) -> None:
    config = {"forecast": {"cache": False}, "episode": {"max_time": 20.0}}
    acts = [np.array([0.5, 0.2])] * 5
    reference, _ = fuzz.rollout(DiLongCrowdEnv(config=config), 0, acts)
    env = DiLongCrowdEnv(config=config)
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"config": bad})
    after, problem = fuzz.rollout(env, 0, acts)
    assert problem is None and after == reference
