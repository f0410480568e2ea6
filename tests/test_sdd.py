"""SDD raw reader on the real files, checked against counts computed here from the raw text."""

from __future__ import annotations

import itertools
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from predictors.data import sdd
from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.scene import SEMANTIC_CLASSES
from predictors.data.windows import WindowConfig, count_windows, scene_windows

VIDEOS = ["gates/video2", "hyang/video8", "nexus/video10", "deathCircle/video2"]


def _raw_pedestrian_rows(path: Path) -> dict[int, list[tuple[int, float, float]]]:
    """Plain-Python parse: non-lost Pedestrian rows per track id, as (frame, cx, cy) pixels."""
    rows: dict[int, list[tuple[int, float, float]]] = defaultdict(list)
    for line in path.read_text().splitlines():
        f = line.split()
        if f[9] == '"Pedestrian"' and f[6] == "0":
            rows[int(f[0])].append((int(f[5]), (int(f[1]) + int(f[3])) / 2, (int(f[2]) + int(f[4])) / 2))
    return rows


def _raw_window_count(
    rows: dict[int, list[tuple[int, float, float]]], step: int, window: int, stride: int
) -> int:
    total = 0
    for track in rows.values():
        track.sort()
        pieces, current = [], [track[0]]
        for prev, row in itertools.pairwise(track):
            if row[0] != prev[0] + 1:
                pieces.append(current)
                current = []
            current.append(row)
        pieces.append(current)
        for piece in pieces:
            n = len(piece[::step])
            total += (n - window) // stride + 1 if n >= window else 0
    return total


@pytest.mark.parametrize("video", VIDEOS)
def test_pedestrian_tracks_and_windows_match_raw_file(data_root: Path, video: str) -> None:
    scene = sdd.load_scene(data_root, video)
    raw = _raw_pedestrian_rows(data_root / "sdd" / video / "annotations.txt")
    assert len(scene.tracks_of("Pedestrian")) == len(raw)
    long_cfg, short_cfg = WindowConfig.preset("long"), WindowConfig.preset("short")
    assert count_windows(scene, long_cfg) == _raw_window_count(raw, 30, 35, 35)
    assert count_windows(scene, short_cfg) == _raw_window_count(raw, 12, 20, 5)
    assert len(scene_windows(scene, short_cfg)) == count_windows(scene, short_cfg)


def test_positions_are_box_centres_in_metres(data_root: Path) -> None:
    scene = sdd.load_scene(data_root, "sdd:gates/video2")
    scale = sdd.load_scales(data_root)["gates/video2"]
    raw = _raw_pedestrian_rows(data_root / "sdd" / "gates" / "video2" / "annotations.txt")
    track = next(t for t in scene.tracks if t.agent_id in raw and t.label == "Pedestrian")
    frames, cx, cy = map(np.array, zip(*sorted(raw[track.agent_id]), strict=True))
    np.testing.assert_array_equal(track.frames, frames)
    np.testing.assert_allclose(track.positions, np.stack([cx, cy], 1) * scale)
    np.testing.assert_allclose(scene.to_pixels(track.positions), np.stack([cx, cy], 1))
    assert scene.fps == 30.0 and scene.meters_per_pixel == scale
    assert scene.scene_id == "sdd:gates/video2"


def test_all_classes_kept_with_labels(data_root: Path) -> None:
    scene = sdd.load_scene(data_root, "gates/video4")
    counts = scene.agents_by_class()
    assert {"Pedestrian", "Biker", "Skater", "Car", "Bus"} <= set(counts)
    assert counts["Pedestrian"] == 44


def test_reference_image_and_semantic_map_align(data_root: Path) -> None:
    scene = sdd.load_scene(data_root, "nexus/video10")
    img = scene.reference_image
    assert img.shape == (*scene.image_size, 3) and img.dtype == np.uint8
    onehot = scene.semantic_map()
    assert onehot.shape == (len(SEMANTIC_CLASSES), *scene.image_size)
    np.testing.assert_array_equal(onehot.sum(axis=0), 1.0)
    # Pedestrians mostly walk on walkable classes (they also enter doors, labelled structure); a map
    # flipped upside down, i.e. misaligned, puts far fewer of them there.
    px = (
        np.concatenate([t.positions for t in scene.tracks_of("Pedestrian")]) / scene.meters_per_pixel
    ).astype(int)
    rows = px[:, 1].clip(0, scene.image_size[0] - 1)
    cols = px[:, 0].clip(0, scene.image_size[1] - 1)
    walkable = np.isin(scene.semantic_labels[rows, cols], [1, 2, 4]).mean()
    flipped = np.isin(scene.semantic_labels[::-1][rows, cols], [1, 2, 4]).mean()
    assert walkable > 0.5 and walkable > flipped + 0.1


