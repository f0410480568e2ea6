"""Observed/future windows cut from tracks, with the neighbours present at the same times.

The literature's processing (Y-Net, Goal-SAR, Trajectron++; see the README's data section):
split tracks where frames are not consecutive, keep every ``step``-th row of each piece starting
from its first row (``step = native_fps / fps``), drop pieces shorter than a window, then cut
``n = (len - window) // stride + 1`` windows of ``obs_len + pred_len`` rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from predictors.data.scene import PEDESTRIAN, FrameIndex, Scene, Track

#: Largest coordinate (metres) a reader accepts: far beyond any recorded scene, and well inside the
#: float32 range of `Windows.neighbours` (a cast of 1e308 m would be inf there).
MAX_COORDINATE_M = 1e6


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut. Lengths and stride count resampled steps at ``fps``."""

    obs_len: int = 5  # K_p, observed steps
    pred_len: int = 30  # K_f, predicted steps
    fps: float = 1.0  # sampling rate of the windows, Hz
    stride: int = 35  # steps between window starts on one track piece (35 = no overlap long-term)
    labels: tuple[str, ...] = (PEDESTRIAN,)  # classes windowed as targets; neighbours are all classes
    max_neighbours: int = 16  # M, nearest other agents kept per window (padded + masked)

    def __post_init__(self) -> None:
        for name in ("obs_len", "pred_len", "stride", "max_neighbours"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < (0 if name == "max_neighbours" else 1):
                raise ValueError(f"WindowConfig.{name} must be a positive integer, got {value!r}")
        if not self.fps > 0:
            raise ValueError(f"WindowConfig.fps must be positive, got {self.fps!r}")
        object.__setattr__(self, "labels", tuple(self.labels))

    @property
    def window(self) -> int:
        return self.obs_len + self.pred_len

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def preset(cls, setting: str, **overrides) -> WindowConfig:
        """``long`` (1 fps, 5 + 30, stride 35) or ``short`` (2.5 fps, 8 + 12, stride 5)."""
        if setting not in WINDOW_PRESETS:
            raise ValueError(f"unknown setting {setting!r}; expected one of {sorted(WINDOW_PRESETS)}")
        return cls(**{**WINDOW_PRESETS[setting], **overrides})


WINDOW_PRESETS: dict[str, dict] = {
    "long": {"obs_len": 5, "pred_len": 30, "fps": 1.0, "stride": 35},
    "short": {"obs_len": 8, "pred_len": 12, "fps": 2.5, "stride": 5},
}


def frame_step(native_fps: float, fps: float) -> int:
    """Native frames per resampled step; the ratio must be a whole number (30 -> 1 fps: 30)."""
    ratio = native_fps / fps
    step = round(ratio)
    if step < 1 or abs(ratio - step) > 1e-6:
        raise ValueError(f"cannot resample {native_fps:g} fps to {fps:g} fps by keeping every n-th frame")
    return step


@dataclass(eq=False)
class Windows:
    """A batch of windows, all at one fps. Positions in metres in each window's scene frame."""

    obs: np.ndarray  # (N, K_p, 2) float64 metres
    fut: np.ndarray  # (N, K_f, 2) float64 metres
    scene_index: np.ndarray  # (N,) int64 into ``scene_ids``
    scene_ids: list[str]
    meters_per_pixel: np.ndarray  # (N,) float64, to report SDD errors in pixels
    agent_id: np.ndarray  # (N,) int64 track id in the source
    start_frame: np.ndarray  # (N,) int64 native frame of the first observed step
    fps: float
    neighbours: np.ndarray  # (N, M, K_p + K_f, 2) float32 metres, zeros where masked
    neighbour_mask: np.ndarray  # (N, M, K_p + K_f) bool, True where the neighbour is present
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        for name in ("fut", "scene_index", "meters_per_pixel", "agent_id", "start_frame", "neighbours"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"Windows.{name} has {getattr(self, name).shape[0]} rows, expected {n}")
        if self.neighbours.shape[:3] != self.neighbour_mask.shape:
            raise ValueError("Windows.neighbours and neighbour_mask shapes disagree")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_len(self) -> int:
        return int(self.obs.shape[1])

    @property
    def pred_len(self) -> int:
        return int(self.fut.shape[1])

    @property
    def trajectories(self) -> np.ndarray:
        """(N, K_p + K_f, 2) observed then future positions."""
        return np.concatenate([self.obs, self.fut], axis=1)

    def scene_of(self, i: int) -> str:
        return self.scene_ids[int(self.scene_index[i])]

    def select(self, index: np.ndarray | Sequence[int] | slice) -> Windows:
        """A subset (boolean mask, indices or slice); scene ids are kept as they are."""
        return Windows(
            obs=self.obs[index],
            fut=self.fut[index],
            scene_index=self.scene_index[index],
            scene_ids=list(self.scene_ids),
            meters_per_pixel=self.meters_per_pixel[index],
            agent_id=self.agent_id[index],
            start_frame=self.start_frame[index],
            fps=self.fps,
            neighbours=self.neighbours[index],
            neighbour_mask=self.neighbour_mask[index],
            meta=dict(self.meta),
        )

    def truncated(self, pred_len: int) -> Windows:
        """The same windows with only the first ``pred_len`` future steps (and neighbour rows)."""
        if not 1 <= pred_len <= self.pred_len:
            raise ValueError(
                f"can cut these windows' {self.pred_len} future steps to 1..{self.pred_len}, not {pred_len}"
            )
        rows = self.obs_len + pred_len
        return Windows(
            obs=self.obs,
            fut=self.fut[:, :pred_len],
            scene_index=self.scene_index,
            scene_ids=list(self.scene_ids),
            meters_per_pixel=self.meters_per_pixel,
            agent_id=self.agent_id,
            start_frame=self.start_frame,
            fps=self.fps,
            neighbours=self.neighbours[:, :, :rows],
            neighbour_mask=self.neighbour_mask[:, :, :rows],
            meta=dict(self.meta),
        )

    def in_scenes(self, scene_ids: Sequence[str]) -> Windows:
        wanted = {i for i, s in enumerate(self.scene_ids) if s in set(scene_ids)}
        return self.select(np.isin(self.scene_index, list(wanted)))

    def counts_by_scene(self) -> dict[str, int]:
        counts = np.bincount(self.scene_index, minlength=len(self.scene_ids))
        return {s: int(c) for s, c in zip(self.scene_ids, counts, strict=True) if c}

    # ----------------------------------------------------------------- arrays round trip (cache)
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "obs": self.obs,
            "fut": self.fut,
            "scene_index": self.scene_index,
            "scene_ids": np.array(self.scene_ids, dtype=np.str_),
            "meters_per_pixel": self.meters_per_pixel,
            "agent_id": self.agent_id,
            "start_frame": self.start_frame,
            "fps": np.array(self.fps),
            "neighbours": self.neighbours,
            "neighbour_mask": self.neighbour_mask,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict | None = None) -> Windows:
        return cls(
            obs=arrays["obs"],
            fut=arrays["fut"],
            scene_index=arrays["scene_index"],
            scene_ids=[str(s) for s in arrays["scene_ids"]],
            meters_per_pixel=arrays["meters_per_pixel"],
            agent_id=arrays["agent_id"],
            start_frame=arrays["start_frame"],
            fps=float(arrays["fps"]),
            neighbours=arrays["neighbours"],
            neighbour_mask=arrays["neighbour_mask"],
            meta=meta or {},
        )

    @classmethod
    def empty(cls, obs_len: int, pred_len: int, fps: float, max_neighbours: int = 0) -> Windows:
        k = obs_len + pred_len
        return cls(
            obs=np.zeros((0, obs_len, 2)),
            fut=np.zeros((0, pred_len, 2)),
            scene_index=np.zeros(0, np.int64),
            scene_ids=[],
            meters_per_pixel=np.zeros(0),
            agent_id=np.zeros(0, np.int64),
            start_frame=np.zeros(0, np.int64),
            fps=fps,
            neighbours=np.zeros((0, max_neighbours, k, 2), np.float32),
            neighbour_mask=np.zeros((0, max_neighbours, k), bool),
        )


