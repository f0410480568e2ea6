"""benchmarks/horizon.py and benchmarks/teacher_length.py: --quick runs and their Markdown."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import horizon, teacher_length

PNG = b"\x89PNG\r\n\x1a\n"


def _finite_scores(record: dict) -> None:
    for key in ("ade", "fde", "ade_m", "fde_m"):
        assert math.isfinite(record[key]) and record[key] > 0, (key, record)
        assert record[f"{key}_std"] >= 0
    assert record["fde"] >= record["ade"] * 0.999  # the last step is the worst one on average here


def test_horizon_quick_writes_one_record_per_horizon_and_method(tmp_path: Path, cache_dir: Path) -> None:
    out = tmp_path / "results"
    assert horizon.main(["--quick", "--quiet", "--out", str(out), "--runs", str(tmp_path / "runs")]) == 0
    payload = json.loads((out / "horizon.json").read_text())
    assert payload["benchmark"] == "horizon" and payload["quick"] is True
    assert {"machine", "data", "plots", "records", "differs_from_paper"} <= set(payload)
    pairs = {(r["horizon_s"], r["method"]) for r in payload["records"]}
    assert pairs == {(h, m) for h in (10, 20) for m in ("cv", "cv-sampled", "linear", "dilong")}
    for r in payload["records"]:
        _finite_scores(r)
        assert r["test_windows"] > 0 and r["train_windows"] > 0
    dilong = {r["horizon_s"]: r for r in payload["records"] if r["method"] == "dilong"}
    assert Path(dilong[20]["checkpoint"]).is_file()
    # errors grow with the horizon for the deterministic baseline
    cv = {r["horizon_s"]: r for r in payload["records"] if r["method"] == "cv"}
    assert cv[20]["fde"] > cv[10]["fde"]
    assert (out / "horizon.png").read_bytes()[:8] == PNG
    assert (out / "horizon.md").read_text() == horizon.markdown(payload)


def test_horizon_markdown_from_payload_alone() -> None:
    rec = {"unit": "px", "train_windows": 10, "test_windows": 4, "ade_std": 0.0, "fde_std": 0.0}
    payload = {"data": "fixture", "samples": 20, "records": [
        {"method": "cv", "horizon_s": 10, "ade": 1.0, "fde": 2.0, **rec},
        {"method": "dilong", "horizon_s": 10, "ade": 0.5, "fde": 1.25, **rec},
        {"method": "cv", "horizon_s": 20, "ade": 3.0, "fde": 6.0, **rec},
    ]}  # fmt: skip
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in horizon.markdown(payload).splitlines() if line.startswith("| ")}  # fmt: skip
    assert rows["horizon"] == ["train / test windows", "cv", "dilong"]
    assert rows["10 s"] == ["10 / 4", "1.00 / 2.00", "0.50 / 1.25"]
    assert rows["20 s"] == ["10 / 4", "3.00 / 6.00", "-"]  # no dilong row at 20 s


def test_sdd_horizons_up_to_30_s_train_and_score_on_the_ynet_windows_cut(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    """On SDD a horizon <= 30 s plans its jobs on the processed Y-Net windows with the future cut
    (dataset sdd, window pred_len only); a longer one on the raw annotations; the windows agree."""
    from benchmarks.sweeps import SweepBudget

    planned = {j.name: j for j in horizon.jobs("sdd", [10, 40], SweepBudget(), str(data_root), tmp_path, 5)}
    short, long = planned["10 s: dilong training"].config, planned["40 s: dilong training"].config
    assert (short["dataset"], short["window"]) == ("sdd", {"pred_len": 10})
    assert long["dataset"] == "sdd-raw" and long["window"]["stride"] == 5
    assert planned["10 s: cv"].config["window"] == {"pred_len": 10}
    train, test, where = horizon._windows("sdd", {"pred_len": 10}, SweepBudget(), str(data_root))
    assert (where["train_windows"], where["test_windows"], where["windows"]) == (1064, 330, "sdd-processed")
    assert train.fut.shape[1] == test.fut.shape[1] == 10
    assert horizon.sources("synthetic", 10) == horizon.DATASETS["synthetic"]


def test_teacher_length_quick_sweeps_the_anchor(tmp_path: Path, cache_dir: Path) -> None:
    out = tmp_path / "results"
    argv = ["--quick", "--quiet", "--out", str(out), "--runs", str(tmp_path / "runs")]
    assert teacher_length.main(argv) == 0
    payload = json.loads((out / "teacher_length.json").read_text())
    assert [r["teacher_obs_s"] for r in payload["records"]] == [5, 20]
    assert [r["method"] for r in payload["references"]] == ["Di-Long w/o distillation", "cv-sampled"]
    for r in payload["records"] + payload["references"]:
        _finite_scores(r)
    configs = [
        json.loads((Path(r["checkpoint"]).parent / "config.json").read_text()) for r in payload["records"]
    ]
    anchors = [c["model_config"]["anchor"] for c in configs]
    assert anchors == [0, 15]
    assert (out / "teacher_length.png").read_bytes()[:8] == PNG
    assert "| 20 s" in teacher_length.markdown(payload)


def test_teacher_length_rejects_an_anchor_past_the_horizon(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        teacher_length.main(["--anchors", "30"])
    assert "--anchors must lie in [0, 30)" in capsys.readouterr().err
