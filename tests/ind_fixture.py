"""A small synthetic inD dataset in the official file layout and headers, with its ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

RECORDING_META_HEADER = (
    "recordingId,locationId,frameRate,speedLimit,weekday,startTime,duration,numTracks,numVehicles,numVRUs,"
    "latLocation,lonLocation,xUtmOrigin,yUtmOrigin,orthoPxToMeter"
).split(",")
TRACKS_META_HEADER = "recordingId,trackId,initialFrame,finalFrame,numFrames,width,length,class".split(",")
TRACKS_HEADER = (
    "recordingId,trackId,frame,trackLifetime,xCenter,yCenter,heading,width,length,xVelocity,yVelocity,"
    "xAcceleration,yAcceleration,lonVelocity,latVelocity,lonAcceleration,latAcceleration"
).split(",")

FPS = 25.0
IMAGE_SIZE = (750, 1000)  # (height, width) of the background, pixels
N_FRAMES = 300  # frames per recording (12 s)


@dataclass
class IndTrackTruth:
    """One written track: inD class, frames, and (xCenter, yCenter) in inD's y-up metres as written."""

    track_id: int
    ind_class: str
    frames: np.ndarray
    xy: np.ndarray


@dataclass
class IndRecordingTruth:
    """What was written for one recording."""

    recording_id: str
    location_id: int
    frame_rate: float
    ortho_px_to_meter: float
    image_size: tuple[int, int]
    tracks: dict[int, IndTrackTruth] = field(default_factory=dict)


@dataclass
class IndFixture:
    """The folder written and the ground truth of each recording in it."""

    folder: Path
    recordings: dict[str, IndRecordingTruth]


def location_of(recording_id: str) -> tuple[int, float]:
    """(locationId, orthoPxToMeter) as inD v1.0 is believed to have them (00-06 is the coarser location)."""
    rid = int(recording_id)
    if rid <= 6:
        return 4, 0.0127
    return (1 if rid <= 17 else 2 if rid <= 29 else 3), 0.00814


def _path(n: int, start: np.ndarray, heading: float, speed: float, turn: float) -> np.ndarray:
    """(n, 2) positions at FPS, constant speed, constant turn rate (rad/s; 0 = straight)."""
    t = np.arange(n) / FPS
    theta = heading + turn * t
    step = speed / FPS * np.column_stack([np.cos(theta), np.sin(theta)])
    return start + np.vstack([[0.0, 0.0], np.cumsum(step[:-1], axis=0)])


def _agents(
    rng: np.random.Generator, n_peds: int, n_bikes: int, n_cars: int, n_trucks: int, extent: np.ndarray
):
    """(class, initialFrame, positions) of every agent, in inD's y-up frame (y <= 0 inside the image)."""
    w, h = extent
    agents = []
    for i in range(n_peds):
        n = int(rng.integers(100, 200))
        first = int(rng.integers(0, N_FRAMES - n))
        if i == 0:
            # Walks out over the image's top border (yCenter > 0), as some real inD tracks do.
            start, heading = np.array([0.4 * w, -2.0]), np.pi / 2
        else:
            start, heading = (
                np.array([rng.uniform(0.2, 0.8) * w, -rng.uniform(0.2, 0.8) * h]),
                rng.uniform(0, 2 * np.pi),
            )
        turn = 0.0 if i % 2 else rng.uniform(-0.2, 0.2)
        agents.append(("pedestrian", first, _path(n, start, heading, rng.uniform(1.0, 1.6), turn)))
    for cls, count, speed, n in (
        ("bicycle", n_bikes, 4.0, 120),
        ("car", n_cars, 8.0, 80),
        ("truck_bus", n_trucks, 6.0, 80),
    ):
        for _ in range(count):
            first = int(rng.integers(0, N_FRAMES - n))
            start = np.array([rng.uniform(0.3, 0.5) * w, -rng.uniform(0.3, 0.7) * h])
            agents.append((cls, first, _path(n, start, rng.choice([0.0, np.pi / 2]), speed, 0.0)))
    return agents


def _fmt(values: np.ndarray) -> list[str]:
    return [f"{v:.5f}" for v in values]