def concatenate(parts: Sequence[Windows]) -> Windows:
    """Join windows from several scenes (same fps and lengths); neighbours padded to the widest M."""
    parts = [p for p in parts if len(p)]
    if not parts:
        raise ValueError("no windows to concatenate")
    fps = {p.fps for p in parts}
    shapes = {(p.obs_len, p.pred_len) for p in parts}
    if len(fps) != 1 or len(shapes) != 1:
        raise ValueError(f"cannot concatenate windows of different fps {fps} or lengths {shapes}")
    scene_ids: list[str] = []
    index = []
    for p in parts:
        lut = []
        for s in p.scene_ids:
            if s not in scene_ids:
                scene_ids.append(s)
            lut.append(scene_ids.index(s))
        index.append(np.asarray(lut, np.int64)[p.scene_index])
    m = max(p.neighbours.shape[1] for p in parts)
    nb, nm = [], []
    for p in parts:
        pad = m - p.neighbours.shape[1]
        nb.append(np.pad(p.neighbours, ((0, 0), (0, pad), (0, 0), (0, 0))))
        nm.append(np.pad(p.neighbour_mask, ((0, 0), (0, pad), (0, 0))))
    return Windows(
        obs=np.concatenate([p.obs for p in parts]),
        fut=np.concatenate([p.fut for p in parts]),
        scene_index=np.concatenate(index),
        scene_ids=scene_ids,
        meters_per_pixel=np.concatenate([p.meters_per_pixel for p in parts]),
        agent_id=np.concatenate([p.agent_id for p in parts]),
        start_frame=np.concatenate([p.start_frame for p in parts]),
        fps=parts[0].fps,
        neighbours=np.concatenate(nb),
        neighbour_mask=np.concatenate(nm),
        meta=dict(parts[0].meta),
    )


