"""Episodes: where and when the robot starts, where it must go, and versioned manifests of them.

Default protocol (as SocNavBench does with real data): the robot takes the place of one recorded
pedestrian, with that pedestrian's start time, start position and final position as its goal;
the pedestrian is removed from the replay. The alternative ``random`` protocol draws start and
goal in the walkable area. A manifest is a JSON file that `reset(options={"episode": ...})`
replays exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.data.scene import PEDESTRIAN

MANIFEST_VERSION = 1
MANIFEST_FORMAT = "dilong-crowd/episodes"


@dataclass(frozen=True)
class Episode:
    """One navigation task. Positions in metres (scene frame), times in seconds of the recording."""

    scene: str
    start_time: float
    start: tuple[float, float]
    goal: tuple[float, float]
    time_limit: float  # s after start_time
    replaced_agent: int | None = None  # source track id of the pedestrian the robot replaces
    seed: int | None = None  # seed the episode was drawn with (provenance)
    protocol: str = "replace"

    def __post_init__(self) -> None:
        values = [self.start_time, *self.start, *self.goal, self.time_limit]
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise ValueError(f"episode of {self.scene!r} has non-finite times or positions: {self}")
        if self.time_limit <= 0:
            raise ValueError(f"episode of {self.scene!r}: time_limit must be positive, got {self.time_limit}")
        if self.protocol not in ("replace", "random"):
            raise ValueError(f"episode protocol must be 'replace' or 'random', got {self.protocol!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["start"], d["goal"] = list(self.start), list(self.goal)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "episode") -> Episode:
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        missing = sorted({"scene", "start_time", "start", "goal", "time_limit"} - set(data))
        if unknown or missing:
            raise ValueError(
                f"{where}: unknown keys {unknown}, missing keys {missing}; expected {sorted(known)}"
            )
        try:
            return cls(
                scene=str(data["scene"]),
                start_time=float(data["start_time"]),
                start=(float(data["start"][0]), float(data["start"][1])),
                goal=(float(data["goal"][0]), float(data["goal"][1])),
                time_limit=float(data["time_limit"]),
                replaced_agent=None if data.get("replaced_agent") is None else int(data["replaced_agent"]),
                seed=None if data.get("seed") is None else int(data["seed"]),
                protocol=str(data.get("protocol", "replace")),
            )
        except (TypeError, IndexError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


def replace_episodes(
    replay,
    scene_id: str,
    episode_cfg: dict,
    seed: int | None = None,
    preferred_speed: float | None = None,
    connected: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> list[Episode]:
    """Every episode of the replace protocol in a scene: one per long enough pedestrian track.

    With ``connected(start, goal)``, tracks whose start and goal it says no free path joins are
    left out (the robot could not follow the pedestrian through what the world makes a wall).

    With ``preferred_speed`` (m/s), tracks whose time limit would not let the robot cover the
    straight start-goal distance at that comfortable pace are left out (a jogger's 25 m in 14 s,
    or a track cut by the recording's end): a planner could only make it by rushing past people
    at top speed in a straight line, so such episodes measure little.
    """
    spans = replay.spans
    labels = np.asarray(replay.labels)
    episodes = []
    for i in np.flatnonzero(labels == PEDESTRIAN):
        t0, t1 = float(spans[i, 0]), float(spans[i, 1])
        if t1 - t0 < episode_cfg["min_track_duration"]:
            continue
        pos, valid = replay.positions_at(np.array([i]), np.array([t0, t1]))
        dist = float(np.linalg.norm(pos[0, 1] - pos[0, 0]))
        if not valid.all() or dist < episode_cfg["min_displacement"]:
            continue
        if connected is not None and not connected(pos[0, 0], pos[0, 1]):
            continue
        # the recording ends at replay.t_end: past it the scene is empty, so the limit stops there
        limit = min(episode_cfg["max_time"], episode_cfg["time_limit_factor"] * (t1 - t0), replay.t_end - t0)
        if preferred_speed is not None and limit * preferred_speed < dist:
            continue
        episodes.append(
            Episode(
                scene=scene_id,
                start_time=t0,
                start=(float(pos[0, 0, 0]), float(pos[0, 0, 1])),
                goal=(float(pos[0, 1, 0]), float(pos[0, 1, 1])),
                time_limit=float(limit),
                replaced_agent=int(replay.agent_ids[i]),
                seed=seed,
                protocol="replace",
            )
        )
    if not episodes:
        raise ValueError(
            f"scene {scene_id!r} has no pedestrian track of at least {episode_cfg['min_track_duration']} s "
            f"and {episode_cfg['min_displacement']} m (reachable in its time limit at the preferred speed) "
            "for the robot to replace; lower episode.min_track_duration or episode.min_displacement, "
            "raise episode.time_limit_factor or episode.max_time, or use episode.protocol='random'"
        )
    return episodes


def sample_random_episode(
    scene_id: str,
    free_space: np.ndarray,
    meters_per_pixel: float,
    time_range: tuple[float, float],
    rng: np.random.Generator,
    episode_cfg: dict,
    preferred_speed: float,
    seed: int | None = None,
    tries: int = 200,
    connected: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> Episode:
    """Start and goal drawn in ``free_space`` (H, W bool: walkable with clearance), at least min apart.

    With ``connected(start, goal)``, pairs it says no free path joins are drawn again.
    """
    rows, cols = np.nonzero(free_space)
    if rows.size < 2:
        raise ValueError(f"scene {scene_id!r} has no free space for random episodes")
    for _ in range(tries):
        a, b = rng.integers(rows.size, size=2)
        start = np.array([cols[a] + 0.5, rows[a] + 0.5]) * meters_per_pixel
        goal = np.array([cols[b] + 0.5, rows[b] + 0.5]) * meters_per_pixel
        dist = float(np.linalg.norm(goal - start))
        if dist >= episode_cfg["min_displacement"] and (connected is None or connected(start, goal)):
            break
    else:
        raise ValueError(
            f"scene {scene_id!r}: no start/goal pair {episode_cfg['min_displacement']} m apart and joined "
            f"by a free path found in {tries} draws"
        )
    t0 = float(rng.uniform(*time_range))
    limit = min(episode_cfg["max_time"], episode_cfg["time_limit_factor"] * dist / preferred_speed)
    return Episode(
        scene=scene_id,
        start_time=t0,
        start=(float(start[0]), float(start[1])),
        goal=(float(goal[0]), float(goal[1])),
        time_limit=float(limit),
        replaced_agent=None,
        seed=seed,
        protocol="random",
    )


def write_manifest(path: str | Path, episodes: list[Episode], meta: dict | None = None) -> Path:
    """Write a versioned episode manifest atomically."""
    doc = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "meta": meta or {},
        "episodes": [e.to_dict() for e in episodes],
    }
    return atomic_write_json(path, doc)


def read_manifest(path: str | Path) -> list[Episode]:
    """Episodes of a manifest; clear errors for a wrong format, version or entry."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode manifest {path} does not exist")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: not a DiLong-Crowd episode manifest (expected format {MANIFEST_FORMAT!r})")
    if doc.get("version") != MANIFEST_VERSION:
        raise ValueError(
            f"{path}: manifest version {doc.get('version')!r}, this version reads {MANIFEST_VERSION}"
        )
    entries = doc.get("episodes")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'episodes' must be a non-empty list")
    return [Episode.from_dict(e, where=f"{path}: episode {i}") for i, e in enumerate(entries)]


