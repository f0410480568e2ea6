"""Training and scoring Di-Long variants for the sweep benchmarks (horizon, teacher length).

A sweep point trains one ``cpu``-preset Di-Long with some overrides into ``runs/<name>`` (resumed
when an earlier, interrupted sweep left a ``last.pt`` there, so a rerun only finishes what is
missing) and scores its student, and the baselines, on the test windows with best-of-K ADE/FDE
over several sampling seeds.

Every sweep is a grid of jobs (`benchmarks.grid`): `training_job` (one `train_point`, the shared
unit of the Di-Long sweeps: horizon, teacher length, seeds, ablations) and one scoring job per
method and point, run by `run_jobs` on the runner ``--backend`` asks for, with each finished job
recorded under ``<runs>/jobs`` so a rerun skips it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from predictors.data.root import DataRoot
from predictors.data.windows import Windows
from predictors.metrics import displacement_errors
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
    threads: int | None = None  # torch threads (the CPUs a job takes; None: 1)
    model: dict[str, Any] = field(default_factory=dict)  # DiLongConfig overrides for every point
    device: str = "cpu"  # Di-Long training device ("cuda": each training job takes a GPU)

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
    train: dict[str, Any] | None = None,
) -> Path:
    """Train (or finish training) one Di-Long of a sweep; returns its best checkpoint.

    ``train``: `DiLongTrainConfig` fields over the preset's (e.g. ``{"lr_schedule": "cosine"}``);
    its ``preset`` names the preset (default ``cpu``).
    """
    from predictors.dilong.training import DiLongTrainConfig, resolve_config, train_dilong

    train = dict(train or {})
    preset = train.pop("preset", "cpu")
    explicit = {"epochs": budget.epochs, **train}
    config = DiLongTrainConfig(
        preset=preset,
        dataset=dataset,
        setting="long",
        out=str(out),
        seed=seed,
        data_root=data_root,
        threads=budget.threads,
        device=budget.device,
        max_train_windows=budget.max_train_windows,
        val_max_windows=budget.val_max_windows,
        window=dict(window or {}),
        model={**budget.model, **(model or {})},
        crop=dict(crop or {}),
        **explicit,
    )
    config = resolve_config(config, explicit)
    # a point killed in its first epoch holds config.json only: resuming restarts it from epoch 1
    resume = (out / "last.pt").is_file() or (out / "config.json").is_file()
    if resume:
        _check_same_setup(out, config.to_dict())
    train_dilong(config, resume=resume, progress=False)
    return out / "best.pt"


def train_point_job(
    out: str,
    dataset: str,
    budget: dict[str, Any],
    data_root: str | None,
    window: dict[str, Any] | None = None,
    model: dict[str, Any] | None = None,
    crop: dict[str, Any] | None = None,
    seed: int = 0,
    train: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """`train_point` as a grid job (plain arguments in, ``{"checkpoint": path}`` out)."""
    best = train_point(Path(out), dataset, SweepBudget(**budget), data_root, window, model, crop, seed, train)
    return {"checkpoint": str(best)}


#: Errors a retry cannot mend (no data, a run folder trained otherwise): reported at once.
SETUP_ERRORS = ("DataError", "FileNotFoundError", "ValueError")


def training_job(
    name: str,
    out: Path,
    dataset: str,
    budget: SweepBudget,
    data_root: str | None,
    window: dict[str, Any] | None = None,
    model: dict[str, Any] | None = None,
    crop: dict[str, Any] | None = None,
    seed: int = 0,
    train: dict[str, Any] | None = None,
) -> Any:
    """The `Job` of one sweep point's training: ``budget.threads`` CPUs (1 by default), a GPU
    where ``budget.device`` is CUDA."""
    from benchmarks.grid import Job, Resources

    config = {"out": str(out), "dataset": dataset, "budget": asdict(budget), "data_root": data_root,
              "window": window, "model": model, "crop": crop, "seed": seed}  # fmt: skip
    if train:  # only when set, so the keys (records) of the jobs before this option stay
        config["train"] = train
    resources = Resources.for_device(budget.threads, budget.device)
    return Job(name, "benchmarks.sweeps:train_point_job", config, resources, permanent=SETUP_ERRORS)


def scoring(budget: SweepBudget) -> dict[str, Any]:
    """The budget fields a scoring job depends on (so a longer training does not rescore baselines)."""
    return {"max_test_windows": budget.max_test_windows, "seeds": budget.seeds, "samples": budget.samples}


def run_jobs(jobs: list[Any], runs: Path, runner: Any, progress: bool, desc: str) -> Any:
    """Run a sweep's jobs (`benchmarks.grid.run_grid`), recording finished ones in ``runs/jobs``."""
    from benchmarks.grid import run_grid

    return run_grid(jobs, runner, records=runs / "jobs", progress=progress, desc=desc)


