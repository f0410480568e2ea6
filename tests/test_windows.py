"""Window cutting: the literature's formula, resampling, neighbours, masks."""

from __future__ import annotations

import numpy as np
import pytest

from predictors.data.scene import Scene, Track
from predictors.data.windows import (
    WindowConfig,
    concatenate,
    frame_step,
    resampled_pieces,
    scene_windows,
    window_starts,
)


def _line_track(agent_id: int, frames: np.ndarray, label: str = "Pedestrian", speed: float = 0.05) -> Track:
    pos = np.stack([frames * speed, np.full(frames.size, float(agent_id))], axis=1)
    return Track(agent_id, label, frames.astype(np.int64), pos)


def _scene(tracks: list[Track], fps: float = 10.0) -> Scene:
    return Scene("synthetic:test", "synthetic", fps, 0.1, tracks, (100, 100))


@pytest.mark.parametrize(
    ("length", "window", "stride"), [(35, 35, 35), (70, 35, 35), (100, 20, 5), (19, 20, 5)]
)
def test_window_count_formula(length: int, window: int, stride: int) -> None:
    expected = (length - window) // stride + 1 if length >= window else 0
    starts = window_starts(length, window, stride)
    assert starts.size == expected
    if expected:
        assert starts[-1] + window <= length


def test_frame_step_rejects_fractional_ratio() -> None:
    assert frame_step(30, 1) == 30 and frame_step(30, 2.5) == 12 and frame_step(25, 2.5) == 10
    with pytest.raises(ValueError, match="cannot resample 30 fps to 4 fps"):
        frame_step(30, 4)


def test_resampling_restarts_after_gaps() -> None:
    frames = np.r_[np.arange(0, 25), np.arange(40, 61)]
    pieces = resampled_pieces(_line_track(1, frames), step=10)
    assert [p.frames.tolist() for p in pieces] == [[0, 10, 20], [40, 50, 60]]


def test_scene_windows_positions_labels_and_neighbours() -> None:
    cfg = WindowConfig(obs_len=2, pred_len=3, fps=1.0, stride=5, max_neighbours=2)
    frames = np.arange(0, 100)
    tracks = [_line_track(1, frames), _line_track(2, frames[20:]), _line_track(3, frames, label="Biker")]
    w = scene_windows(_scene(tracks), cfg)
    # only pedestrians are targets: track 1 has 10 resampled rows -> 2 windows, track 2 has 8 -> 1
    assert len(w) == 3 and sorted(w.agent_id.tolist()) == [1, 1, 2]
    np.testing.assert_allclose(w.obs[0, :, 0], [0.0, 0.5])  # frames 0 and 10 at 0.05 m/frame
    np.testing.assert_allclose(w.fut[0, :, 0], [1.0, 1.5, 2.0])
    # neighbours of track 1's first window: the biker (all steps) and track 2 (from frame 20 on)
    first = np.flatnonzero(w.agent_id == 1)[0]
    mask = w.neighbour_mask[first]
    assert mask.shape == (2, 5)
    present = sorted(mask.sum(axis=1).tolist())
    assert present == [3, 5]
    assert np.all(w.neighbours[first][~mask] == 0)


def test_neighbours_capped_and_nearest_first() -> None:
    frames = np.arange(0, 60)
    tracks = [_line_track(i, frames) for i in range(6)]  # agent i sits at y = i
    cfg = WindowConfig(obs_len=2, pred_len=2, fps=1.0, stride=10, max_neighbours=2)
    w = scene_windows(_scene(tracks), cfg)
    sel = np.flatnonzero(w.agent_id == 0)[0]
    ys = w.neighbours[sel, :, 0, 1]
    np.testing.assert_allclose(ys, [1.0, 2.0])


def test_concatenate_pads_neighbours_and_merges_scenes() -> None:
    frames = np.arange(0, 60)
    a = scene_windows(
        _scene([_line_track(1, frames), _line_track(2, frames)]),
        WindowConfig(2, 2, 1.0, 10, max_neighbours=1),
    )
    b_scene = _scene([_line_track(5, frames)])
    b_scene.scene_id = "synthetic:other"
    b = scene_windows(b_scene, WindowConfig(2, 2, 1.0, 10, max_neighbours=3))
    c = concatenate([a, b])
    assert len(c) == len(a) + len(b) and c.neighbours.shape[1] == 3
    assert c.scene_ids == ["synthetic:test", "synthetic:other"]
    assert c.counts_by_scene() == {"synthetic:test": len(a), "synthetic:other": len(b)}
    with pytest.raises(ValueError, match="different fps"):
        concatenate([a, scene_windows(b_scene, WindowConfig(2, 2, 2.0, 10))])


@pytest.mark.parametrize("field", ["obs_len", "stride"])
def test_window_config_rejects_bad_values(field: str) -> None:
    with pytest.raises(ValueError, match=f"WindowConfig.{field} must be a positive integer"):
        WindowConfig(**{field: 0})
    with pytest.raises(ValueError, match="unknown setting 'medium'"):
        WindowConfig.preset("medium")