class ReplayWithFreeStartGoal:
    """A view of a scene's replay that hides pedestrians whose start or goal has no room for the robot.

    `replace_episodes` reads only ``agent_ids``, ``spans``, ``t_end``, ``labels`` and
    ``positions_at``; hidden pedestrians are relabelled ``"blocked"`` so it skips them.
    """

    def __init__(self, replay, free_space: np.ndarray, meters_per_pixel: float):
        self.agent_ids = replay.agent_ids
        self.spans = replay.spans
        self.t_end = replay.t_end
        self._replay = replay
        labels = np.asarray(replay.labels).copy()
        for i in np.flatnonzero(labels == PEDESTRIAN):
            pos, valid = replay.positions_at(np.array([i]), np.asarray(self.spans[i], np.float64))
            if not valid.all() or not all(_is_free(free_space, p, meters_per_pixel) for p in pos[0]):
                labels[i] = "blocked"
        self.labels = labels

    def positions_at(self, idx: np.ndarray, times: np.ndarray):
        return self._replay.positions_at(idx, times)


def _is_free(free: np.ndarray, xy: np.ndarray, mpp: float) -> bool:
    col, row = int(xy[0] / mpp), int(xy[1] / mpp)
    return 0 <= row < free.shape[0] and 0 <= col < free.shape[1] and bool(free[row, col])
