"""The CPU preset's trade-off at convergence: candidate Di-Long configurations, each trained to a
plateau, in one table of test accuracy, training time and forecast latency.

Each candidate (`CANDIDATES`) changes one thing that limits long-term accuracy on a CPU: how the
decoder learns where the goal is, how blurred the heatmaps are (inputs and targets share them). Each
trains ``--epochs`` (default 100) with seed 0 on the Y-Net long-term training windows as a grid
job (`benchmarks.sweeps.training_job`: resumed after a kill, skipped once finished; ``--epochs``
above a finished run's trains it further), and is then

- calibrated: its sampling temperature chosen on the validation windows
  (`predictors.dilong.calibration`, ``calibrated.pt`` beside ``best.pt``), as the shipped
  default was (the row "shipped before" is the default before it, `PREVIOUS_DEFAULT`);
- scored on the long-term test split: best-of-20 ADE/FDE (px), KDE-NLL and miss rate, mean +- std
  over ``--seeds`` sampling seeds of its calibrated best-validation checkpoint;
- timed: one forecast of 20 pedestrians x 20 samples x 30 s on the test scene with the most
  windows, every candidate and the shipped checkpoint (the current preset) called in turn in
  each of ``--repeats`` rounds in this process, so the ratio to the shipped one is same-run;
- judged for convergence from its ``metrics.csv``: the best validation FDE of the last quarter
  of its epochs against the best before them (under 3 % better: plateaued).

The training wall time is the sum of the epochs' seconds in ``metrics.csv`` (the training
passes; validation, a few per cent more, is not in it; other jobs sharing the cores slow it).
``--candidates NAME:N`` (or ``--training-seeds N`` for the candidates named without a count)
trains a candidate with seeds 0..N-1 (seed 0 in ``<runs>/<name>``, the others in
``<name>-s<k>``) and reports the mean and the std across them: one seed of this preset spreads
by more than most candidates differ. ``--quick`` trains tiny models on the embedded
plaza for a few seconds (CI); its numbers mean nothing.

    python -m benchmarks.tradeoff [--candidates cpu:3 cpu-goal ...] [--epochs 100] [--runs DIR]
        [--repeats 30] [--latency-threads 2] [--backend ray]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.machine import add_io_arguments, machine_info, publish, read_results, save_figure
from benchmarks.sweeps import (
    PLATEAU_GAIN,
    SDD_LONG_DATA,
    SweepBudget,
    calibrated,
    check_budget_args,
    convergence,
    convergence_cell,
    pool_training_seeds,
    report_failures,
    run_jobs,
    score_checkpoint,
    seeded,
    temperatures_cell,
    training_job,
)
from predictors.data.root import DataRoot
from predictors.tables import format_table

NAME = "tradeoff"
LATENCY_AGENTS = 20
#: The rows of the shipped checkpoint (the default, and its weights before calibration), not candidates.
SHIPPED_ROWS = ("shipped", "shipped before")


@dataclass(frozen=True)
class Candidate:
    """A preset variant: what it changes, and its DiLongConfig, CropSpec, DiLongTrainConfig and
    WindowConfig overrides. Every candidate varies `cpu-v1`, the `cpu` preset this study started
    from (before its crops looked ahead), so a rerun trains what the table's row measured."""

    change: str
    model: dict[str, Any] = field(default_factory=dict)
    crop: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    window: dict[str, Any] = field(default_factory=dict)
    preset: str = "cpu-v1"