def write_ind_fixture(
    folder: str | Path,
    recordings: tuple[str, ...] = ("00", "07"),
    seed: int = 0,
    n_peds: int = 6,
    n_cars: int = 2,
    n_bikes: int = 1,
    n_trucks: int = 1,
) -> IndFixture:
    """Write the four official files of each recording (``XX_tracks.csv``, ...) and return their truth."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth: dict[str, IndRecordingTruth] = {}
    for rid in recordings:
        location, ortho = location_of(rid)
        extent = np.array([IMAGE_SIZE[1], IMAGE_SIZE[0]]) * ortho * 12  # (width, height) in metres
        rec = IndRecordingTruth(rid, location, FPS, ortho, IMAGE_SIZE)
        meta_rows, track_rows = [], []
        sizes = {"pedestrian": (0.0, 0.0), "bicycle": (0.0, 0.0), "car": (1.8, 4.5), "truck_bus": (2.5, 10.0)}
        for track_id, (cls, first, xy) in enumerate(_agents(rng, n_peds, n_bikes, n_cars, n_trucks, extent)):
            xy = np.round(xy, 5)
            n = xy.shape[0]
            frames = np.arange(first, first + n, dtype=np.int64)
            vel = np.gradient(xy, 1 / FPS, axis=0)
            acc = np.gradient(vel, 1 / FPS, axis=0)
            heading = np.arctan2(vel[:, 1], vel[:, 0])
            c, s = np.cos(heading), np.sin(heading)
            lon_v, lat_v = vel[:, 0] * c + vel[:, 1] * s, -vel[:, 0] * s + vel[:, 1] * c
            lon_a, lat_a = acc[:, 0] * c + acc[:, 1] * s, -acc[:, 0] * s + acc[:, 1] * c
            width, length = sizes[cls]
            meta_rows.append(
                f"{int(rid)},{track_id},{frames[0]},{frames[-1]},{n},{width:.2f},{length:.2f},{cls}"
            )
            columns = [
                _fmt(xy[:, 0]),
                _fmt(xy[:, 1]),
                _fmt(np.degrees(heading) % 360.0),
                [f"{width:.2f}"] * n,
                [f"{length:.2f}"] * n,
                _fmt(vel[:, 0]),
                _fmt(vel[:, 1]),
                _fmt(acc[:, 0]),
                _fmt(acc[:, 1]),
                _fmt(lon_v),
                _fmt(lat_v),
                _fmt(lon_a),
                _fmt(lat_a),
            ]
            for k in range(n):
                rest = ",".join(col[k] for col in columns)
                track_rows.append(f"{int(rid)},{track_id},{frames[k]},{frames[k] - frames[0]},{rest}")
            rec.tracks[track_id] = IndTrackTruth(track_id, cls, frames, xy)

        classes = [t.ind_class for t in rec.tracks.values()]
        n_vru = sum(c in ("pedestrian", "bicycle") for c in classes)
        meta = [
            int(rid),
            location,
            f"{FPS:.0f}",
            "13.89",
            "tuesday",
            8,
            f"{N_FRAMES / FPS:.2f}",
            len(classes),
            len(classes) - n_vru,
            n_vru,
            "50.78563",
            "6.07292",
            "293487.1",
            "5629711.0",
            repr(ortho),
        ]
        (folder / f"{rid}_recordingMeta.csv").write_text(
            ",".join(RECORDING_META_HEADER) + "\n" + ",".join(map(str, meta)) + "\n"
        )
        (folder / f"{rid}_tracksMeta.csv").write_text(
            "\n".join([",".join(TRACKS_META_HEADER), *meta_rows]) + "\n"
        )
        (folder / f"{rid}_tracks.csv").write_text("\n".join([",".join(TRACKS_HEADER), *track_rows]) + "\n")
        background = np.full((*IMAGE_SIZE, 3), 128, np.uint8)
        background[:, : IMAGE_SIZE[1] // 3] = (60, 140, 60)  # a green verge beside grey asphalt
        cv2.imwrite(str(folder / f"{rid}_background.png"), background)
        truth[rid] = rec
    return IndFixture(folder, truth)
