"""Predictor latency: median milliseconds per ``predict`` call for 1, 20 and 200 agents.

Run ``python -m benchmarks.predictor_latency [--quick] [--json PATH]``. Long-term protocol
(1 fps, 5 observed, 30 forecast steps), S = 20 samples, request validation included. The env
forecasts every pedestrian every step, so cv-sampled at 200 agents has a budget of 5 ms.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.protocol import LONG_TERM, PredictionRequest
from predictors.registry import make_predictor

PREDICTORS = ("cv", "cv-sampled", "linear", "oracle")
AGENT_COUNTS = (1, 20, 200)
NUM_SAMPLES = 20
TARGET_MS = 5.0  # cv-sampled, 200 agents


def _request(num_agents: int, seed: int = 0) -> PredictionRequest:
    """Random walkers at about 1.3 m/s, with their recorded future (for the oracle)."""
    rng = np.random.default_rng(seed)
    steps = LONG_TERM.obs_len + LONG_TERM.pred_len
    vel = rng.normal(size=(num_agents, 1, 2)) * 1.3 / LONG_TERM.fps
    path = rng.uniform(0, 50, size=(num_agents, 1, 2)) + np.cumsum(
        vel + rng.normal(scale=0.1, size=(num_agents, steps, 2)), axis=1
    )
    return PredictionRequest(path[:, : LONG_TERM.obs_len], future=path[:, LONG_TERM.obs_len :])


def time_predict(
    predictor, request: PredictionRequest, repeats: int, warmup: int = 3, num_samples: int = NUM_SAMPLES
) -> dict[str, Any]:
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


def measure(name: str, num_agents: int, repeats: int, warmup: int = 3) -> dict[str, Any]:
    """Median/min milliseconds of ``predict`` for one predictor and batch size."""
    predictor = make_predictor(name, setting=LONG_TERM)
    timing = time_predict(predictor, _request(num_agents), repeats, warmup)
    return {"predictor": name, "agents": num_agents, "num_samples": NUM_SAMPLES, **timing}


def run(quick: bool = False) -> dict[str, Any]:
    """Measure every predictor at every batch size."""
    repeats = 20 if quick else 200
    rows = [measure(name, n, repeats) for name in PREDICTORS for n in AGENT_COUNTS]
    target = next(r for r in rows if r["predictor"] == "cv-sampled" and r["agents"] == 200)
    return {
        "benchmark": "predictor_latency",
        "setting": {
            "name": LONG_TERM.name,
            "fps": LONG_TERM.fps,
            "obs_len": LONG_TERM.obs_len,
            "pred_len": LONG_TERM.pred_len,
        },
        "quick": quick,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "processor": platform.processor(),
            "platform": platform.platform(),
        },
        "rows": rows,
        "target": {
            "predictor": "cv-sampled",
            "agents": 200,
            "target_ms": TARGET_MS,
            "median_ms": target["median_ms"],
            "met": target["median_ms"] <= TARGET_MS,
        },
    }


def format_table(result: dict[str, Any]) -> str:
    """Median ms per predictor (rows) and batch size (columns), plus the target line."""
    header = f"{'predictor':<12}" + "".join(f"{f'{n} agents':>14}" for n in AGENT_COUNTS)
    lines = [
        f"predictor latency, long-term, S={NUM_SAMPLES}, median ms over {result['rows'][0]['repeats']} calls",
        header,
        "-" * len(header),
    ]
    for name in PREDICTORS:
        cells = {r["agents"]: r["median_ms"] for r in result["rows"] if r["predictor"] == name}
        lines.append(f"{name:<12}" + "".join(f"{cells[n]:>14.3f}" for n in AGENT_COUNTS))
    t = result["target"]
    verdict = "ok" if t["met"] else "MISSED"
    lines.append(f"cv-sampled 200 agents: {t['median_ms']:.3f} ms (target <= {TARGET_MS:g} ms: {verdict})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; prints whether the cv-sampled target is met (timings never fail a run)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20 repeats instead of 200")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON (atomically)")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    print(format_table(result))
    if args.json:
        atomic_write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
