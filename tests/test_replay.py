"""Replay of recorded agents (`ReplayTracks`) and the reactive crowd (`ReactiveCrowd`)."""

from __future__ import annotations

import numpy as np
import pytest

from dilong_env.replay import ReactiveConfig, ReactiveCrowd, ReplayTracks
from predictors.data.catalog import load_scene
from predictors.data.scene import Scene, Track
from predictors.data.synthetic import make_plaza_scene

FPS = 10.0


def _track(agent_id: int, label: str, frames: np.ndarray, positions: np.ndarray) -> Track:
    return Track(agent_id, label, np.asarray(frames, dtype=np.int64), np.asarray(positions, dtype=np.float64))


def _scene(tracks: list[Track], fps: float = FPS) -> Scene:
    return Scene("test:replay", "synthetic", fps, 0.05, tracks, (2000, 2000))


def _walker(agent_id: int, start: tuple[float, float], speed: float, n: int, first: int = 0) -> Track:
    frames = np.arange(first, first + n)
    xy = np.stack([start[0] + (frames - first) / FPS * speed, np.full(n, start[1])], axis=1)
    return _track(agent_id, "Pedestrian", frames, xy)


@pytest.fixture(scope="module")
def plaza() -> Scene:
    return make_plaza_scene()


def _check_fidelity(scene: Scene, frames: np.ndarray) -> None:
    replay = ReplayTracks(scene)
    row = {int(a): i for i, a in enumerate(replay.agent_ids)}
    checked = 0
    for f in frames:
        owners, recorded = scene.present(int(f))
        idx, pos, vel = replay.state(f / scene.fps)
        expected = np.array([row[scene.tracks[o].agent_id] for o in owners], dtype=np.int64)
        order = np.argsort(expected)
        np.testing.assert_array_equal(idx, expected[order])
        np.testing.assert_allclose(pos, recorded[order], rtol=0, atol=1e-6)
        assert np.all(np.isfinite(vel))
        checked += idx.size
    assert checked > 0


def test_replay_matches_sdd_recording(data_root):
    scene = load_scene("sdd:hyang/video8", data_root)
    f0, f1 = scene.frame_range
    _check_fidelity(scene, np.linspace(f0, f1, 300).round().astype(int))


def test_replay_matches_plaza_recording(plaza):
    f0, f1 = plaza.frame_range
    _check_fidelity(plaza, np.arange(f0, f1 + 1, 7))


def test_arrays_spans_and_ids():
    gap = _track(5, "Pedestrian", [2, 3, 4, 8, 9], [[0, 0], [1, 0], [2, 0], [6, 0], [7, 0]])
    bike = _track(9, "Biker", [0, 1, 2], [[0, 5], [1, 5], [2, 5]])
    replay = ReplayTracks(_scene([gap, bike]))
    assert replay.positions.shape == (10, 2, 2) and replay.positions.dtype == np.float64
    assert replay.present.shape == (10, 2) and replay.present.dtype == bool
    np.testing.assert_array_equal(replay.present[:, 0], [0, 0, 1, 1, 1, 0, 0, 0, 1, 1])
    assert np.isnan(replay.positions[5, 0]).all()
    np.testing.assert_array_equal(replay.agent_ids, [5, 9])
    assert list(replay.labels) == ["Pedestrian", "Biker"]
    assert replay.fps == FPS and replay.t_start == 0.0 and replay.t_end == pytest.approx(0.9)
    assert replay.span(0) == pytest.approx((0.2, 0.9))
    np.testing.assert_allclose(replay.spans, [[0.2, 0.9], [0.0, 0.2]])
    assert replay.index_of(9) == 1
    with pytest.raises(KeyError):
        replay.index_of(77)
    only_bikes = ReplayTracks(_scene([gap, bike]), labels=["Biker"])
    np.testing.assert_array_equal(only_bikes.agent_ids, [9])


