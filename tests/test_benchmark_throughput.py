"""benchmarks/throughput.py --quick: JSON structure, positive finite ratios, PNGs, Markdown (no timings)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from benchmarks import throughput as bench

PNG = b"\x89PNG\r\n\x1a\n"


def _positive(value: object) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_quick_run_writes_json_markdown_and_pngs(tmp_path: Path, cache_dir: Path) -> None:
    assert bench.main(["--quick", "--quiet", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "throughput.json").read_text())
    assert {"benchmark", "quick", "machine", "data", "plots", "env", "vec_env", "latency", "training",
            "peak_rss_mb", "targets"} <= set(doc)  # fmt: skip
    assert doc["benchmark"] == bench.NAME and doc["quick"] is True
    assert "plaza" in doc["data"] and doc["machine"]["cores"] >= 1

    cases = {e["case"]: e for e in doc["env"]["cases"]}
    assert {"none", "cv online", "cv cached"} <= set(cases)
    assert cases["none"]["ratio"] == 1.0
    for e in cases.values():
        assert _positive(e["steps_per_s"]) and _positive(e["ratio"])
    assert cases["cv online"]["target"]["value"] == 2000 and cases["cv cached"]["target"]["value"] == 3000

    vec = doc["vec_env"]["cases"]
    assert [e["envs"] for e in vec] == [1, 2] and vec[0]["ratio"] == 1.0
    assert all(_positive(e["ratio"]) and _positive(e["vs_single_process"]) for e in vec)

    rows = doc["latency"]["rows"]
    assert {r["predictor"] for r in rows} >= {"cv", "cv-sampled", "linear", "oracle"}
    assert all(_positive(r["median_ms"]) and _positive(r["ratio"]) for r in rows)
    assert all(r["ratio"] == 1.0 for r in rows if r["predictor"] == "cv-sampled")
    assert any(r["predictor"] == "cv-sampled" and r["agents"] == 200 and "target" in r for r in rows)

    train = doc["training"]["cases"]
    assert train and all(_positive(e["windows_per_s"]) and _positive(e["ratio"]) for e in train)
    assert _positive(doc["peak_rss_mb"])
    assert all(isinstance(g["met"], bool) for g in doc["targets"])

    assert doc["plots"] == ["throughput_env.png", "throughput_latency.png"]
    for name in doc["plots"]:
        assert (tmp_path / name).read_bytes()[:8] == PNG
    text = bench.markdown(json.loads((tmp_path / "throughput.json").read_text()))
    for name in [*cases, "cv-sampled", "x2", "Targets", "Peak memory"]:
        assert name in text
    assert (tmp_path / "throughput.md").read_text() == text
    assert not list(tmp_path.glob("*.tmp*"))


def test_markdown_renders_a_constructed_payload() -> None:
    env = [
        {"case": "none", "steps_per_s": 4000.0, "us_per_step": 250.0, "mean_agents_present": 21.0,
         "ratio": 1.0},
        {"case": "cv cached", "steps_per_s": 2500.0, "us_per_step": 400.0, "mean_agents_present": 21.0,
         "ratio": 0.625, "target": {"op": ">=", "value": 3000.0, "unit": "steps/s", "met": False}},
    ]  # fmt: skip
    latency = [
        {"predictor": "cv-sampled", "agents": 20, "median_ms": 0.2, "ratio": 1.0},
        {"predictor": "dilong", "agents": 20, "median_ms": 40.0, "ratio": 200.0,
         "target": {"op": "<=", "value": 50.0, "unit": "ms", "met": True}},
    ]  # fmt: skip
    payload = {
        "benchmark": "throughput",
        "env": {"scene": "synthetic:plaza", "baseline": "none", "cases": env},
        "vec_env": {"config": "cv cached", "start_method": "forkserver", "baseline": "x1", "cases": [
            {"envs": 1, "steps_per_s": 900.0, "ratio": 1.0, "vs_single_process": 0.36},
            {"envs": 2, "steps_per_s": 1700.0, "ratio": 1.89, "worker_peak_rss_mb": 310.0}]},
        "latency": {"scene": "synthetic:plaza", "samples": 20, "horizon_s": 30, "baseline": "cv-sampled",
                    "rows": latency},
        "training": {"preset": "cpu", "data": "plaza windows", "windows": 112, "baseline": "1 thread(s)",
                     "cases": [{"threads": 1, "windows_per_s": 40.0, "ratio": 1.0, "ms_per_batch": 400.0,
                                "data_ms_per_batch": 2.0, "epoch_s_estimate": 3.0}]},
        "peak_rss_mb": 812.3,
        "memory_by_phase_mb": {"env": 500.0},
    }  # fmt: skip
    text = bench.markdown(payload)
    assert "| cv cached" in text and "0.62x" in text and ">= 3000: MISSED" in text
    assert "| x2" in text and "1.89x" in text and "310" in text
    assert "40 (200x)" in text and "0.2 (1.00x)" in text
    assert "dilong latency, 20 agents" in text and "| ok" in text
    assert "40" in text and "812" in text and "after env" in text
    # an empty payload (a benchmark that measured nothing) still renders
    assert bench.markdown({"benchmark": "throughput"}).strip() == ""
