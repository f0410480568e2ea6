"""Split assignment by video: deterministic, disjoint, selectable."""

from __future__ import annotations

from pathlib import Path

import pytest

from predictors.data import catalog
from predictors.data.errors import DataNotFoundError
from predictors.data.splits import SDD_TEST_VIDEOS, SplitSpec

IDS = [f"sdd:gates/video{i}" for i in range(9)] + ["sdd:hyang/video8", "sdd:nexus/video5"]


def test_assignment_is_deterministic_disjoint_and_complete() -> None:
    spec = SplitSpec()
    a = spec.assign(IDS)
    assert a == spec.assign(list(reversed(IDS)))
    assert set(a) == set(IDS)
    assert {s for s, v in a.items() if v == "test"} == {
        "sdd:gates/video2",
        "sdd:hyang/video8",
        "sdd:nexus/video5",
    }
    val = spec.select(IDS, "val")
    assert len(val) == 1 and val[0] not in spec.select(IDS, "test")
    assert SplitSpec(seed=1).select(IDS, "val") != val or len(spec.select(IDS, "train")) == 1


def test_explicit_validation_and_custom_test() -> None:
    spec = SplitSpec(test=("gates/video0",), val=("gates/video1",))
    assert spec.select(IDS, "test") == ["sdd:gates/video0"]
    assert spec.select(IDS, "val") == ["sdd:gates/video1"]
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        spec.select(IDS, "dev")
    with pytest.raises(ValueError, match="val_fraction"):
        SplitSpec(val_fraction=1.5)


def test_default_sdd_test_videos_are_trajnet() -> None:
    assert "gates/video2" in SDD_TEST_VIDEOS and len(SDD_TEST_VIDEOS) == 17


def test_raw_sdd_splits_have_windows(data_root: Path, cache_dir: Path) -> None:
    test = catalog.load_windows("sdd", "short", "test", data_root)
    assert set(test.counts_by_scene()) <= {"sdd:gates/video2", "sdd:hyang/video8", "sdd:nexus/video5"}
    train = catalog.load_windows("sdd", "short", "train", data_root)
    assert not set(train.counts_by_scene()) & set(test.counts_by_scene())


def test_empty_split_lists_what_exists(tmp_path: Path) -> None:
    (tmp_path / "sdd" / "gates" / "video0").mkdir(parents=True)
    (tmp_path / "sdd" / "gates" / "video0" / "annotations.txt").write_text("")
    with pytest.raises(DataNotFoundError, match=r"test split of sdd is empty.*sdd:gates/video0"):
        catalog.load_windows("sdd", "long", "test", tmp_path)


def test_unknown_scene_and_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"must be '<dataset>:<name>'"):
        catalog.load_scene("gates/video2", tmp_path)
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'"):
        catalog.load_scene("kitti:0001", tmp_path)
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'"):
        catalog.load_windows("kitti", "long", "test", tmp_path)
