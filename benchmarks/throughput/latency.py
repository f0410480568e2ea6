"""Timing ``predict``: the median milliseconds of one call for ``n`` agents of one scene.

Requests are long-term windows of the scene with the most of them, with its semantic map as
context and the recorded future (for the oracle). Which predictors and agent counts run, and their
targets, are the benchmark's (`benchmarks.throughput`); this module only measures.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np


def latency_windows(data_root: str | None, dataset: str = "sdd-processed"):
    """Long-term test windows of one scene and its map: ``(windows, rows, context, scene_id)``.

    The scene is the one with the most windows (``dataset="sdd-processed"``: an SDD test video;
    ``"synthetic"``: the embedded plaza's windows, built from ``synthetic:plaza``, no data root).
    """
    from predictors.context import scene_context
    from predictors.data import catalog
    from predictors.data.windows import WindowConfig

    if dataset == "synthetic":
        windows = catalog.load_scene_windows("synthetic:plaza", WindowConfig.preset("long"))
    else:
        windows = catalog.load_windows(dataset, "long", "test", data_root)
    which = int(np.bincount(windows.scene_index, minlength=len(windows.scene_ids)).argmax())
    scene = windows.scene_ids[which]
    rows = np.flatnonzero(windows.scene_index == which)
    context = scene_context(scene, data_root, float(windows.meters_per_pixel[rows[0]]))
    return windows, rows, context, scene


def latency_request(windows, rows: np.ndarray, context, n: int):
    """``n`` agents of those windows (repeated when there are fewer), with their future (oracle)."""
    from predictors.protocol import PredictionRequest

    pick = np.resize(rows, n)
    return PredictionRequest(windows.obs[pick], context=context, future=windows.fut[pick])


def time_predict(predictor, request, repeats: int, warmup: int, num_samples: int) -> dict[str, Any]:
    """Median/min milliseconds of ``predictor.predict(request, num_samples, ...)`` over ``repeats``."""
    generator = np.random.default_rng(0)
    for _ in range(warmup):
        predictor.predict(request, num_samples, generator)
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        predictor.predict(request, num_samples, generator)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"repeats": len(times), "median_ms": statistics.median(times), "min_ms": min(times)}
