"""Per-scene counts for ``dilong data summary``: agents by class, pedestrian tracks, windows."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from predictors.data import catalog, sdd_processed
from predictors.data.root import DataRoot, DataRootLike
from predictors.data.scene import PEDESTRIAN, Scene
from predictors.data.windows import WindowConfig, count_windows, frame_step


def scene_summary(scene: Scene) -> dict:
    """Counts for one scene; ``pedestrian_tracks`` = distinct Pedestrian ids with a non-lost row."""
    return {
        "agents_by_class": scene.agents_by_class(),
        "pedestrian_tracks": len({t.agent_id for t in scene.tracks if t.label == PEDESTRIAN and len(t)}),
        "windows_long": _window_count(scene, WindowConfig.preset("long")),
        "windows_short": _window_count(scene, WindowConfig.preset("short")),
        "duration_s": round((scene.frame_range[1] - scene.frame_range[0] + 1) / scene.fps, 2),
        "fps": scene.fps,
        "meters_per_pixel": scene.meters_per_pixel,
    }


def _window_count(scene: Scene, config: WindowConfig) -> int:
    """`count_windows`; 0 where the scene's fps cannot be resampled to the setting's (ETH/UCY's 2.5 fps
    has no 1 fps long-term windows)."""
    try:
        frame_step(scene.fps, config.fps)
    except ValueError:
        return 0
    return count_windows(scene, config)


def processed_summary(root: Path, progress: bool = False) -> dict[str, dict]:
    """Window counts of the processed SDD splits per video (and which published split it is in)."""
    out: dict[str, dict] = {}
    jobs = [(s, sp) for s in ("long", "short") for sp in sdd_processed.available_splits(root, s)]
    for setting, split in tqdm(jobs, desc="sdd-processed", disable=not progress, unit="split"):
        windows = sdd_processed.read_split(root, setting, split)
        for scene_id, n in windows.counts_by_scene().items():
            entry = out.setdefault(
                scene_id.removeprefix("sdd:"),
                {"agents_by_class": {}, "pedestrian_tracks": None, "windows_long": 0, "windows_short": 0},
            )
            entry[f"windows_{setting}"] += n
            entry.setdefault("splits", {})[setting] = split
            if setting == "long":
                sel = windows.scene_index == windows.scene_ids.index(scene_id)
                entry["pedestrian_tracks"] = int(np.unique(windows.agent_id[sel]).size)
                entry["agents_by_class"] = {PEDESTRIAN: entry["pedestrian_tracks"]}
    return dict(sorted(out.items()))


def summarize(dataset: str, data_root: DataRootLike = None, progress: bool = False) -> dict[str, dict]:
    """Mapping from scene id (without dataset prefix, e.g. ``gates/video2``) to its counts."""
    data_root = DataRoot.resolve(data_root)
    if dataset == "sdd-processed":
        return processed_summary(data_root.require(), progress)
    ids = catalog.list_scenes(dataset, data_root)
    load: Callable[[str], Scene] = lambda sid: catalog.load_scene(sid, data_root)  # noqa: E731
    out = {}
    for scene_id in tqdm(ids, desc=f"{dataset} summary", disable=not progress, unit="scene"):
        out[scene_id.split(":", 1)[1]] = scene_summary(load(scene_id))
    return out