def test_appearance_gaps_and_disappearance():
    gap = _track(5, "Pedestrian", [2, 3, 4, 8, 9], [[0, 0], [1, 0], [2, 0], [6, 0], [7, 0]])
    replay = ReplayTracks(_scene([gap, _walker(1, (0, 9), 1.0, 20)]))

    def seen(frame: float) -> bool:
        return 0 in replay.state(frame / FPS)[0]

    assert not seen(1) and not seen(1.5) and seen(2) and seen(3.5) and seen(4)
    # A gap hides the agent from just after its last frame before the gap to its first frame after.
    assert not seen(4.5) and not seen(5) and not seen(7) and not seen(7.9)
    assert seen(8) and seen(8.5) and seen(9) and not seen(9.5) and not seen(30)
    assert len(replay.state(-1.0)[0]) == 0 and len(replay.state(100.0)[0]) == 0
    # At the last frame before a gap the velocity is the backward difference.
    idx, _, vel = replay.state(4 / FPS)
    np.testing.assert_allclose(vel[idx == 0][0], [FPS, 0.0])


def test_interpolation_and_velocity():
    xy = np.array([[0.0, 0.0], [0.3, 0.1], [0.5, 0.5], [0.2, 0.9]])
    replay = ReplayTracks(_scene([_track(3, "Pedestrian", [10, 11, 12, 13], xy)]))
    for k in range(3):
        idx, pos, vel = replay.state((10 + k + 0.5) / FPS)
        np.testing.assert_array_equal(idx, [0])
        np.testing.assert_allclose(pos[0], (xy[k] + xy[k + 1]) / 2, atol=1e-12)
        np.testing.assert_allclose(vel[0], (xy[k + 1] - xy[k]) * FPS, atol=1e-9)
        # On a recorded frame: exactly the recorded value, velocity toward the next frame.
        _, pos, vel = replay.state((10 + k) / FPS)
        assert np.abs(pos[0] - xy[k]).max() <= 1e-9
        np.testing.assert_allclose(vel[0], (xy[k + 1] - xy[k]) * FPS, atol=1e-9)
    _, pos, vel = replay.state(13 / FPS)
    np.testing.assert_array_equal(pos[0], xy[3])
    np.testing.assert_allclose(vel[0], (xy[3] - xy[2]) * FPS, atol=1e-9)
    lone = ReplayTracks(_scene([_track(4, "Pedestrian", [5], [[1.0, 2.0]])]))
    idx, pos, vel = lone.state(0.5)
    np.testing.assert_array_equal(idx, [0])
    np.testing.assert_array_equal(pos, [[1.0, 2.0]])
    np.testing.assert_array_equal(vel, [[0.0, 0.0]])


def test_positions_at_and_history_match_state(plaza):
    replay = ReplayTracks(plaza)
    rng = np.random.default_rng(0)
    times = np.sort(rng.uniform(replay.t_start - 1, replay.t_end + 1, 40))
    times[::5] = np.round(times[::5] * replay.fps) / replay.fps  # some on recorded frames
    idx = np.arange(replay.num_agents)
    pos, valid = replay.positions_at(idx, times)
    assert pos.shape == (idx.size, times.size, 2) and valid.shape == (idx.size, times.size)
    assert np.all(pos[~valid] == 0.0)
    for k, t in enumerate(times):
        present, p, _ = replay.state(t)
        np.testing.assert_array_equal(np.flatnonzero(valid[:, k]), present)
        np.testing.assert_allclose(pos[present, k], p, rtol=0, atol=1e-12)

    t, fps, length = 120.0, 2.5, 8
    present, _, _ = replay.state(t)
    hist, hvalid = replay.history(present, t, fps, length)
    assert hist.shape == (present.size, length, 2)
    assert hvalid[:, -1].all()
    for k in range(length):
        tk = t - (length - 1 - k) / fps
        seen, p, _ = replay.state(tk)
        np.testing.assert_array_equal(hvalid[:, k], np.isin(present, seen))
        rows = np.flatnonzero(hvalid[:, k])
        np.testing.assert_allclose(hist[rows, k], p[np.searchsorted(seen, present[rows])], atol=1e-12)


