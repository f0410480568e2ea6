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


def test_ind_in_the_data_root_is_picked_up_and_empty_results_are_an_error(tmp_path: Path, cache_dir: Path,
                                                                           capsys) -> None:  # fmt: skip
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from ind_fixture import write_ind_fixture

    write_ind_fixture(tmp_path / "root" / "ind", recordings=("00", "07"), seed=3)
    assert bench._has_ind(str(tmp_path / "root")) and not bench._has_ind(str(tmp_path))
    # the fixture's tracks are shorter than a window and there is no SDD: every cell is skipped, by name
    code = bench.main(["--data-root", str(tmp_path / "root"), "--out", str(tmp_path / "out"), "--seeds", "1"])
    captured = capsys.readouterr()
    assert code == 2 and "nothing to report" in captured.err
    assert "skipping sdd long-term" in captured.out and "skipping ind short-term" in captured.out
    assert not (tmp_path / "out" / "predictors.json").exists()


def test_checkpoints_of_one_method_pool_into_mean_and_std_across_them() -> None:
    where = {"dataset": "sdd", "setting": "long", "unit": "px", "seeds": 3}
    runs = [
        {**where, "checkpoint": f"s{i}.pt", "ade": a, "ade_std": 0.5, "fde": f, "fde_std": 1.0,
         "kde_nll": None, "kde_nll_std": None, "miss_rate": 0.5, "miss_rate_std": 0.0,
         "ade_m": a / 10, "ade_m_std": 0.05, "fde_m": f / 10, "fde_m_std": 0.1}
        for i, (a, f) in enumerate([(60.0, 120.0), (70.0, 130.0), (80.0, 150.0)])
    ]  # fmt: skip
    pooled = bench.pool_checkpoints(runs)
    # the sample std across training seeds (ddof 1): sqrt(200 / 2) = 10, not sqrt(200 / 3)
    assert pooled["ade"] == 70.0 and abs(pooled["ade_std"] - 10.0) < 1e-9
    assert abs(pooled["fde"] - 400 / 3) < 1e-9 and pooled["kde_nll"] is None
    assert pooled["training_seeds"] == 3 and pooled["checkpoint"] == ["s0.pt", "s1.pt", "s2.pt"]
    assert [r["fde"] for r in pooled["per_checkpoint"]] == [120.0, 130.0, 150.0]
    assert pooled["per_checkpoint"][0]["fde_std"] == 1.0  # each keeps its sampling spread
    assert bench.pool_checkpoints(runs[:1]) is runs[0]
    text = bench.markdown({"records": [{"method": "Di-Long", "quoted": False, **pooled}]})
    assert "Di-Long: over training seeds" in text and "70.00 +- 10.00" in text
