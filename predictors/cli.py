"""The ``dilong data`` and ``dilong predict`` subcommands, and the argument helpers every layer's
subcommands share (the data root, JSON objects).

Each subcommand parses its arguments and calls one package function; imports happen inside the
command so that ``dilong --help`` stays fast. The ``dilong`` command itself is assembled in
`benchmarks.cli.main`, the top layer.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from predictors.data.root import DataRoot
from predictors.tables import format_table


def add_data_root(p: argparse.ArgumentParser) -> None:
    """The ``--data-root`` option, as every subcommand that reads data spells it."""
    p.add_argument(
        "--data-root",
        default=None,
        help="folder holding sdd/, sdd_processed/, sdd_semantic/, ind/ ... (default: $DILONG_DATA_ROOT)",
    )


def json_object(text: str | None, flag: str, example: str = '{"key": 1}') -> dict[str, Any]:
    """Parse a JSON-object option (``{}`` when absent); a ValueError names ``flag`` otherwise."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{flag} must be a JSON object, e.g. '{example}': {exc}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{flag} must be a JSON object, got {type(value).__name__}")
    return value


# --------------------------------------------------------------------------- data
def cmd_data_summary(args: argparse.Namespace) -> int:
    from predictors.atomic import atomic_write_json
    from predictors.data.summary import summarize

    summary = summarize(args.dataset, DataRoot.resolve(args.data_root), progress=not args.quiet)
    classes = sorted({c for s in summary.values() for c in s["agents_by_class"]})
    rows = [
        [
            sid,
            *(s["agents_by_class"].get(c, 0) for c in classes),
            s["pedestrian_tracks"],
            s["windows_long"],
            s["windows_short"],
        ]
        for sid, s in summary.items()
    ]
    if rows:
        total = ["total", *(sum(r[1 + i] for r in rows) for i in range(len(classes)))]
        total += [sum(r[-3] or 0 for r in rows), sum(r[-2] for r in rows), sum(r[-1] for r in rows)]
        rows.append(total)
    headers = ["scene", *classes, "ped tracks", "windows long", "windows short"]
    print(f"{args.dataset}: {len(summary)} scenes")
    print(format_table(headers, rows))
    if args.json:
        atomic_write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0


