"""The paper's Fig. 4 on the data present: best-of-20 ADE/FDE as the prediction horizon grows.

For each horizon t_f (default 10, 20, ..., 60 s) windows of 5 s observed + t_f s future at 1 fps
are cut from the scenes (default: the raw SDD annotations present; ``--dataset ind`` where the
data root has inD, the paper's dataset for this figure), split by video. The baselines (cv,
cv-sampled fitted on that horizon's training windows, linear) and a Di-Long trained with the
``cpu`` preset on that horizon's training windows are scored on its test windows. The processed
Y-Net files fix t_f = 30 s, so they cannot serve here. The crop grows with longer horizons
(2 m per cell x max(t_f, 30 s) / 30 s) so the 32-cell grid keeps covering the walk. Each
horizon is scored on its own test windows: longer ones keep only the longer tracks. Windows overlap
(``--stride``, default 5 s) because long windows of the raw videos are few.

    python -m benchmarks.horizon [--data-root R] [--out DIR] [--epochs 15] [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from benchmarks.machine import publish, save_figure
from benchmarks.sweeps import (
    SweepBudget,
    add_sweep_arguments,
    cap,
    score,
    sweep_payload,
    sweep_setup,
    train_point,
)
from predictors.tables import format_table

NAME = "horizon"
BASELINES = ("cv", "cv-sampled", "linear")
#: benchmark dataset -> (catalog dataset of the test windows, Di-Long training dataset)
DATASETS = {"sdd": ("sdd", "sdd-raw"), "ind": ("ind", "ind"), "synthetic": ("synthetic", "synthetic")}
OBS_LEN = 5
BASE_METERS_PER_CELL = 2.0  # the cpu preset's long-term crop, made for t_f = 30 s


def run(
    dataset: str,
    horizons: list[int],
    budget: SweepBudget,
    data_root: str | None,
    runs: Path,
    stride: int,
    with_dilong: bool = True,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """One record per (horizon, method) with ADE/FDE mean and std over seeds."""
    from predictors.baselines import ConstantVelocitySampled
    from predictors.data import catalog
    from predictors.data.windows import WindowConfig
    from predictors.protocol import ForecastSetting
    from predictors.registry import make_predictor

    windows_of, train_dataset = DATASETS[dataset]
    pixels = dataset == "sdd"
    records = []
    steps = len(horizons) * (len(BASELINES) + int(with_dilong))
    with tqdm(total=steps, desc="horizon sweep", disable=not progress, unit="run") as bar:
        for horizon in horizons:
            window = {"obs_len": OBS_LEN, "pred_len": horizon, "fps": 1.0, "stride": stride}
            config = WindowConfig(**window)
            train = catalog.load_windows(windows_of, "long", "train", data_root, config=config)
            test = cap(catalog.load_windows(windows_of, "long", "test", data_root, config=config),
                       budget.max_test_windows)  # fmt: skip
            where = {"horizon_s": horizon, "train_windows": len(train), "test_windows": len(test)}
            for name in BASELINES:
                bar.set_postfix(horizon=horizon, method=name)
                if name == "cv-sampled":
                    predictor = ConstantVelocitySampled.fit(train.obs, train.fut, fps=1.0)
                else:
                    predictor = make_predictor(
                        name, setting=ForecastSetting(f"{horizon} s", 1.0, OBS_LEN, horizon)
                    )
                records.append({"method": name, **where, **score(predictor, test, budget, data_root, pixels)})
                bar.update(1)
            if not with_dilong:
                continue
            bar.set_postfix(horizon=horizon, method="dilong (training)")
            crop = {"meters_per_cell": BASE_METERS_PER_CELL * max(horizon, 30) / 30}
            best = train_point(runs / f"horizon_{horizon}s", train_dataset, budget, data_root,
                               window=window, crop=crop)  # fmt: skip
            predictor = make_predictor("dilong", checkpoint=str(best))
            bar.set_postfix(horizon=horizon, method="dilong")
            records.append({"method": "dilong", **where, "checkpoint": str(best), "crop": crop,
                            **score(predictor, test, budget, data_root, pixels)})  # fmt: skip
            bar.update(1)
    return records


def markdown(payload: dict[str, Any]) -> str:
    """ADE / FDE per method (columns) and horizon (rows)."""
    records = payload["records"]
    if not records:
        return "_no horizon records_\n"
    unit = records[0]["unit"]
    methods = list(dict.fromkeys(r["method"] for r in records))
    horizons = sorted({r["horizon_s"] for r in records})
    by = {(r["horizon_s"], r["method"]): r for r in records}
    rows = []
    for h in horizons:
        first = next(r for r in records if r["horizon_s"] == h)
        cells = [f"{h} s", f"{first['train_windows']} / {first['test_windows']}"]
        for m in methods:
            r = by.get((h, m))
            cells.append("-" if r is None else f"{r['ade']:.2f} / {r['fde']:.2f}")
        rows.append(cells)
    head = (f"**ADE / FDE vs horizon** ({payload['data']}; best of {payload['samples']}, {unit}, mean over "
            f"{payload.get('seeds', 1)} sampling seeds)\n\n")  # fmt: skip
    return head + format_table(["horizon", "train / test windows", *methods], rows, markdown=True) + "\n"


def plot(records: list[dict[str, Any]], path: Path, samples: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    unit = records[0]["unit"]
    for method in dict.fromkeys(r["method"] for r in records):
        rows = sorted((r for r in records if r["method"] == method), key=lambda r: r["horizon_s"])
        xs = [r["horizon_s"] for r in rows]
        for ax, metric in zip(axes, ("ade", "fde"), strict=True):
            ax.errorbar(xs, [r[metric] for r in rows], yerr=[r[f"{metric}_std"] for r in rows],
                        marker="o", capsize=3, label=method)  # fmt: skip
    for ax, metric in zip(axes, ("ADE", "FDE"), strict=True):
        ax.set_xlabel("prediction horizon t_f (s)")
        ax.set_ylabel(f"{metric}, best of {samples} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend()
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sweep_arguments(parser, DATASETS, "horizon")
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 30, 40, 50, 60])
    parser.add_argument("--stride", type=int, default=5, help="seconds between window starts")
    parser.add_argument("--no-dilong", action="store_true", help="baselines only")
    args = parser.parse_args(argv)
    if any(h < 1 for h in args.horizons) or args.stride < 1:
        parser.error("--horizons and --stride must be positive whole seconds")
    dataset, horizons, budget, data_root, runs = sweep_setup(parser, args, NAME, args.horizons, [10, 20])
    records = run(dataset, horizons, budget, data_root, runs, args.stride, not args.no_dilong, not args.quiet)
    data = {
        "sdd": "raw SDD annotations present under the data root, split by video",
        "ind": "inD recordings, split by recording",
        "synthetic": "the embedded plaza",
    }[dataset]
    payload = sweep_payload(
        NAME,
        args,
        dataset,
        budget,
        data=f"{data}; {OBS_LEN} s observed at 1 fps, windows every {args.stride} s",
        differs_from_paper="the paper uses inD and its full 500-epoch training; here "
        f"{dataset} with the cpu preset for {budget.epochs} epochs per horizon, each horizon scored on "
        "its own windows (longer horizons keep only longer tracks), std over sampling seeds only",
        records=records,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    plot(records, args.out / f"{NAME}.png", budget.samples)
    publish(args.out, NAME, payload, markdown(payload))
    return 0


if __name__ == "__main__":
    sys.exit(main())
