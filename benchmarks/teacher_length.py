"""The paper's Fig. 5 on the data present: student ADE/FDE as the teacher's observation grows.

The teacher observes t_p + t_a seconds (t_p = 5 s, the student's), so it predicts only the
remaining t_f - t_a. One ``cpu``-preset Di-Long is trained per anchor time t_a (default 0, 5, ...,
25 and 29 s; the model needs 0 <= t_a < t_f = 30, so t_p + t_a spans 5 to 34 s) on the
processed SDD long-term training windows, and its student is scored on the test split. Beside it,
measured in the same run: the student trained without distillation at the same budget, and
cv-sampled. The paper ran this on inD; ``--dataset synthetic`` (and ``--quick``) use the plaza.

    python -m benchmarks.teacher_length [--data-root R] [--out DIR] [--epochs 15] [--quick]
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

NAME = "teacher_length"
OBS_S = 5  # t_p of the long-term protocol
PRED_S = 30  # t_f of the long-term protocol
#: benchmark dataset -> (catalog dataset of the windows, Di-Long training dataset)
DATASETS = {"sdd": ("sdd-processed", "sdd"), "synthetic": ("synthetic", "synthetic")}


def run(
    dataset: str,
    anchors: list[int],
    budget: SweepBudget,
    data_root: str | None,
    runs: Path,
    progress: bool = True,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(one record per anchor, the reference rows: no distillation and cv-sampled)."""
    from predictors.baselines import ConstantVelocitySampled
    from predictors.data import catalog
    from predictors.registry import make_predictor

    windows_of, train_dataset = DATASETS[dataset]
    pixels = dataset == "sdd"
    test = cap(catalog.load_windows(windows_of, "long", "test", data_root), budget.max_test_windows)
    records, references = [], []
    with tqdm(total=len(anchors) + 2, desc="teacher length sweep", disable=not progress, unit="run") as bar:
        for anchor in anchors:
            bar.set_postfix(teacher_s=OBS_S + anchor)
            best = train_point(runs / f"anchor_{anchor}s", train_dataset, budget, data_root,
                               model={"anchor": anchor, "distillation": "full"})  # fmt: skip
            predictor = make_predictor("dilong", checkpoint=str(best))
            records.append({"anchor_s": anchor, "teacher_obs_s": OBS_S + anchor, "checkpoint": str(best),
                            **score(predictor, test, budget, data_root, pixels)})  # fmt: skip
            bar.update(1)
        bar.set_postfix(reference="no distillation")
        best = train_point(runs / "no_distillation", train_dataset, budget, data_root,
                           model={"distillation": "none"})  # fmt: skip
        predictor = make_predictor("dilong", checkpoint=str(best))
        references.append({"method": "Di-Long w/o distillation", "checkpoint": str(best),
                           **score(predictor, test, budget, data_root, pixels)})  # fmt: skip
        bar.update(1)
        bar.set_postfix(reference="cv-sampled")
        train = catalog.load_windows(windows_of, "long", "train", data_root)
        predictor = ConstantVelocitySampled.fit(train.obs, train.fut, fps=1.0)
        references.append({"method": "cv-sampled", **score(predictor, test, budget, data_root, pixels)})
        bar.update(1)
    return records, references


def markdown(payload: dict[str, Any]) -> str:
    """Student ADE / FDE per teacher observation length, then the reference rows."""
    records, refs = payload["records"], payload["references"]
    unit = (records or refs)[0]["unit"] if (records or refs) else "m"

    def cell(r: dict, m: str) -> str:
        return f"{r[m]:.2f} +- {r[f'{m}_std']:.2f}"

    rows = [
        [f"{r['teacher_obs_s']} s", f"{r['anchor_s']} s", cell(r, "ade"), cell(r, "fde")] for r in records
    ]
    rows += [[r["method"], "-", cell(r, "ade"), cell(r, "fde")] for r in refs]
    head = (
        f"**Student ADE / FDE vs the teacher's observation t_p + t_a** ({payload['data']}; "
        f"best of {payload['samples']}, {unit}, mean +- std over {payload['seeds']} sampling seeds of one "
        "trained model per row)\n\n"
    )
    return head + format_table(["teacher observes", "t_a", "ADE", "FDE"], rows, markdown=True) + "\n"


def plot(records: list[dict[str, Any]], references: list[dict[str, Any]], path: Path, samples: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    xs = [r["teacher_obs_s"] for r in records]
    unit = (records or references)[0]["unit"]
    for ax, metric in zip(axes, ("ade", "fde"), strict=True):
        ax.errorbar(xs, [r[metric] for r in records], yerr=[r[f"{metric}_std"] for r in records],
                    marker="o", capsize=3, label="Di-Long student")  # fmt: skip
        for ref, style in zip(references, ("--", ":"), strict=False):
            ax.axhline(ref[metric], linestyle=style, color="grey", label=ref["method"])
        ax.set_xlabel("teacher observation t_p + t_a (s)")
        ax.set_ylabel(f"{metric.upper()}, best of {samples} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sweep_arguments(parser, DATASETS, "anchor")
    parser.add_argument("--anchors", type=int, nargs="+", default=[0, 5, 10, 15, 20, 25, 29],
                        help="anchor times t_a in seconds, each in [0, 30)")  # fmt: skip
    args = parser.parse_args(argv)
    bad = [a for a in args.anchors if not 0 <= a < PRED_S]
    if bad:
        parser.error(f"--anchors must lie in [0, {PRED_S}) s (the teacher must predict something); got {bad}")
    dataset, anchors, budget, data_root, runs = sweep_setup(parser, args, NAME, args.anchors, [0, 15])
    records, references = run(dataset, anchors, budget, data_root, runs, not args.quiet)
    data = {"sdd": "processed SDD long-term windows (Y-Net split)", "synthetic": "the embedded plaza"}[
        dataset
    ]
    payload = sweep_payload(
        NAME,
        args,
        dataset,
        budget,
        data=data,
        differs_from_paper="the paper uses inD and 500 epochs; here "
        f"{dataset} with the cpu preset for {budget.epochs} epochs per anchor; t_p + t_a ends at "
        f"{OBS_S + max(anchors)} s because t_a < t_f; std over sampling seeds only",
        records=records,
        references=references,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    plot(records, references, args.out / f"{NAME}.png", budget.samples)
    publish(args.out, NAME, payload, markdown(payload))
    return 0


if __name__ == "__main__":
    sys.exit(main())
