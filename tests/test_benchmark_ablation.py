"""benchmarks/ablation.py: the paired interval of distillation's gain, and a quick run's rows and files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import ablation


def test_paired_gain_is_a_student_t_interval_over_seeds() -> None:
    sure = ablation.paired_gain([13.0, 15.0, 14.0], [10.0, 10.0, 10.0])  # gains 3, 5, 4: sd 1
    assert sure["gains"] == [3.0, 5.0, 4.0] and sure["mean"] == pytest.approx(4.0)
    half = 4.303 / 3**0.5  # t(0.975, 2 df) x sd / sqrt(n)
    assert sure["ci95"] == pytest.approx([4.0 - half, 4.0 + half]) and sure["significant"]
    unsure = ablation.paired_gain([11.0, 9.0, 13.0], [10.0, 10.0, 10.0])  # gains 1, -1, 3: sd 2
    assert unsure["ci95"][0] < 0 < unsure["ci95"][1] and unsure["significant"] is False
    single = ablation.paired_gain([12.0], [10.0])
    assert single["mean"] == 2.0 and single["ci95"] is None and single["significant"] is None
    with pytest.raises(ValueError, match="paired scores of equal, non-zero length"):
        ablation.paired_gain([1.0, 2.0], [1.0])


def test_quick_run_trains_every_component_row(tmp_path: Path, cache_dir: Path) -> None:
    out = tmp_path / "out"
    argv = ["--quick", "--quiet", "--out", str(out), "--training-seeds", "1"]
    assert ablation.main(argv) == 0
    payload = json.loads((out / "ablation.json").read_text())
    rows = [r["row"] for r in payload["records"]]
    assert rows == [key for key, _, _ in ablation.ROWS]
    for r in payload["records"]:
        goal_free = r["model"].get("use_goal", True) is False
        assert (r["calibration"] is None) == goal_free and r["fde"] > 0 and r["epochs"] == 1
    gain = payload["distillation_gain"]
    full, none = (next(r["fde"] for r in payload["records"] if r["row"] == k) for k in ("full", "goal"))
    assert gain["seeds"] == [0] and gain["mean"] == pytest.approx(none - full)
    table = (out / "ablation.md").read_text()
    assert "| plain temporal model " in table and "*Y-Net (paper, quoted)*" in table
    assert "Distillation's FDE gain" in table
    assert (out / "ablation.png").stat().st_size > 0
