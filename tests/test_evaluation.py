"""`dilong predict eval` end to end on a small real subset, and its error messages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cli.main import main
from predictors.evaluation import EvalConfig, build_predictor, evaluate, load_eval_windows

KEYS = {"predictor", "dataset", "setting", "split", "unit", "n_agents", "ade", "fde", "kde_nll", "miss_rate",
        "ade_std", "fde_std"}  # fmt: skip


@pytest.fixture()
def small_root(tmp_path: Path, data_root: Path, cache_dir: Path) -> Path:
    """A data root holding only part of SDD's long-term test split (two videos)."""
    src = data_root / "sdd_processed" / "ynet_pickles_pixels" / "test_longterm.csv"
    lines = src.read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if ln.split(",")[4] in {"coupa_0", "hyang_3"}]
    folder = tmp_path / "root" / "sdd_processed" / "ynet_pickles_pixels"
    folder.mkdir(parents=True)
    (folder / "test_longterm.csv").write_text("\n".join(keep) + "\n")
    (tmp_path / "root" / "sdd").mkdir()
    (tmp_path / "root" / "sdd" / "H_SDD.txt").write_bytes((data_root / "sdd" / "H_SDD.txt").read_bytes())
    return tmp_path / "root"


def test_eval_cli_writes_all_keys(small_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval.json"
    argv = ["predict", "eval", "--predictor", "cv-sampled", "--data-root", str(small_root), "--seeds", "2",
            "--json", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert KEYS <= set(result)
    assert result["unit"] == "px" and result["dataset"] == "sdd" and result["split"] == "test"
    assert set(result["scenes"]) == {"sdd:coupa/video0", "sdd:hyang/video3"}
    assert result["fitted_on"] is None  # no train split in this root: published CVM-S defaults
    assert result["ade"] < result["fde"] and result["ade_std"] >= 0 and 0 <= result["miss_rate"] <= 1
    assert np.isfinite(result["kde_nll"])
    printed = capsys.readouterr().out
    assert "ADE (px)" in printed and "+-" in printed


def test_oracle_is_exact_and_cv_is_deterministic(small_root: Path) -> None:
    oracle = evaluate(EvalConfig(predictor="oracle", data_root=str(small_root), seeds=1), progress=False)
    assert oracle["ade"] == 0.0 and oracle["fde"] == 0.0 and oracle["miss_rate"] == 0.0
    cv = evaluate(EvalConfig(predictor="cv", data_root=str(small_root), seeds=2), progress=False)
    assert cv["ade_std"] == 0.0 and cv["kde_nll"] is None  # all samples equal: KDE undefined
    assert cv["ade"] > 0 and cv["fde_m"] < cv["fde"]  # pixels are smaller than metres here


def test_evaluate_reuses_given_windows_and_predictor(small_root: Path) -> None:
    cfg = EvalConfig(predictor="dilong", data_root=str(small_root), seeds=1)
    windows = load_eval_windows(cfg)
    built, _ = build_predictor(cfg)
    by_name = evaluate(cfg, progress=False)
    given = evaluate(cfg, progress=False, windows=windows, predictor=built)
    assert {k: given[k] for k in KEYS} == {k: by_name[k] for k in KEYS}
    # a predictor built for another setting is still refused
    short = EvalConfig(predictor="cv", setting="short", data_root=str(small_root))
    with pytest.raises(ValueError, match="short-term setting"):
        evaluate(short, progress=False, windows=windows, predictor=built)


def test_sampled_baseline_fits_on_train_and_beats_cv(data_root: Path, cache_dir: Path) -> None:
    cfg = EvalConfig(predictor="cv-sampled", setting="long", data_root=str(data_root), seeds=1)
    sampled = evaluate(cfg, progress=False)
    assert sampled["fitted_on"].startswith("sdd long train")
    cv_cfg = EvalConfig(predictor="cv", setting="long", data_root=str(data_root), seeds=1)
    cv = evaluate(cv_cfg, progress=False)
    assert sampled["fde"] < cv["fde"]  # best-of-20 over sampled headings beats one straight line


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--predictor", "kalman"], "unknown predictor 'kalman'"),
        (["--predictor", "cv", "--checkpoint", "x.pt"], "takes no checkpoint"),
        (["--predictor", "cv-sampled", "--checkpoint", "missing.json"], "missing.json does not exist"),
        (["--predictor", "cv", "--split", "train"], "no SDD long-term train split"),
    ],
)
def test_eval_errors_are_plain(small_root: Path, argv: list[str], message: str, capsys) -> None:
    assert main(["predict", "eval", *argv, "--data-root", str(small_root), "--quiet"]) == 2
    assert message in capsys.readouterr().err
