"""The main job runs end to end on the embedded scene and writes its summary and video."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.cli.main import main


def test_demo_on_the_embedded_scene(tmp_path: Path, capsys, monkeypatch, cache_dir: Path) -> None:
    monkeypatch.delenv("DILONG_DATA_ROOT", raising=False)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"]["id"] == "synthetic:plaza" and summary["scene"]["windows_long"] > 0
    names = [r["predictor"] for r in summary["forecasts"]["synthetic"]]
    assert names[:3] == ["cv", "cv-sampled", "linear"]
    # the planners, then the shipped policies trained on the embedded scene, each with its forecasts
    assert [r["policy"] for r in summary["navigation"]["synthetic"]] == [
        "goal",
        "social-force",
        "forecast-mpc",
        "ppo-dilong-plaza (dilong)",
        "ppo-dilong-plaza-v2 (dilong)",
        "ppo-dilong-plaza-v3 (dilong)",
        "ppo-none-plaza (none)",
    ]
    assert all(0.0 <= r["success_rate"] <= 1.0 for r in summary["navigation"]["synthetic"])
    assert (out / "demo_episode.mp4").stat().st_size > 0 and (out / "demo_episode.png").is_file()
    printed = capsys.readouterr().out
    assert "4/4 forecast-MPC episode video" in printed and "demo finished" in printed
