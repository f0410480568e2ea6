"""Scene context for predictors that use the map: semantic labels of a scene id, cached per process."""

from __future__ import annotations

import functools
from pathlib import Path

from predictors.data import catalog, sdd
from predictors.data.root import DataRootLike, resolve_data_root
from predictors.protocol import SceneContext


@functools.lru_cache(maxsize=32)
def _labels(scene_id: str, root: str | None):
    dataset, _, name = scene_id.partition(":")
    if dataset == "sdd":
        path = sdd.semantic_mask_path(Path(root), name)
        return None if path is None else sdd.read_semantic_mask(path)
    found = catalog.scene_semantic_map(scene_id, root)
    return None if found is None else found[0]


def scene_context(scene_id: str, data_root: DataRootLike, meters_per_pixel: float) -> SceneContext:
    """The semantic labels of ``scene_id`` (None where the scene has no map), placed at ``meters_per_pixel``.

    ``meters_per_pixel`` must be the scale the caller's coordinates use (for the processed SDD
    splits: their H_SDD ratio), so that metres / scale is a pixel of the map.
    """
    dataset = scene_id.partition(":")[0]
    root = None if dataset == "synthetic" else str(resolve_data_root(data_root))
    return SceneContext(scene_id, None, float(meters_per_pixel), semantic_labels=_labels(scene_id, root))
