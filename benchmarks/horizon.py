"""The paper's Fig. 4 on the data present: best-of-20 ADE/FDE as the prediction horizon grows.

For each horizon t_f (default 10, 20, ..., 60 s) windows of 5 s observed + t_f s future at 1 fps
are scored. On SDD, horizons up to 30 s use the processed Y-Net windows (5 + 30 s) with their
future cut to t_f, so every such horizon trains on Y-Net's 1,064 training windows and is scored
on its 330 test windows; longer horizons have no processed windows and are cut from the raw SDD
annotations present (split by video, overlapping every ``--stride`` s, default 5 s, because long
windows are few; fewer and fewer tracks last that long, so say how many windows each point
rests on: the table does). ``--dataset ind`` (where the data root has inD, the paper's dataset
for this figure) and the plaza cut every horizon from their scenes. The baselines (cv,
cv-sampled fitted on that horizon's training windows, linear) and a Di-Long trained with the
``cpu`` preset on that horizon's training windows are scored on its test windows. The crop grows
with longer horizons (`horizon_crop`: the preset's cells and look-ahead, 2 m and 16 m, x
max(t_f, 30 s) / 30 s) so the 32-cell grid keeps covering the walk.

    python -m benchmarks.horizon [--data-root R] [--out DIR] [--epochs 15] [--quick]
        [--backend ray [--address ADDR]]

Each training and scoring is a job (`jobs`, `benchmarks.grid`): ``--backend ray`` runs them on Ray
with the same results, and finished ones are recorded under ``<runs>/jobs`` so a rerun skips them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from benchmarks.grid import Job, Resources
from benchmarks.machine import publish, save_figure
from benchmarks.sweeps import (
    SETUP_ERRORS,
    SweepBudget,
    add_sweep_arguments,
    calibrated_point,
    cap,
    convergence_cell,
    pool_training_seeds,
    report_failures,
    run_jobs,
    score,
    scoring,
    seeded,
    spread,
    sweep_payload,
    sweep_setup,
    temperatures_cell,
    training_job,
)
from predictors.tables import format_table

NAME = "horizon"
MODULE = "benchmarks.horizon"  # where the jobs' functions are (also when run as __main__)
BASELINES = ("cv", "cv-sampled", "linear")
#: benchmark dataset -> (catalog dataset of the test windows, Di-Long training dataset)
DATASETS = {"sdd": ("sdd", "sdd-raw"), "ind": ("ind", "ind"), "synthetic": ("synthetic", "synthetic")}
OBS_LEN = 5
YNET_HORIZON = 30  # seconds of future the processed Y-Net windows hold (SDD horizons up to it use them)


def run(
    dataset: str,
    horizons: list[int],
    budget: SweepBudget,
    data_root: str | None,
    runs: Path,
    stride: int,
    with_dilong: bool = True,
    progress: bool = True,
    runner: Any = None,
    training_seeds: int = 1,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(one record per (horizon, method) with ADE/FDE mean and std, failed jobs by name).

    Each baseline scoring, Di-Long training and Di-Long scoring is a job (`jobs`), run by
    ``runner`` (default: here, one after another); the records keep the plan's order. A Di-Long
    trained with several seeds is one record (`pool_training_seeds`: std across the seeds).
    """
    planned = jobs(dataset, horizons, budget, data_root, runs, stride, with_dilong, training_seeds)
    grid = run_jobs(planned, runs, runner, progress, "horizon sweep")
    scored = [grid.results[j.name] for j in planned if j.fn.startswith(MODULE) and j.name in grid.results]
    by_point: dict[tuple, list[dict[str, Any]]] = {}  # (horizon, method) -> its records, in plan order
    for record in scored:
        by_point.setdefault((record["horizon_s"], record["method"]), []).append(record)
    records = [pool_training_seeds(same) if method == "dilong" else same[0]
               for (_, method), same in by_point.items()]  # fmt: skip
    return records, grid.failed


