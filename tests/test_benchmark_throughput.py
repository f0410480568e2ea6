"""python -m benchmarks.throughput --quick [--only ...]: JSON keys, ratios against each phase's
baseline, target verdicts, PNGs and Markdown. Never a timing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import throughput as bench

PNG = b"\x89PNG\r\n\x1a\n"


def _positive(value: object) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def _run(out: Path, *argv: str) -> dict:
    assert bench.main(["--quick", "--quiet", "--out", str(out), *argv]) == 0
    return json.loads((out / "throughput.json").read_text())


def _check_verdicts(doc: dict) -> None:
    """Every ``target`` entry is TARGETS' and its verdict follows from the measured figure."""
    measured = [(bench.TARGETS["env"][e["case"]], e["steps_per_s"], e["target"])
                for e in doc.get("env", {}).get("cases", []) if "target" in e]  # fmt: skip
    measured += [(bench.TARGETS["learn"][e["case"]], e["steps_per_s"], e["target"])
                 for e in doc.get("learn", {}).get("cases", []) if "target" in e]  # fmt: skip
    measured += [(bench.TARGETS["latency"][(r["predictor"], r["agents"])], r["median_ms"], r["target"])
                 for r in doc.get("latency", {}).get("rows", []) if "target" in r]  # fmt: skip
    for target, value, entry in measured:
        assert entry == target.check(value)
        assert entry["met"] is (value >= target.value if target.op == ">=" else value <= target.value)
    assert [(g["measured"], g["met"]) for g in doc["targets"]] == [(v, e["met"]) for _, v, e in measured]


def test_quick_run_writes_every_phase_json_markdown_and_pngs(tmp_path: Path, cache_dir: Path) -> None:
    doc = _run(tmp_path)
    assert {"benchmark", "quick", "phases", "machine", "data", "plots", "env", "vec_env", "latency",
            "training", "peak_rss_mb", "memory_by_phase_mb", "targets", "notes"} <= set(doc)  # fmt: skip
    assert doc["benchmark"] == bench.NAME and doc["quick"] is True and doc["phases"] == list(bench.PHASES)
    assert "plaza" in doc["data"] and doc["machine"]["cores"] >= 1
    assert list(doc["memory_by_phase_mb"]) == list(bench.PHASES)
    assert _positive(doc["peak_rss_mb"]) and all(_positive(v) for v in doc["memory_by_phase_mb"].values())

    env = doc["env"]["cases"]
    cases = {e["case"]: e for e in env}
    assert {"none", "cv online", "oracle online", "cv cached"} <= set(cases) and env[0]["case"] == "none"
    for e in env:
        assert _positive(e["steps_per_s"]) and e["ratio"] == pytest.approx(
            e["steps_per_s"] / env[0]["steps_per_s"]
        )
    assert set(bench.TARGETS["env"]) == {e["case"] for e in env if "target" in e}

    vec = doc["vec_env"]["cases"]
    single = cases["cv cached"]["steps_per_s"]
    assert [e["envs"] for e in vec] == [1, 2] and doc["vec_env"]["single_process_steps_per_s"] == single
    for e in vec:
        assert e["ratio"] == pytest.approx(e["steps_per_s"] / vec[0]["steps_per_s"])
        assert e["vs_single_process"] == pytest.approx(e["steps_per_s"] / single)

    rows = doc["latency"]["rows"]
    assert {r["predictor"] for r in rows} >= {"cv", "cv-sampled", "linear", "oracle"}
    base = {r["agents"]: r["median_ms"] for r in rows if r["predictor"] == "cv-sampled"}
    assert sorted(base) == [1, 20, 200]
    for r in rows:
        assert _positive(r["median_ms"]) and r["ratio"] == pytest.approx(r["median_ms"] / base[r["agents"]])
    assert any(r["predictor"] == "cv-sampled" and r["agents"] == 200 and "target" in r for r in rows)

    train = doc["training"]["cases"]
    assert train and all(_positive(e["windows_per_s"]) for e in train)
    assert all(e["ratio"] == pytest.approx(e["windows_per_s"] / train[0]["windows_per_s"]) for e in train)

    learn = doc["learn"]["cases"]
    assert [(e["case"], e["envs"]) for e in learn] == [
        ("1 env", 1), ("16 envs, 1 process", 16), ("16 envs, worker processes", 16)
    ]  # fmt: skip
    assert learn[2]["workers"] >= 2 and all(0.0 < e["collect_share"] <= 1.0 for e in learn)
    assert all(e["ratio"] == pytest.approx(e["steps_per_s"] / learn[0]["steps_per_s"]) for e in learn)
    assert set(bench.TARGETS["learn"]) == {e["case"] for e in learn if "target" in e}
    _check_verdicts(doc)

    assert doc["plots"] == ["throughput_env.png", "throughput_latency.png"]
    for name in doc["plots"]:
        assert (tmp_path / name).read_bytes()[:8] == PNG
    text = bench.markdown(json.loads((tmp_path / "throughput.json").read_text()))
    for name in [*cases, "cv-sampled", "x2", "Targets", "Peak memory"]:
        assert name in text
    assert "partial run" not in text
    assert (tmp_path / "throughput.md").read_text() == text
    assert not list(tmp_path.glob("*.tmp*"))


