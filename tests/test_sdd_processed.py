"""The literature's processed SDD splits: window shapes, fps, units and the pixel round trip."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from predictors.data import catalog, sdd_processed
from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.windows import WindowConfig


def test_longterm_csv_windows(data_root: Path, cache_dir: Path) -> None:
    test = catalog.load_windows("sdd-processed", "long", "test", data_root)
    assert len(test) == 330  # Y-Net test_longterm minus the held-out little_* scenes
    assert test.obs.shape == (330, 5, 2) and test.fut.shape == (330, 30, 2)
    assert test.fps == 1.0
    # units: metres, so a pedestrian moves well under 3 m between 1 s steps
    steps = np.linalg.norm(np.diff(test.trajectories, axis=1), axis=-1)
    assert np.median(steps) < 2.0 and np.median(steps) > 0.1
    # pixels round trip: metres / ratio gives back the CSV's pixels exactly
    path = data_root / "sdd_processed" / "ynet_pickles_pixels" / "test_longterm.csv"
    with open(path) as fh:
        first = next(csv.DictReader(fh))
    i = int(
        np.flatnonzero((test.agent_id == int(first["trackId"])) & (test.start_frame == int(first["frame"])))[
            0
        ]
    )
    px = test.obs[i, 0] / test.meters_per_pixel[i]
    np.testing.assert_allclose(px, [float(first["x"]), float(first["y"])], atol=1e-9)
    assert test.scene_of(i) == "sdd:" + first["sceneId"].replace("_", "/video")


def test_a_shorter_horizon_cuts_the_same_windows_future(data_root: Path, cache_dir: Path) -> None:
    full = catalog.load_windows("sdd-processed", "long", "train", data_root)
    cut = catalog.load_windows("sdd-processed", "long", "train", data_root,
                               config=WindowConfig.preset("long", pred_len=10))  # fmt: skip
    assert len(cut) == len(full) == 1064 and cut.fut.shape[1:] == (10, 2)
    np.testing.assert_array_equal(cut.fut, full.fut[:, :10])
    np.testing.assert_array_equal(cut.obs, full.obs)
    np.testing.assert_array_equal(cut.neighbour_mask, full.neighbour_mask[:, :, :15])
    with pytest.raises(ValueError, match=r"only a shorter pred_len, cut from their future, and a training"):
        catalog.load_windows("sdd-processed", "long", "test", data_root,
                             config=WindowConfig.preset("long", pred_len=40))  # fmt: skip
    with pytest.raises(ValueError, match=r"fixed \(5 \+ 30 steps at 1 fps\)"):
        catalog.load_windows("sdd-processed", "long", "test", data_root,
                             config=WindowConfig.preset("long", obs_len=8))  # fmt: skip
    with pytest.raises(ValueError, match=r"only the long-term windows may be re-cut"):
        catalog.load_windows("sdd-processed", "short", "train", data_root,
                             config=WindowConfig.preset("short", stride=2))  # fmt: skip
    with pytest.raises(ValueError, match=r"test windows are never re-cut: a stride of 5 steps"):
        catalog.load_windows("sdd-processed", "long", "test", data_root,
                             config=WindowConfig.preset("long", stride=5))  # fmt: skip


def _keyed(w) -> dict:
    return {
        (w.scene_ids[w.scene_index[i]], int(w.agent_id[i]), int(w.start_frame[i])): i for i in range(len(w))
    }


def test_back_to_back_windows_are_stitched_and_cut_again(data_root: Path, cache_dir: Path) -> None:
    files = catalog.load_windows("sdd-processed", "long", "train", data_root)
    same = sdd_processed.recut_tracks(files, 35)  # cut where Y-Net cut: the files' windows again
    a, b = _keyed(files), _keyed(same)
    assert a.keys() == b.keys() and len(same) == 1064
    order = [b[k] for k in a]
    np.testing.assert_array_equal(same.trajectories[order], files.trajectories[list(a.values())])
    np.testing.assert_array_equal(same.neighbour_mask[order].sum((1, 2)), files.neighbour_mask.sum((1, 2)))
    recut = catalog.load_windows("sdd-processed", "long", "train", data_root,
                                 config=WindowConfig.preset("long", stride=5))  # fmt: skip
    assert len(recut) == 2756
    assert set(a) <= set(_keyed(recut))  # every window of the files is one of the re-cut ones
    # a re-cut window that straddles two of the files' windows follows the track through both
    old, cut = files.trajectories, recut.trajectories  # (properties that concatenate obs and fut)
    by_frame = {}
    for (scene, agent, start), i in a.items():
        for k in range(35):
            by_frame[(scene, agent, start + 30 * k)] = old[i, k]
    new = [(k, i) for k, i in _keyed(recut).items() if k not in a]
    assert len(new) == 2756 - 1064
    for (scene, agent, start), i in new[::50]:
        expected = np.stack([by_frame[(scene, agent, start + 30 * k)] for k in range(35)])
        np.testing.assert_array_equal(cut[i], expected)
    val = catalog.load_windows("sdd-processed", "long", "val", data_root,
                               config=WindowConfig.preset("long", stride=5))  # fmt: skip

    def present(w) -> set[str]:
        return {w.scene_ids[i] for i in np.unique(w.scene_index)}

    assert len(val) == 116 and present(val) and not present(val) & present(recut)


def test_trajnet_short_windows_in_metres(data_root: Path, cache_dir: Path) -> None:
    test = catalog.load_windows("sdd-processed", "short", "test", data_root)
    assert len(test) == 2191 and test.obs.shape[1:] == (8, 2) and test.fut.shape[1:] == (12, 2)
    assert test.fps == 2.5
    ratios = sdd_processed.h_ratios(data_root)
    raw = np.loadtxt(
        data_root / "sdd_processed" / "ynet_trajnet_split_socialvae_metres" / "test" / "coupa_0.txt"
    )
    wid = raw[0, 1]
    rows = raw[raw[:, 1] == wid]
    sel = np.flatnonzero(
        (test.agent_id == int(wid)) & (test.scene_index == test.scene_ids.index("sdd:coupa/video0"))
    )
    np.testing.assert_allclose(test.trajectories[sel[0]], rows[:, 2:4])
    np.testing.assert_allclose(test.meters_per_pixel[sel[0]], ratios["coupa_0"])


def test_validation_is_carved_from_train_by_video(data_root: Path, cache_dir: Path) -> None:
    train = catalog.load_windows("sdd-processed", "long", "train", data_root)
    val = catalog.load_windows("sdd-processed", "long", "val", data_root)
    test = catalog.load_windows("sdd-processed", "long", "test", data_root)
    assert len(train) + len(val) == 1120
    train_v, val_v, test_v = (set(w.counts_by_scene()) for w in (train, val, test))
    assert val_v and not (train_v & val_v) and not (val_v & test_v) and not (train_v & test_v)
    again = catalog.load_windows("sdd-processed", "long", "val", data_root)
    assert set(again.counts_by_scene()) == val_v  # deterministic


def test_neighbours_are_other_agents_at_the_same_frames(data_root: Path, cache_dir: Path) -> None:
    w = catalog.load_windows("sdd-processed", "short", "test", data_root)
    i = int(np.argmax(w.neighbour_mask.any(axis=2).sum(axis=1)))
    k = int(np.flatnonzero(w.neighbour_mask[i, 0])[0])
    nb = w.neighbours[i, 0, k]
    same_scene = np.flatnonzero((w.scene_index == w.scene_index[i]) & (w.agent_id != w.agent_id[i]))
    frame = w.start_frame[i] + 12 * k
    found = False
    for j in same_scene:
        offset = frame - w.start_frame[j]
        if offset % 12 == 0 and 0 <= offset // 12 < 20:
            found |= bool(np.allclose(w.trajectories[j, offset // 12], nb, atol=1e-5))
    assert found


def test_root_with_only_a_test_split(tmp_path: Path, data_root: Path, cache_dir: Path) -> None:
    base = tmp_path / "sdd_processed" / "ynet_pickles_pixels"
    base.mkdir(parents=True)
    (base / "test_longterm.csv").write_bytes(
        (data_root / "sdd_processed" / "ynet_pickles_pixels" / "test_longterm.csv").read_bytes()
    )
    (tmp_path / "sdd").mkdir()
    (tmp_path / "sdd" / "H_SDD.txt").write_bytes((data_root / "sdd" / "H_SDD.txt").read_bytes())
    assert len(catalog.load_windows("sdd-processed", "long", "test", tmp_path)) == 330
    with pytest.raises(DataNotFoundError, match=r"no SDD long-term train split.*long/test"):
        catalog.load_windows("sdd-processed", "long", "train", tmp_path)


def test_malformed_window_is_named(tmp_path: Path, data_root: Path) -> None:
    src = (data_root / "sdd_processed" / "ynet_pickles_pixels" / "test_longterm.csv").read_text().splitlines()
    bad = tmp_path / "test_longterm.csv"
    bad.write_text("\n".join(src[:1] + src[2:40]) + "\n")  # first window loses a row
    with pytest.raises(
        DataFormatError, match=r"test_longterm.csv, line \d+: window 0 of coupa_0 has 34 rows"
    ):
        sdd_processed.read_longterm_csv(bad, sdd_processed.h_ratios(data_root), WindowConfig.preset("long"))
    bad.write_text("\n".join([src[0], src[1].replace("1608.0", "abc"), *src[2:36]]) + "\n")
    with pytest.raises(DataFormatError, match=r"line 2: non-numeric field"):
        sdd_processed.read_longterm_csv(bad, sdd_processed.h_ratios(data_root), WindowConfig.preset("long"))