# --------------------------------------------------------------------------- cutting
def window_starts(length: int, window: int, stride: int) -> np.ndarray:
    """Start rows of the windows cut from a piece of ``length`` rows."""
    if length < window:
        return np.zeros(0, np.int64)
    return np.arange((length - window) // stride + 1, dtype=np.int64) * stride


def resampled_pieces(track: Track, step: int) -> list[Track]:
    """Split at gaps, then keep every ``step``-th row of each piece from its first row."""
    return [Track(p.agent_id, p.label, p.frames[::step], p.positions[::step]) for p in track.segments()]


def scene_windows(scene: Scene, config: WindowConfig) -> Windows:
    """Cut the windows of every track of ``config.labels`` in ``scene``, with neighbours."""
    step = frame_step(scene.fps, config.fps)
    obs, fut, agent, start, frames = [], [], [], [], []
    for track in scene.tracks:
        if track.label not in config.labels:
            continue
        for piece in resampled_pieces(track, step):
            for s in window_starts(len(piece), config.window, config.stride):
                rows = piece.positions[s : s + config.window]
                obs.append(rows[: config.obs_len])
                fut.append(rows[config.obs_len :])
                agent.append(track.agent_id)
                start.append(piece.frames[s])
                frames.append(piece.frames[s : s + config.window])
    n = len(obs)
    if n == 0:
        return Windows.empty(config.obs_len, config.pred_len, config.fps, config.max_neighbours)
    agent_arr = np.asarray(agent, np.int64)
    nb, nm = gather_neighbours(
        scene.frame_index,
        np.asarray([t.agent_id for t in scene.tracks], np.int64),
        np.stack(frames),
        np.concatenate([np.stack(obs), np.stack(fut)], axis=1),
        agent_arr,
        config.max_neighbours,
    )
    return Windows(
        obs=np.stack(obs).astype(np.float64),
        fut=np.stack(fut).astype(np.float64),
        scene_index=np.zeros(n, np.int64),
        scene_ids=[scene.scene_id],
        meters_per_pixel=np.full(n, scene.meters_per_pixel),
        agent_id=agent_arr,
        start_frame=np.asarray(start, np.int64),
        fps=config.fps,
        neighbours=nb,
        neighbour_mask=nm,
        meta={"config": config.to_dict()},
    )


def count_windows(scene: Scene, config: WindowConfig) -> int:
    """Number of windows `scene_windows` would cut, without building them."""
    step = frame_step(scene.fps, config.fps)
    total = 0
    for track in scene.tracks:
        if track.label in config.labels:
            total += sum(
                len(window_starts(len(p), config.window, config.stride))
                for p in resampled_pieces(track, step)
            )
    return total


def gather_neighbours(
    index: FrameIndex,
    owner_agent: np.ndarray,
    frames: np.ndarray,
    positions: np.ndarray,
    agent: np.ndarray,
    max_neighbours: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Other agents recorded at each window's frames, the ``max_neighbours`` closest first.

    ``index`` holds every row of the source (its ``track`` entries index ``owner_agent``);
    ``frames`` (N, K) are the native frames of each window, ``positions`` (N, K, 2) the target's
    positions there, ``agent`` (N,) the target's id, which is excluded. Closeness is the minimum
    distance over the frames both are present.
    """
    n, k = frames.shape
    nb = np.zeros((n, max_neighbours, k, 2), np.float32)
    mask = np.zeros((n, max_neighbours, k), bool)
    if max_neighbours == 0 or index.frames.size == 0:
        return nb, mask
    lo = np.searchsorted(index.frames, frames, side="left")
    hi = np.searchsorted(index.frames, frames, side="right")
    for i in range(n):
        lengths = hi[i] - lo[i]
        total = int(lengths.sum())
        if total == 0:
            continue
        step_of_row = np.repeat(np.arange(k), lengths)
        rows = np.repeat(lo[i] - np.cumsum(lengths) + lengths, lengths) + np.arange(total)
        other = index.track[rows]
        keep = owner_agent[other] != agent[i]
        if not keep.any():
            continue
        other, step_of_row, rows = other[keep], step_of_row[keep], rows[keep]
        pos = index.positions[rows]
        dist = np.linalg.norm(pos - positions[i, step_of_row], axis=1)
        uniq, inv = np.unique(other, return_inverse=True)
        closest = np.full(uniq.size, np.inf)
        np.minimum.at(closest, inv, dist)
        farthest = np.zeros(uniq.size)
        np.maximum.at(farthest, inv, dist)
        # A candidate that coincides with the target wherever both exist is the target itself under
        # another id (TrajNet's train files number overlapping windows of one person separately).
        closest[farthest < 1e-6] = np.inf
        max_slots = min(max_neighbours, int(np.isfinite(closest).sum()))
        chosen = np.argsort(closest, kind="stable")[:max_slots]
        slot = np.full(uniq.size, -1)
        slot[chosen] = np.arange(chosen.size)
        s = slot[inv]
        ok = s >= 0
        nb[i, s[ok], step_of_row[ok]] = pos[ok]
        mask[i, s[ok], step_of_row[ok]] = True
    return nb, mask