# --------------------------------------------------------------------------- predict
def cmd_predict_eval(args: argparse.Namespace) -> int:
    from predictors.atomic import atomic_write_json
    from predictors.evaluation import EvalConfig, evaluate

    config = EvalConfig(
        predictor=args.predictor,
        dataset=args.dataset,
        setting=args.setting,
        split=args.split,
        samples=args.samples,
        seeds=args.seeds,
        checkpoint=args.checkpoint,
        data_root=DataRoot.resolve(args.data_root),
    )
    result = evaluate(config, progress=not args.quiet)
    print(format_eval_result(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def cmd_predict_train(args: argparse.Namespace) -> int:
    from predictors.dilong.training import DiLongTrainConfig, resolve_config, train_dilong

    explicit = {k: getattr(args, k) for k in ("epochs", "batch_size", "lr", "lr_schedule", "ema_decay")
                if getattr(args, k) is not None}  # fmt: skip
    config = DiLongTrainConfig(
        preset=args.config,
        dataset=args.dataset,
        setting=args.setting,
        out=str(args.out),
        seed=args.seed,
        data_root=DataRoot.resolve(args.data_root).config_value,
        device=args.device,
        threads=args.threads,
        max_train_windows=args.max_train_windows,
        val_max_windows=args.val_max_windows,
        model=json_object(args.model_overrides, "--model-overrides", '{"n_layers": 1}'),
        crop=json_object(args.crop_overrides, "--crop-overrides", '{"grid": 32}'),
        window=json_object(args.window_overrides, "--window-overrides", '{"pred_len": 60}'),
        **explicit,
    )
    config = resolve_config(config, explicit)
    out = train_dilong(config, resume=args.resume, progress=not args.quiet, overwrite=args.overwrite)
    best = out / "best.pt"
    if best.is_file():
        print(f"checkpoints and metrics in {out} (best: {best})")
    else:
        print(f"checkpoints and metrics in {out} (no best.pt: no epoch had a finite validation FDE)")
    return 0


def cmd_predict_calibrate(args: argparse.Namespace) -> int:
    from predictors.dilong.calibration import calibrate_temperature

    record = calibrate_temperature(
        args.checkpoint,
        args.out,
        temperatures=tuple(args.temperatures),
        seeds=args.seeds,
        data_root=DataRoot.resolve(args.data_root),
        progress=not args.quiet,
    )
    rows = [[t, f"{fde:.3f}", "<- chosen" if float(t) == record["temperature"] else ""]
            for t, fde in record["val_fde_m"].items()]  # fmt: skip
    print(f"validation: {record['windows']} windows of {', '.join(record['scenes'])}, best of "
          f"{record['samples']}, {record['seeds']} sampling seeds")  # fmt: skip
    print(format_table(["temperature", "val FDE (m)", ""], rows))
    chosen = "expectation" if record["waypoint_expectation"] else "draw"
    if record["by_waypoint"]:
        rows = [[name, f"{v['val_ade_m']:.3f}", f"{v['val_fde_m']:.3f}", "<- chosen" * (name == chosen)]
                for name, v in record["by_waypoint"].items()]  # fmt: skip
        print(f"the waypoint at temperature {record['temperature']:g}, chosen by validation ADE:")
        print(format_table(["waypoint", "val ADE (m)", "val FDE (m)", ""], rows))
    print(f"wrote {args.out} (temperature {record['temperature_before']:g} -> {record['temperature']:g}, "
          f"waypoint {chosen})")  # fmt: skip
    return 0


def format_eval_result(result: dict) -> str:
    """The table `dilong predict eval` prints: metrics with mean +- std over seeds."""

    def cell(metric: str) -> str:
        mean, std = result.get(metric), result.get(f"{metric}_std")
        if mean is None:
            return "n/a"
        return f"{mean:.3f} +- {std:.3f}"

    unit = result["unit"]
    headers = [
        "predictor",
        f"ADE ({unit})",
        f"FDE ({unit})",
        f"KDE-NLL ({unit})",
        f"miss rate (>{result['miss_threshold']:g} {unit})",
        "agents",
    ]
    row = [
        result["predictor"],
        cell("ade"),
        cell("fde"),
        cell("kde_nll"),
        cell("miss_rate"),
        result["n_agents"],
    ]
    if unit == "px":
        headers[4:4] = ["ADE (m)", "FDE (m)"]
        row[4:4] = [cell("ade_m"), cell("fde_m")]
    title = (
        f"{result['dataset']} {result['setting']}-term {result['split']} split, best of {result['samples']}, "
        f"{result['seeds']} seeds"
    )
    notes = []
    if result.get("kde_nll") is None:
        notes.append("KDE-NLL is undefined for a deterministic predictor (all samples equal)")
    if "fitted_on" in result:
        notes.append(f"noise scales fitted on: {result['fitted_on'] or 'nothing (published defaults)'}")
    return "\n".join([title, format_table(headers, [row]), *notes])


# --------------------------------------------------------------------------- parsers
def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``data`` and ``predict`` to the ``dilong`` command's subparsers."""
    data = sub.add_parser("data", help="inspect datasets").add_subparsers(dest="action", required=True)
    p = data.add_parser("summary", help="per-scene agents by class, pedestrian tracks and window counts")
    add_data_root(p)
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "sdd-processed", "ind", "eth-ucy", "synthetic"],
        help="which dataset to summarise (default: sdd)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data_summary)

    predict = sub.add_parser("predict", help="evaluate forecasters").add_subparsers(
        dest="action", required=True
    )
    p = predict.add_parser("eval", help="best-of-K ADE/FDE, KDE-NLL and miss rate on the literature's splits")
    p.add_argument("--predictor", required=True, help="cv, cv-sampled, linear, oracle, dilong")
    p.add_argument(
        "--checkpoint", default=None, help="model weights (dilong) or fitted parameters (cv-sampled)"
    )
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "ind", "synthetic"],
        help="sdd = the processed SDD splits; synthetic = the embedded plaza (no data needed)",
    )
    p.add_argument(
        "--setting", default="long", choices=["long", "short"], help="long: 1 fps 5+30; short: 2.5 fps 8+12"
    )
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    add_data_root(p)
    p.add_argument("--samples", type=int, default=20, help="K of best-of-K (default 20)")
    p.add_argument("--seeds", type=int, default=3, help="sampling runs; mean and std over them (default 3)")
    p.add_argument("--json", type=Path, default=None, help="also write the result record to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predict_eval)
    p = predict.add_parser("train", help="train the Di-Long teacher/student pair on the processed SDD splits")
    p.add_argument(
        "--config",
        default="cpu",
        choices=["cpu", "cpu-v1", "paper"],
        help="size preset (default: cpu; cpu-v1: cpu before its long-term crops looked ahead)",
    )
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "sdd-raw", "ind", "synthetic"],
        help="sdd: the processed splits (default); sdd-raw / ind / synthetic: windows cut from scenes",
    )
    p.add_argument("--setting", default="long", choices=["long", "short"])
    add_data_root(p)
    p.add_argument(
        "--window-overrides",
        default=None,
        help="WindowConfig fields as JSON for sdd-raw/ind/synthetic, e.g. '{\"pred_len\": 60}'",
    )
    p.add_argument(
        "--out", type=Path, default=Path("runs/dilong"), help="output folder (default: runs/dilong)"
    )
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--lr", type=float, default=None, help="default: the preset's")
    p.add_argument(
        "--lr-schedule", choices=("constant", "cosine"), default=None,
        help="constant, or cosine decay to 1%% of --lr by the last epoch (default: the preset's)",
    )  # fmt: skip
    p.add_argument(
        "--ema-decay", type=float, default=None,
        help="validate and keep an exponential moving average of the weights, e.g. 0.999 (default: none)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--resume", action="store_true", help="continue from OUT/last.pt exactly (with the run's settings)"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in OUT (default: refuse a non-empty OUT)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument(
        "--model-overrides", default=None, help="DiLongConfig fields as JSON, e.g. '{\"n_layers\": 1}'"
    )
    p.add_argument("--crop-overrides", default=None, help="CropSpec fields as JSON, e.g. '{\"grid\": 32}'")
    p.add_argument(
        "--max-train-windows", type=int, default=None, help="use only the first N training windows"
    )
    p.add_argument("--val-max-windows", type=int, default=512, help="validation subset size (default 512)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predict_train)
    p = predict.add_parser(
        "calibrate",
        help="choose a Di-Long checkpoint's sampling temperature and waypoint draw on its validation windows",
    )
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by `dilong predict train`")
    p.add_argument("--out", required=True, type=Path, help="where the calibrated copy is written")
    p.add_argument("--temperatures", type=float, nargs="+", default=[0.5, 0.7, 1.0, 1.3, 1.8])
    p.add_argument("--seeds", type=int, default=3, help="sampling seeds per temperature (default 3)")
    add_data_root(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predict_calibrate)
