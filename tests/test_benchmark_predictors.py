"""benchmarks/predictors.py --quick: the expected JSON keys, Markdown table and plot."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import predictors as bench


def test_quick_run_writes_json_markdown_and_png(tmp_path: Path, cache_dir: Path) -> None:
    assert bench.main(["--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "predictors.json").read_text())
    methods = [r["method"] for r in doc["records"]]
    assert methods[:3] == ["cv", "cv-sampled", "linear"]
    for r in doc["records"]:
        assert {
            "method",
            "quoted",
            "dataset",
            "setting",
            "unit",
            "ade",
            "fde",
            "kde_nll",
            "miss_rate",
        } <= set(r)
        assert r["dataset"] == "synthetic" and not r["quoted"]
    text = (tmp_path / "predictors.md").read_text()
    assert "| cv-sampled" in text and "synthetic long-term" in text
    assert (tmp_path / "predictors_fde.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_markdown_marks_quoted_rows() -> None:
    where = {"dataset": "sdd", "setting": "long", "unit": "px"}
    measured = {"ade": 1.0, "fde": 2.0, "kde_nll": None, "miss_rate": 0.5, "ade_std": 0.1, "fde_std": 0.2}
    quoted = {"ade": 48.21, "fde": 72.41, "kde_nll": 10.85, "miss_rate": 0.28}
    records = [
        {"method": "cv", "quoted": False, **where, **measured},
        {"method": "Di-Long (paper, quoted)", "quoted": True, **where, **quoted},
    ]
    text = bench.markdown({"records": records})
    assert "*Di-Long (paper, quoted)*" in text and "1.00 +- 0.10" in text and "72.41 " in text
