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
    assert rows["horizon"][:3] == ["train / test windows", "cv", "dilong"]
    assert rows["horizon"][3:] == ["dilong T", "dilong epochs (best), training wall, last-quarter val gain"]
    assert rows["10 s"] == ["10 / 4", "1.00 / 2.00", "0.50 / 1.25", "-", "-"]
    assert rows["20 s"] == ["10 / 4", "3.00 / 6.00", "-", "-", "-"]  # no dilong row at 20 s


def test_training_seeds_pool_into_one_record_with_their_spread() -> None:
    from benchmarks.sweeps import convergence_cell, pool_training_seeds

    def seed(i: int, fde: float, gain: float) -> dict:
        return {"method": "dilong", "horizon_s": 10, "seed": i, "temperature": 0.7 + i, "ade": fde / 2,
                "fde": fde, "ade_m": fde / 60, "fde_m": fde / 30, "ade_std": 0.1, "fde_std": 0.2,
                "unit": "px", "train_windows": 10, "test_windows": 4, "epochs": 100, "best_epoch": 60 + i,
                "train_seconds": 600.0 + 60 * i, "last_quarter_gain": gain,
                "plateaued": gain < 0.03}  # fmt: skip

    one = pool_training_seeds([seed(0, 100.0, 0.01)])
    assert one["training_seeds"] == 1 and one["fde_std"] == 0.2  # one model: the sampling std stays
    two = pool_training_seeds([seed(0, 100.0, 0.01), seed(1, 110.0, 0.05)])
    assert two["fde"] == pytest.approx(105.0) and two["ade"] == pytest.approx(52.5)
    assert two["fde_std"] == pytest.approx(7.0711, abs=1e-3)  # across the two seeds, ddof 1
    assert [r["seed"] for r in two["per_seed"]] == [0, 1] and "temperature" not in two
    assert two["plateaued"] is False and two["last_quarter_gain"] == 0.05  # the worst seed decides
    assert convergence_cell(two) == "100 (61), 10 min, +5.0 %"
    assert convergence_cell(one) == "100 (60), 10 min, +1.0 % plateau"
    text = horizon.markdown({"data": "fixture", "samples": 20, "records": [two]})
    row = next(
        [c.strip() for c in line.split("|")[2:-1]] for line in text.splitlines() if line.startswith("| 10 s")
    )
    assert row[1:] == ["52.50 / 105.00 +- 7.07", "0.7, 1.7", "100 (61), 10 min, +5.0 %"]
    assert "mean over 2 training seeds" in text
    with pytest.raises(ValueError, match="no records"):
        pool_training_seeds([])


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


@pytest.mark.parametrize("seconds", [10, 30, 40, 60])
def test_each_horizons_crop_reaches_a_brisk_walk_ahead_and_keeps_the_agent_inside(seconds: int) -> None:
    """The crop a horizon trains with (`horizon.horizon_crop`, planned into its training job) is a
    valid look-ahead crop whose forward edge lies beyond a 1.5 m/s walk of that horizon; up to 30 s
    it is the preset's own."""
    from benchmarks.sweeps import SweepBudget
    from predictors.dilong.crops import CropSpec
    from predictors.dilong.training import PRESETS

    crop = horizon.horizon_crop(seconds)
    preset = PRESETS["cpu"]["crop"]["long"]
    spec = CropSpec(grid=preset["grid"], **crop)  # validates: the agent lies inside
    half = spec.extent_m / 2
    assert spec.lookahead_m + half >= 1.5 * seconds
    if seconds <= 30:
        assert crop == {"meters_per_cell": preset["meters_per_cell"], "lookahead_m": preset["lookahead_m"]}
    (training,) = [j for j in horizon.jobs("synthetic", [seconds], SweepBudget(), None, Path("runs"), 5)
                   if j.name.endswith("dilong training")]  # fmt: skip
    assert training.config["crop"] == crop


def test_teacher_length_quick_sweeps_the_anchor(tmp_path: Path, cache_dir: Path) -> None:
    out = tmp_path / "results"
    argv = [
        "--quick",
        "--quiet",
        "--out",
        str(out),
        "--runs",
        str(tmp_path / "runs"),
        "--training-seeds",
        "2",
    ]
    assert teacher_length.main(argv) == 0
    payload = json.loads((out / "teacher_length.json").read_text())
    assert [r["teacher_obs_s"] for r in payload["records"]] == [5, 20]
    assert [r["method"] for r in payload["references"]] == ["Di-Long w/o distillation", "cv-sampled"]
    for r in payload["records"] + payload["references"]:
        _finite_scores(r)
    for r in payload["records"] + payload["references"][:1]:  # every Di-Long: two seeds, each calibrated
        assert r["training_seeds"] == 2 and [s["seed"] for s in r["per_seed"]] == [0, 1]
        assert r["per_seed"][0]["checkpoint"] != r["per_seed"][1]["checkpoint"]
        assert all(
            Path(s["checkpoint"]).name == "calibrated.pt" and s["temperature"] > 0 for s in r["per_seed"]
        )
        assert r["epochs"] == 1 and r["best_epoch"] == 1
    configs = [json.loads((Path(r["per_seed"][0]["checkpoint"]).parent / "config.json").read_text())
               for r in payload["records"]]  # fmt: skip
    anchors = [c["model_config"]["anchor"] for c in configs]
    assert anchors == [0, 15]
    assert (out / "teacher_length.png").read_bytes()[:8] == PNG
    assert "| 20 s" in teacher_length.markdown(payload)


def test_teacher_length_rejects_an_anchor_past_the_horizon(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        teacher_length.main(["--anchors", "30"])
    assert "--anchors must lie in [0, 30)" in capsys.readouterr().err


def test_sweeps_refuse_zero_training_seeds_by_flag(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        horizon.main(["--quick", "--training-seeds", "0"])
    assert (
        exit_info.value.code == 2 and "--training-seeds must be at least 1, got 0" in capsys.readouterr().err
    )