def jobs(
    dataset: str,
    horizons: list[int],
    budget: SweepBudget,
    data_root: str | None,
    runs: Path,
    stride: int,
    with_dilong: bool = True,
    training_seeds: int = 1,
) -> list[Job]:
    """The sweep's jobs: per horizon the baselines' scorings, then per training seed Di-Long's
    training and scoring."""
    planned, trainings = [], []
    for horizon in horizons:
        windows_of, train_dataset = sources(dataset, horizon)
        if windows_of == "sdd-processed":
            window = {"pred_len": horizon}  # the Y-Net windows, their future cut
        else:
            window = {"obs_len": OBS_LEN, "pred_len": horizon, "fps": 1.0, "stride": stride}
        where = {"dataset": dataset, "window": window, "budget": scoring(budget), "data_root": data_root}
        for name in BASELINES:
            planned.append(
                Job(
                    f"{horizon} s: {name}",
                    f"{MODULE}:score_baseline",
                    {"method": name, **where},
                    permanent=SETUP_ERRORS,
                )
            )
        if not with_dilong:
            continue
        crop = horizon_crop(horizon)
        for seed in range(training_seeds):
            train = training_job(seeded(f"{horizon} s: dilong training", seed),
                                 runs / seeded(f"horizon_{horizon}s", seed, "-"), train_dataset,
                                 budget, data_root, window=window, crop=crop, seed=seed)  # fmt: skip
            scoring_job = Job(seeded(f"{horizon} s: dilong", seed), f"{MODULE}:score_dilong",
                              {"crop": crop, **where}, Resources.for_device(budget.threads, "cpu"),
                              after=(train.name,),
                              permanent=SETUP_ERRORS)  # fmt: skip
            trainings.append((seed, [train, scoring_job]))
    # every horizon's seed 0 first, then seed 1 ...: a sweep stopped early has whole curves of fewer seeds
    for _, pair in sorted(trainings, key=lambda item: item[0]):
        planned += pair
    return planned


def horizon_crop(horizon: int) -> dict[str, float]:
    """The ``cpu`` preset's long-term crop (made for t_f = 30 s) scaled to cover a ``horizon`` s walk.

    Cells and look-ahead grow by max(t_f, 30 s) / 30 s, so the grid spans the same share of a longer
    walk; shorter horizons keep the preset's (their walks lie well inside it).
    """
    from predictors.dilong.training import PRESETS

    base = PRESETS["cpu"]["crop"]["long"]
    factor = max(horizon, YNET_HORIZON) / YNET_HORIZON
    return {"meters_per_cell": base["meters_per_cell"] * factor, "lookahead_m": base["lookahead_m"] * factor}


def sources(dataset: str, horizon: int) -> tuple[str, str]:
    """(catalog dataset of the windows, Di-Long training dataset) of one horizon."""
    if dataset == "sdd" and horizon <= YNET_HORIZON:
        return "sdd-processed", "sdd"
    return DATASETS[dataset]


def _windows(dataset: str, window: dict[str, Any], budget: SweepBudget, data_root: str | None) -> tuple:
    """(training windows, capped test windows, the record's where-fields) of one horizon."""
    from predictors.data import catalog
    from predictors.data.windows import WindowConfig

    horizon = window["pred_len"]
    windows_of, _ = sources(dataset, horizon)
    config = WindowConfig.preset("long", **window)
    train = catalog.load_windows(windows_of, "long", "train", data_root, config=config)
    test = cap(catalog.load_windows(windows_of, "long", "test", data_root, config=config),
               budget.max_test_windows)  # fmt: skip
    return (
        train,
        test,
        {"horizon_s": horizon, "windows": windows_of, "train_windows": len(train), "test_windows": len(test)},
    )


def score_baseline(
    method: str, dataset: str, window: dict[str, Any], budget: dict[str, Any], data_root: str | None
) -> dict[str, Any]:
    """One baseline's record at one horizon (a job)."""
    from predictors.baselines import ConstantVelocitySampled
    from predictors.protocol import ForecastSetting
    from predictors.registry import make_predictor

    scored = SweepBudget(**budget)
    train, test, where = _windows(dataset, window, scored, data_root)
    horizon = window["pred_len"]
    if method == "cv-sampled":
        predictor = ConstantVelocitySampled.fit(train.obs, train.fut, fps=1.0)
    else:
        predictor = make_predictor(method, setting=ForecastSetting(f"{horizon} s", 1.0, OBS_LEN, horizon))
    return {"method": method, **where, **score(predictor, test, scored, data_root, dataset == "sdd")}


