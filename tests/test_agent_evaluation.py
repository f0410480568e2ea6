"""The agents' evaluator: hand-checked aggregates and bootstrap CIs, result files, episode records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agents.evaluation import SUMMARY_KEYS, aggregate, run_episodes, write_episode_results
from agents.planners import GoalPolicy
from dilong_env.env import DiLongCrowdEnv

FAST = {"forecast": {"cache": False}}
STATS = ("success_rate", "collision_rate", "timeout_rate", "time_to_goal", "path_length")
STATS += ("min_distance", "intimate_share", "personal_share", "jerk")


def record(outcome: str, **values) -> dict:
    base = {
        "scene": "synthetic:plaza",
        "success": outcome == "success",
        "collision": outcome == "collision",
        "timeout": outcome == "timeout",
        "time_to_goal": None,
        "path_length": 0.0,
        "min_distance": None,
        "intimate_share": 0.0,
        "personal_share": 0.0,
        "jerk": 0.0,
    }
    return {**base, **values}


RECORDS = [
    record("success", time_to_goal=10.0, path_length=12.0, min_distance=1.0, personal_share=0.2, jerk=1.0),
    record(
        "success",
        time_to_goal=20.0,
        path_length=18.0,
        min_distance=2.0,
        intimate_share=0.1,
        personal_share=0.4,
        jerk=3.0,
    ),
    record("collision", path_length=5.0, min_distance=0.5, intimate_share=0.3, personal_share=0.6, jerk=2.0),
    record("timeout", path_length=30.0, jerk=2.0),  # no pedestrian ever seen: min_distance None
]


def test_aggregate_means_and_rates_by_hand() -> None:
    agg = aggregate(RECORDS, n_boot=500, seed=0)
    assert agg["n_episodes"] == 4
    assert agg["success_rate"] == pytest.approx(0.5)
    assert agg["collision_rate"] == pytest.approx(0.25)
    assert agg["timeout_rate"] == pytest.approx(0.25)
    assert agg["time_to_goal"] == pytest.approx(15.0)  # successes only
    assert agg["path_length"] == pytest.approx(15.0)  # successes only: 5 and 30 are not counted
    assert agg["min_distance"] == pytest.approx(3.5 / 3)  # where defined
    assert agg["intimate_share"] == pytest.approx(0.1)
    assert agg["personal_share"] == pytest.approx(0.3)
    assert agg["jerk"] == pytest.approx(2.0)
    assert "perturbation" not in agg
    for key in STATS:
        lo, hi = agg[f"{key}_ci"]
        assert lo <= agg[key] <= hi
    assert agg["time_to_goal_ci"][0] >= 10.0 and agg["time_to_goal_ci"][1] <= 20.0
    assert agg["success_rate_ci"][0] >= 0.0 and agg["success_rate_ci"][1] <= 1.0
    json.dumps(agg)  # plain JSON types


def test_undefined_statistics_are_none() -> None:
    failures = [record("collision", min_distance=0.4), record("timeout")]
    agg = aggregate(failures, n_boot=200)
    assert agg["success_rate"] == 0.0 and agg["success_rate_ci"] == pytest.approx([0.0, 0.6576], abs=1e-4)
    assert agg["time_to_goal"] is None and agg["time_to_goal_ci"] is None
    assert agg["path_length"] is None and agg["path_length_ci"] is None
    assert agg["min_distance"] == pytest.approx(0.4)
    empty = aggregate([])
    assert empty["n_episodes"] == 0
    assert all(empty[k] is None and empty[f"{k}_ci"] is None for k in STATS)


def test_intervals_are_seeded_and_calibrated() -> None:
    rng = np.random.default_rng(1)
    many = [record("success" if u < 0.3 else "collision") for u in rng.uniform(size=200)]
    a, b = aggregate(many, seed=7), aggregate(many, seed=7)
    assert a == b
    p = a["success_rate"]
    half = 1.96 * np.sqrt(p * (1 - p) / len(many))  # the normal approximation, for a sanity check
    lo, hi = a["success_rate_ci"]
    assert lo < p < hi
    assert lo == pytest.approx(p - half, abs=0.015) and hi == pytest.approx(p + half, abs=0.015)
    # no success in 16 episodes is not a rate known to be 0: Wilson's upper bound is 0.19
    none = aggregate([record("collision") for _ in range(16)])
    assert none["success_rate"] == 0.0 and none["success_rate_ci"] == pytest.approx([0.0, 0.1936], abs=1e-4)


def test_perturbation_means_when_present() -> None:
    reactive = [
        record("success", time_to_goal=5.0, perturbation={"mean_displacement_m": 0.2, "n_perturbed": 1}),
        record("collision", perturbation={"mean_displacement_m": 0.4, "n_perturbed": 3}),
    ]
    agg = aggregate(reactive, n_boot=100)
    assert agg["perturbation"] == {
        "mean_displacement_m": pytest.approx(0.3),
        "n_perturbed": pytest.approx(2.0),
    }


def test_results_are_written_and_round_trip(tmp_path: Path) -> None:
    agg = aggregate(RECORDS, n_boot=100)
    jsonl, js = write_episode_results(
        RECORDS, agg, tmp_path / "out" / "episodes.jsonl", tmp_path / "out" / "agg.json"
    )
    lines = jsonl.read_text().splitlines()
    assert [json.loads(line) for line in lines] == RECORDS
    assert json.loads(js.read_text()) == agg
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["agg.json", "episodes.jsonl"]


def test_run_episodes_on_plaza_episodes() -> None:
    env = DiLongCrowdEnv(config=FAST)
    rng = np.random.default_rng(0)
    episodes = [env.sample_episode(rng) for _ in range(2)]
    records = run_episodes(env, GoalPolicy(), episodes, seed=0, progress=False)
    assert [r["index"] for r in records] == [0, 1]
    for r, episode in zip(records, episodes, strict=True):
        assert set(SUMMARY_KEYS) | {"scene", "index", "policy", "steps", "return"} <= set(r)
        assert r["scene"] == episode.scene and r["policy"] == "goal"
        assert r["steps"] >= 1 and np.isfinite(r["return"])
        assert r["success"] + r["collision"] + r["timeout"] == 1
        assert r["time"] == pytest.approx(r["steps"] * env.dt)
        assert "perturbation" not in r
    json.dumps(records)
    # the same manifest and seed give the same records
    assert run_episodes(env, GoalPolicy(), episodes, seed=0, progress=False) == records
    agg = aggregate(records, n_boot=100)
    assert agg["n_episodes"] == 2


def test_run_episodes_reports_reactive_perturbation() -> None:
    env = DiLongCrowdEnv(config={**FAST, "mode": "reactive"})
    episodes = [env.sample_episode(np.random.default_rng(2))]
    records = run_episodes(env, GoalPolicy(), episodes, progress=False)
    assert {"mean_displacement_m", "n_perturbed"} <= set(records[0]["perturbation"])
    assert "perturbation" in aggregate(records, n_boot=50)


def test_a_policy_keeps_the_di_long_weights_it_trained_with(tmp_path: Path) -> None:
    """Training pins the shipped default by name; an evaluation of a trained policy forecasts with
    the checkpoint its run names (an explicit one wins); runs from before the pin resume and are
    evaluated with the default of their time."""
    from agents.envs import forecast_checkpoint, make_env_config
    from agents.evaluation import eval_env_config
    from agents.train_config import TrainConfig
    from dilong_env.episodes import Episode
    from predictors.dilong.serving import DEFAULT_CHECKPOINT, FIRST_DEFAULT

    trained = make_env_config(TrainConfig(forecast="dilong"), ["synthetic:plaza"])
    assert trained["predictor_kwargs"] == {"checkpoint": DEFAULT_CHECKPOINT.stem}
    given = TrainConfig(forecast="dilong", env_config={"predictor_kwargs": {"checkpoint": "mine.pt"}})
    assert make_env_config(given, ["synthetic:plaza"])["predictor_kwargs"] == {"checkpoint": "mine.pt"}
    assert make_env_config(TrainConfig(forecast="cv"), ["synthetic:plaza"])["predictor_kwargs"] == {}

    shipped = Path("agents/trained/ppo-dilong-plaza")  # trained before the default changed
    episodes = [Episode("synthetic:plaza-5", 0.0, (0.0, 0.0), (5.0, 0.0), time_limit=30.0)]
    config = eval_env_config(episodes, "dilong", trained_policy=shipped)
    assert config["predictor_kwargs"] == {"checkpoint": FIRST_DEFAULT}
    own = eval_env_config(episodes, "dilong", checkpoint="other.pt", trained_policy=shipped)
    assert own["predictor_kwargs"] == {"checkpoint": "other.pt"}
    assert eval_env_config(episodes, "cv", trained_policy=shipped)["predictor_kwargs"] == {}

    # a run from before training pinned the checkpoint names none: it forecast with the default of then
    old = tmp_path / "old-run"
    shutil.copytree(shipped, old)
    saved = json.loads((old / "train_config.json").read_text())
    saved["env_config"]["predictor_kwargs"] = {}
    (old / "train_config.json").write_text(json.dumps(saved))
    assert eval_env_config(episodes, "dilong", trained_policy=old)["predictor_kwargs"] == {
        "checkpoint": FIRST_DEFAULT
    }
    assert forecast_checkpoint({"predictor": "dilong", "predictor_kwargs": {}}) == FIRST_DEFAULT
    assert forecast_checkpoint({"predictor": "dilong", "predictor_kwargs": {"checkpoint": "a.pt"}}) == "a.pt"
    assert forecast_checkpoint({"predictor": "cv", "predictor_kwargs": {}}) is None
