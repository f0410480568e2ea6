"""rl-zoo3 trains DiLongCrowd-v0 from the shipped hyperparameter file (the `zoo` extra)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

HYPERPARAMS = Path(__file__).resolve().parents[1] / "agents" / "hyperparams" / "ppo.yaml"


def _require_zoo() -> None:
    if importlib.util.find_spec("rl_zoo3") is None:
        message = 'rl-zoo3 is not installed: pip install -e ".[zoo]"'
        if os.environ.get("CI"):
            pytest.fail(message + " (CI installs it, so this is an error, not a skip)")
        pytest.skip(message)


def test_rl_zoo_trains_a_few_hundred_steps_and_saves_the_model(tmp_path: Path) -> None:
    _require_zoo()
    cmd = [
        sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "DiLongCrowd-v0",
        "--gym-packages", "dilong_env", "-conf", str(HYPERPARAMS), "-n", "256", "--eval-freq", "-1",
        "-f", str(tmp_path), "--num-threads", "1", "--seed", "0",
        "--hyperparams", "n_envs:2", "n_steps:128", "batch_size:64",
        "--env-kwargs", 'config:dict(observation=dict(frame="goal"),guidance=dict(type="path"))',
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    run = tmp_path / "ppo" / "DiLongCrowd-v0_1"
    assert (run / "DiLongCrowd-v0.zip").is_file()
    assert (run / "DiLongCrowd-v0" / "vecnormalize.pkl").is_file()  # the file's normalize setting
    assert re.search(r"total_timesteps\s*\|\s*256\b", done.stdout)


def test_the_hyperparameter_file_holds_train_configs_defaults() -> None:
    """The file documents itself as TrainConfig's defaults: they must not drift apart."""
    import yaml

    from agents.train_config import TRAIN_ENV_DEFAULTS, TrainConfig

    text = HYPERPARAMS.read_text()
    params = yaml.safe_load(text)["DiLongCrowd-v0"]
    defaults = TrainConfig()
    for key in ("n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda",
                "clip_range", "ent_coef"):  # fmt: skip
        assert params[key] == getattr(defaults, key), key
    assert params["n_timesteps"] == defaults.total_steps
    curriculum = params["env_wrapper"][0]["agents.curriculum.GoalCurriculum"]
    assert curriculum["start_seconds"] == defaults.curriculum_start_seconds
    assert curriculum["steps"] == defaults.curriculum_steps and curriculum["n_envs"] == defaults.n_envs
    assert f"log_std_init={defaults.log_std_init}" in params["policy_kwargs"]
    assert f"net_arch={defaults.net_arch}" in params["policy_kwargs"]
    assert f"norm_reward={defaults.normalize_reward}" in params["normalize"]
    # the env settings the command line passes, as the comment shows them
    kwargs = ",".join(
        f"{k}=dict({','.join(f'{a}={b!r}' for a, b in v.items())})" for k, v in TRAIN_ENV_DEFAULTS.items()
    )
    assert f"config:dict({kwargs})".replace("'", '"') in text