def report_failures(name: str, failed: dict[str, Any]) -> int:
    """Print each failed job (stderr, the last line a one-line summary); 1 if any failed, else 0."""
    import sys

    if not failed:
        return 0
    for job, why in failed.items():
        print(f"{name}: job {job!r} failed: {why}", file=sys.stderr)
    first, why = next(((j, w) for j, w in failed.items() if getattr(w, "type", None) != "NotRun"),
                      next(iter(failed.items())))  # fmt: skip
    print(f"{name}: {len(failed)} job(s) failed, the first {first!r} with {why}; the others' results are "
          "kept and a rerun runs only what is missing", file=sys.stderr)  # fmt: skip
    return 1


def _check_same_setup(out: Path, wanted: dict[str, Any]) -> None:
    """Refuse to resume (or reuse) a sweep point trained with another setup than ``wanted``."""
    import json

    from predictors.dilong.training import RESUMABLE_DIFFERENCES, effective_settings

    saved = effective_settings(json.loads((out / "config.json").read_text())["train_config"])
    wanted = effective_settings(wanted)  # what trains, not how a preset or its overrides spell it
    differ = sorted(k for k in set(saved) | set(wanted)
                    if k not in RESUMABLE_DIFFERENCES and saved.get(k) != wanted.get(k))  # fmt: skip
    if differ:
        raise ValueError(
            f"{out} holds a run trained with other {differ} (saved {[saved.get(k) for k in differ]}, "
            f"asked {[wanted.get(k) for k in differ]}); pass another --runs folder or delete it"
        )


def add_sweep_arguments(parser, datasets: dict, point: str) -> None:
    """The options `sweep_setup` reads, shared by every sweep (``point``: what one sweep point is)."""
    from benchmarks.grid import add_backend_arguments
    from benchmarks.machine import add_io_arguments

    add_io_arguments(parser)
    add_backend_arguments(parser)
    parser.add_argument(
        "--runs", type=Path, default=None, help="Di-Long checkpoints (default: OUT/runs, beside the results)"
    )
    parser.add_argument("--dataset", choices=sorted(datasets), default="sdd")
    parser.add_argument("--epochs", type=int, default=15, help=f"Di-Long training epochs per {point}")
    parser.add_argument("--seeds", type=int, default=3, help="sampling seeds of each score")
    parser.add_argument(
        "--training-seeds", type=int, default=1,
        help=f"Di-Long training seeds per {point} (2+: mean and std across them)",
    )  # fmt: skip
    parser.add_argument(
        "--threads", type=int, default=None, help=f"CPUs (torch threads) of each {point}'s jobs"
    )
    parser.add_argument("--device", default="cpu", help="Di-Long training device (cuda: a GPU per training)")
    parser.add_argument("--quick", action="store_true", help=f"embedded plaza, 2 {point}s, tiny training")
    parser.add_argument("--quiet", action="store_true")


def sweep_setup(parser, args, name: str, points: list[int], quick_points: list[int]) -> tuple:
    """(dataset, sorted points, budget, data_root, runs folder, runner) of a sweep's command line.

    ``--quick`` is the embedded plaza with ``quick_points`` and `SweepBudget.quick`; otherwise a
    real dataset needs a data root (``--data-root`` or ``$DILONG_DATA_ROOT``). The runner is the
    one ``--backend`` / ``--address`` / ``--retries`` ask for (`benchmarks.grid`).
    """
    from benchmarks.grid import runner_from_args

    check_budget_args(parser, args)
    runner = runner_from_args(parser, args)
    data_root = DataRoot.resolve(args.data_root).config_value
    if args.quick:
        dataset, chosen, budget = "synthetic", list(quick_points), SweepBudget.quick()
    else:
        if args.dataset != "synthetic" and not data_root:
            parser.error("no data root: pass --data-root or set DILONG_DATA_ROOT (or use --quick)")
        dataset, chosen = args.dataset, sorted(set(points))
        budget = SweepBudget(epochs=args.epochs, seeds=args.seeds, threads=args.threads)
    budget.threads = args.threads
    budget.device = getattr(args, "device", "cpu")
    runs = args.runs if args.runs is not None else args.out / "runs"
    return dataset, chosen, budget, data_root, runs / f"{name}-{'quick' if args.quick else dataset}", runner


def sweep_payload(name: str, args, dataset: str, budget: SweepBudget, **fields: Any) -> dict[str, Any]:
    """The fields every sweep's JSON shares (benchmark, machine, budget, its one plot), plus ``fields``."""
    from benchmarks.machine import machine_info

    return {"benchmark": name, "quick": args.quick, "machine": machine_info(), "dataset": dataset,
            "samples": budget.samples, "seeds": budget.seeds, "epochs": budget.epochs,
            "training_seeds": getattr(args, "training_seeds", 1),
            "plots": [f"{name}.png"], **fields}  # fmt: skip