CANDIDATES: dict[str, Candidate] = {
    "cpu": Candidate(
        "32 x 32 cells at 2 m, heatmaps of sigma 2 cells (4 m); the goal reaches the decoder as patches"
    ),
    "cpu-goal": Candidate("+ goal and waypoint coordinates in the decoder's tokens", {"goal_coords": True}),
    "cpu-sigma1": Candidate("heatmaps of sigma 1 cell (2 m): sharper inputs and targets", {"sigma": 1.0}),
    "cpu-sigma3": Candidate("heatmaps of sigma 3 cells (6 m): wider inputs and targets", {"sigma": 3.0}),
    "cpu-cosine": Candidate(
        "learning rate decayed along a cosine to 1 % by the last epoch (constant before)",
        train={"lr_schedule": "cosine"},
    ),
    "cpu-cosine-wide": Candidate(
        "+ the U-Net at Y-Net's widths (twice the preset's channels)",
        model={
            "unet_encoder": [32, 32, 64, 64, 64],
            "unet_decoder": [64, 64, 64, 32, 32],
            "unet_centre": 128,
        },
        train={"lr_schedule": "cosine"},
    ),
    "cpu-heading": Candidate(
        "crops turned so the observed heading points up (augmentation: the mirror only)",
        crop={"heading_aligned": True},
    ),
    "cpu-recut5": Candidate(
        "training windows re-cut every 5 s from the stitched tracks (2,756 instead of 1,064), 60 epochs",
        train={"epochs": 60},
        window={"stride": 5},
    ),
    "cpu-ema": Candidate(
        "weights averaged after each step (EMA 0.999, warmed up): validation and best.pt use the average",
        train={"ema_decay": 0.999},
    ),
    # A crop centred on the agent (+-32 m) leaves 28 % of the training goals outside it, where the
    # heatmaps cannot put them; these four give the goal module the whole future (with the average
    # of the weights, the best candidate above, so they compare with cpu-ema).
    "cpu-ahead": Candidate(
        "crops centred 16 m ahead along the observed heading (2.3 % of training goals outside, not 28 %);"
        " EMA",
        crop={"lookahead_m": 16.0},
        train={"ema_decay": 0.999},
    ),
    "cpu-ahead-goal": Candidate(
        "+ goal and waypoint coordinates in the decoder's tokens",
        {"goal_coords": True},
        crop={"lookahead_m": 16.0},
        train={"ema_decay": 0.999},
    ),
    "cpu-ahead-goal-none": Candidate(
        "the same without distillation (the student alone): distillation's gain at this preset",
        {"goal_coords": True, "distillation": "none"},
        crop={"lookahead_m": 16.0},
        train={"ema_decay": 0.999},
    ),
    # the two above trained on to 200 epochs (their last quarter at 100 was still gaining)
    "cpu-ahead-goal-200": Candidate(
        "cpu-ahead-goal trained to 200 epochs",
        {"goal_coords": True},
        crop={"lookahead_m": 16.0},
        train={"ema_decay": 0.999, "epochs": 200},
    ),
    "cpu-ahead-goal-none-200": Candidate(
        "cpu-ahead-goal-none trained to 200 epochs",
        {"goal_coords": True, "distillation": "none"},
        crop={"lookahead_m": 16.0},
        train={"ema_decay": 0.999, "epochs": 200},
    ),
    "cpu-3m": Candidate(
        "32 x 32 cells at 3 m (+-48 m; 0.4 % of training goals outside), heatmap sigma 4/3 cells (4 m); EMA",
        {"sigma": 4 / 3},
        crop={"meters_per_cell": 3.0},
        train={"ema_decay": 0.999},
    ),
    "cpu-3m-goal": Candidate(
        "+ goal and waypoint coordinates in the decoder's tokens",
        {"sigma": 4 / 3, "goal_coords": True},
        crop={"meters_per_cell": 3.0},
        train={"ema_decay": 0.999},
    ),
    "cpu-cosine-64": Candidate(
        "+ 64 x 64 cells at 1 m (the same 64 m of map, twice as fine), heatmap sigma 4 cells (4 m)",
        model={"sigma": 4.0},
        crop={"grid": 64, "meters_per_cell": 1.0},
        train={"lr_schedule": "cosine"},
    ),
}