def test_exclude(plaza):
    replay = ReplayTracks(plaza)
    idx, pos, _ = replay.state(100.0)
    drop = int(idx[len(idx) // 2])
    idx2, pos2, _ = replay.state(100.0, exclude=drop)
    assert drop not in idx2
    np.testing.assert_array_equal(idx2, idx[idx != drop])
    np.testing.assert_array_equal(pos2, pos[idx != drop])


# ---------------------------------------------------------------------------------------- reactive


def _line_scene() -> Scene:
    walker = _walker(7, (2.0, 10.0), 1.2, 400)  # walks +x along y = 10 at 1.2 m/s for 40 s
    far = _walker(8, (2.0, 40.0), 1.0, 400)  # never near the robot
    bike_frames = np.arange(0, 120)
    bike_xy = np.stack([30.0 - bike_frames / FPS * 3.0, np.full(120, 9.5)], axis=1)  # rides past the robot
    return _scene([walker, far, _track(9, "Biker", bike_frames, bike_xy)])


def _run(crowd: ReactiveCrowd, t0: float, t1: float, dt: float, robot: np.ndarray) -> list:
    out = []
    for k in range(round((t1 - t0) / dt)):
        t = t0 + (k + 1) * dt
        crowd.step(t, dt, robot, np.zeros(2))
        out.append((t, *crowd.state(), crowd.deviating().copy()))
    return out


def test_reactive_pedestrian_avoids_parked_robot_and_rejoins():
    replay = ReplayTracks(_line_scene())
    cfg = ReactiveConfig()
    robot = np.array([20.0, 10.0])  # on the walker's path, which it reaches at t = 15 s
    crowd = ReactiveCrowd(replay, cfg, None)
    crowd.reset(0.0)
    log = _run(crowd, 0.0, 45.0, 0.05, robot)

    min_gap, max_off, deviated, rejoined_at = np.inf, 0.0, False, None
    for t, idx, pos, _, dev in log:
        deviated |= 0 in dev
        if deviated and rejoined_at is None and 0 not in dev:
            rejoined_at = t
        if 0 in idx:
            p = pos[idx == 0][0]
            min_gap = min(min_gap, float(np.linalg.norm(p - robot)))
            rec, _, ok = replay.sample(np.array([0]), t)
            if ok[0]:
                max_off = max(max_off, float(np.linalg.norm(p - rec[0])))
        # Other classes and the far pedestrian replay exactly.
        for other in (1, 2):
            rec, _, ok = replay.sample(np.array([other]), t)
            assert (other in idx) == bool(ok[0])
            if ok[0]:
                np.testing.assert_array_equal(pos[idx == other][0], rec[0])
    assert deviated and max_off > 0.3
    assert min_gap >= cfg.robot_radius_m + cfg.social_force.radius - 0.1
    assert rejoined_at is not None and rejoined_at < 30.0
    lag = crowd.lags()[0]
    assert lag > 0
    # After rejoining: exactly the recording, delayed by the lag.
    checked = 0
    for t, idx, pos, vel, _ in log:
        if t > rejoined_at + 0.5 and t - lag <= replay.span(0)[1]:
            rec, rvel, ok = replay.sample(np.array([0]), t - lag)
            assert ok[0]
            np.testing.assert_allclose(pos[idx == 0][0], rec[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(vel[idx == 0][0], rvel[0], rtol=0, atol=1e-9)
            checked += 1
    assert checked > 100
    # Its recording ends lag seconds late, and then it is gone.
    end = replay.span(0)[1]
    seen_until = max(t for t, idx, *_ in log if 0 in idx)
    assert seen_until == pytest.approx(end + lag, abs=0.051)
    stats = crowd.perturbation()
    assert stats["n_perturbed"] == 1
    assert stats["mean_displacement_m"] > 0.1 and stats["max_displacement_m"] > 0.3
    assert stats["extra_time_s"] == pytest.approx(lag)


def test_reactive_far_robot_equals_replay(plaza):
    replay = ReplayTracks(plaza)
    crowd = ReactiveCrowd(replay, ReactiveConfig(), plaza.metadata["segments_m"])
    t0 = 60.0
    exclude = int(replay.state(t0)[0][0])
    crowd.reset(t0, exclude=exclude)
    robot = np.array([-500.0, -500.0])
    for t, idx, pos, vel, dev in _run(crowd, t0, t0 + 20.0, 0.05, robot):
        ridx, rpos, rvel = replay.state(t, exclude=exclude)
        np.testing.assert_array_equal(idx, ridx)
        np.testing.assert_allclose(pos, rpos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(vel, rvel, rtol=0, atol=1e-6)
        assert dev.size == 0
    assert crowd.perturbation() == {
        "mean_displacement_m": 0.0,
        "max_displacement_m": 0.0,
        "extra_time_s": 0.0,
        "n_perturbed": 0,
    }


def test_reactive_in_the_plaza_keeps_clear_of_the_robot(plaza):
    replay = ReplayTracks(plaza)
    cfg = ReactiveConfig()
    crowd = ReactiveCrowd(replay, cfg, plaza.metadata["segments_m"])
    t0 = 150.0
    idx, pos, _ = replay.state(t0)
    robot = pos[np.argmin(np.linalg.norm(pos - pos.mean(axis=0), axis=1))] + 0.5
    crowd.reset(t0)
    gaps = []
    for _, idx, pos, _, _ in _run(crowd, t0, t0 + 20.0, 0.05, robot):
        peds = replay.labels[idx] == "Pedestrian"
        gaps.append(np.linalg.norm(pos[peds] - robot, axis=1).min())
        assert np.all(np.isfinite(pos))
    assert min(gaps) >= cfg.robot_radius_m + cfg.social_force.radius - 0.1
    stats = crowd.perturbation()
    assert stats["n_perturbed"] >= 1 and stats["mean_displacement_m"] > 0 and stats["extra_time_s"] > 0
    # Deterministic: the same episode again gives the same crowd.
    crowd.reset(t0)
    again = _run(crowd, t0, t0 + 5.0, 0.05, robot)
    first = ReactiveCrowd(replay, cfg, plaza.metadata["segments_m"])
    first.reset(t0)
    for (_, i1, p1, v1, _), (_, i2, p2, v2, _) in zip(
        _run(first, t0, t0 + 5.0, 0.05, robot), again, strict=True
    ):
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(v1, v2)


def test_reactive_bridges_gaps_and_ends_tracks():
    frames = np.concatenate([np.arange(0, 140), np.arange(160, 300)])  # a 2 s gap around x = 20
    xy = np.stack([2.0 + frames / FPS * 1.2, np.full(frames.size, 10.0)], axis=1)
    replay = ReplayTracks(_scene([_track(1, "Pedestrian", frames, xy)]))
    crowd = ReactiveCrowd(replay, ReactiveConfig(), None)
    crowd.reset(0.0)
    log = _run(crowd, 0.0, 40.0, 0.05, np.array([19.0, 10.0]))
    seen = np.array([k for k, (_, idx, *_) in enumerate(log) if 0 in idx])
    assert all(np.all(np.isfinite(pos)) for _, _, pos, *_ in log)
    # Replayed, the gap hides it; deviating across the gap, it stays in the scene throughout.
    assert any(len(replay.state(t)[0]) == 0 for t in np.arange(14.05, 16.0, 0.1))
    np.testing.assert_array_equal(seen, np.arange(seen[0], seen[-1] + 1))
    assert log[seen[-1]][0] < 39.0  # gone after its last recorded time (plus its lag)
    assert crowd.perturbation()["n_perturbed"] == 1


def test_reactive_pedestrian_leaves_at_its_track_end_while_deviating():
    replay = ReplayTracks(_scene([_walker(7, (2.0, 10.0), 1.2, 400)]))  # last recorded at x = 49.88
    crowd = ReactiveCrowd(replay, ReactiveConfig(), None)
    crowd.reset(0.0)
    log = _run(crowd, 0.0, 60.0, 0.05, np.array([51.0, 10.0]))  # parked just past the track's end
    seen = [t for t, idx, *_ in log if 0 in idx]
    deviating = [t for t, *_, dev in log if 0 in dev]
    assert deviating and deviating[-1] == seen[-1]  # it was still deviating when it left
    lag = crowd.lags()[0]
    assert 0 < lag < 5 and seen[-1] == pytest.approx(replay.span(0)[1] + lag, abs=0.051)
    assert crowd.perturbation()["extra_time_s"] == pytest.approx(lag)


def test_reactive_substeps_and_config_checks():
    replay = ReplayTracks(_line_scene())
    a, b = ReactiveCrowd(replay, ReactiveConfig(), None), ReactiveCrowd(replay, ReactiveConfig(), None)
    a.reset(0.0)
    b.reset(0.0)
    robot = np.array([20.0, 10.0])
    for k in range(100):
        a.step(0.2 * (k + 1), 0.05, robot, np.zeros(2))  # four substeps each
        for s in range(4):
            b.step(0.2 * k + 0.05 * (s + 1), 0.05, robot, np.zeros(2))
    np.testing.assert_allclose(a.state()[1], b.state()[1], atol=1e-9)
    with pytest.raises(ValueError):
        a.step(1.0, 0.05, robot, np.zeros(2))
    with pytest.raises(ValueError):
        ReactiveConfig(trigger_distance_m=5.0, release_distance_m=4.0)
