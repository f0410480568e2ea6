"""Episodes: where and when the robot starts, where it must go, and versioned manifests of them.

Default protocol (as SocNavBench does with real data): the robot takes the place of one recorded
pedestrian, with that pedestrian's start time, start position and final position as its goal;
the pedestrian is removed from the replay. The alternative ``random`` protocol draws start and
goal in the walkable area. A manifest is a JSON file that `reset(options={"episode": ...})`
replays exactly.

Manifests carry a content checksum (``"sha256"``, `predictors.integrity.sign_json`) that
`read_manifest` verifies, so a damaged or edited generated manifest fails loudly on load.
Checksum policy: a manifest WITHOUT a checksum (one written by hand) is accepted, because every
episode is checked against its scene whenever it is used (`check_episode`, called by
``reset(options={"episode": ...})``; `validate_manifest` checks a whole manifest up front), so a
hand-written episode cannot run silently wrong; one WITH a checksum is always verified. A top-level
key other than a manifest's own (a damaged ``"sha256"`` key above all) is refused, so a damaged
checksum key never makes an edited manifest read as a hand-written one.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.data.scene import PEDESTRIAN
from predictors.integrity import JSON_KEY, ChecksumError, sign_json, verify_json

#: Datasets whose scenes an episode can name (the processed splits are windows, not scenes).
SCENE_DATASETS = ("sdd", "ind", "eth-ucy", "synthetic")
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
        values = {"start_time": self.start_time, "start": self.start, "goal": self.goal,
                  "time_limit": self.time_limit}  # fmt: skip
        for key, value in values.items():
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in np.atleast_1d(value)):
                raise ValueError(f"episode of {self.scene!r}: {key} must be finite, got {value}")
        if self.time_limit <= 0:
            raise ValueError(f"episode of {self.scene!r}: time_limit must be positive, got {self.time_limit}")
        if self.protocol not in ("replace", "random"):
            raise ValueError(f"episode protocol must be 'replace' or 'random', got {self.protocol!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["start"], d["goal"] = list(self.start), list(self.goal)
        return d

    @classmethod
    def from_dict(cls, data: Any, where: str = "episode") -> Episode:
        """An episode from its JSON object; a ValueError naming ``where`` for anything malformed."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: an episode must be a JSON object, got {_describe(data)}")
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(map(str, data)) - known)
        missing = sorted({"scene", "start_time", "start", "goal", "time_limit"} - set(data))
        if unknown or missing:
            raise ValueError(
                f"{where}: unknown keys {unknown}, missing keys {missing}; expected {sorted(known)}"
            )
        scene, protocol = data["scene"], data.get("protocol", "replace")
        if not isinstance(scene, str) or not scene:
            raise ValueError(f"{where}: 'scene' must be a non-empty scene id string, got {_describe(scene)}")
        dataset, sep, name = scene.partition(":")
        if not sep or not name or dataset not in SCENE_DATASETS:
            raise ValueError(
                f"{where}: scene {scene!r} is not a scene id '<dataset>:<name>' of "
                f"{', '.join(SCENE_DATASETS)} (e.g. 'sdd:gates/video2', 'synthetic:plaza')"
            )
        if not isinstance(protocol, str):
            raise ValueError(f"{where}: 'protocol' must be 'replace' or 'random', got {_describe(protocol)}")
        try:
            return cls(
                scene=scene,
                start_time=_number(data["start_time"], "start_time"),
                start=_point(data["start"], "start"),
                goal=_point(data["goal"], "goal"),
                time_limit=_number(data["time_limit"], "time_limit"),
                replaced_agent=_integer(data.get("replaced_agent"), "replaced_agent"),
                seed=_integer(data.get("seed"), "seed"),
                protocol=protocol,
            )
        except (TypeError, IndexError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{key!r} must be a number, got {_describe(value)}")
    return float(value)


def _point(value: Any, key: str) -> tuple[float, float]:
    if isinstance(value, str | bytes | Mapping) or not isinstance(value, Iterable):
        raise ValueError(f"{key!r} must be a list [x, y] of two numbers in metres, got {_describe(value)}")
    items = list(value)
    if len(items) != 2:
        raise ValueError(f"{key!r} must be a list [x, y] of two numbers in metres, got {_describe(value)}")
    return _number(items[0], key), _number(items[1], key)


def _integer(value: Any, key: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, float) and value.is_integer():
        return int(value)
    raise ValueError(f"{key!r} must be an integer or null, got {_describe(value)}")


def check_episode(episode: Episode, assets: Any, config: Mapping[str, Any], where: str = "episode") -> None:
    """Refuse an episode its scene cannot run: a ValueError naming ``where``, the key and the bounds.

    ``assets`` is the scene's `dilong_env.scene_assets.SceneAssets`, ``config`` the env config.
    The checks: ``start`` and ``goal`` inside the scene and in its free space (walkable, with room
    for the robot: where the env draws its own episodes); ``start_time`` within the recording
    ``[t_start, t_end)``; ``time_limit`` at most the config's ``episode.max_time`` (which also
    bounds what an episode allocates); ``replaced_agent``, when given, an agent of the scene.
    Without them a start far outside the scene runs for the whole limit and scores a timeout, and a
    start time past the recording gives an empty scene scored as a success.
    """
    scene_id = episode.scene
    head = f"{where} ({scene_id})"
    width, height = assets.scene.extent_m
    mpp = assets.scene.meters_per_pixel
    for key, (x, y) in (("start", episode.start), ("goal", episode.goal)):
        if not (0.0 <= x <= width and 0.0 <= y <= height):
            raise ValueError(
                f"{head}: {key} ({x:g}, {y:g}) m is outside the scene, which spans [0, {width:g}] x "
                f"[0, {height:g}] m"
            )
        if not _is_free(assets.free_space, np.array([x, y]), mpp):
            raise ValueError(
                f"{head}: {key} ({x:g}, {y:g}) m is not in the scene's free space (walkable, clear of "
                f"obstacles and the scene's edge by more than the robot's radius, "
                f"{config['robot']['radius']:g} m)"
            )
    t_start, t_end = float(assets.replay.t_start), float(assets.replay.t_end)
    if not (t_start - 1e-6 <= episode.start_time < t_end):
        raise ValueError(
            f"{head}: start_time {episode.start_time:g} s is outside the recording, which runs from "
            f"{t_start:g} to {t_end:g} s"
        )
    max_time = float(config["episode"]["max_time"])
    if episode.time_limit > max_time + 1e-9:
        raise ValueError(
            f"{head}: time_limit {episode.time_limit:g} s exceeds the config's episode.max_time "
            f"({max_time:g} s); raise episode.max_time to run it"
        )
    if episode.replaced_agent is not None:
        try:
            assets.replay.index_of(episode.replaced_agent)
        except KeyError:
            raise ValueError(
                f"{head}: replaced_agent {episode.replaced_agent} is not an agent of the scene "
                f"({len(assets.replay.agent_ids)} recorded agents)"
            ) from None


def validate_manifest(
    episodes: str | Path | Iterable[Episode], env: Any, where: str | Path | None = None
) -> list[Episode]:
    """Check every episode of a manifest (a path, or episodes read from one) against an env, up front.

    ``env`` is a `DiLongCrowdEnv` (or a wrapper of one); each episode's scene is loaded. A
    ValueError names the manifest (``where``, else its path, else "manifest") and the episode's
    index: call it after building the env and before running any episode, so a bad manifest fails
    before hours of evaluation, not midway. Returns the episodes.
    """
    if isinstance(episodes, str | Path):
        where, episodes = where or episodes, read_manifest(episodes)
    where = str(where or "manifest")
    episodes = list(episodes)
    base = getattr(env, "unwrapped", env)
    for i, episode in enumerate(episodes):
        if not isinstance(episode, Episode):
            raise ValueError(f"{where}: episode {i} is a {type(episode).__name__}, not an Episode")
        base.check_episode(episode, where=f"{where}: episode {i}")
    return episodes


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
    """Write a versioned, checksummed episode manifest atomically."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder: give the manifest's file path, e.g. {path / 'episodes.json'}")
    if not episodes:
        raise ValueError(f"no episodes to write to {path}: a manifest holds at least one")
    doc = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "meta": meta or {},
        "episodes": [e.to_dict() for e in episodes],
    }
    try:
        return atomic_write_json(path, sign_json(doc))
    except OSError as exc:
        raise ValueError(f"cannot write episode manifest {path}: {exc.strerror or exc}") from None


#: Every top-level key a manifest may hold (its checksum is optional: see the module docstring).
_MANIFEST_KEYS = ("format", "version", "meta", "episodes", JSON_KEY)


def _looks_like_checksum_key(key: str) -> bool:
    """Whether ``key`` reads as a damaged ``"sha256"`` (a changed, added or lost character or two)."""
    folded = key.strip().lower()
    return folded.startswith("sha") or difflib.SequenceMatcher(None, folded, JSON_KEY).ratio() >= 0.6


def read_manifest(path: str | Path) -> list[Episode]:
    """Episodes of a manifest; one-sentence errors naming the file (and the episode's index)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"episode manifest {path} is a folder, not a manifest file")
    if not path.exists():
        raise FileNotFoundError(f"episode manifest {path} does not exist")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"episode manifest {path} cannot be read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); a manifest is JSON in UTF-8"
        ) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise ValueError(f"{path}: not a DiLong-Crowd episode manifest (JSON nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: not a DiLong-Crowd episode manifest (expected format {MANIFEST_FORMAT!r})")
    if doc.get("version") != MANIFEST_VERSION:
        raise ValueError(
            f"{path}: manifest version {doc.get('version')!r}, this version reads {MANIFEST_VERSION}"
        )
    unknown = sorted((k for k in doc if k not in _MANIFEST_KEYS), key=repr)
    if unknown:
        key = unknown[0]
        text = repr(key) if len(repr(key)) <= 40 else repr(key)[:37] + "..."
        hint = (
            f"a damaged {JSON_KEY!r} checksum key? write it again with the command that made it, or delete "
            "the key if you edited it on purpose"
            if isinstance(key, str) and _looks_like_checksum_key(key)
            else f"a manifest holds only {', '.join(repr(k) for k in _MANIFEST_KEYS)}"
        )
        more = f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""
        raise ValueError(f"{path}: unknown top-level key {text}{more} ({hint})")
    try:
        doc = verify_json(doc, path, required=False)  # policy: see the module docstring
    except ChecksumError as exc:
        raise ChecksumError(f"{exc} (or, if you edited it on purpose, delete its {JSON_KEY!r} key)") from None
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


def shorten_episode(episode: Episode, replay, seconds: float, episode_cfg: dict) -> Episode:
    """A replace-protocol episode cut to the first ``seconds`` of its pedestrian's track.

    The goal becomes where the replaced pedestrian was ``seconds`` after the start (a point it
    reached, so the shorter task stays feasible) and the time limit the configured factor of
    that time. Episodes of the random protocol, and tracks no longer than ``seconds``, are
    returned as they are. Curricula of goal distance (`agents.curriculum`) are built on this.
    """
    if episode.protocol != "replace" or episode.replaced_agent is None or seconds <= 0:
        return episode
    i = replay.index_of(episode.replaced_agent)
    t_goal = episode.start_time + seconds
    if t_goal >= float(replay.spans[i, 1]):
        return episode
    pos, valid = replay.positions_at(np.array([i]), np.array([t_goal]))
    if not valid.all():
        return episode
    limit = min(episode.time_limit, episode_cfg["time_limit_factor"] * seconds)
    goal = (float(pos[0, 0, 0]), float(pos[0, 0, 1]))
    return dataclasses.replace(episode, goal=goal, time_limit=float(limit))
