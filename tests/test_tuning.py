"""agents.tuning: the Optuna study over TrainConfig, its trials, resumption and refusals."""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

if not os.environ.get("CI"):  # CI installs the extra: there a missing Optuna fails collection
    pytest.importorskip("optuna", reason='Optuna is not installed: pip install -e ".[tune]"')
import optuna
from optuna.trial import TrialState

from agents.train_config import TrainConfig
from agents.tuning import (
    PruneCallback,
    TuneConfig,
    _study,
    default_params,
    overrides_for,
    requeue_stale,
    train_command,
    trial_config,
    tune,
    validation_scenes,
)
from benchmarks.cli.main import main as dilong
from predictors.cli import json_object
from predictors.data.catalog import SYNTHETIC_VAL_SCENE
from predictors.integrity import verify_json

TINY = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1}


def test_sampled_parameters_become_train_config_overrides() -> None:
    got = overrides_for(
        {"net_arch": "large", "normalize_obs": True, "horizon_steps": 8, "learning_rate": 2e-4},
        base={"env_config": {"guidance": {"type": "path"}}, "n_envs": 8},
        forecast="dilong",
    )
    assert got == {
        "env_config": {"guidance": {"type": "path"}, "observation": {"horizon_steps": 8}},
        "n_envs": 8,
        "net_arch": [256, 256],
        "normalize_obs_keys": ["robot", "agents", "forecast", "obstacles"],
        "learning_rate": 2e-4,
    }
    # without a forecast there is no forecast key to normalise
    assert "forecast" not in overrides_for({"normalize_obs": True}, forecast="none")["normalize_obs_keys"]
    assert overrides_for({"normalize_obs": False})["normalize_obs_keys"] == []