def check_budget_args(parser, args) -> None:
    """``parser.error`` for a sweep's --epochs, --seeds, --threads or --training-seeds below 1."""
    for name in ("epochs", "seeds", "threads", "training_seeds"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {value}")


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
    """Best-of-K ADE/FDE in metres and, with ``pixels``, SDD pixels: mean and std over sampling seeds.

    The std is that of the forecasts' sampling (one trained model per point), not of training.
    """
    from predictors.evaluation import forecast_windows

    per_seed: dict[str, list[float]] = {"ade": [], "fde": [], "ade_m": [], "fde_m": []}
    scale = 1.0 / windows.meters_per_pixel if pixels else np.ones(len(windows))
    for seed in range(budget.seeds):
        samples = forecast_windows(predictor, windows, budget.samples, seed, data_root=data_root)
        ade, fde = displacement_errors(samples, windows.fut)
        per_seed["ade_m"].append(float(np.nanmean(ade)))
        per_seed["fde_m"].append(float(np.nanmean(fde)))
        per_seed["ade"].append(float(np.nanmean(ade * scale)))
        per_seed["fde"].append(float(np.nanmean(fde * scale)))
    out: dict[str, Any] = {"unit": "px" if pixels else "m", "n_windows": len(windows)}
    for key, values in per_seed.items():
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values))
    return out


# --------------------------------------------------------------------------- trained checkpoints
#: What the SDD long-term runs of the trade-off and the ablation train, calibrate and score on.
SDD_LONG_DATA = (
    "processed SDD long-term windows (Y-Net split: 1,064 training windows; 56 validation windows of 3 "
    "videos carved from them, where checkpoints and temperatures are chosen; 330 test windows)"
)
#: The test scores a Di-Long checkpoint's record keeps (`score_checkpoint`).
SCORE_KEYS = ("ade", "ade_std", "fde", "fde_std", "kde_nll", "kde_nll_std", "miss_rate", "miss_rate_std",
              "unit", "n_agents")  # fmt: skip
#: A run still gaining this much validation FDE in its last quarter of epochs has not plateaued.
PLATEAU_GAIN = 0.03


def calibrated(best: Path, target: Path, budget: SweepBudget, data_root: str | None) -> dict[str, Any]:
    """Write ``target``: ``best`` with its sampling temperature chosen on its validation windows
    (`predictors.dilong.calibration`), unless one newer than ``best`` is there; its record."""
    from predictors.dilong.calibration import calibrate_temperature
    from predictors.dilong.training import load_checkpoint

    if not target.is_file() or target.stat().st_mtime < best.stat().st_mtime:
        calibrate_temperature(best, target, seeds=budget.seeds, samples=budget.samples, data_root=data_root,
                              progress=False)  # fmt: skip
    return load_checkpoint(target)["calibration"]


def calibrated_point(
    best: str | Path, budget: SweepBudget, data_root: str | None
) -> tuple[Path, dict[str, Any]]:
    """(``calibrated.pt`` beside a sweep point's ``best.pt``, the record fields of both): the
    temperature its validation windows chose and how its training converged (`convergence`).

    Every Di-Long of a sweep is sampled as the shipped checkpoint is, at the temperature its own
    validation windows pick, so a point is not judged at a temperature its maps were not made for.
    """
    import json

    best = Path(best)
    target = best.with_name("calibrated.pt")
    calibration = calibrated(best, target, budget, data_root)
    trained = convergence(best.with_name("metrics.csv"))
    # the run's training seed from its config.json: no second load of the checkpoint for it
    seed = int(json.loads(best.with_name("config.json").read_text())["train_config"]["seed"])
    fields = {"seed": seed, "temperature": calibration["temperature"],
              **{k: v for k, v in trained.items() if k not in ("val_fde_m", "val_fde_px")}}  # fmt: skip
    return target, fields


#: The scores `pool_training_seeds` averages over training seeds (those every record has).
POOLED_SCORES = ("ade", "fde", "ade_m", "fde_m", "kde_nll", "miss_rate")


