"""The embedded synthetic plaza: a `Scene` like the real readers', deterministic, with plausible walkers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from predictors.data.errors import DataNotFoundError
from predictors.data.scene import PEDESTRIAN, SEMANTIC_CLASSES, Scene
from predictors.data.synthetic import BIKER, PlazaConfig, make_plaza_scene

BLOCKING = (SEMANTIC_CLASSES.index("structure"), SEMANTIC_CLASSES.index("tree"))
SHORT = PlazaConfig(duration_s=30.0, warmup_s=15.0)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_plaza_scene()


def _durations_s(scene: Scene, label: str) -> np.ndarray:
    return np.array([(t.frames[-1] - t.frames[0]) / scene.fps for t in scene.tracks_of(label)])


def _speeds(scene: Scene, label: str) -> np.ndarray:
    steps = [np.linalg.norm(np.diff(t.positions, axis=0), axis=1) for t in scene.tracks_of(label)]
    return np.concatenate(steps) * scene.fps


def test_scene_fields(scene: Scene) -> None:
    cfg = PlazaConfig()
    assert scene.scene_id == "synthetic:plaza"
    assert scene.dataset == "synthetic"
    assert scene.fps == cfg.fps
    assert scene.meters_per_pixel == cfg.meters_per_pixel
    assert scene.image_size == (
        round(cfg.height_m / cfg.meters_per_pixel),
        round(cfg.width_m / cfg.meters_per_pixel),
    )
    assert scene.extent_m == pytest.approx((cfg.width_m, cfg.height_m))
    meta = scene.metadata
    assert len(meta["entrances"]) == len(cfg.entrances)
    assert {ob["kind"] for ob in meta["obstacles"]} == {"wall", "fountain", "pillar", "planter"}
    assert meta["config"]["duration_s"] == cfg.duration_s
    assert meta["segments_m"].shape[1:] == (2, 2)
    assert make_plaza_scene(5, SHORT).scene_id == "synthetic:plaza-5"


def test_semantic_map_and_reference_image(scene: Scene) -> None:
    labels = scene.semantic_labels
    assert labels.shape == scene.image_size and labels.dtype == np.uint8
    assert set(np.unique(labels).tolist()) == set(range(len(SEMANTIC_CLASSES)))
    assert scene.semantic_map().shape == (len(SEMANTIC_CLASSES), *scene.image_size)
    image = scene.reference_image
    assert image.shape == (*scene.image_size, 3) and image.dtype == np.uint8
    # Rendered from the map: classes look different, and there is texture within a class.
    means = [image[labels == c].mean(axis=0) for c in range(len(SEMANTIC_CLASSES))]
    gaps = [np.abs(means[a] - means[b]).max() for a in range(6) for b in range(a + 1, 6)]
    assert min(gaps) > 10
    assert image[labels == SEMANTIC_CLASSES.index("pavement")].std(axis=0).min() > 2
    # Each obstacle polygon's centre lies on a blocking cell of the map.
    for ob in scene.metadata["obstacles"]:
        cx, cy = (ob["polygon_m"].mean(axis=0) / scene.meters_per_pixel).astype(int)
        assert labels[cy, cx] in BLOCKING


def test_same_seed_same_scene_other_seed_other_tracks() -> None:
    a, b, c = make_plaza_scene(3, SHORT), make_plaza_scene(3, SHORT), make_plaza_scene(4, SHORT)
    assert len(a.tracks) == len(b.tracks) > 0
    for ta, tb in zip(a.tracks, b.tracks, strict=True):
        assert (ta.agent_id, ta.label) == (tb.agent_id, tb.label)
        np.testing.assert_array_equal(ta.frames, tb.frames)
        np.testing.assert_array_equal(ta.positions, tb.positions)
    np.testing.assert_array_equal(a.reference_image, b.reference_image)
    np.testing.assert_array_equal(a.semantic_labels, b.semantic_labels)
    first = {t.agent_id: t.positions for t in a.tracks}
    other = {t.agent_id: t.positions for t in c.tracks}
    differs = len(first) != len(other) or any(
        k not in other or other[k].shape != v.shape or not np.array_equal(other[k], v)
        for k, v in first.items()
    )
    assert differs


def test_tracks_are_well_formed_and_stay_on_walkable_ground(scene: Scene) -> None:
    cfg = PlazaConfig()
    labels = scene.semantic_labels
    width, height = scene.extent_m
    assert len({t.agent_id for t in scene.tracks}) == len(scene.tracks)
    for track in scene.tracks:
        assert track.frames.dtype == np.int64 and track.positions.dtype == np.float64
        assert np.all(np.diff(track.frames) == 1)
        assert track.frames[0] >= 0 and track.frames[-1] < round(cfg.duration_s * cfg.fps)
        xy = track.positions
        assert np.all(np.isfinite(xy))
        assert np.all((xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height))
        px = np.floor(xy / scene.meters_per_pixel).astype(int)
        assert not np.isin(labels[px[:, 1], px[:, 0]], BLOCKING).any(), (
            f"track {track.agent_id} hits an obstacle"
        )


def test_agents_enter_and_leave_only_through_entrances(scene: Scene) -> None:
    mouths = [e["mouth_m"] for e in scene.metadata["entrances"]]
    last_frame = scene.frame_range[1]

    def near_entrance(p: np.ndarray) -> bool:
        # Within 1.5 m of some entrance's gap: spawn is on it, removal happens right past it.
        for a, b in mouths:
            t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            if np.linalg.norm(p - (a + t * (b - a))) < 1.5:
                return True
        return False

    ends = 0
    for track in scene.tracks:
        if track.frames[0] > 0:
            assert near_entrance(track.positions[0]), f"track {track.agent_id} appears mid-plaza"
        if track.frames[-1] < last_frame:
            assert near_entrance(track.positions[-1]), f"track {track.agent_id} vanishes mid-plaza"
            ends += 1
    assert ends > 50


def test_enough_long_pedestrian_tracks_at_walking_speed(scene: Scene) -> None:
    durations = _durations_s(scene, PEDESTRIAN)
    assert len(durations) >= 80
    assert (durations >= 35.0).sum() >= 60
    assert np.median(durations) >= 40.0
    assert 0.8 <= np.median(_speeds(scene, PEDESTRIAN)) <= 1.8
    assert np.percentile(_speeds(scene, PEDESTRIAN), 99.9) < 2.5


def test_bikers_ride_fast(scene: Scene) -> None:
    assert 1 <= len(scene.tracks_of(BIKER)) <= 20
    assert 3.0 <= np.median(_speeds(scene, BIKER)) <= 5.0


def test_pedestrians_do_not_overlap(scene: Scene) -> None:
    radius = PlazaConfig().pedestrian_radius_m
    ped = np.array([t.label == PEDESTRIAN for t in scene.tracks])
    first, last = scene.frame_range
    closest = np.inf
    for frame in range(first, last + 1, 2):
        idx, xy = scene.present(frame)
        xy = xy[ped[idx]]
        if len(xy) > 1:
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            closest = min(closest, d.min())
    assert closest > 0.8 * 2 * radius


def test_config_is_honoured() -> None:
    cfg = dataclasses.replace(SHORT, fps=5.0, arrival_rate=0.0, biker_rate=0.0)
    empty = make_plaza_scene(0, cfg)
    assert empty.tracks == [] and empty.fps == 5.0
    busy = make_plaza_scene(0, dataclasses.replace(SHORT, arrival_rate=1.0))
    assert len(busy.tracks_of(PEDESTRIAN)) > len(make_plaza_scene(0, SHORT).tracks_of(PEDESTRIAN))


def test_semantic_map_without_simulation_matches_the_scene() -> None:
    from predictors.data import catalog

    scene = catalog.load_scene("synthetic:plaza-3")
    labels, mpp = catalog.scene_semantic_map("synthetic:plaza-3")
    np.testing.assert_array_equal(labels, scene.semantic_labels)
    assert mpp == scene.meters_per_pixel
    with pytest.raises(DataNotFoundError, match="unknown synthetic scene 'square'"):
        catalog.scene_semantic_map("synthetic:square")
