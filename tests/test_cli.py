"""The ``dilong`` command: data summary output and JSON, plain-words errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from benchmarks.cli.main import main


def test_data_summary_json_on_real_sdd(data_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "summary.json"
    assert main(["data", "summary", "--data-root", str(data_root), "--json", str(out), "--quiet"]) == 0
    summary = json.loads(out.read_text())
    assert len(summary) == 18
    entry = summary["gates/video2"]
    assert set(entry) >= {"agents_by_class", "pedestrian_tracks", "windows_long", "windows_short"}
    assert entry["pedestrian_tracks"] == 56  # distinct Pedestrian ids with a row not lost
    assert entry["agents_by_class"]["Biker"] == 67
    printed = capsys.readouterr().out
    assert "gates/video2" in printed and "total" in printed


def test_missing_data_root_is_one_plain_sentence(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.delenv("DILONG_DATA_ROOT", raising=False)
    assert main(["data", "summary", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dilong: error: no data root given") and "DILONG_DATA_ROOT" in err
    assert main(["data", "summary", "--data-root", str(tmp_path / "nope"), "--quiet"]) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_unknown_option_value_is_rejected() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.cli.main", "data", "summary", "--dataset", "kitti"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "invalid choice: 'kitti'" in proc.stderr


def test_env_episodes_and_video(tmp_path: Path, capsys) -> None:
    import cv2

    from dilong_env.episodes import read_manifest

    manifest = tmp_path / "episodes.json"
    assert main(["env", "episodes", "--n", "3", "--seed", "1", "--out", str(manifest)]) == 0
    episodes = read_manifest(manifest)
    assert len(episodes) == 3 and all(e.scene == "synthetic:plaza" and e.seed == 1 for e in episodes)
    again = tmp_path / "again.json"
    assert main(["env", "episodes", "--n", "3", "--seed", "1", "--out", str(again)]) == 0
    assert read_manifest(again) == episodes  # the seed fixes the manifest
    video, png = tmp_path / "run.mp4", tmp_path / "run.png"
    argv = ["env", "video", "--episodes", str(manifest), "--index", "2", "--max-steps", "12"]
    argv += ["--out", str(video), "--png", str(png)]
    assert main(argv) == 0
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 13
    cap.release()
    assert cv2.imread(str(png)) is not None
    assert "wrote" in capsys.readouterr().out


def test_agent_train_overrides_are_checked(tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "run")
    assert (
        main(["agent", "train", "--steps", "64", "--out", out, "--overrides", '{"bogus": 1}', "--quiet"]) == 2
    )
    assert "unknown TrainConfig keys ['bogus']" in capsys.readouterr().err
    assert main(["agent", "train", "--out", out, "--overrides", '{"seed": 3}', "--quiet"]) == 2
    assert "may not set ['seed']: use their own flags" in capsys.readouterr().err
    assert main(["agent", "train", "--out", out, "--overrides", "[1", "--quiet"]) == 2
    assert "--overrides must be a JSON object" in capsys.readouterr().err
    residual = ["--residual", "goal", "--residual-scale", "0"]
    assert main(["agent", "train", "--out", out, *residual, "--quiet"]) == 2
    assert "residual_scale must be positive, got 0.0" in capsys.readouterr().err


def test_agent_eval_runs_a_manifest_with_its_defaults(tmp_path: Path, capsys, monkeypatch) -> None:
    from agents.evaluation import resolve_manifest
    from dilong_env.episodes import read_manifest, write_manifest

    manifest = write_manifest(tmp_path / "two.json", read_manifest(resolve_manifest("plaza-5"))[:2])
    out = tmp_path / "goal.json"
    argv = ["agent", "eval", "--policy", "goal", "--episodes", str(manifest), "--json", str(out), "--quiet"]
    assert main(argv) == 0  # every optional flag at its default (a None seed once broke this)
    assert "success_rate" in capsys.readouterr().out
    summary = json.loads(out.read_text())
    assert summary["n_episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0
    assert len(out.with_suffix(".jsonl").read_text().splitlines()) == 2
    # without --json the results go under ./runs/eval, never beside a (shipped, packaged) manifest
    monkeypatch.chdir(tmp_path)
    assert main([*argv[:-3], "--quiet"]) == 0
    assert (tmp_path / "runs" / "eval" / "two.goal-cv.json").is_file()
    assert sorted(p.name for p in manifest.parent.glob("two.*")) == ["two.json"]