def test_frame_index_lists_who_is_present(data_root: Path) -> None:
    scene = sdd.load_scene(data_root, "hyang/video9")
    frame = int(np.median(np.concatenate([t.frames for t in scene.tracks])))
    idx, pos = scene.present(frame)
    expected = [i for i, t in enumerate(scene.tracks) if frame in set(t.frames.tolist())]
    assert sorted(idx.tolist()) == expected
    for i, p in zip(idx, pos, strict=True):
        t = scene.tracks[i]
        np.testing.assert_array_equal(p, t.positions[np.flatnonzero(t.frames == frame)[0]])


def test_unknown_video_lists_available(data_root: Path) -> None:
    with pytest.raises(DataNotFoundError, match=r"gates/video2"):
        sdd.load_scene(data_root, "gates/video99")


# --------------------------------------------------------------------------- malformed input
def _fake_root(tmp_path: Path, lines: list[str], scale: bool = True) -> Path:
    folder = tmp_path / "sdd" / "plaza" / "video0"
    folder.mkdir(parents=True)
    (folder / "annotations.txt").write_text("\n".join(lines) + "\n")
    import cv2

    cv2.imwrite(str(folder / "reference.jpg"), np.zeros((40, 60, 3), np.uint8))
    if scale:
        (tmp_path / "sdd" / "estimated_scales.yaml").write_text("plaza:\n  video0:\n    scale: 0.05\n")
    return tmp_path


GOOD = '1 10 10 20 20 {f} 0 0 0 "Pedestrian"'


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ('1 10 10 20 20 3 0 0 "Pedestrian"', "9 fields"),
        ('1 10 ten 20 20 3 0 0 0 "Pedestrian"', "ymin 'ten' is not an integer"),
        ('1 10 10 20 20 3 0 0 0 "Robot"', 'unknown label "Robot"'),
        ('1 10 10 20 20 3 7 0 0 "Pedestrian"', "lost = 7"),
    ],
)
def test_malformed_line_is_named(tmp_path: Path, bad: str, message: str) -> None:
    root = _fake_root(tmp_path, [GOOD.format(f=1), GOOD.format(f=2), bad, GOOD.format(f=4)])
    with pytest.raises(DataFormatError) as info:
        sdd.load_scene(root, "plaza/video0")
    text = str(info.value)
    assert "annotations.txt, line 3" in text and message in text
    assert info.value.line == 3


def test_missing_scale_is_explained(tmp_path: Path) -> None:
    root = _fake_root(tmp_path, [GOOD.format(f=1)], scale=False)
    (tmp_path / "sdd" / "estimated_scales.yaml").write_text("other:\n  video0:\n    scale: 0.05\n")
    with pytest.raises(DataNotFoundError, match=r"no metres-per-pixel scale for plaza/video0.*other/video0"):
        sdd.load_scene(root, "plaza/video0")


def test_mask_of_wrong_size_is_rejected(tmp_path: Path) -> None:
    import cv2

    root = _fake_root(tmp_path, [GOOD.format(f=1)])
    masks = tmp_path / "sdd_semantic" / "train_masks"
    masks.mkdir(parents=True)
    cv2.imwrite(str(masks / "plaza_0_mask.png"), np.ones((30, 60), np.uint8))
    scene = sdd.load_scene(root, "plaza/video0")
    with pytest.raises(DataFormatError, match=r"mask is 60x30 px but the reference image is 60x40 px"):
        _ = scene.semantic_labels


def test_lost_rows_dropped_and_gaps_split(tmp_path: Path) -> None:
    lines = [GOOD.format(f=f) for f in range(0, 10)]
    lines[4] = lines[4].replace(" 0 0 0 ", " 1 0 0 ")  # frame 4 lost
    root = _fake_root(tmp_path, lines)
    scene = sdd.load_scene(root, "plaza/video0")
    (track,) = scene.tracks
    assert 4 not in track.frames.tolist() and len(track) == 9
    assert [len(p) for p in track.segments()] == [4, 5]
    np.testing.assert_allclose(track.positions[0], [0.75, 0.75])  # centre (15, 15) px x 0.05 m/px
