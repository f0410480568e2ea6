"""Agent-centred semantic crops, the cell frame, dihedral augmentation and the Di-Long dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predictors.data.scene import Scene
from predictors.data.windows import Windows
from predictors.dilong.crops import (
    Augmentation,
    CropSpec,
    SceneMaps,
    crop_batch,
    crop_centres,
    crop_labels,
    heading_rotations,
    mode_map,
    to_cells,
    to_meters,
)
from predictors.dilong.dataset import WindowDataset, collate

SPEC = CropSpec(grid=32, meters_per_cell=1.0)
STRUCTURE, PAVEMENT = 3, 1
WALKABLE = (1, 2, 4)


def block_scene(mpp: float = 0.1) -> tuple[np.ndarray, float]:
    """A 60 m x 40 m pavement map with one structure block over x in [20, 23) m, y in [10, 12) m."""
    labels = np.full((round(40 / mpp), round(60 / mpp)), PAVEMENT, np.uint8)
    labels[round(10 / mpp) : round(12 / mpp), round(20 / mpp) : round(23 / mpp)] = STRUCTURE
    return labels, mpp


def block_maps() -> SceneMaps:
    maps = SceneMaps()
    maps.add("toy:block", *block_scene())
    return maps


# --------------------------------------------------------------------------- coordinates
def test_dihedral_group_is_closed_and_inverses_match() -> None:
    mats = Augmentation.MATRICES
    assert len({tuple(m.ravel()) for m in mats}) == 8
    for a in range(8):
        assert np.array_equal(mats[Augmentation.INVERSE[a]] @ mats[a], np.eye(2))
    img = np.arange(12).reshape(3, 4)
    assert len({Augmentation.apply_image(img, a).tobytes() for a in range(8)}) == 8


@pytest.mark.parametrize("aug", range(8))
def test_round_trip_and_centre(aug: int) -> None:
    rng = np.random.default_rng(aug)
    spec = CropSpec(grid=64, meters_per_cell=0.7)
    centres = rng.uniform(-50, 150, size=(5, 2))
    xy = rng.uniform(-100, 200, size=(5, 7, 2))
    cells = to_cells(xy, centres, spec, np.full(5, aug))
    back = to_meters(cells, centres, spec, np.full(5, aug))
    np.testing.assert_allclose(back, xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(to_cells(centres, centres, spec, aug), np.full((5, 2), 32.0), atol=1e-12)
    # Distances scale by 1 / meters_per_cell under every transform.
    d_cells = np.linalg.norm(cells[:, 1:] - cells[:, :-1], axis=-1)
    np.testing.assert_allclose(d_cells, np.linalg.norm(np.diff(xy, axis=1), axis=-1) / 0.7, rtol=1e-12)


def test_identity_frame_axes() -> None:
    centre = np.array([10.0, 20.0])
    cells = to_cells(np.array([[11.0, 20.0], [10.0, 22.0]]), centre, SPEC)
    np.testing.assert_allclose(cells, [[17.0, 16.0], [16.0, 18.0]])  # x -> column, y -> row


def test_per_item_augmentations_broadcast() -> None:
    rng = np.random.default_rng(1)
    xy = rng.normal(size=(8, 3, 4, 2)) * 10
    centres = rng.normal(size=(8, 2))
    augs = np.arange(8)
    together = to_cells(xy, centres, SPEC, augs)
    for i in range(8):
        np.testing.assert_allclose(together[i], to_cells(xy[i], centres[i], SPEC, i), atol=1e-12)


# --------------------------------------------------------------------------- heading frame
ALIGNED = CropSpec(grid=32, meters_per_cell=1.0, heading_aligned=True)


def test_heading_rotations_turn_the_observed_heading_up_the_crop() -> None:
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, 20)
    heading = np.stack([np.cos(angles), np.sin(angles)], -1)
    start = rng.uniform(-20, 20, (20, 2))
    obs = start[:, None] + np.linspace(0, 4.0, 5)[None, :, None] * heading[:, None]  # 4 m in 5 steps
    rot = heading_rotations(obs, ALIGNED)
    assert rot.shape == (20, 2, 2)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(2), (20, 2, 2)), atol=1e-12
    )
    np.testing.assert_allclose((rot @ heading[..., None])[..., 0], np.tile([0.0, -1.0], (20, 1)), atol=1e-12)
    cells = to_cells(obs, obs[:, -1], ALIGNED, rotation=rot)
    np.testing.assert_allclose(cells[:, :, 0], 16.0, atol=1e-9)  # the track runs up the centre column
    assert (np.diff(cells[:, :, 1], axis=1) < 0).all()
    # standing still (0.3 m of jitter) or not aligned: the world's axes
    still = start[:, None] + rng.uniform(-0.1, 0.1, (20, 5, 2))
    np.testing.assert_array_equal(heading_rotations(still, ALIGNED), np.broadcast_to(np.eye(2), (20, 2, 2)))
    assert heading_rotations(obs, SPEC) is None


@pytest.mark.parametrize("aug", [0, 4])
def test_round_trip_with_rotation_and_mirror(aug: int) -> None:
    rng = np.random.default_rng(aug)
    obs = np.cumsum(rng.normal(size=(5, 5, 2)), axis=1) * 2
    rot = heading_rotations(obs, ALIGNED)
    xy = rng.uniform(-100, 200, size=(5, 7, 3, 2))
    back = to_meters(
        to_cells(xy, obs[:, -1], ALIGNED, np.full(5, aug), rot), obs[:, -1], ALIGNED, np.full(5, aug), rot
    )
    np.testing.assert_allclose(back, xy, rtol=0, atol=1e-9)


@pytest.mark.parametrize("quarter", range(4))
def test_a_crop_turned_by_a_quarter_is_the_plain_crop_turned(quarter: int) -> None:
    # walking right (+x) points up after np.rot90's quarter turn, which is augmentation 1
    maps = block_maps()
    centres = np.array([[21.5, 11.0], [30.25, 5.75], [12.0, 20.5], [25.0, 14.0]])
    heading = [np.array([0.0, -1.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0])][
        quarter
    ]
    obs = centres[:, None] + (np.arange(5) - 4.0)[None, :, None] * heading
    rot = heading_rotations(obs, ALIGNED)
    np.testing.assert_allclose(rot, np.broadcast_to(Augmentation.MATRICES[quarter], (4, 2, 2)), atol=1e-12)
    turned = crop_labels(maps, ["toy:block"] * 4, centres, ALIGNED, rotation=rot)
    plain = crop_labels(maps, ["toy:block"] * 4, centres, SPEC)
    for i in range(4):
        assert np.array_equal(turned[i], Augmentation.apply_image(plain[i], quarter)), i


def test_a_point_on_a_structure_stays_on_it_in_a_turned_crop() -> None:
    maps = block_maps()
    rng = np.random.default_rng(4)
    centres = rng.uniform(10, 35, (16, 2))
    angles = rng.uniform(-np.pi, np.pi, 16)
    obs = (
        centres[:, None]
        + (np.arange(5) - 4.0)[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
    )
    rot = heading_rotations(obs, ALIGNED)
    for aug in (0, 4):
        crops = crop_labels(maps, ["toy:block"] * 16, centres, ALIGNED, np.full(16, aug), rot)
        # >= 1 m inside the block: a turned cell's centre is within 0.71 m of any point in it, and
        # the world-aligned square there is then mostly block
        for point in ([21.5, 11.0], [21.2, 11.0], [21.8, 11.0]):
            cells = to_cells(np.array(point), centres, ALIGNED, np.full(16, aug), rot)
            for i, (x, y) in enumerate(cells):
                if 0 <= x < 32 and 0 <= y < 32:
                    assert crops[i, int(np.floor(y)), int(np.floor(x))] == STRUCTURE, (aug, point, i)


# --------------------------------------------------------------------------- crops
def test_block_appears_at_expected_cells() -> None:
    maps = block_maps()
    centre = np.array([[21.0, 11.0]])  # block x in [20, 23) m -> columns [15, 18), y -> rows [15, 17)
    crop = crop_labels(maps, ["toy:block"], centre, SPEC)[0]
    rows, cols = np.nonzero(crop == STRUCTURE)
    assert set(rows.tolist()) == {15, 16} and set(cols.tolist()) == {15, 16, 17} and rows.size == 6
    # An arbitrary centre: the block lands where to_cells puts its metre corners.
    centre = np.array([[30.3, 5.8]])
    crop = crop_labels(maps, ["toy:block"], centre, SPEC)[0]
    (x0, y0), (x1, y1) = to_cells(np.array([[20.0, 10.0], [23.0, 12.0]]), centre[0], SPEC)
    rows, cols = np.nonzero(crop == STRUCTURE)
    assert abs(cols.min() - x0) <= 0.5 and abs(cols.max() + 1 - x1) <= 0.5
    assert abs(rows.min() - y0) <= 0.5 and abs(rows.max() + 1 - y1) <= 0.5


@pytest.mark.parametrize("aug", range(8))
def test_augmented_point_stays_on_structure(aug: int) -> None:
    maps = block_maps()
    centres = np.array([[21.5, 11.0], [30.3, 5.8], [12.1, 20.7], [25.0, 14.0]])
    crops = crop_labels(maps, ["toy:block"] * 4, centres, SPEC, np.full(4, aug))
    plain = crop_labels(maps, ["toy:block"] * 4, centres, SPEC)
    for point in ([21.5, 11.0], [20.6, 10.5], [22.4, 11.5]):
        cells = to_cells(np.array(point), centres, SPEC, np.full(4, aug))
        for i, (x, y) in enumerate(cells):
            assert crops[i, int(np.floor(y)), int(np.floor(x))] == STRUCTURE, (aug, point, i)
    for i in range(4):
        assert np.array_equal(crops[i], Augmentation.apply_image(plain[i], aug))


def test_outside_scene_is_unlabeled_and_onehot_sums_to_one() -> None:
    maps = block_maps()
    centres = np.array([[0.0, 0.0], [59.9, 39.9], [-100.0, 20.0], [30.0, 1e4]])
    onehot = crop_batch(maps, ["toy:block"] * 4, centres, SPEC, np.array([0, 3, 5, 7]))
    assert onehot.shape == (4, 6, 32, 32) and onehot.dtype == np.float32
    assert np.array_equal(onehot.sum(axis=1), np.ones((4, 32, 32), np.float32))
    labels = onehot.argmax(axis=1)
    first = labels[0]  # the scene's top-left corner at the centre: 3 quadrants outside
    assert (first[:16, :] == 0).all() and (first[:, :16] == 0).all() and (first[16:, 16:] == PAVEMENT).all()
    assert (labels[2] == 0).all() and (labels[3] == 0).all()


def test_absent_maps_give_unlabeled_crops() -> None:
    scene = Scene("toy:none", "synthetic", 1.0, 0.1, [], (10, 10))
    maps = SceneMaps.from_scenes([scene])
    assert not maps.has_map("toy:none")
    crop = crop_batch(maps, ["toy:none"], np.zeros((1, 2)), SPEC)
    assert (crop[:, 0] == 1).all() and crop.sum() == 32 * 32
    assert (crop_labels(SceneMaps(), ["anything"], np.zeros((1, 2)), SPEC) == 0).all()
    with pytest.raises(KeyError):
        maps.source("toy:unknown")


def test_mode_keeps_majority_not_a_sampled_pixel() -> None:
    # 1 m cells of 10 px: a stripe 4 px wide of structure every cell; the nearest pixel of a
    # cell may hit it, the mode never does, and 6 px wide stripes always win.
    labels = np.full((200, 200), PAVEMENT, np.uint8)
    labels[:, 3::10] = STRUCTURE
    labels[:, 4::10] = STRUCTURE
    labels[:, 5::10] = STRUCTURE
    labels[:, 6::10] = STRUCTURE
    mm = mode_map(labels, 0.1, CropSpec(grid=32, subcell=1))
    core = mm.labels[mm.pad : mm.pad + 20, mm.pad : mm.pad + 20]
    assert (core == PAVEMENT).all()
    labels[:, 7::10] = STRUCTURE
    labels[:, 8::10] = STRUCTURE
    mm = mode_map(labels, 0.1, CropSpec(grid=32, subcell=1))
    assert (mm.labels[mm.pad : mm.pad + 20, mm.pad : mm.pad + 20] == STRUCTURE).all()


def test_crop_speed() -> None:
    import time

    labels = np.random.default_rng(0).integers(0, 6, size=(1900, 1400), dtype=np.uint8)
    maps = SceneMaps()
    maps.add("toy:big", labels, 0.04)
    spec = CropSpec()
    rng = np.random.default_rng(1)
    centres = rng.uniform(0, 60, size=(256, 2))
    augs = rng.integers(0, 8, 256)
    crop_batch(maps, ["toy:big"] * 256, centres, spec, augs)  # builds the mode map
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        crop_batch(maps, ["toy:big"] * 256, centres, spec, augs)
        best = min(best, time.perf_counter() - t)
    assert best < 0.05  # 15 ms measured budget; loose here for loaded CI machines


# --------------------------------------------------------------------------- dataset
def toy_windows(n: int = 12) -> Windows:
    rng = np.random.default_rng(3)
    obs = rng.uniform(5, 55, size=(n, 5, 2))
    fut = obs[:, -1:] + np.cumsum(rng.normal(size=(n, 30, 2)), axis=1)
    nb = rng.uniform(0, 60, size=(n, 4, 35, 2)).astype(np.float32)
    mask = rng.random((n, 4, 35)) < 0.5
    nb[~mask] = 0
    return Windows(
        obs=obs,
        fut=fut,
        scene_index=np.zeros(n, np.int64),
        scene_ids=["toy:block"],
        meters_per_pixel=np.full(n, 0.1),
        agent_id=np.arange(n),
        start_frame=np.zeros(n, np.int64),
        fps=1.0,
        neighbours=nb,
        neighbour_mask=mask,
    )


def test_dataset_items_and_batch_match() -> None:
    windows = toy_windows()
    ds = WindowDataset(windows, block_maps(), SPEC, augment=True, seed=5)
    ds.set_epoch(2)
    item = ds[3]
    assert item["traj"].shape == (35, 2) and item["traj"].dtype == torch.float32
    assert item["semantic"].shape == (6, 32, 32)
    assert item["neighbours"].shape == (4, 35, 2) and item["neighbour_mask"].dtype == torch.bool
    assert int(item["index"]) == 3
    np.testing.assert_allclose(item["traj"][4].numpy(), [16.0, 16.0], atol=1e-5)
    idx = [7, 0, 3, 11, 3]
    stacked = collate([ds[i] for i in idx])
    batched = ds.batch(idx)
    assert stacked.keys() == batched.keys()
    for key in batched:
        assert torch.equal(stacked[key], batched[key]), key
    aug = int(item["aug"])
    back = to_meters(item["traj"].double().numpy(), windows.obs[3, -1], SPEC, aug)
    np.testing.assert_allclose(back, windows.trajectories[3], atol=1e-4)
    assert (item["neighbours"][~item["neighbour_mask"]] == 0).all()


def test_augmentation_reproducible_per_epoch() -> None:
    windows = toy_windows(200)
    a = WindowDataset(windows, block_maps(), SPEC, augment=True, seed=1)
    b = WindowDataset(windows, block_maps(), SPEC, augment=True, seed=1)
    a.set_epoch(4)
    b.set_epoch(4)
    order = np.random.default_rng(0).permutation(200)
    in_order = a.augmentations(range(200))
    shuffled = b.batch(order)["aug"].numpy()  # read in another order, by another instance
    assert np.array_equal(shuffled, in_order[order])
    assert [int(b[i]["aug"]) for i in range(5)] == in_order[:5].tolist()
    epoch4 = a.augmentations(range(200))
    a.set_epoch(5)
    assert not np.array_equal(a.augmentations(range(200)), epoch4)
    a.set_epoch(4)
    assert np.array_equal(a.augmentations(range(200)), epoch4)
    assert set(epoch4.tolist()) == set(range(8))
    plain = WindowDataset(windows, block_maps(), SPEC, augment=False, seed=1)
    assert (plain.batch(range(200))["aug"] == 0).all()


def test_real_sdd_dataset(data_root, cache_dir) -> None:
    from predictors.data.catalog import load_windows

    windows = load_windows("sdd-processed", "long", "test", data_root)
    maps = SceneMaps.for_windows(windows, data_root)
    spec = CropSpec()
    by_root = SceneMaps.from_data_root(data_root)
    for scene_id in windows.scene_ids:  # estimated_scales.yaml agrees with the windows' H_SDD ratios
        assert by_root.meters_per_pixel(scene_id) == pytest.approx(maps.meters_per_pixel(scene_id), rel=1e-9)
    ds = WindowDataset(windows, maps, spec, augment=True, seed=0)
    m = windows.neighbours.shape[1]
    item = ds[0]
    assert item["traj"].shape == (35, 2) and item["semantic"].shape == (6, 64, 64)
    assert item["neighbours"].shape == (m, 35, 2) and item["neighbour_mask"].shape == (m, 35)
    batch = ds.batch(np.arange(len(ds)))
    assert batch["semantic"].shape == (len(ds), 6, 64, 64)
    assert torch.equal(batch["semantic"].sum(1), torch.ones(len(ds), 64, 64))
    # Observed positions (K_p steps) read off each augmented crop fall on walkable classes.
    obs = batch["traj"][:, : windows.obs_len].numpy()
    cell = np.clip(np.floor(obs).astype(int), 0, 63)
    b = np.repeat(np.arange(len(ds)), windows.obs_len)
    labels = batch["semantic"].argmax(1).numpy()[b, cell[..., 1].ravel(), cell[..., 0].ravel()]
    assert np.isin(labels, WALKABLE).mean() > 0.8  # 0.84 measured; the full-res masks give 0.85
    # Away from the crop centre (a cell corner), the 1 m crop agrees with the full-res mask.
    k = windows.obs_len - 1
    full = np.concatenate(
        [
            maps.labels(windows.scene_of(i))[px[:, 1], px[:, 0]]
            for i in range(len(ds))
            for px in [np.floor(windows.obs[i, :k] / maps.meters_per_pixel(windows.scene_of(i))).astype(int)]
        ]
    )
    crop = labels.reshape(len(ds), windows.obs_len)[:, :k].ravel()
    assert (crop == full).mean() > 0.9  # 0.945 measured


def test_heading_aligned_items_point_up_and_are_only_mirrored() -> None:
    windows = toy_windows(40)
    ds = WindowDataset(windows, block_maps(), ALIGNED, augment=True, seed=2)
    seen = set()
    for epoch in range(3):
        ds.set_epoch(epoch)
        seen |= set(ds.augmentations(range(40)).tolist())
    assert seen == {0, 4}
    batch = ds.batch(range(40))
    obs = batch["traj"][:, :5].double().numpy()
    moving = np.linalg.norm(windows.obs[:, -1] - windows.obs[:, 0], axis=-1) >= 0.5
    assert moving.all()
    np.testing.assert_allclose(obs[:, 0, 0], 16.0, atol=1e-4)  # first and last point on the centre column
    assert (obs[:, 0, 1] > obs[:, -1, 1]).all()
    back = to_meters(batch["traj"].double().numpy(), windows.obs[:, -1], ALIGNED, batch["aug"].numpy(),
                     batch["rotation"].numpy())  # fmt: skip
    np.testing.assert_allclose(back, windows.trajectories, atol=1e-4)
    plain = WindowDataset(windows, block_maps(), SPEC).batch([0, 1])
    np.testing.assert_array_equal(plain["rotation"].numpy(), np.broadcast_to(np.eye(2), (2, 2, 2)))


# --------------------------------------------------------------------------- look-ahead crops
AHEAD = CropSpec(grid=32, meters_per_cell=2.0, lookahead_m=16.0)


def test_crop_centres_lie_ahead_along_the_heading_and_stay_on_agents_that_stood_still() -> None:
    rng = np.random.default_rng(4)
    angles = rng.uniform(-np.pi, np.pi, 12)
    heading = np.stack([np.cos(angles), np.sin(angles)], -1)
    start = rng.uniform(-20, 20, (12, 2))
    walking = start[:, None] + np.linspace(0, 5.0, 5)[None, :, None] * heading[:, None]
    centres = crop_centres(walking, AHEAD)
    np.testing.assert_allclose(centres, walking[:, -1] + 16.0 * heading, atol=1e-12)
    still = start[:, None] + rng.uniform(-0.1, 0.1, (12, 5, 2))
    np.testing.assert_array_equal(crop_centres(still, AHEAD), still[:, -1])
    np.testing.assert_array_equal(crop_centres(walking, SPEC), walking[:, -1])  # lookahead 0: on the agent
    # the agent sits 8 cells behind the centre, on the line back along its heading
    cells = to_cells(walking[:, -1], centres, AHEAD)
    np.testing.assert_allclose(np.linalg.norm(cells - 16.0, axis=-1), 8.0, atol=1e-9)


def test_look_ahead_items_round_trip_and_put_the_future_inside() -> None:
    windows = toy_windows(40)
    ds = WindowDataset(windows, block_maps(), AHEAD, augment=True, seed=3)
    batch = ds.batch(range(40))
    np.testing.assert_allclose(batch["centre"].numpy(), crop_centres(windows.obs, AHEAD))
    back = to_meters(batch["traj"].double().numpy(), batch["centre"].numpy(), AHEAD, batch["aug"].numpy())
    np.testing.assert_allclose(back, windows.trajectories, atol=1e-4)
    plain = WindowDataset(windows, block_maps(), CropSpec(grid=32, meters_per_cell=2.0)).batch(range(40))
    np.testing.assert_allclose(plain["centre"].numpy(), windows.obs[:, -1])


@pytest.mark.parametrize("bad", [-1.0, 32.0, float("nan"), True])
def test_look_ahead_must_keep_the_agent_inside_its_crop(bad: object) -> None:
    with pytest.raises(ValueError, match="lookahead_m"):
        CropSpec(grid=32, meters_per_cell=2.0, lookahead_m=bad)  # type: ignore[arg-type]


def test_real_sdd_goals_outside_the_crop_look_ahead(data_root) -> None:
    # What the look-ahead is for: on the Y-Net training windows, a crop centred on the agent
    # (+-32 m) misses 28 % of the 30 s goals; centred 16 m ahead, 2.3 %.
    from predictors.data import catalog

    w = catalog.load_windows("sdd-processed", "long", "train", data_root)

    def outside(spec: CropSpec) -> float:
        cells = to_cells(w.fut[:, -1], crop_centres(w.obs, spec), spec)
        return float(((cells < 0) | (cells >= spec.grid)).any(-1).mean())

    centred, ahead = outside(CropSpec(grid=32, meters_per_cell=2.0)), outside(AHEAD)
    assert 0.25 < centred < 0.32
    assert ahead < 0.04
