"""The ETH/UCY Social-GAN-format reader: real files (counts from the data README) and malformed input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.eth_ucy import ETH_UCY_FOLDS, list_scenes, load_fold, load_scene

#: (rows, distinct ids) per scene, as /work/shared/data/eth_ucy/README.md reports them.
README_COUNTS = {
    "biwi_eth": (5492, 360),
    "biwi_hotel": (6543, 389),
    "crowds_zara01": (5153, 148),
    "crowds_zara02": (9722, 204),
    "crowds_zara03": (5005, 137),
    "students001": (21813, 415),
    "students003": (17953, 434),
    "uni_examples": (2747, 118),
}


def _write(folder: Path, name: str, text: str) -> Path:
    (folder / "all_data").mkdir(parents=True, exist_ok=True)
    path = folder / "all_data" / f"{name}.txt"
    path.write_text(text)
    return path


@pytest.mark.real_data
def test_real_scenes_match_readme_counts(data_root: Path) -> None:
    assert list_scenes(data_root) == sorted(README_COUNTS)
    for name, (rows, ids) in README_COUNTS.items():
        scene = load_scene(data_root, name)
        assert sum(len(t) for t in scene.tracks) == rows == scene.metadata["rows"]
        assert len(scene.tracks) == ids == scene.agents_by_class()["Pedestrian"]
        assert scene.fps == 2.5 and scene.dataset == "eth-ucy" and scene.scene_id == f"eth-ucy:{name}"
        pos = np.concatenate([t.positions for t in scene.tracks])
        w, h = scene.extent_m
        assert pos.min() >= 1.0 - 1e-9 and (pos[:, 0] <= w).all() and (pos[:, 1] <= h).all()
        # Consecutive annotations are consecutive frames: most tracks are one unbroken piece.
        assert np.mean([len(t.segments()) == 1 for t in scene.tracks]) > 0.9


@pytest.mark.real_data
def test_real_file_values_are_recovered_with_the_origin(data_root: Path) -> None:
    scene = load_scene(data_root, "biwi_eth")
    first = scene.tracks[0]
    # all_data/biwi_eth.txt starts "780 1.0 8.46 3.59": ped 1 at frame 780 (= step 78).
    assert first.agent_id == 1 and first.frames[0] == 78
    np.testing.assert_allclose(first.positions[0] + scene.metadata["origin_m"], [8.46, 3.59])


@pytest.mark.real_data
def test_real_folds(data_root: Path) -> None:
    assert [s.metadata["scene"] for s in load_fold(data_root, "univ", "test")] == [
        "students001",
        "students003",
    ]
    train = [s.metadata["scene"] for s in load_fold(data_root, "eth", "train")]
    assert train == sorted(set(README_COUNTS) - {"biwi_eth"})
    val = load_fold(data_root, "zara1", "val")
    assert all(s.metadata["part"] == "val" and s.scene_id.endswith(":val") for s in val)
    assert sorted(ETH_UCY_FOLDS) == ["eth", "hotel", "univ", "zara1", "zara2"]


def test_synthetic_file_round_trip(tmp_path: Path) -> None:
    _write(
        tmp_path, "toy", "0\t1.0\t-2.5\t3.0\n10\t1.0\t-2.0\t3.5\n10\t2.0\t4.0\t-1.0\n\n30\t1.0\t-1.0\t4.5\n"
    )
    scene = load_scene(tmp_path, "toy")
    assert scene.metadata["origin_m"] == (-4.0, -2.0)
    by_id = {t.agent_id: t for t in scene.tracks}
    np.testing.assert_array_equal(by_id[1].frames, [0, 1, 3])
    np.testing.assert_allclose(by_id[1].positions, [[1.5, 5.0], [2.0, 5.5], [3.0, 6.5]])
    assert len(by_id[1].segments()) == 2  # the missing step 2 is a gap
    assert scene.image_size == (75, 90)  # data span + 1 m margins, at 0.1 m/px


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0\t1\t1.0\t2.0\n10\t1\t1.5\n", r"toy\.txt, line 2: 3 fields"),
        ("0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n", r"toy\.txt, line 2: non-numeric field"),
        ("5\t1\t1.0\t2.0\n", r"toy\.txt, line 1: frame 5 is not a multiple of 10"),
        ("0\t1\t1.0\t2.0\n0\t1\t1.0\t2.0\n", r"toy\.txt, line 2: ped 1 appears twice at frame 0"),
        ("0\t1.5\t1.0\t2.0\n", r"toy\.txt, line 1: frame and ped_id must be integers"),
    ],
)
def test_malformed_lines_name_file_and_line(tmp_path: Path, text: str, message: str) -> None:
    _write(tmp_path, "toy", text)
    with pytest.raises(DataFormatError, match=message):
        load_scene(tmp_path, "toy")


def test_missing_scene_and_folder(tmp_path: Path) -> None:
    _write(tmp_path, "toy", "0\t1\t1.0\t2.0\n")
    with pytest.raises(DataNotFoundError, match=r"nope\.txt is missing.*Available: toy"):
        load_scene(tmp_path, "nope")
    with pytest.raises(DataNotFoundError, match="no ETH/UCY Social-GAN copy"):
        list_scenes(tmp_path / "all_data")
    with pytest.raises(ValueError, match="unknown ETH/UCY part"):
        load_scene(tmp_path, "toy", part="test")
