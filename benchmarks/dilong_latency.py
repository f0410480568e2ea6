"""Di-Long on this CPU: forecast latency in the env setting, training throughput, peak memory.

Latency: one ``predict`` call of the served student for 1, 20 and 100 pedestrians of an SDD scene
(S = 20 samples, 30 s horizon, the scene's semantic map as context), median over repeats; target
<= 50 ms for 20 pedestrians with the ``cpu`` preset. The same call for cv-sampled is measured
beside it as the baseline. Training: windows/s of the ``cpu`` preset's loss + backward + Adam
step on real SDD long-term windows. Peak memory: max RSS of this process.

    python -m benchmarks.dilong_latency [--checkpoint P] [--data-root R] [--threads N] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from predictors.atomic import atomic_write_json

TARGET_MS = 50.0


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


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


def train_throughput(
    net: torch.nn.Module, dataset, batch_size: int, n_batches: int, lr: float = 1e-4, warmup: int = 1,
    seed: int = 0,
) -> dict:  # fmt: skip
    """Windows/s of ``net.loss`` + backward + Adam step on shuffled batches of ``dataset``.

    ``warmup`` untimed batches first; ``data_ms_per_batch`` is the batch building share.
    """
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="Di-Long checkpoint (default: the shipped one)")
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2 = this machine)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from predictors.data import catalog
    from predictors.dilong.serving import DEFAULT_CHECKPOINT, DiLongPredictor
    from predictors.registry import make_predictor

    data_root = args.data_root or os.environ.get("DILONG_DATA_ROOT")
    checkpoint = args.checkpoint or DEFAULT_CHECKPOINT
    dilong = DiLongPredictor(checkpoint)
    cvs = make_predictor("cv-sampled")
    windows, rows, context, scene = latency_windows(data_root)
    out: dict = {"checkpoint": str(checkpoint), "threads": args.threads, "scene": scene, "latency": []}
    print(f"Di-Long latency ({checkpoint}, {args.threads} threads), S=20, 30 s horizon, scene {scene}")
    for n in (1, 20, 100):
        req = latency_request(windows, rows, context, n)
        gen = np.random.default_rng(0)
        ms = _median_ms(lambda r=req, g=gen: dilong.predict(r, 20, g), args.repeats)
        base = _median_ms(lambda r=req, g=gen: cvs.predict(r, 20, g), args.repeats)
        out["latency"].append({"agents": n, "dilong_ms": ms, "cv_sampled_ms": base, "ratio": ms / base})
        verdict = f" (target <= {TARGET_MS:g} ms: {'ok' if ms <= TARGET_MS else 'MISSED'})" if n == 20 else ""
        ratio = f"{ms / base:5.0f}x"
        print(f"  {n:3d} pedestrians: dilong {ms:7.1f} ms, cv-sampled {base:6.2f} ms ({ratio}){verdict}")

    from predictors.dilong.crops import SceneMaps
    from predictors.dilong.dataset import WindowDataset

    train_w = catalog.load_windows("sdd-processed", "long", "train", data_root)
    ds = WindowDataset(train_w, SceneMaps.for_windows(train_w, data_root), dilong.spec, augment=True, seed=0)
    r = train_throughput(dilong.net, ds, batch_size=16, n_batches=8)
    out["train_windows_per_s"] = r["windows_per_s"]
    out["epoch_seconds_estimate"] = len(train_w) / out["train_windows_per_s"]
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"training: {out['train_windows_per_s']:.1f} windows/s (batch {r['batch_size']}), "
          f"~{out['epoch_seconds_estimate']:.0f} s per epoch of {len(train_w)} windows")  # fmt: skip
    print(f"peak memory (max RSS): {out['max_rss_mb']:.0f} MB")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
