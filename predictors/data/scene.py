"""The `Scene`: every agent track of one recording, in metres, with its image and semantic map.

World frame (used everywhere in the project): metres, origin at the top-left corner of the
scene's reference image, x to the right, y **down** (the image's axes). A point in metres maps to
the reference image's pixels by dividing by ``meters_per_pixel``. inD's native y-up frame is
flipped by its reader so that every scene speaks the same frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

#: Agent classes kept by the readers. SDD labels map 1:1; inD classes map as its reader documents.
AGENT_CLASSES: tuple[str, ...] = ("Pedestrian", "Biker", "Skater", "Cart", "Car", "Bus")
PEDESTRIAN = "Pedestrian"

#: The 6 semantic classes of the Y-Net SDD/inD masks (label value = index).
SEMANTIC_CLASSES: tuple[str, ...] = ("unlabeled", "pavement", "road", "structure", "terrain", "tree")
#: Classes nobody walks through (the env's static obstacles): structure and tree.
BLOCKING_CLASSES: tuple[int, ...] = (SEMANTIC_CLASSES.index("structure"), SEMANTIC_CLASSES.index("tree"))
#: Classes people walk on: pavement, road, terrain (unlabeled is neither).
WALKABLE_CLASSES: tuple[int, ...] = tuple(
    i for i in range(1, len(SEMANTIC_CLASSES)) if i not in BLOCKING_CLASSES
)


@dataclass(frozen=True, eq=False)
class Track:
    """One agent's recorded path: frames at the scene's native fps and positions in metres."""

    agent_id: int
    label: str
    frames: np.ndarray  # (T,) int64, strictly increasing native frame indices
    positions: np.ndarray  # (T, 2) float64, metres in the scene's world frame

    def __post_init__(self) -> None:
        if self.frames.ndim != 1 or self.positions.shape != (self.frames.shape[0], 2):
            raise ValueError(
                f"track {self.agent_id}: frames {self.frames.shape} and positions {self.positions.shape} "
                "do not match; expected (T,) and (T, 2)"
            )

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def segments(self) -> list[Track]:
        """Split at frame gaps (non-consecutive frames), as the literature does before windowing."""
        if len(self) == 0:
            return []
        breaks = np.flatnonzero(np.diff(self.frames) != 1) + 1
        if breaks.size == 0:
            return [self]
        return [
            Track(self.agent_id, self.label, f, p)
            for f, p in zip(np.split(self.frames, breaks), np.split(self.positions, breaks), strict=True)
        ]


def semantic_onehot(labels: np.ndarray, num_classes: int = len(SEMANTIC_CLASSES)) -> np.ndarray:
    """(H, W) integer labels -> (C, H, W) float32 one-hot, as Y-Net builds its input channels."""
    if labels.ndim != 2:
        raise ValueError(f"semantic labels must be (H, W), got shape {labels.shape}")
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(
            f"semantic labels must lie in 0..{num_classes - 1}, got {labels.min()}..{labels.max()}"
        )
    return (labels[None] == np.arange(num_classes, dtype=labels.dtype)[:, None, None]).astype(np.float32)


@dataclass(eq=False)
class Scene:
    """One recording (an SDD video, an inD recording, the embedded plaza).

    ``reference_image`` (H, W, 3 uint8 BGR) and ``semantic_labels`` (H, W uint8, values 0..5) are
    loaded on first access when the scene was built with loaders, so reading tracks stays cheap.
    """

    scene_id: str  # e.g. "sdd:gates/video2", "ind:07", "synthetic:plaza-0"
    dataset: str  # "sdd", "ind", "eth-ucy", "synthetic"
    fps: float  # native frame rate of ``Track.frames``
    meters_per_pixel: float  # world metres per reference-image pixel
    tracks: list[Track]
    image_size: tuple[int, int]  # (height, width) of the reference image, pixels
    load_reference_image: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    load_semantic_labels: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise ValueError(f"{self.scene_id}: fps must be positive, got {self.fps}")
        if not (self.meters_per_pixel > 0 and np.isfinite(self.meters_per_pixel)):
            raise ValueError(
                f"{self.scene_id}: meters_per_pixel must be positive, got {self.meters_per_pixel}"
            )

    # ----------------------------------------------------------------- images and maps
    @cached_property
    def reference_image(self) -> np.ndarray:
        if self.load_reference_image is None:
            raise LookupError(f"{self.scene_id}: no reference image")
        img = self.load_reference_image()
        if img.shape[:2] != tuple(self.image_size):
            raise ValueError(
                f"{self.scene_id}: reference image is {img.shape[:2]}, expected {self.image_size}"
            )
        return img

    @cached_property
    def semantic_labels(self) -> np.ndarray:
        if self.load_semantic_labels is None:
            raise LookupError(f"{self.scene_id}: no semantic map")
        labels = self.load_semantic_labels()
        if labels.shape != tuple(self.image_size):
            raise ValueError(
                f"{self.scene_id}: semantic map is {labels.shape}, expected the reference image size "
                f"{self.image_size}"
            )
        return labels

    @property
    def has_semantic_map(self) -> bool:
        return self.load_semantic_labels is not None

    def semantic_map(self) -> np.ndarray:
        """(6, H, W) float32 one-hot semantic map aligned with the reference image."""
        return semantic_onehot(self.semantic_labels)

    @property
    def extent_m(self) -> tuple[float, float]:
        """(width, height) of the scene in metres."""
        h, w = self.image_size
        return w * self.meters_per_pixel, h * self.meters_per_pixel

    # ----------------------------------------------------------------- units
    def to_pixels(self, xy_m: np.ndarray) -> np.ndarray:
        return np.asarray(xy_m) / self.meters_per_pixel

    def to_meters(self, xy_px: np.ndarray) -> np.ndarray:
        return np.asarray(xy_px) * self.meters_per_pixel

    # ----------------------------------------------------------------- tracks
    def tracks_of(self, labels: str | Sequence[str]) -> list[Track]:
        wanted = {labels} if isinstance(labels, str) else set(labels)
        return [t for t in self.tracks if t.label in wanted]

    def agents_by_class(self) -> dict[str, int]:
        """Distinct agent ids per class label."""
        out: dict[str, set[int]] = {}
        for t in self.tracks:
            out.setdefault(t.label, set()).add(t.agent_id)
        return {k: len(v) for k, v in sorted(out.items())}

    @cached_property
    def frame_index(self) -> FrameIndex:
        return FrameIndex(self.tracks)

    def present(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(track indices, positions (n, 2) m) of the agents recorded at native ``frame``."""
        return self.frame_index.at(frame)

    @property
    def frame_range(self) -> tuple[int, int]:
        idx = self.frame_index
        if idx.frames.size == 0:
            return (0, -1)
        return int(idx.frames[0]), int(idx.frames[-1])

    def __repr__(self) -> str:
        return (
            f"Scene({self.scene_id!r}, {len(self.tracks)} tracks, {self.fps:g} fps, "
            f"{self.meters_per_pixel:.4f} m/px, image {self.image_size[1]}x{self.image_size[0]})"
        )


class FrameIndex:
    """All track rows sorted by frame, for "who is where at frame f" look-ups in O(log n)."""

    def __init__(self, tracks: Sequence[Track]):
        if tracks:
            frames = np.concatenate([t.frames for t in tracks])
            owner = np.concatenate([np.full(len(t), i, dtype=np.int64) for i, t in enumerate(tracks)])
            pos = np.concatenate([t.positions for t in tracks])
        else:
            frames = np.zeros(0, np.int64)
            owner = np.zeros(0, np.int64)
            pos = np.zeros((0, 2))
        order = np.argsort(frames, kind="stable")
        self.frames = frames[order]
        self.track = owner[order]
        self.positions = pos[order]

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.searchsorted(self.frames, [frame, frame + 1])
        return self.track[lo:hi], self.positions[lo:hi]
