"""Timing Di-Long training: windows/s of ``net.loss`` + backward + Adam step on shuffled batches.

The thread counts and the preset are the benchmark's (`benchmarks.throughput`); this module only
measures.
"""

from __future__ import annotations

import time

import numpy as np


def training_data(source: str, data_root: str | None):
    """``(windows, maps, description)``: the embedded plaza's (``"synthetic"``) or SDD's train windows."""
    from predictors.data import catalog
    from predictors.dilong.crops import SceneMaps

    if source == "synthetic":
        from predictors.data.windows import WindowConfig

        windows = catalog.load_scene_windows("synthetic:plaza", WindowConfig.preset("long"))
        maps = SceneMaps.from_scenes([catalog.load_scene("synthetic:plaza")])
        return windows, maps, "the embedded plaza's long-term windows"
    windows = catalog.load_windows(source, "long", "train", data_root)
    return windows, SceneMaps.for_windows(windows, data_root), "processed SDD long-term train windows"


def train_throughput(
    net, dataset, batch_size: int, n_batches: int, lr: float = 1e-4, warmup: int = 1, seed: int = 0
) -> dict:
    """Windows/s of ``net.loss`` + backward + Adam step on shuffled batches of ``dataset``.

    ``warmup`` untimed batches first; ``data_ms_per_batch`` is the batch building share.
    """
    import torch

    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    total = warmup + n_batches
    order = np.resize(np.random.default_rng(seed).permutation(len(dataset)), total * batch_size)
    data_s = step_s = 0.0
    for k in range(total):
        t0 = time.perf_counter()
        batch = dataset.batch(order[k * batch_size : (k + 1) * batch_size])
        t1 = time.perf_counter()
        loss, _ = net.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if k >= warmup:
            data_s += t1 - t0
            step_s += time.perf_counter() - t1
    seconds = data_s + step_s
    return {
        "batch_size": batch_size,
        "batches": n_batches,
        "windows_per_s": batch_size * n_batches / seconds,
        "ms_per_batch": seconds / n_batches * 1e3,
        "data_ms_per_batch": data_s / n_batches * 1e3,
    }
