"""The paper's component ablation (Fig. 3) on SDD long term, and distillation's gain over seeds.

Starting from a plain temporal model (no semantic map, no neighbours, no goal or waypoint, no
distillation), one component is added a row (`ROWS`): the semantic map, the social tokens, the
goal module with its goal and waypoint heatmaps (GW-Heatmap), goal-module distillation, then
temporal-module distillation (the full Di-Long). Every row is the ``cpu`` preset with its
overrides, trained ``--epochs`` (default 100) with the same budget on the Y-Net long-term training
windows as a resumable grid job (`benchmarks.sweeps.training_job`), its sampling temperature
chosen on validation (rows with a goal module; the goal-free rows decode one trajectory per agent,
so their best of 20 is that one), and scored on the 330 test windows (best of 20, px, mean +-
std over ``--seeds`` sampling seeds). Y-Net's and Goal-SAR's published SDD rows stand beside them.

``--training-seeds N`` (default 3) also trains the "+ goal and waypoint" row (no distillation) and
the full model with seeds 0..N-1: distillation's FDE gain is reported per seed, as a mean, and
with a paired Student-t 95 % interval across seeds (pairs by seed); an interval that holds 0
says the gain is not significant at that many seeds.

The paper ran this ablation on inD (not redistributable); SDD is the dataset present here.

    python -m benchmarks.ablation [--epochs 100] [--training-seeds 3] [--runs DIR] [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from benchmarks.machine import add_io_arguments, machine_info, publish, save_figure
from benchmarks.sweeps import (
    SDD_LONG_DATA,
    SweepBudget,
    calibrated,
    check_budget_args,
    convergence,
    report_failures,
    run_jobs,
    score_checkpoint,
    training_job,
)
from predictors.data.root import DataRoot
from predictors.tables import format_table

NAME = "ablation"
_NO_GOAL = {"use_goal": False, "use_waypoint": False, "distillation": "none"}
#: (key, label, DiLongConfig overrides of the cpu preset), in the order components are added.
ROWS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("plain", "plain temporal model", {**_NO_GOAL, "use_semantic_map": False, "use_social": False}),
    ("semantic", "+ semantic map", {**_NO_GOAL, "use_social": False}),
    ("social", "+ social tokens", dict(_NO_GOAL)),
    ("goal", "+ goal and waypoint (GW-Heatmap)", {"distillation": "none"}),
    ("goal-distill", "+ goal-module distillation", {"distillation": "goal"}),
    ("full", "+ temporal-module distillation (Di-Long)", {"distillation": "full"}),
)
#: Published SDD long-term rows (px), quoted beside the measured ones.
QUOTED = (("Y-Net (paper, quoted)", 46.00, 77.45), ("Goal-SAR (paper, quoted)", 53.08, 79.26))
#: Student-t 97.5 % quantiles by degrees of freedom (a paired interval over few training seeds).
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def paired_gain(without: list[float], with_: list[float]) -> dict[str, Any]:
    """Mean and paired Student-t 95 % interval of ``without - with_`` (pairs by training seed)."""
    import statistics

    if len(without) != len(with_) or not without:
        raise ValueError(f"need paired scores of equal, non-zero length, got {len(without)} and {len(with_)}")
    gains = [a - b for a, b in zip(without, with_, strict=True)]
    mean = statistics.fmean(gains)
    if len(gains) < 2:
        return {"gains": gains, "mean": mean, "ci95": None, "significant": None}
    df = len(gains) - 1
    half = _T975.get(df, 1.96) * statistics.stdev(gains) / len(gains) ** 0.5
    low, high = mean - half, mean + half
    return {"gains": gains, "mean": mean, "ci95": [low, high], "significant": low > 0 or high < 0}


def jobs(budget: SweepBudget, dataset: str, data_root: str | None, runs: Path, seeds: int) -> list[Any]:
    """One training job per (row, training seed): every row at seed 0, ``goal`` and ``full`` at all."""
    return [training_job(f"train:{key}-s{seed}", runs / f"{key}-s{seed}", dataset, budget, data_root,
                         model=model, seed=seed) for key, _, model, seed in _points(seeds)]  # fmt: skip


def _points(seeds: int) -> list[tuple[str, str, dict[str, Any], int]]:
    """(key, label, overrides, training seed) of every run, in `ROWS` order."""
    return [(key, label, model, seed) for key, label, model in ROWS
            for seed in range(seeds if key in ("goal", "full") else 1)]  # fmt: skip


def run(
    budget: SweepBudget,
    dataset: str,
    data_root: str | None,
    runs: Path,
    seeds: int,
    progress: bool,
    runner: Any,
) -> tuple[list[dict[str, Any]], dict[str, Any] | None, dict[str, Any]]:
    """(one record per trained (row, seed), distillation's gain across seeds or None, failed jobs)."""
    from predictors.evaluation import EvalConfig, load_eval_windows

    planned = jobs(budget, dataset, data_root, runs, seeds)
    grid = run_jobs(planned, runs, runner, progress, "ablation trainings")
    windows = load_eval_windows(EvalConfig(dataset=dataset, data_root=data_root))
    records = []
    for key, label, model, seed in _points(seeds):
        run_dir = runs / f"{key}-s{seed}"
        if f"train:{key}-s{seed}" not in grid.results:
            continue
        best = run_dir / "best.pt"
        path, calibration = best, None
        if model.get("use_goal", True):  # a goal-free model draws nothing a temperature could shape
            path = run_dir / "calibrated.pt"
            calibration = calibrated(best, path, budget, data_root)
        record = {"row": key, "label": label, "seed": seed, "model": model, "calibration": calibration,
                  **score_checkpoint(path, dataset, windows, budget, data_root)}  # fmt: skip
        record.update({k: v for k, v in convergence(run_dir / "metrics.csv").items() if k != "val_fde_px"})
        records.append(record)
    by = {(r["row"], r["seed"]): r["fde"] for r in records}
    both = [s for s in range(seeds) if ("goal", s) in by and ("full", s) in by]
    gain = None
    if both:
        gain = paired_gain([by[("goal", s)] for s in both], [by[("full", s)] for s in both])
        gain["seeds"] = both
    return records, gain, grid.failed


def markdown(payload: dict[str, Any]) -> str:
    """The component rows (seed 0), the quoted rows, and distillation's gain across seeds."""
    records = payload["records"]
    unit = records[0]["unit"] if records else "px"
    head = (f"**Component ablation, {payload['dataset']} long-term test** (best of {payload['samples']}; "
            f"{unit}; mean +- std over {payload['seeds']} sampling seeds of training seed 0; "
            f"{payload['epochs']} epochs each, the cpu preset)\n")  # fmt: skip
    rows = []
    for r in (r for r in records if r["seed"] == 0):
        rows.append([r["label"], f"{r['ade']:.2f} +- {r['ade_std']:.2f}",
                     f"{r['fde']:.2f} +- {r['fde_std']:.2f}",
                     "-" if r.get("kde_nll") is None else f"{r['kde_nll']:.2f}", f"{r['miss_rate']:.2f}",
                     f"{r['temperature']:g}" if r["calibration"] else "-",
                     f"{r['epochs']} ({r['best_epoch']})"])  # fmt: skip
    rows += [[f"*{label}*", f"{ade:.2f}", f"{fde:.2f}", "-", "-", "-", "-"] for label, ade, fde in QUOTED]
    cols = ["model", "ADE", "FDE", "KDE-NLL", "miss rate", "T", "epochs (best)"]
    out = [head, format_table(cols, rows, markdown=True), ""]
    gain = payload.get("distillation_gain")
    if gain:
        ci = gain["ci95"]
        verdict = {None: "", True: " (significant)", False: " (not significant: the interval holds 0)"}[
            gain["significant"]
        ]
        interval = "" if ci is None else f", paired 95 % t-interval [{ci[0]:+.2f}, {ci[1]:+.2f}]"
        per_seed = ", ".join(f"seed {s}: {g:+.2f}" for s, g in zip(gain["seeds"], gain["gains"], strict=True))
        out.append(f"Distillation's FDE gain (no distillation - full, {unit}) over {len(gain['seeds'])} "
                   f"training seeds: {gain['mean']:+.2f}{interval}{verdict}; {per_seed}.\n")  # fmt: skip
    return "\n".join(out)


def plot(records: list[dict[str, Any]], path: Path, title: str) -> None:
    """ADE and FDE bars per component row (seed 0, sampling std as error bars), quoted rows as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in records if r["seed"] == 0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.9 + 0.45 * max(len(rows), 3)), sharey=True)
    unit = rows[0]["unit"] if rows else "px"
    labels = [r["label"] for r in rows]
    for ax, metric, quoted_at in zip(axes, ("ade", "fde"), (1, 2), strict=True):
        ax.barh(labels, [r[metric] for r in rows], xerr=[r[f"{metric}_std"] for r in rows], color="#3b78c4",
                capsize=3)  # fmt: skip
        for (label, *values), style in zip(QUOTED, ("--", ":"), strict=True):
            ax.axvline(values[quoted_at - 1], color="grey", ls=style, label=label)
        ax.set_xlabel(f"{metric.upper()}, best of 20 ({unit}); lower is better")
        ax.grid(axis="x", alpha=0.3)
    axes[0].invert_yaxis()
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.grid import add_backend_arguments, runner_from_args

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_io_arguments(parser)
    add_backend_arguments(parser)
    parser.add_argument("--epochs", type=int, default=100, help="training epochs of every row")
    parser.add_argument("--seeds", type=int, default=3, help="sampling seeds of the test scores")
    parser.add_argument("--training-seeds", type=int, default=3,
                        help="training seeds of the no-distillation and full rows")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each training job")
    parser.add_argument(
        "--runs", type=Path, default=None, help="run folders (default: OUT/runs/ablation-sdd)"
    )
    parser.add_argument("--quick", action="store_true", help="tiny models on the embedded plaza (CI)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    check_budget_args(parser, args)
    runner = runner_from_args(parser, args)
    data_root = DataRoot.resolve(args.data_root).config_value
    if args.quick:
        dataset, budget = "synthetic", SweepBudget.quick()
    else:
        if not data_root:
            parser.error("no data root: pass --data-root or set DILONG_DATA_ROOT (or use --quick)")
        # the training CLI's validation size, so runs started with `dilong predict train` resume here
        dataset, budget = "sdd", SweepBudget(epochs=args.epochs, seeds=args.seeds, val_max_windows=512)
    budget.threads = args.threads
    base = args.runs if args.runs is not None else args.out / "runs"
    runs = base / f"{NAME}-{'quick' if args.quick else dataset}"
    records, gain, failed = run(budget, dataset, data_root, runs, args.training_seeds, not args.quiet, runner)
    data = SDD_LONG_DATA if dataset == "sdd" else "the embedded plaza"
    differs = (f"the paper's ablation is on inD (not redistributable) with 500 epochs at 256 x 256; here "
               f"{dataset} with the cpu preset, {budget.epochs} epochs a row")  # fmt: skip
    payload = {"benchmark": NAME, "quick": args.quick, "machine": machine_info(), "dataset": dataset,
               "data": data, "differs_from_paper": differs,
               "samples": budget.samples, "seeds": budget.seeds, "epochs": budget.epochs,
               "training_seeds": args.training_seeds, "records": records, "distillation_gain": gain,
               "quoted": [{"method": m, "ade": a, "fde": f} for m, a, f in QUOTED], "plots": [f"{NAME}.png"],
               **({"failed_jobs": {j: str(w) for j, w in failed.items()}} if failed else {})}  # fmt: skip
    if not records:
        return report_failures(NAME, failed) or 1
    args.out.mkdir(parents=True, exist_ok=True)
    title = f"Di-Long components added one at a time, {dataset} long term, {budget.epochs} epochs each"
    plot(records, args.out / f"{NAME}.png", title)
    publish(args.out, NAME, payload, markdown(payload))
    return report_failures(NAME, failed)


if __name__ == "__main__":
    sys.exit(main())
