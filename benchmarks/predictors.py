"""The paper's Tables I-IV protocol on the data present: methods x {ADE, FDE, KDE-NLL, miss rate}.

Writes ``predictors.json``, ``predictors.md`` and ``predictors_fde.png`` into ``--out``. Rows: the
baselines (cv, cv-sampled fitted on train, linear) and every Di-Long checkpoint given with
``--dilong NAME=PATH`` (default: the shipped long-term one), mean +- std over ``--seeds``; next to
them the paper's published rows, labelled as quoted. ``--dilong NAME=P1,P2,P3`` names one method
trained with several seeds: its row is the mean over the checkpoints and the std across them
(each checkpoint scored with ``--seeds`` sampling runs; the record keeps every checkpoint's own
scores). ``--quick`` evaluates one seed on the embedded plaza (no data needed), for CI.

    python -m benchmarks.predictors [--data-root R] [--out benchmarks/results] [--seeds 3] [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.machine import add_io_arguments, machine_info, publish, save_figure
from predictors.data.root import DataRoot
from predictors.tables import format_table

NAME = "predictors"
#: Published rows (Das et al., SDD tables; pixels), quoted, not measured here.
PAPER_ROWS = {
    ("sdd", "long"): [
        ("Y-Net (paper, quoted)", 46.00, 77.45, 11.23, 0.26),
        ("Goal-SAR (paper, quoted)", 53.08, 79.26, 11.53, 0.31),
        ("Di-Long w/o distillation (paper, quoted)", 48.92, 76.31, 10.93, 0.34),
        ("Di-Long (paper, quoted)", 48.21, 72.41, 10.85, 0.28),
    ],
    ("sdd", "short"): [
        ("Y-Net (paper, quoted)", 8.25, 12.10, 8.22, 0.25),
        ("Goal-SAR (paper, quoted)", 7.98, 12.21, 7.93, 0.23),
        ("Di-Long (paper, quoted)", 7.43, 12.07, 7.85, 0.20),
    ],
}
BASELINES = ("cv", "cv-sampled", "linear")


def pool_checkpoints(results: list[dict]) -> dict:
    """One record from the results of several checkpoints of a method (training seeds).

    Each metric is the mean of the checkpoints' means and its ``_std`` the standard deviation
    across them (ddof 1, as `benchmarks.sweeps.pool_training_seeds` pools a sweep's seeds);
    ``per_checkpoint`` keeps each one's scores (with their sampling std).
    """
    from predictors.evaluation import METRICS, mean_and_std

    if len(results) == 1:
        return results[0]
    pooled = {k: v for k, v in results[0].items() if k not in METRICS and not k.endswith("_std")}
    pooled["checkpoint"] = [r["checkpoint"] for r in results]
    pooled["training_seeds"] = len(results)
    pooled.update(mean_and_std(results, ddof=1))
    pooled["per_checkpoint"] = [
        {"checkpoint": r["checkpoint"], **{k: r.get(k) for m in METRICS for k in (m, f"{m}_std")}}
        for r in results
    ]
    return pooled


def run(
    datasets: list[str], settings: list[str], seeds: int, data_root: str | None, dilong: dict[str, list[str]]
) -> list[dict]:
    """One record per (dataset, setting, method): measured rows, then quoted rows.

    A dataset/setting without test windows under the data root is skipped with a printed note;
    Di-Long checkpoints (trained on SDD) are scored on SDD only.
    """
    from predictors.data.errors import DataNotFoundError
    from predictors.evaluation import SETTINGS, EvalConfig, evaluate, fits_setting, load_eval_windows
    from predictors.registry import make_predictor

    records = []
    for dataset in datasets:
        for setting in settings:
            try:
                windows = load_eval_windows(EvalConfig(dataset=dataset, setting=setting, data_root=data_root))
            except DataNotFoundError as exc:
                print(f"skipping {dataset} {setting}-term: {exc}")
                continue
            # label -> [(predictor name, checkpoint, the predictor when already built)]
            methods = {m: [(m, None, None)] for m in BASELINES}
            for label, paths in dilong.items() if dataset in ("sdd", "synthetic") else ():
                try:
                    built = [(path, make_predictor("dilong", checkpoint=path)) for path in paths]
                except (FileNotFoundError, ValueError) as exc:
                    print(f"skipping {label}: {exc}")
                    continue
                fits = [fits_setting(predictor, SETTINGS[setting]) for _, predictor in built]
                if any(fits) and not all(fits):
                    raise ValueError(f"{label}: its checkpoints {paths} are not all for the same setting")
                if all(fits):
                    methods[label] = [("dilong", path, predictor) for path, predictor in built]
            for label, runs in methods.items():
                results = []
                for name, checkpoint, built in runs:
                    cfg = EvalConfig(predictor=name, dataset=dataset, setting=setting, seeds=seeds,
                                     checkpoint=checkpoint, data_root=data_root)  # fmt: skip
                    results.append(evaluate(cfg, progress=False, windows=windows, predictor=built))
                records.append({"method": label, "quoted": False, **pool_checkpoints(results)})
            for label, ade, fde, nll, mr in PAPER_ROWS.get((dataset, setting), []):
                quoted = {"ade": ade, "fde": fde, "kde_nll": nll, "miss_rate": mr, "unit": "px"}
                records.append(
                    {"method": label, "quoted": True, "dataset": dataset, "setting": setting, **quoted}
                )
    return records


def _has_ind(data_root: str) -> bool:
    """Whether the data root holds inD recordings (then their rows join SDD's)."""
    from predictors.data import catalog
    from predictors.data.errors import DataError

    try:
        return bool(catalog.list_scenes("ind", data_root))
    except (DataError, FileNotFoundError):
        return False


def markdown(payload: dict) -> str:
    """One table per dataset and setting; quoted rows in italics."""
    records = payload["records"]
    out = []
    for key in dict.fromkeys((r["dataset"], r["setting"]) for r in records):
        rows = [r for r in records if (r["dataset"], r["setting"]) == key]
        unit = rows[0]["unit"]
        pooled = [r["method"] for r in rows if r.get("training_seeds")]
        across = f"; {', '.join(pooled)}: over training seeds" if pooled else ""
        out.append(
            f"**{key[0]} {key[1]}-term** (best of 20; {unit}; mean +- std over sampling seeds{across})\n"
        )

        def cell(r: dict, m: str) -> str:
            v = r.get(m)
            if v is None:
                return "-"
            std = r.get(f"{m}_std")
            return f"{v:.2f}" + (f" +- {std:.2f}" if std is not None and not r["quoted"] else "")

        table = [[f"*{r['method']}*" if r["quoted"] else r["method"], *(cell(r, m) for m in
                  ("ade", "fde", "kde_nll", "miss_rate"))] for r in rows]  # fmt: skip
        out.append(format_table(["method", "ADE", "FDE", "KDE-NLL", "miss rate"], table, markdown=True))
        out.append("")
    return "\n".join(out)


def plot(records: list[dict], path: Path) -> None:
    """FDE bars, one panel per dataset and setting stacked vertically so long method names keep
    their room; measured rows in blue with the seed spread as error bars, quoted ones in grey,
    each bar labelled with its value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    groups = list(dict.fromkeys((r["dataset"], r["setting"]) for r in records))
    sizes = [sum((r["dataset"], r["setting"]) == key for r in records) for key in groups]
    fig, axes = plt.subplots(
        len(groups), 1, figsize=(9.5, 1.2 + 0.34 * sum(sizes) + 0.9 * len(groups)), squeeze=False,
        gridspec_kw={"height_ratios": sizes},
    )  # fmt: skip
    for ax, key in zip(axes[:, 0], groups, strict=True):
        rows = [r for r in records if (r["dataset"], r["setting"]) == key]
        colours = ["#bbbbbb" if r["quoted"] else "#3b78c4" for r in rows]
        errors = [0.0 if r["quoted"] else (r.get("fde_std") or 0.0) for r in rows]
        bars = ax.barh([r["method"] for r in rows], [r["fde"] for r in rows], color=colours)
        spread = [i for i, e in enumerate(errors) if e > 0]  # no zero-width caps on single runs
        if spread:
            ax.errorbar([rows[i]["fde"] for i in spread], spread, xerr=[errors[i] for i in spread],
                        fmt="none", ecolor="black", elinewidth=1, capsize=3)  # fmt: skip
        top = max(r["fde"] + e for r, e in zip(rows, errors, strict=True))
        for bar, r, e in zip(bars, rows, errors, strict=True):
            ax.text(r["fde"] + e + top * 0.01, bar.get_y() + bar.get_height() / 2, f"{r['fde']:.1f}",
                    va="center", fontsize=8)  # fmt: skip
        ax.set_xlim(0, top * 1.12)
        ax.invert_yaxis()
        ax.tick_params(axis="y", labelsize=8.5)
        samples, unit = rows[0].get("samples", 20), rows[0]["unit"]
        ax.set_xlabel(f"FDE, best of {samples} samples ({unit}); lower is better")
        ax.set_title(f"{key[0].upper()} {key[1]}-term test", loc="left", fontsize=11)
    axes[0, 0].legend(
        handles=[Patch(color="#3b78c4", label="measured here (bar: mean, line: std over seeds)"),
                 Patch(color="#bbbbbb", label="quoted from the papers")],
        loc="lower right", fontsize=8, framealpha=0.9,
    )  # fmt: skip
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_io_arguments(parser)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--settings", nargs="+", default=["long", "short"], choices=["long", "short"])
    parser.add_argument(
        "--dilong",
        action="append",
        default=None,
        metavar="NAME=PATH",
        help="a Di-Long checkpoint to evaluate, or several comma-separated ones of one method trained "
        "with different seeds (repeatable; default: the shipped one)",
    )
    parser.add_argument("--quick", action="store_true", help="one seed on the embedded plaza (for CI)")
    parser.add_argument("--quiet", action="store_true", help="accepted for the suite; this script has no bar")
    args = parser.parse_args(argv)
    from predictors.dilong.serving import DEFAULT_CHECKPOINT

    bad = [item for item in args.dilong or [] if "=" not in item]
    if bad:
        parser.error(f"--dilong expects NAME=PATH, got {bad[0]!r}")
    dilong = {}
    for item in args.dilong or []:
        label, paths = item.split("=", 1)
        dilong[label] = [p for p in paths.split(",") if p]
    if args.dilong is None and DEFAULT_CHECKPOINT.is_file():
        dilong = {"Di-Long cpu (shipped)": [str(DEFAULT_CHECKPOINT)]}
    data_root = DataRoot.resolve(args.data_root).config_value
    if args.quick:
        datasets, settings, seeds = ["synthetic"], ["long"], 1
    else:
        if not data_root:
            parser.error("no data root: pass --data-root or set DILONG_DATA_ROOT (or use --quick)")
        datasets, settings, seeds = (
            ["sdd", *(["ind"] if _has_ind(data_root) else [])],
            args.settings,
            args.seeds,
        )
    records = run(datasets, settings, seeds, data_root, dilong)
    if not records:
        print(
            f"no test windows for {datasets} x {settings} under {data_root}: nothing to report",
            file=sys.stderr,
        )
        return 2
    data = "the embedded plaza (synthetic:plaza-5 test windows)" if args.quick else (
        "processed SDD test splits: Y-Net long-term windows and TrajNet short-term windows"
        + ("; inD test recordings 00-06" if "ind" in datasets else ""))  # fmt: skip
    payload = {
        "benchmark": NAME,
        "quick": args.quick,
        "machine": machine_info(),
        "data": data,
        "seeds": seeds,
        "plots": ["predictors_fde.png"],
        "differs_from_paper": "Di-Long rows are checkpoints trained on this machine (each record names its "
        "checkpoint; the shipped ones: the cpu preset, 32 x 32 crops around the agent, in the long term "
        "centred 16 m ahead of it), not the paper's 500 epochs at 256 x 256 on a GPU; the SDD test split "
        "holds the videos present in the shared data",
        "records": records,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    plot(records, args.out / "predictors_fde.png")
    publish(args.out, NAME, payload, markdown(payload))
    return 0


if __name__ == "__main__":
    sys.exit(main())
