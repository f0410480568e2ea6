"""benchmarks/tradeoff.py: convergence read from a run's CSV, and a quick run's table and files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import sweeps, tradeoff


def _csv(path: Path, fde: list[float]) -> Path:
    rows = ["epoch,seconds,val_fde_m,val_fde_px"]
    rows += [f"{e},{10.0 + e},{v},{v * 30}" for e, v in enumerate(fde, start=1)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_convergence_compares_the_last_quarter_with_the_best_before(tmp_path: Path) -> None:
    still = sweeps.convergence(_csv(tmp_path / "a.csv", [8.0, 6.0, 5.0, 4.8, 4.6, 4.4, 4.0, 3.0]))
    assert still["epochs"] == 8 and still["best_epoch"] == 8 and still["best_val_fde_m"] == 3.0
    assert still["last_quarter_gain"] == pytest.approx((4.4 - 3.0) / 4.4) and not still["plateaued"]
    assert still["train_seconds"] == pytest.approx(sum(10.0 + e for e in range(1, 9)))
    flat = sweeps.convergence(_csv(tmp_path / "b.csv", [8.0, 5.0, 4.0, 3.0, 3.05, 3.1, 3.02, 3.04]))
    assert flat["best_epoch"] == 4 and flat["plateaued"] and flat["last_quarter_gain"] < 0
    assert flat["val_fde_px"][0] == pytest.approx(240.0)
    with pytest.raises(ValueError, match="holds no epochs"):
        sweeps.convergence(_csv(tmp_path / "c.csv", []))


def test_quick_run_scores_times_and_draws_every_candidate(tmp_path: Path, cache_dir: Path) -> None:
    out = tmp_path / "out"
    argv = ["--quick", "--quiet", "--out", str(out), "--candidates", "cpu", "cpu-goal", "--repeats", "2"]
    assert tradeoff.main([*argv, "--training-seeds", "2"]) == 0
    payload = json.loads((out / "tradeoff.json").read_text())
    records = {r["candidate"]: r for r in payload["records"]}
    assert list(records) == ["shipped", "cpu", "cpu-goal"]  # the shipped one is calibrated on SDD only
    assert all(s["calibration"]["split"] == "val" for s in records["cpu-goal"]["per_seed"])
    assert records["shipped"]["latency"]["ratio_to_shipped"] == 1.0
    for name in ("cpu", "cpu-goal"):
        r = records[name]
        assert r["epochs"] == 1 and r["fde"] > 0 and r["latency"]["repeats"] == 2
        assert r["model"] == tradeoff.CANDIDATES[name].model
        assert r["training_seeds"] == 2 and [s["seed"] for s in r["per_seed"]] == [0, 1]
        assert r["fde"] == pytest.approx(sum(s["fde"] for s in r["per_seed"]) / 2)
    assert "2+ training seeds" in (out / "tradeoff.md").read_text()
    # seeds per candidate: cpu keeps its two, cpu-goal is its seed 0 alone
    mixed = [*argv[:4], "--candidates", "cpu:2", "cpu-goal", "--repeats", "2"]
    assert tradeoff.main(mixed) == 0
    records = {r["candidate"]: r for r in json.loads((out / "tradeoff.json").read_text())["records"]}
    assert records["cpu"]["training_seeds"] == 2 and records["cpu-goal"]["training_seeds"] == 1
    assert (
        "cpu 2 training seeds, cpu-goal 1 training seed"
        in json.loads((out / "tradeoff.json").read_text())["differs_from_paper"]
    )
    assert (out / "tradeoff.png").stat().st_size > 0
    table = (out / "tradeoff.md").read_text()
    assert "| cpu-goal " in table and "vs shipped" in table
    # a rerun finds the trainings done (job records) and only scores again; one seed: seed 0's runs
    assert tradeoff.main(argv) == 0
    records = {r["candidate"]: r for r in json.loads((out / "tradeoff.json").read_text())["records"]}
    assert records["cpu-goal"]["calibration"]["split"] == "val" and "per_seed" not in records["cpu-goal"]
    # --keep-earlier: a run of one candidate keeps the other's row from the file, marked
    assert tradeoff.main([*argv[:4], "--candidates", "cpu", "--repeats", "2", "--keep-earlier"]) == 0
    payload = json.loads((out / "tradeoff.json").read_text())
    records = {r["candidate"]: r for r in payload["records"]}
    assert list(records) == ["shipped", "cpu-goal", "cpu"]
    assert records["cpu-goal"]["earlier"]["machine"] and "earlier" not in records["cpu"]
    assert "cpu-goal 1 training seed" in payload["differs_from_paper"]
    assert "| cpu-goal* " in (out / "tradeoff.md").read_text()
    assert tradeoff.main([*argv[:4], "--candidates", "cpu", "--repeats", "2"]) == 0  # without: dropped
    assert [r["candidate"] for r in json.loads((out / "tradeoff.json").read_text())["records"]] == [
        "shipped",
        "cpu",
    ]


@pytest.mark.parametrize(
    ("candidate", "message"), [("cpu:0", "whole number >= 1"), ("nope", "unknown candidate")]
)
def test_bad_candidates_are_named(candidate: str, message: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        tradeoff.main(["--quick", "--candidates", candidate])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