def test_a_trial_scales_the_curriculum_and_ends_on_an_evaluation(tmp_path: Path) -> None:
    config = TuneConfig(out=str(tmp_path), forecast="cv", trial_steps=300_000, evals_per_trial=3)
    tc = trial_config(config, {"n_steps": 256}, tmp_path / "t0", [SYNTHETIC_VAL_SCENE])
    default = TrainConfig()
    assert tc.eval_scenes == [SYNTHETIC_VAL_SCENE] and tc.n_eval_episodes == config.n_val_episodes
    # 60 % of the trial, as 600k of the default 1M
    assert tc.curriculum_steps == round(default.curriculum_steps / default.total_steps * 300_000)
    # whole rollouts between evaluations, and the trial exactly three of those intervals long, so
    # PPO (which trains whole rollouts) ends on the last evaluation; within a rollout of 300k
    rollout = 256 * tc.n_envs
    assert tc.eval_freq % rollout == 0 and tc.total_steps == 3 * tc.eval_freq
    assert abs(tc.total_steps - 300_000) <= 3 * rollout
    fixed = TuneConfig(out=str(tmp_path), forecast="cv", base={"curriculum_steps": 1234})
    assert trial_config(fixed, {}, tmp_path / "t1", [SYNTHETIC_VAL_SCENE]).curriculum_steps == 1234


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"space": ["learning_rate", "lr"]}, "unknown hyperparameters to search ['lr']"),
        ({"forecast": "none", "space": ["horizon_steps"]}, "needs a forecast"),
        ({"base": {"seed": 3}}, "may not set ['seed']"),
        ({"base": {"learning_rate": 1e-4}, "space": ["learning_rate"]}, "both fixed in base and searched"),
        ({"base": {"learnign_rate": 1e-4}}, "unknown TrainConfig keys ['learnign_rate']"),
        ({"base": {"env_config": {"observation": {"horizon_steps": 8}}}}, "['horizon_steps'] are both fixed"),
        ({"trial_steps": 0}, "trial_steps must be at least 1"),
    ],
)
def test_bad_study_settings_are_refused_by_name(tmp_path: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        TuneConfig(out=str(tmp_path), **kwargs)


def test_validation_scenes_are_apart_from_training_and_test(tmp_path: Path) -> None:
    assert validation_scenes(TuneConfig(out=str(tmp_path), forecast="cv")) == [SYNTHETIC_VAL_SCENE]
    with pytest.raises(ValueError, match="default test scenes"):
        validation_scenes(TuneConfig(out=str(tmp_path), forecast="cv", val_scenes=["synthetic:plaza-5"]))
    with pytest.raises(ValueError, match="also training scenes"):
        validation_scenes(TuneConfig(out=str(tmp_path), forecast="cv", val_scenes=["synthetic:plaza"]))


def test_the_prune_callback_reports_each_evaluation_and_stops_a_pruned_trial() -> None:
    reports: list[tuple[float, int]] = []
    trial = SimpleNamespace(report=lambda v, s: reports.append((v, s)), should_prune=lambda: len(reports) > 1)
    cb = PruneCallback(trial)
    cb.parent = SimpleNamespace(_is_success_buffer=[True, False, False, True], num_timesteps=1000)
    assert cb._on_step() is True and not cb.pruned
    cb.parent = SimpleNamespace(_is_success_buffer=[False, False], num_timesteps=2000)
    assert cb._on_step() is False and cb.pruned
    assert reports == [(0.5, 1000), (0.0, 2000)] and cb.last_success == 0.0
    # the trial's last evaluation is its score: reported, never pruned
    last = PruneCallback(trial, final_steps=3000)
    last.parent = SimpleNamespace(_is_success_buffer=[True], num_timesteps=3000)
    assert last._on_step() is True and not last.pruned and reports[-1] == (1.0, 3000)


def test_a_tiny_study_runs_writes_its_summary_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "study"
    config = TuneConfig(
        out=str(out), forecast="none", base=TINY, space=["learning_rate", "net_arch"], n_trials=2,
        trial_steps=256, evals_per_trial=1, n_val_episodes=2,
    )  # fmt: skip
    summary = tune(config, progress=False)
    assert [t["state"] for t in summary["trials"]] == ["complete", "complete"]
    # the first trial measures the defaults: TrainConfig's, under the study's base
    first = summary["trials"][0]
    assert first["defaults"] and first["params"] == {
        "learning_rate": TrainConfig().learning_rate,
        "net_arch": "medium",
    }
    assert not summary["trials"][1]["defaults"]
    assert all(0.0 <= t["success"] <= 1.0 for t in summary["trials"])
    on_disk = verify_json(json.loads((out / "tuning.json").read_text()), out / "tuning.json")
    assert on_disk["best"]["number"] in (0, 1)
    # the best trial's overrides make a valid run config, and its run folder holds the trained model
    best = on_disk["best"]
    TrainConfig.from_dict({"forecast": "none", **best["overrides"]})
    assert (out / "trials" / f"trial-{best['number']:03d}" / "model.zip").is_file()
    run = json.loads((out / "trials" / "trial-000" / "train_config.json").read_text())
    assert run["eval_scenes"] == [SYNTHETIC_VAL_SCENE] and run["config"]["total_steps"] == 256
    # resumed with the study already at n_trials: nothing more runs
    again = tune(config, progress=False)
    assert len(again["trials"]) == 2
    # the study's settings are checksummed: an edited tune_config.json is refused, naming it
    saved = out / "tune_config.json"
    edited = json.loads(saved.read_text())
    edited["val_seed"] = 7
    good = saved.read_text()
    saved.write_text(json.dumps(edited))
    with pytest.raises(ValueError, match=r"tune_config\.json is damaged or was edited"):
        tune(config, progress=False)
    saved.write_text(good)
    # the same folder with other settings is refused, naming what differs
    other = TuneConfig(**{**config.to_dict(), "trial_steps": 512})
    with pytest.raises(ValueError, match="trial_steps differ"):
        tune(other, progress=False)


def test_default_params_are_the_base_config_clipped_into_the_space(tmp_path: Path) -> None:
    observation = {"observation": {"horizon_steps": 8}}
    space = ["ent_coef", "log_std_init", "horizon_steps", "normalize_obs", "gamma", "net_arch"]
    config = TuneConfig(out=str(tmp_path), base={"env_config": observation}, space=space[:2] + space[3:])
    # ent_coef 0 is below the log range: its low end
    assert default_params(config) == {
        "ent_coef": 1e-6, "log_std_init": -1.0, "normalize_obs": False, "gamma": 0.99, "net_arch": "medium",
    }  # fmt: skip
    # the observed horizon comes from the env's defaults unless base sets it (then it is not searched)
    assert default_params(TuneConfig(out=str(tmp_path), space=["horizon_steps"])) == {"horizon_steps": 30}
    # the schedule is searched as a choice and its default is TrainConfig's (or base's)
    schedule = TuneConfig(out=str(tmp_path), space=["learning_rate_schedule"])
    assert default_params(schedule) == {"learning_rate_schedule": "constant"}
    linear = TuneConfig(out=str(tmp_path), base={"learning_rate_schedule": "linear"}, space=["gamma"])
    trial = trial_config(linear, {"gamma": 0.98}, tmp_path / "t", ["synthetic:plaza-4"])
    assert trial.learning_rate_schedule == "linear"
    with pytest.raises(ValueError, match="both fixed in base and searched"):
        TuneConfig(out=str(tmp_path), base={"learning_rate_schedule": "linear"})


def test_a_trial_left_running_by_a_dead_process_is_queued_again(tmp_path: Path) -> None:
    config = TuneConfig(out=str(tmp_path), forecast="cv", space=["learning_rate"])
    tmp_path.mkdir(exist_ok=True)
    study = _study(config)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    trial = study.ask()
    trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True)
    trial.set_user_attr("host", socket.gethostname())
    trial.set_user_attr("pid", int(dead.stdout))
    trial.set_user_attr("folder", str(tmp_path / "trials" / "trial-000"))
    alive = study.ask()  # this process's own running trial stays as it is
    alive.set_user_attr("host", socket.gethostname())
    alive.set_user_attr("pid", os.getpid())
    assert requeue_stale(study) == [trial.number]
    trials = optuna.load_study(study_name="dilong-tune", storage=study._storage).get_trials()
    states = {t.number: t.state for t in trials}
    assert states[trial.number] == TrialState.FAIL and states[alive.number] == TrialState.RUNNING
    queued = [t for t in trials if t.state == TrialState.WAITING]
    assert len(queued) == 1 and queued[0].user_attrs["resume_folder"] == str(
        tmp_path / "trials" / "trial-000"
    )
    assert queued[0].user_attrs["retry_of"] == trial.number


