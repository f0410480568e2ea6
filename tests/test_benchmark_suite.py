"""`dilong bench all` (benchmarks/suite.py) and the README renderer (benchmarks/readme.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import readme, suite
from benchmarks.machine import machine_info

MACHINE = {"cpu": "Test CPU", "cores": 2, "memory_gib": 24.0, "python": "3.12.0", "torch": "2.13.0",
           "torch_threads": 2, "gpu": None, "platform": "Linux"}  # fmt: skip


def _fixture_results(folder: Path, quick: bool = False) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    where = {"dataset": "sdd", "setting": "long", "unit": "px", "quoted": False}
    payload = {
        "benchmark": "predictors", "quick": quick, "machine": MACHINE, "data": "fixture SDD windows",
        "differs_from_paper": "a fixture", "plots": ["predictors_fde.png", "missing.png"],
        "records": [
            {"method": "cv-sampled", **where, "ade": 78.88, "fde": 145.42, "kde_nll": 12.52,
             "miss_rate": 0.58, "ade_std": 1.09, "fde_std": 2.49},
            {"method": "Di-Long (paper, quoted)", **where, "quoted": True, "ade": 48.21, "fde": 72.41,
             "kde_nll": 10.85, "miss_rate": 0.28},
        ],
    }  # fmt: skip
    (folder / "predictors.json").write_text(json.dumps(payload))
    (folder / "predictors_fde.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    rec = {"unit": "px", "train_windows": 40, "test_windows": 10, "ade_std": 0.0, "fde_std": 0.0}
    row = {"method": "cv", "horizon_s": 30, "ade": 120.5, "fde": 290.25, **rec}
    payload = {"benchmark": "horizon", "quick": quick, "machine": MACHINE, "data": "fixture raw SDD",
               "samples": 20, "plots": [], "records": [row]}  # fmt: skip
    (folder / "horizon.json").write_text(json.dumps(payload))


def _readme(path: Path) -> Path:
    path.write_text(f"# Title\n\n## Results\n\n{readme.BEGIN}\nstale text\n{readme.END}\n\n## After\nkept\n")
    return path


def test_renderer_builds_the_section_from_json_alone(tmp_path: Path) -> None:
    results = tmp_path / "benchmarks" / "results"
    _fixture_results(results)
    doc = _readme(tmp_path / "README.md")
    assert readme.main(["--results", str(results), "--readme", str(doc)]) == 0
    text = doc.read_text()
    assert "stale text" not in text and text.endswith("## After\nkept\n") and text.startswith("# Title")
    section = text.split(readme.BEGIN)[1].split(readme.END)[0]
    assert "Machine: 2 cores of Test CPU, 24 GiB RAM" in section
    assert section.index("### Forecast accuracy") < section.index("### Longer horizons")
    assert "| cv-sampled" in section and "78.88 +- 1.09" in section and "*Di-Long (paper, quoted)*" in section
    assert "Data: fixture SDD windows. Differs from the paper: a fixture." in section
    assert "![predictors: predictors_fde.png](benchmarks/results/predictors_fde.png)" in section
    assert "missing.png" not in section  # a plot that is not there is not linked
    assert "120.50 / 290.25" in section and "Quick" not in section
    assert readme.main(["--results", str(results), "--readme", str(doc), "--check"]) == 0
    _fixture_results(results, quick=True)  # the JSON changed: the README is now stale
    assert readme.main(["--results", str(results), "--readme", str(doc), "--check"]) == 1
    assert readme.main(["--results", str(results), "--readme", str(doc)]) == 0
    assert "**Quick (CI-sized) run: not a result.**" in doc.read_text()


def test_renderer_names_what_is_wrong(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _fixture_results(results)
    doc = tmp_path / "README.md"
    doc.write_text("# no markers\n")
    with pytest.raises(ValueError, match="needs exactly one '<!-- results:begin -->'"):
        readme.main(["--results", str(results), "--readme", str(doc)])
    (results / "horizon.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"horizon.json is not valid JSON"):
        readme.load_payloads(results)
    (results / "horizon.json").write_text(json.dumps({"benchmark": "navigation"}))
    with pytest.raises(ValueError, match="does not say benchmark 'horizon'"):
        readme.load_payloads(results)


def test_suite_reports_a_failing_benchmark_and_runs_the_rest(tmp_path: Path) -> None:
    out, missing = tmp_path / "res", tmp_path / "no-such-root"
    record = suite.run_suite(out, data_root=str(missing), only=["horizon", "teacher_length"], progress=False)
    assert [r["benchmark"] for r in record["runs"]] == ["horizon", "teacher_length"]  # the second still ran
    for r in record["runs"]:
        assert r["status"] == "failed" and r["error"].startswith("exit status ")
        assert "no-such-root" in r["error"], r["error"]  # the cause, from the benchmark's own stderr
    written = json.loads((out / "suite.json").read_text())
    assert written["runs"] == record["runs"] and written["machine"]["cores"] == machine_info()["cores"]
    assert not (out / "horizon.json").exists()
    with pytest.raises(ValueError, match="unknown benchmark"):
        suite.run_suite(out, only=["fastest"], progress=False)


def test_renderer_marks_a_benchmark_whose_last_run_failed(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _fixture_results(results)
    runs = [{"benchmark": "horizon", "status": "failed", "error": "exit status 1: disk full"},
            {"benchmark": "predictors", "status": "ok", "error": None}]  # fmt: skip
    (results / "suite.json").write_text(json.dumps({"runs": runs}))
    section = readme.render(results, "benchmarks/results")
    horizon_part = section.split("### Longer horizons")[1]
    assert "last run failed (exit status 1: disk full)" in horizon_part
    assert "last run failed" not in section.split("### Longer horizons")[0]


def test_bench_all_exits_nonzero_when_one_fails(tmp_path: Path) -> None:
    from benchmarks.cli.main import main as cli

    argv = [
        "bench",
        "all",
        "--only",
        "horizon",
        "--out",
        str(tmp_path),
        "--quiet",
        "--data-root",
        str(tmp_path / "x"),
    ]
    assert cli(argv) == 1
    assert json.loads((tmp_path / "suite.json").read_text())["runs"][0]["status"] == "failed"


@pytest.mark.parametrize("name", suite.BENCHMARKS)
def test_every_benchmark_takes_the_flags_the_suite_passes(name: str, capsys, tmp_path: Path) -> None:
    import importlib

    module = importlib.import_module(f"benchmarks.{name}")
    argv = ["--out", str(tmp_path), "--quiet", "--quick", "--data-root", str(tmp_path), "--bogus"]
    with pytest.raises(SystemExit):
        module.main(argv)
    err = capsys.readouterr().err
    assert "unrecognized arguments: --bogus" in err and "--quiet" not in err.split("unrecognized")[1]
