"""Choosing a trained Di-Long's sampling temperature (and waypoint draw) on its validation windows.

Goals and waypoints are drawn from ``sigmoid(logits / T)``; Y-Net's T = 1.8 (long term) suits
its sharp heatmaps (a 4-pixel Gaussian at a quarter of SDD's resolution). The `cpu` preset's
cells are 2 m, so its targets are far wider and its maps already spread: a higher T spreads
the samples further from the mass. T is a test-time knob, so it is chosen here, after training,
by the student's best-of-K FDE on the **validation** windows (the ones training selected its
checkpoint on, carved from the training split by video), never on the test split. The chosen T
is written into a copy of the checkpoint (its ``model_config``), with a ``calibration`` record of
every T tried; the weights are unchanged.

Then, at that T, the waypoint: Y-Net's conditional draw from the waypoint map, or that map's
expectation (``waypoint_expectation``), whichever gives the lower validation **ADE**. T is judged
by the endpoint error because it acts on where the goals go; the waypoint, at the middle of the
horizon, shapes the path to them, which the endpoint error does not see. A decoder that follows
its goal and waypoint (``goal_coords``) passes a drawn waypoint's scatter straight into its path.

    dilong predict calibrate --checkpoint runs/x/best.pt --out runs/x/calibrated.pt
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from predictors.data.root import DataRoot, DataRootLike
from predictors.dilong.dataset import WindowDataset
from predictors.dilong.training import (
    build_model,
    load_checkpoint,
    load_split,
    save_checkpoint,
    scene_maps,
    stored_train_config,
    validate,
)

#: The validation scores (metres) recorded for each waypoint draw.
METRICS_M = ("val_ade_m", "val_fde_m")
#: The temperatures tried by default: around 1 (the map as trained) and up to Y-Net's 1.8.
TEMPERATURES = (0.5, 0.7, 1.0, 1.3, 1.8)


def calibrate_temperature(
    checkpoint: str | Path,
    out: str | Path,
    temperatures: tuple[float, ...] = TEMPERATURES,
    seeds: int = 3,
    samples: int = 20,
    data_root: DataRootLike = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Score each temperature on the checkpoint's validation windows, write the best into ``out``.

    Returns the ``calibration`` record stored with it: the temperatures, the validation FDE
    (metres, mean over ``seeds`` sampling seeds) of each, the chosen one and the one before; and
    the waypoint draw chosen at that temperature by validation ADE (``by_waypoint``: both scores).
    """
    if not temperatures or any(not (t > 0) for t in temperatures):
        raise ValueError(f"temperatures must be positive numbers, got {list(temperatures)}")
    if seeds < 1 or samples < 1:
        raise ValueError(f"seeds and samples must be at least 1, got {seeds} and {samples}")
    checkpoint, out = Path(checkpoint), Path(out)
    if out.resolve() == checkpoint.resolve():
        raise ValueError(f"--out {out} is the checkpoint itself: write the calibrated copy elsewhere")
    payload = load_checkpoint(checkpoint)
    net, spec, stored = build_model(payload, checkpoint)
    config = stored_train_config(stored)
    root = DataRoot.resolve(data_root)
    val = load_split(config, "val", root)
    if len(val) == 0:
        raise ValueError(
            f"{checkpoint}: its validation split ({config.dataset} {config.setting}-term) is empty"
        )
    dataset = WindowDataset(val, scene_maps(config, root), spec)
    rows = np.arange(len(val))
    before = float(net.config.temperature)
    runs: dict[float, list[dict]] = {}  # every validation score of each T, with the waypoint as stored
    for t in tqdm(temperatures, desc="temperatures", disable=not progress):
        net.config.temperature = float(t)
        runs[float(t)] = [validate(net, dataset, rows, samples, seed) for seed in range(seeds)]
    mean = {t: float(np.mean([r["val_fde_m"] for r in v])) for t, v in runs.items()}
    best = min(mean, key=mean.__getitem__)
    net.config.temperature = best
    waypoint_before = bool(net.config.waypoint_expectation)
    by_waypoint: dict[str, dict[str, float]] = {}
    if net.config.use_goal and net.config.use_waypoint:
        for name, expectation in (("draw", False), ("expectation", True)):
            net.config.waypoint_expectation = expectation
            # the stored waypoint draw at the best T was scored above (same seeds): not run again
            scored = (
                runs[best]
                if expectation == waypoint_before
                else [validate(net, dataset, rows, samples, seed) for seed in range(seeds)]
            )
            by_waypoint[name] = {k: float(np.mean([r[k] for r in scored])) for k in METRICS_M}
    waypoint = (
        min(by_waypoint, key=lambda n: by_waypoint[n]["val_ade_m"]) == "expectation"
        if by_waypoint
        else waypoint_before
    )
    record = {
        "split": "val",
        "windows": len(val),
        "scenes": sorted(val.counts_by_scene()),
        "samples": samples,
        "seeds": seeds,
        "source": str(checkpoint),
        "temperature_before": before,
        "temperature": best,
        "val_fde_m": {str(t): v for t, v in mean.items()},
        "waypoint_expectation_before": waypoint_before,
        "waypoint_expectation": waypoint,
        "by_waypoint": by_waypoint,  # at the chosen T: validation ADE and FDE (m) of each waypoint draw
    }
    calibrated = {k: v for k, v in payload.items() if k != "checksums"}
    calibrated["model_config"] = {
        **payload["model_config"],
        "temperature": best,
        "waypoint_expectation": waypoint,
    }
    calibrated["calibration"] = record
    save_checkpoint(out, calibrated)
    return record
