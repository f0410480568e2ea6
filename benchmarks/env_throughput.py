"""Env steps per second, single process and over SubprocVecEnv, with the time split per phase.

Scene: an SDD video with >= 20 pedestrians present (default sdd:nexus/video3; without a data root
the embedded plaza). Predictors: none, cv online (computed at each 1 s forecast update), oracle
online, and cv from the forecast cache. Random actions; resets are timed apart from steps.
Targets (issue: env): >= 2,000 steps/s with cv online, >= 3,000 with cached forecasts.

    python -m benchmarks.env_throughput [--data-root R] [--steps 3000] [--json PATH] [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from predictors.atomic import atomic_write_json

TARGETS = {"cv online": 2000.0, "cv cached": 3000.0}
CASES = (("none", "none", False), ("cv online", "cv", False), ("oracle online", "oracle", False),
         ("cv cached", "cv", True))  # fmt: skip


def env_config(scene: str, data_root: str | None, predictor: str, cached: bool, cache_dir: str) -> dict:
    return {
        "scene": scene,
        "data_root": data_root,
        "predictor": predictor,
        "forecast": {"cache": cached, "cache_dir": cache_dir},
        "episode": {"terminate_on_collision": False, "min_track_duration": 5.0},
    }


def single_process(config: dict, steps: int, seed: int = 0, warmup: int = 200) -> dict:
    """Steps/s (resets excluded), mean agents present, and microseconds per step phase.

    The first reset (which fills the forecast cache of a cached config) is timed apart, then
    ``min(warmup, steps)`` untimed steps, then ``steps`` timed ones.
    """
    from dilong_env.env import DiLongCrowdEnv

    env = DiLongCrowdEnv(config=config)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    first_reset = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
    for a in actions[: min(warmup, steps)]:  # warm-up
        *_, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    env.timings = {}
    step_time = reset_time = 0.0
    agents = 0
    resets = 0
    for a in actions:
        t = time.perf_counter()
        _, _, term, trunc, info = env.step(a)
        step_time += time.perf_counter() - t
        agents += info["n_agents"]
        if term or trunc:
            t = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - t
            resets += 1
    split = {k: v / steps * 1e6 for k, v in env.timings.items()}
    return {
        "steps_per_s": steps / step_time,
        "us_per_step": step_time / steps * 1e6,
        "mean_agents_present": agents / steps,
        "first_reset_s": first_reset,
        "mean_reset_ms": reset_time / max(resets, 1) * 1e3,
        "split_us_per_step": split,
    }


def _make(config: dict):
    import gymnasium as gym

    import dilong_env  # noqa: F401  (registers the id in the subprocess)

    return gym.make("dilong_env:DiLongCrowd-v0", config=config)


def _peak_rss_mb(pid: int) -> float | None:
    """Peak resident set size of a live process (Linux ``VmHWM``), MB; None where unknown."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def vec_env_stats(
    config: dict, n_envs: int, steps: int, start_method: str = "forkserver", warmup: int = 50
) -> dict:
    """A SubprocVecEnv with ``n_envs`` workers (random actions, auto-reset): total steps/s etc.

    ``steps`` env steps in all (``steps // n_envs`` vector steps, at least one) after ``warmup``
    untimed vector steps. ``worker_peak_rss_mb``: the largest worker's peak RSS (None off Linux).
    """
    from functools import partial

    from stable_baselines3.common.vec_env import SubprocVecEnv

    t0 = time.perf_counter()
    venv = SubprocVecEnv([partial(_make, config) for _ in range(n_envs)], start_method=start_method)
    try:
        venv.seed(0)
        venv.reset()
        start_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        for _ in range(warmup):
            venv.step(rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32))
        vector_steps = max(steps // n_envs, 1)
        t = time.perf_counter()
        for _ in range(vector_steps):
            venv.step(rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32))
        seconds = time.perf_counter() - t
        rss = [_peak_rss_mb(p.pid) for p in getattr(venv, "processes", [])]
        rss = [r for r in rss if r is not None]
    finally:
        venv.close()
    return {
        "envs": n_envs,
        "steps": vector_steps * n_envs,
        "steps_per_s": vector_steps * n_envs / seconds,
        "start_s": start_s,
        "worker_peak_rss_mb": max(rss) if rss else None,
    }


def vec_env(config: dict, n_envs: int, steps: int, start_method: str = "forkserver") -> float:
    """Total env steps/s of a SubprocVecEnv with ``n_envs`` workers (see `vec_env_stats`)."""
    return vec_env_stats(config, n_envs, steps, start_method)["steps_per_s"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--scene", default="sdd:nexus/video3", help="scene with many pedestrians")
    parser.add_argument("--steps", type=int, default=3000, help="timed steps per case")
    parser.add_argument("--quick", action="store_true", help="few steps (a smoke run, not a measurement)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    data_root = args.data_root or os.environ.get("DILONG_DATA_ROOT")
    scene = args.scene if data_root else "synthetic:plaza"
    steps = 200 if args.quick else args.steps
    out: dict = {"scene": scene, "steps": steps, "cases": {}, "vec_env": {}}
    with tempfile.TemporaryDirectory(prefix="dilong-bench-forecasts-") as cache_dir:
        for name, predictor, cached in CASES:
            r = single_process(env_config(scene, data_root, predictor, cached, cache_dir), steps)
            out["cases"][name] = r
            target = TARGETS.get(name)
            verdict = (
                ""
                if target is None
                else f"  (target >= {target:.0f}: {'ok' if r['steps_per_s'] >= target else 'MISSED'})"
            )
            print(f"{name:14s} {r['steps_per_s']:7.0f} steps/s  {r['us_per_step']:6.0f} us/step  "
                  f"{r['mean_agents_present']:.1f} agents present{verdict}")  # fmt: skip
            split = ", ".join(f"{k} {v:.0f}" for k, v in r["split_us_per_step"].items())
            print(f"{'':14s} split (us/step): {split}")
        base = out["cases"]["none"]["steps_per_s"]
        for name in ("cv online", "oracle online", "cv cached"):
            print(f"{name} / none: {out['cases'][name]['steps_per_s'] / base:.2f}x")
        cfg = env_config(scene, data_root, "cv", True, cache_dir)
        single_process(cfg, 10)  # fill the forecast cache so workers only read it
        for n in (1, os.cpu_count() or 2):
            out["vec_env"][str(n)] = vec_env(cfg, n, steps)
        one = out["vec_env"]["1"]
        for n, sps in out["vec_env"].items():
            print(f"SubprocVecEnv x{n} (cv cached): {sps:7.0f} steps/s total, {sps / one:.2f}x of x1")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