def test_only_runs_the_phases_named(tmp_path: Path, cache_dir: Path) -> None:
    doc = _run(tmp_path, "--only", "latency", "vec_env")
    assert doc["phases"] == ["vec_env", "latency"]  # suite order, whatever order they were named in
    assert "env" not in doc and "training" not in doc and {"vec_env", "latency"} <= set(doc)
    assert list(doc["memory_by_phase_mb"]) == ["vec_env", "latency"]
    vec = doc["vec_env"]["cases"]  # no single-process run to compare with
    assert doc["vec_env"]["single_process_steps_per_s"] is None
    assert all("vs_single_process" not in e for e in vec) and vec[0]["ratio"] == 1.0
    _check_verdicts(doc)
    assert all("env" not in g["what"] for g in doc["targets"])
    assert any("partial run: only vec_env, latency" in n for n in doc["notes"])
    text = (tmp_path / "throughput.md").read_text()
    assert "Predictor latency" in text and "SubprocVecEnv" in text and "Env steps/s" not in text

    # another partial run into the same folder measures its phase and keeps the others' figures
    earlier = doc
    doc = _run(tmp_path, "--only", "latency")
    assert doc["phases"] == ["vec_env", "latency"] and doc["kept_phases"] == ["vec_env"]
    assert doc["vec_env"] == earlier["vec_env"] and doc["latency"] != earlier["latency"]
    assert any("vec_env kept from the earlier results" in n for n in doc["notes"])
    _check_verdicts(doc)
    with pytest.raises(SystemExit) as exit_info:  # a full partial run over --quick results: refused
        bench.main(["--quiet", "--out", str(tmp_path), "--only", "latency"])
    assert exit_info.value.code == 2


def test_an_unknown_phase_is_an_error(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--quick", "--only", "env", "fastest"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --only: invalid choice: 'fastest'" in err
    assert all(name in err.split("invalid choice")[1] for name in bench.PHASES)


def test_targets_are_defined_once_and_checked_both_ways() -> None:
    assert set(bench.TARGETS) == {"env", "latency", "learn"}
    at_least = bench.TARGETS["env"]["cv cached"]
    assert (at_least.op, at_least.value, at_least.unit) == (">=", 3000.0, "steps/s")
    assert at_least.check(3000.0)["met"] is True and at_least.check(2999.0)["met"] is False
    at_most = bench.TARGETS["latency"][("dilong", 20)]
    assert at_most.check(50.0) == {"op": "<=", "value": 50.0, "unit": "ms", "met": True}
    assert at_most.check(50.1)["met"] is False
    assert bench.TARGETS["latency"][("cv-sampled", 200)].value == 5.0
    assert bench.TARGETS["env"]["cv online"].value == 2000.0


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
    assert [g["what"] for g in bench.targets(payload)] == [
        "env steps/s, cv cached",
        "dilong latency, 20 agents",
    ]
    # an empty payload (a benchmark that measured nothing) still renders
    assert bench.markdown({"benchmark": "throughput"}).strip() == ""
