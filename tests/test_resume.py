"""Resuming an SB3 training run: a finished run trains further, a killed one goes on from its newest
checkpoint with its logs continued, a resumed segment is reproducible, and what may not resume is
refused by name."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import PPO

from agents.curriculum import GoalCurriculum
from agents.train import latest_checkpoint, train
from agents.train_config import TrainConfig
from benchmarks.cli.main import main
from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import read_manifest, write_manifest
from predictors.integrity import ChecksumError
from tests.test_learning import SMALL_NET, _near_goal_episode

ROLLOUT = 256  # 4 envs x 64 steps


def _config(tmp_path: Path, steps: int, **overrides) -> TrainConfig:
    manifest = tmp_path / "one.json"
    if not manifest.is_file():
        write_manifest(manifest, [_near_goal_episode()])
    fields = dict(
        forecast="none", n_envs=4, n_steps=64, batch_size=64, n_epochs=2, total_steps=steps,
        train_episodes=str(manifest), eval_episodes=str(manifest), allow_eval_overlap=True,
        eval_freq=ROLLOUT, checkpoint_freq=ROLLOUT, out=str(tmp_path / "run"), seed=0,
        normalize_obs_keys=["robot"], env_config={"episode": {"protocol": "random"}}, **SMALL_NET,
    )  # fmt: skip
    return TrainConfig(**{**fields, **overrides})


def _episode_steps(run: Path) -> list[int]:
    with open(run / "logs" / "episodes.csv", newline="") as f:
        return [int(row["timesteps"]) for row in csv.DictReader(f)]


def _stats(run: Path) -> dict:
    return json.loads((run / "train_stats.json").read_text())


def _kill_after_checkpoint(run: Path, steps: int) -> None:
    """What a kill leaves: no final model or stats, and no checkpoint after ``steps``."""
    for name in (
        "model.zip",
        "model.zip.sha256",
        "vecnormalize.pkl",
        "vecnormalize.pkl.sha256",
        "train_stats.json",
    ):
        (run / name).unlink(missing_ok=True)
    for path in (run / "checkpoints").iterdir():
        if int(path.name.split("_")[-2]) > steps:
            path.unlink()


def test_a_finished_run_trains_further_and_its_logs_continue(tmp_path: Path) -> None:
    run = train(_config(tmp_path, 2 * ROLLOUT), progress=False)
    first = _stats(run)
    before = _episode_steps(run)
    assert first["resumed_from"] is None and latest_checkpoint(run).steps == 2 * ROLLOUT
    train(_config(tmp_path, 4 * ROLLOUT), progress=False, resume=True)
    stats = _stats(run)
    assert stats["total_timesteps"] == 4 * ROLLOUT and stats["resumed_from"] == 2 * ROLLOUT
    assert stats["learn_seconds"] > first["learn_seconds"]
    after = _episode_steps(run)
    assert after[: len(before)] == before and len(after) > len(before) and after == sorted(after)
    with np.load(run / "eval" / "evaluations.npz") as data:
        assert list(data["timesteps"]) == [ROLLOUT * k for k in (1, 2, 3, 4)]
    assert PPO.load(run / "model.zip").num_timesteps == 4 * ROLLOUT
    saved = json.loads((run / "train_config.json").read_text())["config"]
    assert saved["total_steps"] == 4 * ROLLOUT
    # asked again for what it has: nothing to do, nothing rewritten
    stamp = (run / "model.zip").stat().st_mtime_ns
    train(_config(tmp_path, 4 * ROLLOUT), progress=False, resume=True)
    assert (run / "model.zip").stat().st_mtime_ns == stamp


def test_a_killed_run_goes_on_from_its_newest_checkpoint_reproducibly(tmp_path: Path) -> None:
    run = train(_config(tmp_path, 3 * ROLLOUT), progress=False)
    killed_log = _episode_steps(run)
    _kill_after_checkpoint(run, ROLLOUT)
    assert latest_checkpoint(run).steps == ROLLOUT
    twin = tmp_path / "twin"
    shutil.copytree(run, twin)
    train(_config(tmp_path, 3 * ROLLOUT), progress=False, resume=True)
    train(_config(tmp_path, 3 * ROLLOUT, out=str(twin)), progress=False, resume=True)
    assert _stats(run)["resumed_from"] == ROLLOUT
    steps = _episode_steps(run)
    # the killed segment's episodes after the checkpoint were dropped, not left beside the new ones
    assert steps == sorted(steps) and steps[-1] > ROLLOUT
    assert [s for s in steps if s <= ROLLOUT] == [s for s in killed_log if s <= ROLLOUT]
    assert (run / "logs" / f"progress_before_resume_at_{ROLLOUT}.csv").is_file()
    a, b = PPO.load(run / "model.zip"), PPO.load(twin / "model.zip")
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items(), strict=True):
        assert np.array_equal(x.numpy(), y.numpy()), name


def test_what_may_not_resume_is_refused_by_name(tmp_path: Path) -> None:
    run = train(_config(tmp_path, ROLLOUT), progress=False)
    with pytest.raises(ValueError, match="already holds a training run"):
        train(_config(tmp_path, 2 * ROLLOUT), progress=False)
    with pytest.raises(ValueError, match=r"trained with seed 0 \(now 1\)"):
        train(_config(tmp_path, 2 * ROLLOUT, seed=1), progress=False, resume=True)
    with pytest.raises(ValueError, match="has already taken 256 env steps, more than total_steps=128"):
        train(_config(tmp_path, ROLLOUT // 2), progress=False, resume=True)
    checkpoint = run / "checkpoints" / f"model_{ROLLOUT}_steps.zip"
    checkpoint.write_bytes(checkpoint.read_bytes()[:-1] + b"x")
    _kill_after_checkpoint(run, ROLLOUT)
    with pytest.raises(ChecksumError, match=checkpoint.name):
        train(_config(tmp_path, 2 * ROLLOUT), progress=False, resume=True)
    # a run that failed before its first checkpoint left nothing to go on from: trained afresh
    _kill_after_checkpoint(run, 0)
    assert latest_checkpoint(run) is None
    train(_config(tmp_path, ROLLOUT, seed=2), progress=False)
    assert _stats(run)["resumed_from"] is None


def test_the_cli_resumes_with_the_runs_own_settings(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    train(_config(tmp_path, ROLLOUT), progress=False)
    run = tmp_path / "run"
    base = ["agent", "train", "--resume", "--out", str(run), "--quiet"]
    assert main([*base, "--forecast", "cv"]) == 2
    assert "drop ['--forecast']" in capsys.readouterr().err
    assert main(["agent", "train", "--out", str(run), "--quiet"]) == 2
    assert "already holds a training run" in capsys.readouterr().err
    assert main([*base, "--steps", str(2 * ROLLOUT)]) == 0
    assert _stats(run)["total_timesteps"] == 2 * ROLLOUT


def test_the_curriculum_takes_up_its_schedule_where_a_run_resumes() -> None:
    env = DiLongCrowdEnv(config={"predictor": "none", "observation": {"type": "kinematics"}})
    assert GoalCurriculum(env, 5.0, 1000, n_envs=10, done_steps=500).progress == 0.5
    resumed = GoalCurriculum(env, 5.0, 1000, n_envs=10, done_steps=500)
    resumed.local_steps = 50  # 500 more run steps: the schedule is done
    assert resumed.horizon() is None
    with pytest.raises(ValueError, match="done_steps >= 0"):
        GoalCurriculum(env, 5.0, 1000, done_steps=-1)


def test_a_linear_learning_rate_falls_to_zero_and_a_resumed_run_goes_on_along_it(tmp_path: Path) -> None:
    def rates(run: Path) -> list[tuple[int, float]]:
        rows = []
        for path in sorted((run / "logs").glob("progress*.csv")):
            with open(path, newline="") as f:
                rows += [
                    (int(r["time/total_timesteps"]), float(r["train/learning_rate"]))
                    for r in csv.DictReader(f)
                    if r.get("train/learning_rate")
                ]
        return sorted(rows)

    linear = {"learning_rate": 1e-3, "learning_rate_schedule": "linear"}
    run = train(_config(tmp_path, 2 * ROLLOUT, **linear), progress=False)
    train(_config(tmp_path, 4 * ROLLOUT, **linear), progress=False, resume=True)
    # SB3 logs an update's rate at the next rollout's dump: the updates after rollout 1 of 2 (progress
    # remaining 1/2) and, resumed, after rollout 3, counted against the run's whole 4 rollouts (1/4)
    assert rates(run) == [(2 * ROLLOUT, pytest.approx(5e-4)), (4 * ROLLOUT, pytest.approx(2.5e-4))]
    assert PPO.load(run / "model.zip").policy.optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="learning_rate_schedule must be one of"):
        TrainConfig(learning_rate_schedule="cosine")


def test_a_run_is_evaluated_on_validation_and_a_resumed_one_keeps_its_recorded_scenes(tmp_path: Path) -> None:
    # the default in-training evaluation (which picks best/) is the validation plaza, not the test
    # one; a run begun when the default was the test plaza keeps that series when it is resumed
    config = _config(tmp_path, ROLLOUT, eval_episodes=None, allow_eval_overlap=False, n_eval_episodes=1)
    run = train(config, progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    assert saved["eval_scenes"] == ["synthetic:plaza-4"] and saved["train_scenes"] == ["synthetic:plaza"]
    saved["eval_scenes"] = ["synthetic:plaza-5"]  # as a run from before the validation default
    (run / "train_config.json").write_text(json.dumps(saved))
    train(_config(tmp_path, 2 * ROLLOUT, eval_episodes=None, allow_eval_overlap=False, n_eval_episodes=1),
          progress=False, resume=True)  # fmt: skip
    assert json.loads((run / "train_config.json").read_text())["eval_scenes"] == ["synthetic:plaza-5"]
    assert [e.scene for e in read_manifest(run / "eval_episodes.json")] == ["synthetic:plaza-5"]
