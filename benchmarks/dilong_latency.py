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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="Di-Long checkpoint (default: the shipped one)")
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2 = this machine)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from predictors.context import scene_context
    from predictors.data import catalog
    from predictors.dilong.serving import DEFAULT_CHECKPOINT, DiLongPredictor
    from predictors.protocol import PredictionRequest
    from predictors.registry import make_predictor

    data_root = args.data_root or os.environ.get("DILONG_DATA_ROOT")
    checkpoint = args.checkpoint or DEFAULT_CHECKPOINT
    dilong = DiLongPredictor(checkpoint)
    cvs = make_predictor("cv-sampled")
    windows = catalog.load_windows("sdd-processed", "long", "test", data_root)
    scene = windows.scene_ids[0]
    rows = np.flatnonzero(windows.scene_index == 0)
    context = scene_context(scene, data_root, float(windows.meters_per_pixel[rows[0]]))
    out: dict = {"checkpoint": str(checkpoint), "threads": args.threads, "scene": scene, "latency": []}
    print(f"Di-Long latency ({checkpoint}, {args.threads} threads), S=20, 30 s horizon, scene {scene}")
    for n in (1, 20, 100):
        pick = np.resize(rows, n)
        req = PredictionRequest(windows.obs[pick], context=context)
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
    net = dilong.net
    net.train()
    ds = WindowDataset(train_w, SceneMaps.for_windows(train_w, data_root), dilong.spec, augment=True, seed=0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    batch_size, n_batches = 16, 8
    order = np.random.default_rng(0).permutation(len(train_w))
    t = time.perf_counter()
    for k in range(n_batches):
        batch = ds.batch(order[k * batch_size : (k + 1) * batch_size])
        loss, _ = net.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    seconds = time.perf_counter() - t
    out["train_windows_per_s"] = batch_size * n_batches / seconds
    out["epoch_seconds_estimate"] = len(train_w) / out["train_windows_per_s"]
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"training: {out['train_windows_per_s']:.1f} windows/s (batch {batch_size}), "
          f"~{out['epoch_seconds_estimate']:.0f} s per epoch of {len(train_w)} windows")  # fmt: skip
    print(f"peak memory (max RSS): {out['max_rss_mb']:.0f} MB")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