def score_dilong(
    crop: dict[str, Any],
    dataset: str,
    window: dict[str, Any],
    budget: dict[str, Any],
    data_root: str | None,
    inputs: dict[str, Any],
) -> dict[str, Any]:
    """The record of the Di-Long its training job (the one input) trained for one horizon (a job)."""
    from predictors.registry import make_predictor

    scored = SweepBudget(**budget)
    _, test, where = _windows(dataset, window, scored, data_root)
    (trained,) = inputs.values()
    path, fields = calibrated_point(trained["checkpoint"], scored, data_root)
    predictor = make_predictor("dilong", checkpoint=str(path))
    return {"method": "dilong", **where, "checkpoint": str(path), "crop": crop, **fields,
            **score(predictor, test, scored, data_root, dataset == "sdd")}  # fmt: skip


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
        cut = " (Y-Net, future cut)" if first.get("windows") == "sdd-processed" else ""
        cells = [f"{h} s", f"{first['train_windows']} / {first['test_windows']}{cut}"]
        for m in methods:
            r = by.get((h, m))
            spread = f" +- {r['fde_std']:.2f}" if r is not None and r.get("training_seeds", 1) > 1 else ""
            cells.append("-" if r is None else f"{r['ade']:.2f} / {r['fde']:.2f}{spread}")
        trained = by.get((h, "dilong"))
        if "dilong" in methods:
            cells += (
                ["-", "-"] if trained is None else [temperatures_cell(trained), convergence_cell(trained)]
            )
        rows.append(cells)
    seeds = max((r.get("training_seeds", 1) for r in records if r["method"] == "dilong"), default=1)
    trained_over = (f"; dilong: mean over {seeds} training seeds, +- the FDE's std across them" if seeds > 1
                    else "")  # fmt: skip
    head = (f"**ADE / FDE vs horizon** ({payload['data']}; best of {payload['samples']}, {unit}, mean over "
            f"{payload.get('seeds', 1)} sampling seeds{trained_over})\n\n")  # fmt: skip
    columns = ["horizon", "train / test windows", *methods]
    if "dilong" in methods:
        columns += ["dilong T", "dilong epochs (best), training wall, last-quarter val gain"]
    return head + format_table(columns, rows, markdown=True) + "\n"


def plot(records: list[dict[str, Any]], path: Path, samples: int, title: str = "") -> None:
    """ADE and FDE against the horizon, one line per method (error bars: the records' std, over
    sampling seeds, or for a Di-Long trained with several seeds across them)."""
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
    processed = sorted({r["horizon_s"] for r in records if r.get("windows") == "sdd-processed"})
    raw = sorted({r["horizon_s"] for r in records if r.get("windows") != "sdd-processed"})
    for ax, metric in zip(axes, ("ADE", "FDE"), strict=True):
        ax.set_xlabel("prediction horizon t_f (s)")
        ax.set_ylabel(f"{metric}, best of {samples} ({unit})")
        ax.set_title(f"{metric} vs prediction horizon")
        ax.grid(alpha=0.3)
        if processed and raw and max(processed) < min(raw):
            # the points either side rest on other windows (and far fewer beyond): not one curve
            split = (max(processed) + min(raw)) / 2
            ax.axvline(split, color="grey", linestyle=":", linewidth=1)
            ax.text(split, 0.02, " raw tracks, few windows ", transform=ax.get_xaxis_transform(),
                    ha="left", va="bottom", fontsize=7, color="grey")  # fmt: skip
            ax.text(split, 0.02, " Y-Net windows ", transform=ax.get_xaxis_transform(), ha="right",
                    va="bottom", fontsize=7, color="grey")  # fmt: skip
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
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
    dataset, horizons, budget, data_root, runs, runner = sweep_setup(
        parser, args, NAME, args.horizons, [10, 20]
    )
    records, failed = run(dataset, horizons, budget, data_root, runs, args.stride, not args.no_dilong,
                          not args.quiet, runner, args.training_seeds)  # fmt: skip
    if not records:
        return report_failures(NAME, failed) or 1
    data = {
        "sdd": f"SDD: the Y-Net windows with their future cut to t_f up to {YNET_HORIZON} s, raw SDD "
        "annotations present under the data root (split by video) beyond",
        "ind": "inD recordings, split by recording",
        "synthetic": "the embedded plaza",
    }[dataset]
    payload = sweep_payload(
        NAME,
        args,
        dataset,
        budget,
        data=f"{data}; {OBS_LEN} s observed at 1 fps, windows cut from scenes every {args.stride} s",
        differs_from_paper="the paper uses inD and its full 500-epoch training; here "
        f"{dataset} with the cpu preset for {budget.epochs} epochs per horizon, each horizon scored on "
        f"its own windows (beyond 30 s on SDD only the longer raw tracks), {spread(args.training_seeds)}",
        records=records,
        **({"failed_jobs": {job: str(why) for job, why in failed.items()}} if failed else {}),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    plot(records, args.out / f"{NAME}.png", budget.samples,
         title=f"{dataset}, cpu preset, {budget.epochs} epochs per horizon, "
               f"{spread(args.training_seeds)}")  # fmt: skip
    publish(args.out, NAME, payload, markdown(payload))
    return report_failures(NAME, failed)


if __name__ == "__main__":
    sys.exit(main())
