"""Training and scoring Di-Long variants for the sweep benchmarks (horizon, teacher length).

A sweep point trains one ``cpu``-preset Di-Long with some overrides into ``runs/<name>`` (resumed
when an earlier, interrupted sweep left a ``last.pt`` there, so a rerun only finishes what is
missing) and scores its student, and the baselines, on the test windows with best-of-K ADE/FDE
over several sampling seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from predictors.data.windows import Windows
from predictors.metrics import evaluate_forecast
from predictors.protocol import Predictor


@dataclass
class SweepBudget:
    """How much each sweep point trains and how it is scored; ``quick`` gives the CI-sized one."""

    epochs: int = 15  # training epochs per Di-Long of the sweep
    max_train_windows: int | None = None  # cap (None: all)
    max_test_windows: int | None = None  # cap on scored test windows (None: all)
    val_max_windows: int = 256
    seeds: int = 3  # sampling runs per method; mean and std over them
    samples: int = 20  # K of best-of-K
    threads: int | None = None  # torch threads for training
    model: dict[str, Any] = field(default_factory=dict)  # DiLongConfig overrides for every point

    @classmethod
    def quick(cls) -> SweepBudget:
        tiny = {"unet_encoder": [4, 4, 8, 8, 8], "unet_decoder": [8, 8, 8, 4, 4], "unet_centre": 8,
                "d_model": 16, "ttst_draws": 300}  # fmt: skip
        return cls(epochs=1, max_train_windows=24, max_test_windows=48, val_max_windows=8, seeds=1,
                   samples=5, model=tiny)  # fmt: skip


def train_point(
    out: Path,
    dataset: str,
    budget: SweepBudget,
    data_root: str | None,
    window: dict[str, Any] | None = None,
    model: dict[str, Any] | None = None,
    crop: dict[str, Any] | None = None,
    seed: int = 0,
) -> Path:
    """Train (or finish training) one Di-Long of a sweep; returns its best checkpoint."""
    from predictors.dilong.training import TrainConfig, resolve_config, train

    explicit = {"epochs": budget.epochs}
    config = TrainConfig(
        preset="cpu",
        dataset=dataset,
        setting="long",
        out=str(out),
        seed=seed,
        data_root=data_root,
        threads=budget.threads,
        max_train_windows=budget.max_train_windows,
        val_max_windows=budget.val_max_windows,
        window=dict(window or {}),
        model={**budget.model, **(model or {})},
        crop=dict(crop or {}),
        **explicit,
    )
    config = resolve_config(config, explicit)
    train(config, resume=(out / "last.pt").is_file(), progress=False)
    return out / "best.pt"


def cap(windows: Windows, limit: int | None) -> Windows:
    """A fixed (seed 0) random subset of ``limit`` windows, in their order; all without a limit."""
    if limit is None or len(windows) <= limit:
        return windows
    rng = np.random.default_rng(0)
    return windows.select(np.sort(rng.choice(len(windows), size=limit, replace=False)))


def score(
    predictor: Predictor,
    windows: Windows,
    budget: SweepBudget,
    data_root: str | None,
    pixels: bool,
) -> dict[str, Any]:
    """Best-of-K ADE/FDE (mean and std over seeds) in metres and, with ``pixels``, SDD pixels."""
    from predictors.evaluation import forecast_windows

    per_seed: dict[str, list[float]] = {"ade": [], "fde": [], "ade_m": [], "fde_m": []}
    for seed in range(budget.seeds):
        samples = forecast_windows(predictor, windows, budget.samples, seed, data_root=data_root)
        metres = evaluate_forecast(samples, windows.fut)
        scaled = metres
        if pixels:
            scaled = evaluate_forecast(samples, windows.fut, unit_scale=1.0 / windows.meters_per_pixel)
        for key, source in (("ade", scaled), ("fde", scaled), ("ade_m", metres), ("fde_m", metres)):
            per_seed[key].append(float(source[key.removesuffix("_m")]))
    out: dict[str, Any] = {"unit": "px" if pixels else "m", "n_windows": len(windows)}
    for key, values in per_seed.items():
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values))
    return out