def test_the_best_trial_command_is_one_the_train_cli_accepts(tmp_path: Path) -> None:
    from agents.cli import _new_config
    from benchmarks.cli.main import build_parser

    overrides = overrides_for(
        {"horizon_steps": 8, "learning_rate": 2e-4},
        base={"n_envs": 8, "scenes": ["synthetic:plaza"], "env_config": {"guidance": {"type": "path"}}},
    )
    command = train_command("dilong", overrides)
    argv = [*shlex.split(command)[1:], "--out", str(tmp_path / "run")]
    args = build_parser().parse_args(argv)
    config = _new_config(args, json_object(args.overrides, "--overrides"))
    assert config.n_envs == 8 and config.learning_rate == 2e-4 and config.scenes == ["synthetic:plaza"]
    assert config.env_config == {"guidance": {"type": "path"}, "observation": {"horizon_steps": 8}}


def test_train_flags_are_exactly_the_fields_the_train_cli_refuses_in_overrides(tmp_path: Path) -> None:
    import dataclasses

    from agents.cli import TRAIN_FLAGS, _new_config
    from benchmarks.cli.main import build_parser

    args = build_parser().parse_args(["agent", "train", "--out", str(tmp_path / "run")])
    refused = set()
    for f in dataclasses.fields(TrainConfig):
        try:
            _new_config(args, {f.name: getattr(TrainConfig(), f.name)})
        except ValueError as exc:
            if "may not set" in str(exc):
                refused.add(f.name)
    assert refused == set(TRAIN_FLAGS)
    train = build_parser()._subparsers._group_actions[0].choices["agent"]._subparsers._group_actions[0]
    options = {o for a in train.choices["train"]._actions for o in a.option_strings}
    assert set(TRAIN_FLAGS.values()) <= options


def test_the_cli_refuses_an_unknown_hyperparameter_with_exit_2(tmp_path: Path, capsys) -> None:
    code = dilong(["agent", "tune", "--out", str(tmp_path / "s"), "--space", "learning_rate,gama"])
    assert code == 2
    err = capsys.readouterr().err
    assert "unknown hyperparameters to search ['gama']" in err and err.count("\n") == 1