def time_interleaved(predictors: dict[str, Any], request: Any, repeats: int, samples: int) -> dict[str, dict]:
    """Median and minimum ms of one ``predict`` per predictor, all called in turn in each round.

    Interleaving gives every predictor the same share of this host's speed swings, so their
    ratios hold even where the absolute figures drift.
    """
    import numpy as np

    rng = np.random.default_rng(0)
    for predictor in predictors.values():  # warm-up: first-call allocations and oneDNN's plans
        predictor.predict(request, samples, rng)
    times: dict[str, list[float]] = {name: [] for name in predictors}
    for _ in range(repeats):
        for name, predictor in predictors.items():
            t0 = time.perf_counter()
            predictor.predict(request, samples, rng)
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {
        n: {"median_ms": statistics.median(t), "min_ms": min(t), "repeats": len(t)} for n, t in times.items()
    }


def run(
    names: list[str],
    budget: SweepBudget,
    dataset: str,
    data_root: str | None,
    runs: Path,
    repeats: int,
    threads: int,
    progress: bool = True,
    runner: Any = None,
    training_seeds: int | dict[str, int] = 1,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(one record per candidate plus the shipped checkpoint's, failed trainings by job name).

    ``training_seeds``: seeds per candidate, one number for all or one per name (1 where absent).

    A candidate trained with several seeds is one record (`pool_training_seeds`: the mean and
    the std across seeds, each seed in ``per_seed``); its first seed is the one timed.
    """
    import torch

    from benchmarks.throughput.latency import latency_request, latency_windows
    from predictors.dilong.serving import DEFAULT_CHECKPOINT, PREVIOUS_DEFAULT, SHIPPED_DIR
    from predictors.dilong.training import load_checkpoint
    from predictors.evaluation import EvalConfig, load_eval_windows
    from predictors.registry import make_predictor

    def seeds_of(name: str) -> int:
        return training_seeds.get(name, 1) if isinstance(training_seeds, dict) else training_seeds

    train_set = "sdd" if dataset == "sdd" else "synthetic"
    jobs = [training_job(f"train:{folder}", runs / folder, train_set, budget, data_root,
                         window=CANDIDATES[n].window or None, model=CANDIDATES[n].model,
                         crop=CANDIDATES[n].crop, seed=seed,
                         train={"preset": CANDIDATES[n].preset, **CANDIDATES[n].train})
            for n in names for seed, folder in _seed_folders(n, seeds_of(n))]  # fmt: skip
    grid = run_jobs(jobs, runs, runner, progress, "trade-off trainings")
    torch.set_num_threads(threads)
    checkpoints = {"shipped": Path(DEFAULT_CHECKPOINT)}
    calibrations = {"shipped": load_checkpoint(DEFAULT_CHECKPOINT).get("calibration")}
    before = SHIPPED_DIR / f"{PREVIOUS_DEFAULT}.pt"
    if dataset == "sdd" and before.is_file():  # the default before the current one
        checkpoints["shipped before"] = before
    trained: dict[str, list[str]] = {}  # candidate -> the run folders of its finished seeds
    for n in names:
        for _, folder in _seed_folders(n, seeds_of(n)):
            if f"train:{folder}" in grid.results:
                checkpoints[folder] = runs / folder / "calibrated.pt"
                calibrations[folder] = calibrated(runs / folder / "best.pt", checkpoints[folder], budget,
                                                  data_root)  # fmt: skip
                trained.setdefault(n, []).append(folder)
    windows = load_eval_windows(EvalConfig(dataset=dataset, data_root=data_root))
    predictors = {
        label: make_predictor("dilong", checkpoint=str(path)) for label, path in checkpoints.items()
    }
    scores = {label: score_checkpoint(path, dataset, windows, budget, data_root, predictors[label])
              for label, path in checkpoints.items()}  # fmt: skip
    records = []
    for label in SHIPPED_ROWS:
        if label not in checkpoints:
            continue
        record = {"candidate": label, **scores[label], "calibration": calibrations.get(label)}
        if label == "shipped":
            record["change"] = f"the default shipped checkpoint ({DEFAULT_CHECKPOINT.stem})"
        else:
            record["change"] = f"{PREVIOUS_DEFAULT}: the default before (cpu-v1 preset, crops on the agent)"
        records.append(record)
    for n, folders in trained.items():
        c = CANDIDATES[n]
        per_seed = [{**scores[f], "seed": seed, "calibration": calibrations[f],
                     **convergence(runs / f / "metrics.csv")}
                    for seed, f in _seed_folders(n, seeds_of(n)) if f in folders]  # fmt: skip
        record = pool_training_seeds(per_seed)
        record.update({"candidate": n, "change": c.change, "model": c.model, "crop": c.crop, "train": c.train,
                       "window": c.window, "timed": folders[0]})  # fmt: skip
        records.append(record)
    predictors = {r["candidate"]: predictors[r.get("timed", r["candidate"])] for r in records}
    source = "sdd-processed" if dataset == "sdd" else "synthetic"
    lw, rows, context, scene = latency_windows(data_root, source)
    request = latency_request(lw, rows, context, LATENCY_AGENTS)
    timing = time_interleaved(predictors, request, repeats, budget.samples)
    base = timing["shipped"]["median_ms"]
    for record in records:
        t = timing[record["candidate"]]
        record["latency"] = {**t, "ratio_to_shipped": t["median_ms"] / base, "scene": scene,
                             "agents": LATENCY_AGENTS, "threads": threads}  # fmt: skip
    return records, grid.failed


def _candidate(text: str) -> tuple[str, int | None]:
    """``NAME`` or ``NAME:SEEDS`` of --candidates, checked (argparse's error on a bad one)."""
    name, _, count = text.partition(":")
    if name not in CANDIDATES:
        raise argparse.ArgumentTypeError(f"unknown candidate {name!r}; known: {', '.join(CANDIDATES)}")
    if not count:
        return name, None
    if not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: SEEDS after the colon must be a whole number >= 1")
    return name, int(count)


def _seed_folders(name: str, training_seeds: int) -> list[tuple[int, str]]:
    """(training seed, run folder) of a candidate: seed 0 in ``name`` (the one-seed study's), then
    ``name-s1`` ..."""
    return [(seed, seeded(name, seed, "-")) for seed in range(training_seeds)]


def earlier_records(path: Path, names: list[str]) -> list[dict[str, Any]]:
    """The candidate rows of an earlier ``tradeoff.json`` not rerun now (``names``), marked ``earlier``.

    Their latency ratio stays the one measured against the shipped checkpoint of their own run,
    which is the only same-run ratio they have.
    """
    if not path.is_file():
        return []
    payload = read_results(path, NAME)
    kept = []
    for record in payload.get("records", []):
        if record.get("candidate") in names or record.get("candidate") in SHIPPED_ROWS:
            continue
        kept.append({**record, "earlier": record.get("earlier") or {"machine": payload.get("machine")}})
    return kept


def markdown(payload: dict[str, Any]) -> str:
    """The trade-off table: accuracy, training, latency and convergence per candidate."""
    unit = payload["records"][0].get("unit", "px")
    seeds = payload.get("training_seeds", 1)
    spread = (f"a candidate of 2+ training seeds: mean +- std across them (T: each seed's), each scored over "
              f"{payload['seeds']} sampling seeds; one seed and the shipped rows: mean +- std over sampling "
              "seeds" if seeds > 1 else
              f"mean +- std over {payload['seeds']} sampling seeds of one training seed")  # fmt: skip
    head = (f"**Di-Long candidates on {payload['dataset']} long-term test** (best of {payload['samples']}; "
            f"{unit}; {spread}; latency: "
            f"{LATENCY_AGENTS} pedestrians x {payload['samples']} samples x 30 s, median (min) of "
            f"{payload['repeats']} interleaved calls, {payload['latency_threads']} threads)\n")  # fmt: skip

    def pm(r: dict, key: str) -> str:
        v, s = r.get(key), r.get(f"{key}_std")
        spread = s is not None and (payload["seeds"] > 1 or r.get("training_seeds", 1) > 1)
        return "-" if v is None else f"{v:.2f}" + (f" +- {s:.2f}" if spread else "")

    rows = []
    for r in payload["records"]:
        lat = r["latency"]
        conv = convergence_cell(r)
        temperature = temperatures_cell(r)
        trained_seeds = str(r.get("training_seeds", 1)) if "epochs" in r else "-"
        mark = "*" if r.get("earlier") else ""
        rows.append([r["candidate"] + mark, r["change"], trained_seeds, temperature, pm(r, "ade"),
                     pm(r, "fde"), pm(r, "kde_nll"), pm(r, "miss_rate"),
                     f"{lat['median_ms']:.1f} ({lat['min_ms']:.1f}) ms", f"{lat['ratio_to_shipped']:.2f}x",
                     conv])  # fmt: skip
    cols = ["candidate", "what changes", "seeds", "T", "ADE", "FDE", "KDE-NLL", "miss rate", "latency",
            "vs shipped", "epochs (best), training wall, last-quarter val gain"]  # fmt: skip
    foot = ""
    if any(r.get("earlier") for r in payload["records"]):
        foot = ("\n\\* From an earlier run of this benchmark (its runs are not rerun here): its latency "
                "ratio is to the shipped checkpoint timed in that run.\n")  # fmt: skip
    return head + format_table(cols, rows, markdown=True) + "\n" + foot


def plot(records: list[dict[str, Any]], path: Path, title: str) -> None:
    """Validation FDE against epochs, one line per candidate (px where the data has a pixel scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 5))
    trained = [r for r in records if "val_fde_m" in r]
    px = all(r.get("val_fde_px") for r in trained)
    colours = plt.get_cmap("tab20").colors  # up to 20 distinct lines (tab10 repeats after 10)
    for i, r in enumerate(trained):
        ys = r["val_fde_px"] if px else r["val_fde_m"]
        # a candidate that re-cuts the windows validates on its own (re-cut) validation windows
        own = ", on its re-cut validation windows" if (r.get("window") or {}).get("stride") else ""
        earlier = " *" if r.get("earlier") else ""
        ax.plot(range(1, len(ys) + 1), ys, lw=1.1, color=colours[i % len(colours)],
                ls="--" if r.get("earlier") else "-",
                label=f"{r['candidate']}{earlier} (test FDE {r['fde']:.1f}{own})")  # fmt: skip
    ax.set_yscale("log")  # the first epochs are 5-10x the plateau; a log axis keeps the plateau readable
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"validation FDE, best of 20 ({'px' if px else 'm'}, log scale)")
    ax.set_title(title + ("\n(dashed, *: rows of an earlier run)" if any(r.get("earlier") for r in trained)
                          else ""), fontsize=10)  # fmt: skip
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7.5, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.grid import add_backend_arguments, runner_from_args

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_io_arguments(parser)
    add_backend_arguments(parser)
    parser.add_argument(
        "--candidates", nargs="+", type=_candidate, default=[(n, None) for n in CANDIDATES],
        metavar="NAME[:SEEDS]", help="candidates, each with its own number of training seeds if given "
        f"(default --training-seeds); names: {', '.join(CANDIDATES)}",
    )  # fmt: skip
    parser.add_argument("--epochs", type=int, default=100, help="training epochs per candidate")
    parser.add_argument("--seeds", type=int, default=3, help="sampling seeds of the test scores")
    parser.add_argument("--training-seeds", type=int, default=1,
                        help="training seeds of a candidate named without :SEEDS (2+: mean and std across "
                        "them)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each training job")
    parser.add_argument("--repeats", type=int, default=30, help="interleaved latency rounds")
    parser.add_argument("--latency-threads", type=int, default=2, help="torch threads while timing")
    parser.add_argument(
        "--runs", type=Path, default=None, help="run folders (default: OUT/runs/tradeoff-sdd)"
    )
    parser.add_argument("--quick", action="store_true", help="tiny models on the embedded plaza (CI)")
    parser.add_argument(
        "--keep-earlier", action="store_true",
        help="keep the rows of OUT/tradeoff.json for candidates not named here (their runs may be gone); "
        "each keeps the latency ratio measured in its own run",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    check_budget_args(parser, args)
    for flag in ("repeats", "latency_threads"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be at least 1, got {getattr(args, flag)}")
    runner = runner_from_args(parser, args)
    data_root = DataRoot.resolve(args.data_root).config_value
    if args.quick:
        dataset, budget = "synthetic", SweepBudget.quick()
        args.repeats = min(args.repeats, 3)
    else:
        if not data_root:
            parser.error("no data root: pass --data-root or set DILONG_DATA_ROOT (or use --quick)")
        # the training CLI's validation size, so runs started with `dilong predict train` resume here
        dataset, budget = "sdd", SweepBudget(epochs=args.epochs, seeds=args.seeds, val_max_windows=512)
    budget.threads = args.threads
    runs = (
        args.runs if args.runs is not None else args.out / "runs"
    ) / f"{NAME}-{'quick' if args.quick else dataset}"
    names = list(dict.fromkeys(n for n, _ in args.candidates))
    if len(names) < len(args.candidates):
        parser.error("--candidates names a candidate twice")
    seeds = {n: k if k is not None else args.training_seeds for n, k in args.candidates}
    records, failed = run(names, budget, dataset, data_root, runs, args.repeats,
                          args.latency_threads, progress=not args.quiet, runner=runner,
                          training_seeds=seeds)  # fmt: skip
    earlier = earlier_records(args.out / f"{NAME}.json", names) if args.keep_earlier else []
    if earlier:
        # after the shipped rows, before this run's candidates: the table's order of rows before
        after = 1 + max((i for i, r in enumerate(records) if r["candidate"] in SHIPPED_ROWS), default=-1)
        records[after:after] = earlier
        seeds = {**{r["candidate"]: r.get("training_seeds", 1) for r in earlier}, **seeds}
    data = SDD_LONG_DATA if dataset == "sdd" else "the embedded plaza"
    epochs = sorted({int(r["epochs"]) for r in records if "epochs" in r} | {budget.epochs})
    span = f"{epochs[0]}" if len(epochs) == 1 else f"{epochs[0]}-{epochs[-1]} (each row's)"
    differs = (f"the paper trains 500 epochs at 256 x 256 on a GPU; here {span} epochs of the cpu-v1 "
               "preset's variants on 2 CPU cores, "
               + ", ".join(f"{n} {k} training seed{'s' * (k > 1)}" for n, k in seeds.items()))  # fmt: skip
    payload = {"benchmark": NAME, "quick": args.quick, "machine": machine_info(), "dataset": dataset,
               "data": data, "differs_from_paper": differs,
               "samples": budget.samples, "seeds": budget.seeds, "epochs": budget.epochs,
               "training_seeds": max(seeds.values()),
               "repeats": args.repeats, "latency_threads": args.latency_threads,
               "plateau_gain": PLATEAU_GAIN, "records": records, "plots": [f"{NAME}.png"],
               **({"failed_jobs": {j: str(w) for j, w in failed.items()}} if failed else {})}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    plot(
        records,
        args.out / f"{NAME}.png",
        f"Di-Long candidates, {dataset} long term: validation FDE while training",
    )
    publish(args.out, NAME, payload, markdown(payload))
    return report_failures(NAME, failed)


if __name__ == "__main__":
    sys.exit(main())
