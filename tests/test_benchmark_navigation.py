"""The navigation benchmark: a quick run's files, and the paired deltas on hand-made records."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import navigation
from benchmarks.navigation import Row, compute_deltas, delta_pairs, paired_delta

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def episodes(successes: list[int], collisions: list[int], scene: str = "synthetic:plaza-5") -> list[dict]:
    return [
        {"scene": scene, "index": i, "success": bool(s), "collision": bool(c)}
        for i, (s, c) in enumerate(zip(successes, collisions, strict=True))
    ]


def test_identical_rows_give_zero_delta_with_an_honest_interval() -> None:
    a = episodes([1, 0, 1, 1] * 4, [0, 1, 0, 0] * 4)
    d = paired_delta(a, [dict(r) for r in a], "success")
    # 16 agreeing pairs do not prove the rates equal: Tango's interval keeps z^2 / (n + z^2) a side
    assert d["delta"] == 0.0 and d["n"] == 16
    assert d["delta_ci"] == pytest.approx([-0.1936, 0.1936], abs=1e-3)


def test_paired_delta_known_answer() -> None:
    a = episodes([1, 1, 1, 0], [0, 0, 0, 1])
    b = episodes([0, 1, 0, 0], [1, 0, 1, 1])
    s = paired_delta(a, b, "success", n_boot=500, seed=1)
    c = paired_delta(a, b, "collision", n_boot=500, seed=1)
    assert s["delta"] == pytest.approx(0.5) and c["delta"] == pytest.approx(-0.5)
    # two discordant pairs in four episodes do not exclude no difference
    assert s["delta_ci"][0] < 0.0 < 0.5 < s["delta_ci"][1] <= 1.0
    assert -1.0 <= c["delta_ci"][0] < -0.5 < 0.0 < c["delta_ci"][1]
    # three wins of three are no evidence yet (McNemar's p is 0.08); eight of eight are
    three = paired_delta(episodes([1] * 3, [0] * 3), episodes([0] * 3, [0] * 3), "success")
    assert three["delta"] == 1.0 and three["delta_ci"][0] < 0.0 and three["delta_ci"][1] == 1.0
    eight = paired_delta(episodes([1] * 8, [0] * 8), episodes([0] * 8, [0] * 8), "success")
    assert 0.0 < eight["delta_ci"][0] < 0.8 and eight["delta_ci"][1] == 1.0
    # a continuous metric's paired differences get a bootstrap interval of their mean
    times = [dict(r, time=10.0 + i) for i, r in enumerate(a)]
    slower = [dict(r, time=12.0 + i) for i, r in enumerate(a)]
    t = paired_delta(slower, times, "time")
    assert t["delta"] == pytest.approx(2.0) and t["delta_ci"] == [2.0, 2.0]


def test_paired_delta_matches_episodes_not_positions() -> None:
    a = episodes([1, 0, 1], [0, 0, 0])
    b = list(reversed(episodes([1, 0, 1], [0, 0, 0])))  # same outcomes, other order
    assert paired_delta(a, b, "success")["delta"] == 0.0
    assert paired_delta(a, b[:1], "success")["n"] == 1  # only common episodes count
    other_scene = episodes([0, 0, 0], [0, 0, 0], scene="sdd:gates/video2")
    assert paired_delta(a, other_scene, "success") == {"delta": None, "delta_ci": None, "n": 0}


def test_delta_pairs_cover_planners_and_trained_policies() -> None:
    rows = navigation.planner_rows(quick=False)
    rows += [
        Row("ppo-none", "ppo-none", "none", "a.zip", "ppo", 1000),
        Row("ppo-cv", "ppo-cv", "cv", "b.zip", "ppo", 1000),
        Row("ppo-dilong", "ppo-dilong", "dilong", "c.zip", "ppo", 1000),
        Row("sac-cv", "sac-cv", "cv", "d.zip", "sac", 1000),
        Row("res-none", "res-none", "none", "e.zip", "ppo", 1000, residual="goal"),
        Row("res-dilong", "res-dilong", "dilong", "f.zip", "ppo", 1000, residual="goal"),
    ]
    names = [name for name, _, _ in delta_pairs(rows)]
    assert "forecast-mpc+dilong - forecast-mpc+cv" in names
    assert "forecast-mpc+oracle - forecast-mpc+cv" in names
    assert "forecast-mpc+cv - forecast-mpc+none" in names
    assert "ppo-dilong (dilong) - ppo-cv (cv)" in names and "ppo-cv (cv) - ppo-none (none)" in names
    assert not any("sac-cv" in n for n in names)  # no other sac policy to pair with
    # residual policies pair with residual policies on the same planner only
    assert "res-dilong (dilong) - res-none (none)" in names
    assert not any("res-" in n and "ppo-" in n for n in names)
    per_episode = {"forecast-mpc+cv": episodes([1, 0], [0, 1]), "goal": episodes([0, 0], [1, 1])}
    deltas = compute_deltas("plaza-5", rows, per_episode)
    assert [d["comparison"] for d in deltas] == ["forecast-mpc+cv - goal"]  # the others did not run
    assert deltas[0]["success"] == 0.5 and deltas[0]["collision"] == -0.5


def test_quick_run_writes_results(tmp_path: Path, cache_dir: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "results"
    assert navigation.main(["--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "plaza-5: forecast-mpc+cv" in printed and "wrote" in printed

    payload = json.loads((out / "navigation.json").read_text())
    for key in ("benchmark", "quick", "machine", "data", "plots", "records", "deltas"):
        assert key in payload
    assert payload["benchmark"] == "navigation" and payload["quick"] is True
    assert "plaza-5" in payload["data"]
    labels = [r["label"] for r in payload["records"]]
    assert labels == ["goal", "forecast-mpc+cv", "forecast-mpc+oracle"]
    for rec in payload["records"]:
        assert rec["manifest"] == "plaza-5" and rec["n_episodes"] == navigation.QUICK_EPISODES
        for key in ("success_rate", "collision_rate", "timeout_rate", "personal_share"):
            value, (lo, hi) = rec[key], rec[f"{key}_ci"]
            assert 0.0 <= lo <= value <= hi <= 1.0
        assert rec["success_rate"] + rec["collision_rate"] + rec["timeout_rate"] == pytest.approx(1.0)
        assert len(rec["episodes"]["success"]) == navigation.QUICK_EPISODES

    comparisons = {d["comparison"]: d for d in payload["deltas"]}
    assert set(comparisons) == {"forecast-mpc+oracle - forecast-mpc+cv", "forecast-mpc+cv - goal"}
    for d in comparisons.values():
        assert d["n_episodes"] == navigation.QUICK_EPISODES
        for metric in ("success", "collision"):
            lo, hi = d[f"{metric}_ci"]
            assert -1.0 <= lo <= d[metric] <= hi <= 1.0

    assert payload["plots"] == ["navigation_rates.png", "navigation_deltas.png"]
    for name in payload["plots"]:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 1000

    text = navigation.markdown(payload)
    assert text == (out / "navigation.md").read_text()
    for name in ("goal", "forecast-mpc", "cv", "oracle", "Value of prediction", "[", "|"):
        assert name in text
    for comparison in comparisons:
        assert comparison in text


def test_episode_cap_covers_every_scene() -> None:
    from dilong_env.episodes import Episode

    eps = [Episode(s, 0.0, (0.0, 0.0), (1.0, 1.0), 10.0) for s in ["a"] * 4 + ["b"] * 4 + ["c"] * 2]
    capped = navigation.cap_episodes(eps, 5)
    assert [e.scene for e in capped] == ["a", "a", "b", "b", "c"]
    assert navigation.cap_episodes(eps, None) == eps and navigation.cap_episodes(eps, 50) == eps


def test_each_guidance_runs_the_manifests_again(cache_dir: Path) -> None:
    rows = [Row("goal", "goal", "none"), Row("goal on paths", "goal", "none", guidance="path")]
    result = navigation.run(
        ["plaza-5"], rows, None, max_episodes=2, progress=False, guidances=("direct", "path")
    )
    ran = [(r["manifest"], r["label"], r["guidance"]) for r in result["records"]]
    # the row restricted to path guidance (as a policy trained with it is) runs only there
    assert ran == [
        ("plaza-5", "goal", "direct"),
        ("plaza-5 (path guidance)", "goal", "path"),
        ("plaza-5 (path guidance)", "goal on paths", "path"),
    ]
    # the same planner under the same guidance drives the same episodes
    _, path, restricted = result["records"]
    assert path["episodes"]["success"] == restricted["episodes"]["success"]


def test_trainings_run_as_grid_jobs_then_as_rows(tmp_path: Path) -> None:
    tiny = {"n_steps": 32, "batch_size": 32, "n_epochs": 1, "n_envs": 2, "eval_freq": 0, "checkpoint_freq": 0,
            "n_eval_episodes": 1, "features_dim": 16, "robot_dim": 8, "agent_dim": 8, "forecast_dim": 8,
            "obstacle_dim": 8, "net_arch": [16],
            "env_config": {"forecast": {"cache": False}, "episode": {"max_time": 30.0}}}  # fmt: skip
    argv = ["--quick", "--quiet", "--out", str(tmp_path), "--rows", "goal", "--max-episodes", "2", "--train",
            "none", "cv", "--train-steps", "640", "--train-overrides", json.dumps(tiny)]  # fmt: skip
    assert navigation.main(argv) == 0
    doc = json.loads((tmp_path / "navigation.json").read_text())
    labels = {r["label"] for r in doc["records"]}
    assert {"PPO none seed 0", "PPO cv seed 0"} <= labels
    assert any(d["comparison"] == "PPO cv seed 0 (cv) - PPO none seed 0 (none)" for d in doc["deltas"])
    # the trainings' learning curves, one group per forecast, drawn beside the rates
    assert "navigation_learning_curves.png" in doc["plots"]
    assert (tmp_path / "navigation_learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    curves = json.loads((tmp_path / "navigation_learning_curves.json").read_text())
    assert sorted(curves["groups"]) == ["PPO cv", "PPO none"] and curves["bin_steps"] == 32
    jobs = sorted(p.name for p in (tmp_path / "runs" / "navigation" / "train" / "jobs").glob("*.json"))
    assert len(jobs) == 2  # one record per training: a rerun trains nothing
    assert navigation.main(argv) == 0
    again = sorted(p.name for p in (tmp_path / "runs" / "navigation" / "train" / "jobs").glob("*.json"))
    assert again == jobs
    with pytest.raises(SystemExit) as refused:  # argparse's parser.error: one line, exit status 2
        navigation.main(["--quick", "--quiet", "--out", str(tmp_path), "--train", "bogus"])
    assert refused.value.code == 2


def test_a_row_naming_a_shipped_checkpoint_keys_its_job_on_that_file() -> None:
    """Trained runs record the shipped checkpoint by name: the job key must hash its bytes."""
    from benchmarks.grid.jobs import fingerprint
    from predictors.dilong.serving import DEFAULT_CHECKPOINT, SHIPPED_DIR

    row = navigation.Row("PPO", "ppo", "dilong", checkpoint="sdd_long_cpu")
    job = navigation.row_job("r", row, "plaza-5", 1, None, 0, "replay", None, "path")
    assert job.config["files"]["checkpoint"] == fingerprint(SHIPPED_DIR / "sdd_long_cpu.pt")
    plain = navigation.row_job("r", navigation.Row("goal", "goal", "dilong"), "plaza-5", 1, None, 0,
                               "replay", None, "path")  # fmt: skip
    assert plain.config["files"]["checkpoint"] == fingerprint(DEFAULT_CHECKPOINT)
    assert fingerprint(SHIPPED_DIR / "sdd_long_cpu.pt") != fingerprint(DEFAULT_CHECKPOINT)
