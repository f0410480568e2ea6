"""What the env builds once per scene and reuses across episodes, keyed by the config it reads.

`SceneAssetSpec.from_config` takes from the env config exactly the values that
`build_scene_assets` reads, and nothing else: the builder sees only the spec, so the cache key
(`SceneAssetCache` rebuilds when the spec changes) cannot drift from what the code uses.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from dilong_env.forecasting import ForecastProvider, predictor_identity
from dilong_env.guidance import FreeSpaceGraph
from dilong_env.range_scan import RangeScanner
from dilong_env.replay import ReplayTracks
from dilong_env.world import WorldConfig, extract_obstacles
from predictors.data import catalog
from predictors.data.cache import ArrayCache
from predictors.data.root import DataRoot
from predictors.data.scene import AGENT_CLASSES, BLOCKING_CLASSES, PEDESTRIAN, WALKABLE_CLASSES, Scene
from predictors.protocol import Predictor, SceneContext

CLASS_INDEX = {name: i for i, name in enumerate(AGENT_CLASSES)}


@dataclass(frozen=True)
class SceneAssetSpec:
    """The config values scene assets depend on (compared, never hashed: kwargs may hold lists)."""

    data_root: DataRoot  # resolved from config['data_root'] (compared by its folder)
    robot_radius: float  # m
    cell_size: float  # m, guidance grid
    inflation: float  # m
    inflation_cost: float
    n_rays: int
    ray_range: float  # m
    predictor: str  # name, "none" for no forecasts
    predictor_kwargs: dict[str, Any] = field(default_factory=dict)
    #: forecast cache on disk: replay mode with forecast.cache (reactive forecasts are online)
    cache_forecasts: bool = False
    cache_dir: str | None = None
    samples: int = 20
    interval: float = 1.0  # s
    seed: int = 0

    @classmethod
    def from_config(cls, config: dict[str, Any], data_root: DataRoot | None = None) -> SceneAssetSpec:
        """The spec of a (validated) env config; ``data_root`` is its data root, when already resolved."""
        g, f, obs = config["guidance"], config["forecast"], config["observation"]
        return cls(
            data_root=data_root if data_root is not None else DataRoot.resolve(config["data_root"]),
            robot_radius=config["robot"]["radius"],
            cell_size=g["cell_size"],
            inflation=g["inflation"],
            inflation_cost=g["inflation_cost"],
            n_rays=obs["n_rays"],
            ray_range=obs["ray_range"],
            predictor=config["predictor"],
            predictor_kwargs=copy.deepcopy(config["predictor_kwargs"]),
            cache_forecasts=config["mode"] == "replay" and f["cache"],
            cache_dir=f["cache_dir"],
            samples=f["samples"],
            interval=f["interval"],
            seed=f["seed"],
        )


@dataclass
class SceneAssets:
    """Everything built once per scene and reused across episodes."""

    scene: Scene
    replay: ReplayTracks
    obstacles: list[np.ndarray]
    free_space: np.ndarray  # (H, W) bool: walkable pixels with room for the robot
    world_config: WorldConfig
    class_index: np.ndarray  # (A,) int
    radii: np.ndarray  # (A,) m
    is_pedestrian: np.ndarray  # (A,) bool
    paths: FreeSpaceGraph  # shortest free paths (guidance, episode feasibility)
    scanner: RangeScanner
    obstacle_segments: np.ndarray  # (M, 2, 2) m, obstacle and bound edges (reactive pedestrians' walls)
    forecasts: ForecastProvider | None = None


def build_scene_assets(scene_id: str, spec: SceneAssetSpec, predictor: Predictor | None) -> SceneAssets:
    """Load a scene and build its world parts, free-space graph, range scanner and forecasts.

    ``predictor`` is the env's, built from ``spec.predictor`` and its kwargs (None for "none").
    """
    scene = catalog.load_scene(scene_id, spec.data_root)
    replay = ReplayTracks(scene)
    world_cfg = WorldConfig(robot_radius=spec.robot_radius)
    if scene.has_semantic_map:
        labels = scene.semantic_labels
        obstacles = extract_obstacles(labels, scene.meters_per_pixel, classes=BLOCKING_CLASSES)
    else:
        obstacles = []
        labels = np.ones(scene.image_size, np.uint8)
    free = free_space(labels, scene.meters_per_pixel, spec.robot_radius + 0.1)
    # the robot's body plus the obstacle segments' thickness: where its centre can pass
    passable = clear_of_obstacles(labels, scene.meters_per_pixel, spec.robot_radius + 0.05)
    try:
        paths = FreeSpaceGraph(
            passable, scene.meters_per_pixel, spec.cell_size, spec.inflation, spec.inflation_cost
        )
    except ValueError as exc:
        raise ValueError(
            f"scene {scene_id!r}: {exc} (guidance.cell_size {spec.cell_size} m, robot radius "
            f"{spec.robot_radius} m); lower them or check the scene's semantic map"
        ) from None
    labels_arr = np.asarray(replay.labels)
    assets = SceneAssets(
        scene=scene,
        replay=replay,
        obstacles=obstacles,
        free_space=free,
        world_config=world_cfg,
        class_index=np.array([CLASS_INDEX.get(str(lb), 0) for lb in labels_arr], np.int64),
        radii=np.array([world_cfg.agent_radii.get(str(lb), 0.3) for lb in labels_arr], np.float64),
        is_pedestrian=labels_arr == PEDESTRIAN,
        paths=paths,
        scanner=RangeScanner(
            obstacles, scene.extent_m, spec.n_rays, spec.ray_range, robot_radius=spec.robot_radius
        ),
        obstacle_segments=obstacle_segments(obstacles, scene.extent_m),
    )
    if predictor is not None:
        assets.forecasts = _forecast_provider(scene_id, scene, replay, spec, predictor)
    return assets


def _forecast_provider(
    scene_id: str, scene: Scene, replay: ReplayTracks, spec: SceneAssetSpec, predictor: Predictor
) -> ForecastProvider:
    identity = {
        "scene": scene_id,
        "files": [str(p) for p in catalog.scene_input_files(scene_id, spec.data_root)],
        "predictor_id": predictor_identity(spec.predictor, spec.predictor_kwargs, predictor.cache_identity),
    }
    context = None
    if predictor.needs_context:
        context = SceneContext(
            scene_id,
            None,
            scene.meters_per_pixel,
            semantic_labels=scene.semantic_labels if scene.has_semantic_map else None,
        )
    return ForecastProvider(
        predictor,
        replay,
        samples=spec.samples,
        interval=spec.interval,
        seed=spec.seed,
        cache=ArrayCache(spec.cache_dir) if spec.cache_forecasts else None,
        cache_identity=identity,
        context=context,
    )


class SceneAssetCache:
    """Scene assets by scene id, all dropped when the spec they were built with changes."""

    def __init__(self) -> None:
        self.spec: SceneAssetSpec | None = None
        self._assets: dict[str, SceneAssets] = {}

    def configure(self, spec: SceneAssetSpec) -> bool:
        """Use ``spec`` from now on; True when it differs from the previous one (assets dropped)."""
        changed = spec != self.spec
        if changed:
            self._assets = {}
        self.spec = spec
        return changed

    def get(self, scene_id: str, predictor: Predictor | None) -> SceneAssets:
        if scene_id not in self._assets:
            if self.spec is None:
                raise RuntimeError("SceneAssetCache.configure(spec) must be called before get()")
            self._assets[scene_id] = build_scene_assets(scene_id, self.spec, predictor)
        return self._assets[scene_id]


def free_space(labels: np.ndarray, meters_per_pixel: float, clearance_m: float) -> np.ndarray:
    """Walkable pixels at least ``clearance_m`` from blocking classes and from the image border."""
    return np.isin(labels, WALKABLE_CLASSES) & clear_of_obstacles(labels, meters_per_pixel, clearance_m)


def clear_of_obstacles(labels: np.ndarray, meters_per_pixel: float, clearance_m: float) -> np.ndarray:
    """Pixels at least ``clearance_m`` from blocking classes and from the image border."""
    unblocked = (~np.isin(labels, BLOCKING_CLASSES)).astype(np.uint8)
    unblocked[[0, -1], :] = 0
    unblocked[:, [0, -1]] = 0
    dist = cv2.distanceTransform(unblocked, cv2.DIST_L2, 3) * meters_per_pixel
    return dist >= clearance_m


def obstacle_segments(obstacles: list[np.ndarray], extent: tuple[float, float]) -> np.ndarray:
    """(M, 2, 2) boundary segments of obstacles and scene bounds, for the social-force walls."""
    segs = []
    for poly in obstacles:
        p = np.asarray(poly)
        segs.append(np.stack([p, np.roll(p, -1, axis=0)], axis=1))
    w, h = extent
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    segs.append(np.stack([corners, np.roll(corners, -1, axis=0)], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))