def pool_training_seeds(records: list[dict[str, Any]]) -> dict[str, Any]:
    """One record of a sweep point from its records per training seed (same point, other seeds).

    ADE/FDE (px and m) are the mean over the seeds; with two or more seeds their ``_std`` is the
    standard deviation across training seeds (ddof 1), what a reader needs to judge a difference
    between points; with one it stays the sampling std of that one model. ``per_seed`` keeps each
    seed's scores, temperature and convergence; the convergence fields are the seeds' (epochs,
    the latest best epoch, the mean training time, the largest last-quarter gain).
    """
    if not records:
        raise ValueError("no records to pool")
    first = records[0]
    if len(records) == 1:
        return {**first, "training_seeds": 1, "spread": "sampling seeds"}
    out = {k: v for k, v in first.items() if k not in ("seed", "checkpoint", "temperature", "calibration")}
    for key in POOLED_SCORES:
        values = [r.get(key) for r in records]
        if any(v is None for v in values):
            continue
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values, ddof=1))
    keep = ("seed", "checkpoint", "temperature", "calibration", "ade", "fde", "kde_nll", "miss_rate",
            "epochs", "best_epoch", "train_seconds", "last_quarter_gain", "plateaued")  # fmt: skip
    out["per_seed"] = [{k: r[k] for k in keep if k in r} for r in records]
    if all("best_epoch" in r for r in records):
        gains = [r["last_quarter_gain"] for r in records if r.get("last_quarter_gain") is not None]
        out.update(best_epoch=max(r["best_epoch"] for r in records),
                   train_seconds=float(np.mean([r["train_seconds"] for r in records])),
                   last_quarter_gain=max(gains) if gains else None,
                   plateaued=all(r.get("plateaued") for r in records))  # fmt: skip
    out.update(training_seeds=len(records), spread="training seeds")
    return out


def seeded(name: str, seed: int, sep: str = " ") -> str:
    """A sweep point's job or folder name for a training seed: seed 0 keeps the one-seed sweep's
    ``name``, the others get ``<sep>s<seed>``."""
    return name if seed == 0 else f"{name}{sep}s{seed}"


def temperatures_cell(record: dict[str, Any]) -> str:
    """The sampling temperature(s) validation chose, one per training seed ("-" without any)."""
    seeds = record.get("per_seed") or [record]
    return ", ".join(f"{r['temperature']:g}" for r in seeds if "temperature" in r) or "-"


def spread(training_seeds: int) -> str:
    """What a sweep's Di-Long error bars are, in words."""
    if training_seeds > 1:
        return f"{training_seeds} training seeds a point, Di-Long's std across them"
    return "one training seed a point, std over sampling seeds only"


def convergence_cell(record: dict[str, Any]) -> str:
    """ "epochs (best), wall, plateau" of a record with `convergence` fields ("-" without them)."""
    if "epochs" not in record or "best_epoch" not in record:
        return "-"
    gain = record.get("last_quarter_gain")
    judged = "-" if gain is None else f"{100 * gain:+.1f} %" + (" plateau" if record.get("plateaued") else "")
    return f"{record['epochs']} ({record['best_epoch']}), {record['train_seconds'] / 60:.0f} min, {judged}"


def score_checkpoint(
    path: Path,
    dataset: str,
    windows: Windows,
    budget: SweepBudget,
    data_root: str | None,
    predictor: Any = None,
) -> dict[str, Any]:
    """Test ADE/FDE/KDE-NLL/miss rate (mean and std over sampling seeds) and temperature of one
    Di-Long checkpoint on ``windows`` (the evaluation's test split of ``dataset``)."""
    from predictors.dilong.training import load_checkpoint
    from predictors.evaluation import EvalConfig, evaluate

    cfg = EvalConfig(predictor="dilong", dataset=dataset, seeds=budget.seeds, samples=budget.samples,
                     checkpoint=str(path), data_root=data_root)  # fmt: skip
    scores = evaluate(cfg, progress=False, windows=windows, predictor=predictor)
    temperature = float(load_checkpoint(path)["model_config"]["temperature"])
    return {"checkpoint": str(path), "temperature": temperature, **{k: scores.get(k) for k in SCORE_KEYS}}


def convergence(metrics_csv: Path) -> dict[str, Any]:
    """Epochs, best epoch, wall seconds and the last quarter's validation gain of a run's CSV."""
    import csv

    with open(metrics_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{metrics_csv} holds no epochs")
    fde = [float(r["val_fde_m"]) for r in rows]
    px = [float(r["val_fde_px"]) for r in rows] if "val_fde_px" in rows[0] else None
    best = min(range(len(fde)), key=fde.__getitem__)
    tail = max(1, len(fde) // 4)
    before = min(fde[:-tail]) if len(fde) > tail else float("nan")
    gain = (before - min(fde[-tail:])) / before if before == before and before > 0 else None
    return {
        "epochs": len(rows),
        "best_epoch": int(rows[best]["epoch"]),
        "best_val_fde_m": fde[best],
        "train_seconds": sum(float(r["seconds"]) for r in rows),
        "last_quarter_gain": gain,
        "plateaued": gain is not None and gain < PLATEAU_GAIN,
        "val_fde_m": fde,
        "val_fde_px": px,
    }
