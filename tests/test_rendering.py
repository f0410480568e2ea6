"""Frames of a `RenderState`: pixel placement, colour order, forecasts, collisions, video and PNG files."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from dilong_env.rendering import (
    CLASS_COLOURS_RGB,
    COLLISION_COLOUR_RGB,
    ROBOT_COLOUR_RGB,
    Renderer,
    RenderState,
    VideoWriter,
    save_png,
)
from predictors.data.scene import Scene
from predictors.data.synthetic import PlazaConfig, make_plaza_scene

MPP = 0.05


@pytest.fixture(scope="module")
def plaza() -> Scene:
    return make_plaza_scene(config=PlazaConfig(duration_s=5.0, warmup_s=20.0))


def _black(width: int = 400, height: int = 300) -> np.ndarray:
    return np.zeros((height, width, 3), np.uint8)


def _state(**kw: object) -> RenderState:
    """A robot parked at (10, 7.5) m facing +x, its goal at (16, 12) m, no agents."""
    base = {
        "time_s": 1.5,
        "robot_position": np.array([10.0, 7.5]),
        "robot_velocity": np.array([0.6, 0.8]),
        "goal": np.array([16.0, 12.0]),
    }
    return RenderState(**{**base, **kw})


def _pedestrian(xy: tuple[float, float], radius: float = 0.3, **kw: object) -> RenderState:
    return _state(
        agent_positions=np.array([xy]),
        agent_labels=np.array(["Pedestrian"]),
        agent_radii=np.array([radius]),
        **kw,
    )


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``p`` (n, 2) to the segment a-b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _polyline_distance(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    return np.min([_segment_distance(p, a, b) for a, b in itertools.pairwise(line)], axis=0)


# --------------------------------------------------------------------- frames
def test_frame_is_rgb_uint8_of_the_output_size() -> None:
    bgr_blue = np.zeros((300, 400, 3), np.uint8)
    bgr_blue[..., 0] = 255  # blue in OpenCV's BGR order
    renderer = Renderer(bgr_blue, MPP, width=400)
    frame = renderer.render(_state())
    assert renderer.size == (400, 300)
    assert frame.shape == (300, 400, 3) and frame.dtype == np.uint8
    assert tuple(frame[290, 390]) == (0, 0, 255)  # the background came back as RGB blue

    frame = Renderer(_black(), MPP, width=400).render(_state(robot_radius=0.5))
    assert ROBOT_COLOUR_RGB[0] != ROBOT_COLOUR_RGB[2]  # so that a channel swap would show
    # The robot (radius 10 px) sits at (10, 7.5) m = pixel (200, 150); its heading tick points to +x.
    assert tuple(frame[145, 199]) == ROBOT_COLOUR_RGB


def test_downscaled_frame_keeps_aspect() -> None:
    renderer = Renderer(_black(1600, 1200), 0.02, width=800)
    assert renderer.size == (800, 600)
    assert renderer.pixels_per_meter == pytest.approx(25.0)
    assert renderer.render(_state()).shape == (600, 800, 3)


@pytest.mark.parametrize("xy", [(20.3, 15.7), (31.0, 6.2), (6.02, 12.47)])
def test_pedestrian_lands_at_its_pixel(xy: tuple[float, float]) -> None:
    renderer = Renderer(_black(1600, 1200), 0.02, width=800)  # 25 output pixels per metre
    frame = renderer.render(_pedestrian(xy, radius=0.4, robot_position=np.array([2.0, 2.0])))
    px, py = (int(v) for v in np.floor(np.array(xy) * 25.0))
    colour = CLASS_COLOURS_RGB["Pedestrian"]
    assert tuple(frame[py, px]) == colour
    # Centre of the pedestrian's disc = its position: pixel i covers [i, i + 1), so centres sit at i + 0.5.
    window = (slice(py - 15, py + 16), slice(px - 15, px + 16))
    ys, xs = np.nonzero((frame[window] == colour).all(axis=2))
    centroid = np.array([xs.mean() + px - 15 + 0.5, ys.mean() + py - 15 + 0.5])
    np.testing.assert_allclose(centroid, np.array(xy) * 25.0, atol=0.35)
    np.testing.assert_allclose(renderer.to_pixels(np.array(xy)), np.array(xy) * 25.0)


def test_forecasts_change_the_frame_only_along_their_paths() -> None:
    renderer = Renderer(np.full((600, 800, 3), 128, np.uint8), MPP, width=800)  # 20 px per metre
    origin = np.array([20.0, 15.0])
    t = np.arange(1, 21)[:, None] * 0.4
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [-0.6, -0.8]])
    forecasts = (origin + t[None] * directions[:, None, :])[None]  # (1, 3, 20, 2): three straight samples
    plain = _pedestrian(tuple(origin))
    with_fc = dataclasses.replace(plain, forecasts=forecasts, forecast_owner=np.array([0]))
    before, after = renderer.render(plain), renderer.render(with_fc)

    changed = np.argwhere((before != after).any(axis=2))[:, ::-1].astype(float)  # (x, y) pixel indices
    assert changed.shape[0] > 200
    # In OpenCV's drawing coordinates pixel centres are integers: world px - 0.5.
    lines = [np.vstack([origin, s]) * 20.0 - 0.5 for s in forecasts[0]]
    distance = np.min([_polyline_distance(changed, line) for line in lines], axis=0)
    assert distance.max() <= 2.0
    # Every sample is drawn out to its end, fading along the horizon.
    diff = np.abs(after.astype(int) - before.astype(int)).sum(axis=2)
    for line in lines:
        near_start = _polyline_distance(changed, line[:6]) <= 1.0
        near_end = _polyline_distance(changed, line[-5:]) <= 1.0
        assert near_end.any()
        xs, ys = changed.astype(int).T
        assert diff[ys[near_start], xs[near_start]].mean() > 1.5 * diff[ys[near_end], xs[near_end]].mean()


def test_forecast_weights_fade_unlikely_samples() -> None:
    renderer = Renderer(np.full((600, 800, 3), 128, np.uint8), MPP, width=800)
    origin = np.array([20.0, 15.0])
    t = np.arange(1, 21)[:, None] * 0.4
    forecasts = (origin + t[None] * np.array([[1.0, 0.0], [-1.0, 0.0]])[:, None, :])[None]
    plain = _pedestrian(tuple(origin))
    weighted = dataclasses.replace(
        plain, forecasts=forecasts, forecast_owner=np.array([0]), forecast_weights=np.array([[0.9, 0.05]])
    )
    diff = np.abs(renderer.render(weighted).astype(int) - renderer.render(plain).astype(int)).sum(axis=2)
    row = round(15.0 * 20.0 - 0.5)
    likely = diff[row - 1 : row + 2, 420:550].sum()  # +x sample, beyond the pedestrian's disc
    unlikely = diff[row - 1 : row + 2, 250:380].sum()  # -x sample
    assert likely > 2 * unlikely > 0


def test_collision_turns_the_border_red() -> None:
    renderer = Renderer(np.full((300, 400, 3), 90, np.uint8), MPP, width=400)
    calm, hit = renderer.render(_state()), renderer.render(_state(collided=True))
    border = [(2, 200), (150, 2), (297, 200), (150, 397)]  # (row, col) on each edge
    for r, c in border:
        assert tuple(calm[r, c]) == (90, 90, 90)
        assert tuple(hit[r, c]) == COLLISION_COLOUR_RGB
    assert tuple(hit[150, 150]) == tuple(calm[150, 150])  # the scene inside is left alone


def test_rendering_is_deterministic_and_leaves_the_background_alone(plaza: Scene) -> None:
    state = _plaza_state(plaza)
    first = Renderer(plaza.reference_image, plaza.meters_per_pixel)
    frame = first.render(state)
    frame[:] = 0  # scribbling on a frame must not leak into the next one
    again = first.render(state)
    fresh = Renderer(plaza.reference_image, plaza.meters_per_pixel).render(state)
    np.testing.assert_array_equal(again, fresh)
    assert again.any()


def test_bad_state_is_rejected() -> None:
    renderer = Renderer(_black(), MPP, width=400)
    with pytest.raises(ValueError, match="labels"):
        renderer.render(_state(agent_positions=np.zeros((2, 2)), agent_labels=np.array(["Pedestrian"])))
    with pytest.raises(ValueError, match="forecast_owner"):
        renderer.render(dataclasses.replace(_pedestrian((5.0, 5.0)), forecasts=np.zeros((1, 2, 3, 2))))
    with pytest.raises(ValueError, match="BGR uint8"):
        Renderer(np.zeros((10, 10, 3), np.float32), MPP)


def _plaza_state(scene: Scene, collided: bool = False, time_s: float = 2.0) -> RenderState:
    frame = round(time_s * scene.fps)
    idx, pos = scene.present(frame)
    labels = np.array([scene.tracks[i].label for i in idx])
    tails = []
    for i in idx:
        track = scene.tracks[i]
        keep = (track.frames <= frame) & (track.frames > frame - 20)
        tails.append(track.positions[keep])
    rng = np.random.default_rng(0)
    steps = rng.normal(0.0, 0.15, (len(idx), 6, 12, 2)) + np.array([0.4, 0.0])
    forecasts = pos[:, None, None, :] + np.cumsum(steps, axis=2)
    return RenderState(
        time_s=time_s,
        robot_position=np.array([24.0, 33.0]),
        robot_heading=-np.pi / 2,
        robot_radius=0.35,
        robot_velocity=np.array([0.0, -1.0]),
        goal=np.array([14.0, 3.5]),
        goal_radius=0.6,
        agent_positions=pos,
        agent_labels=labels,
        agent_radii=np.full(len(idx), 0.3),
        agent_tails=tails,
        forecasts=forecasts,
        forecast_owner=np.arange(len(idx)),
        forecast_weights=rng.dirichlet(np.ones(6), size=len(idx)),
        robot_path=np.array([[24.0, 34.0], [24.0, 33.5], [24.0, 33.0]]),
        obstacles=[ob["polygon_m"] for ob in scene.metadata["obstacles"]],
        min_distance_m=1.2,
        collided=collided,
        info_lines=["policy: test"],
    )


def test_plaza_frame_shows_obstacles_and_agents(plaza: Scene) -> None:
    renderer = Renderer(plaza.reference_image, plaza.meters_per_pixel)
    state = _plaza_state(plaza)
    assert len(state.agent_positions) > 0
    frame = renderer.render(state)
    assert frame.shape == (600, 800, 3)
    background = cv2.cvtColor(
        cv2.resize(plaza.reference_image, (800, 600), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
    )
    # Agents clear of each other, the robot and the HUD/legend column show their class colour at their centre.
    pos = state.agent_positions
    gaps = np.linalg.norm(pos[:, None] - np.vstack([pos, state.robot_position])[None], axis=2)
    gaps[np.arange(len(pos)), np.arange(len(pos))] = np.inf
    px = renderer.to_pixels(pos)
    clear = (gaps.min(axis=1) > 1.0) & (px[:, 0] > 150)
    assert clear.any()
    for (x, y), label in zip(px[clear], state.agent_labels[clear], strict=True):
        assert tuple(frame[int(y), int(x)]) == CLASS_COLOURS_RGB[label]
    # Obstacles are shaded; with nothing else drawn the rest of the frame is the background.
    nothing = np.full(2, np.nan)
    bare = renderer.render(RenderState(robot_position=nothing, goal=nothing, obstacles=state.obstacles))
    fx, fy, _ = PlazaConfig().fountain
    cx, cy = (int(v) for v in renderer.to_pixels(np.array([fx, fy])))
    assert bare[cy, cx].astype(int).sum() < background[cy, cx].astype(int).sum()
    np.testing.assert_array_equal(bare[300, 400], background[300, 400])


def test_plaza_frame_on_real_sdd(data_root: Path) -> None:
    from predictors.data.catalog import load_scene

    scene = load_scene("sdd:gates/video2", data_root)
    renderer = Renderer(scene.reference_image, scene.meters_per_pixel, width=640)
    idx, pos = scene.present(300)
    frame = renderer.render(
        RenderState(
            robot_position=pos.mean(axis=0),
            agent_positions=pos,
            agent_labels=np.array([scene.tracks[i].label for i in idx]),
            agent_radii=np.full(len(idx), 0.4),
        )
    )
    h, w = scene.image_size
    assert frame.shape == (round(h * 640 / w), 640, 3)


# --------------------------------------------------------------------- files
def _frames(plaza: Scene, n: int, width: int = 320) -> tuple[Renderer, list[np.ndarray]]:
    renderer = Renderer(plaza.reference_image, plaza.meters_per_pixel, width=width)
    return renderer, [renderer.render(_plaza_state(plaza, time_s=1.0 + 0.1 * i)) for i in range(n)]


def test_video_is_written_whole_and_reads_back(plaza: Scene, tmp_path: Path) -> None:
    renderer, frames = _frames(plaza, 10)
    target = tmp_path / "episode.mp4"
    with VideoWriter(target, fps=10, size=renderer.size) as video:
        for frame in frames:
            video.write(frame)
        assert not target.exists()  # only the temp file exists until the writer closes
    assert video.path == target and video.frames_written == 10
    assert [p.name for p in tmp_path.iterdir()] == ["episode.mp4"]
    assert target.stat().st_size > 0
    capture = cv2.VideoCapture(str(target))
    read = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        read.append(bgr)
    capture.release()
    assert len(read) == 10
    assert all(f.shape == (240, 320, 3) for f in read)
    # Lossy, but the colours must survive in the right order: compare with the RGB frame, swapped.
    assert np.abs(read[5].astype(int) - frames[5][..., ::-1].astype(int)).mean() < 12


def test_video_without_frames_raises_and_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no frame"), VideoWriter(tmp_path / "empty.mp4", 10, (64, 48)):
        pass
    assert list(tmp_path.iterdir()) == []


def test_video_failure_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="frame must be"), VideoWriter(tmp_path / "v.mp4", 10, (64, 48)) as v:
        v.write(np.zeros((48, 64, 3), np.uint8))
        v.write(np.zeros((50, 64, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []


def test_video_falls_back_to_mjpg(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    real = cv2.VideoWriter
    refused = cv2.VideoWriter_fourcc(*"mp4v")

    def no_mp4v(path: str, fourcc: int, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
        return real() if fourcc == refused else real(path, fourcc, fps, size)

    monkeypatch.setattr(cv2, "VideoWriter", no_mp4v)
    with pytest.warns(RuntimeWarning, match="MJPG"), VideoWriter(tmp_path / "clip.mp4", 5, (64, 48)) as v:
        for i in range(3):
            v.write(np.full((48, 64, 3), 40 * i, np.uint8))
    assert v.path == tmp_path / "clip.avi"
    assert [p.name for p in tmp_path.iterdir()] == ["clip.avi"]
    capture = cv2.VideoCapture(str(v.path))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    capture.release()


def test_save_png_round_trips(plaza: Scene, tmp_path: Path) -> None:
    _, (frame,) = _frames(plaza, 1)
    target = save_png(tmp_path / "frame.png", frame)
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]
    np.testing.assert_array_equal(cv2.imread(str(target))[..., ::-1], frame)
