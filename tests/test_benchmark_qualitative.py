"""benchmarks.qualitative: windows picked by a stated rule, drawn on SDD reference images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import qualitative


def test_pick_windows_takes_fde_quantiles_one_per_video() -> None:
    fde = np.arange(10.0)[::-1]  # row 9 is the best, row 0 the worst
    videos = ["a"] * 5 + ["b"] * 5
    rows = qualitative.pick_windows(fde, videos, 2)
    # quantile 0.25 -> rank 2 (row 7, video b); 0.75 -> rank 7 (row 2, video a)
    assert rows == [7, 2]
    # a third panel would need a third video: only as many panels as videos
    assert qualitative.pick_windows(fde, videos, 3) == qualitative.pick_windows(fde, videos, 2)
    # the quantile's own window is in a used video: the nearest rank of an unused one stands in
    assert qualitative.pick_windows(fde, ["a"] * 9 + ["b"], 2) == [7, 9]  # row 9: b, rank 0
    with pytest.raises(ValueError, match="at least 1"):
        qualitative.pick_windows(fde, videos, 0)


def test_figure_and_record_on_real_test_windows(data_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "q"
    code = qualitative.main(
        ["--data-root", str(data_root), "--out", str(out), "--max-windows", "60", "--windows", "2",
         "--samples", "3"]
    )  # fmt: skip
    assert code == 0
    record = json.loads((out / "qualitative.json").read_text())
    panels = record["panels"]
    assert 1 <= len(panels) <= 2 and len({p["scene"] for p in panels}) == len(panels)
    assert record["windows_considered"] == 60 and record["models"] == {"full": "shipped"}
    for p in panels:
        assert np.asarray(p["samples_px"]["full"]).shape == (3, 30, 2)
        assert np.asarray(p["observed_px"]).shape == (5, 2) and p["fde_px"]["full"] >= 0
    assert (out / "qualitative.png").stat().st_size > 10_000


def test_bad_arguments_and_missing_images_exit_2(data_root: Path, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        qualitative.main(["--compare", "no-equals-sign"])
    assert exc.value.code == 2 and "LABEL=CKPT" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        qualitative.main(["--compare", f"none={tmp_path / 'absent.pt'}"])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err
    # a data root with the processed splits but no reference images
    root = tmp_path / "root"
    (root / "sdd").mkdir(parents=True)
    for name in ("sdd_processed", "sdd_semantic"):
        (root / name).symlink_to(data_root / name)
    code = qualitative.main(["--data-root", str(root), "--out", str(tmp_path / "o"), "--max-windows", "20",
                             "--windows", "1", "--samples", "2"])  # fmt: skip
    assert code == 2
    assert "reference.jpg" in capsys.readouterr().err
