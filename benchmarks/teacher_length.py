"""The paper's Fig. 5 on the data present: student ADE/FDE as the teacher's observation grows.

The teacher observes t_p + t_a seconds (t_p = 5 s, the student's), so it predicts only the
remaining t_f - t_a. One ``cpu``-preset Di-Long is trained per anchor time t_a (default 0, 5, ...,
25 and 29 s; the model needs 0 <= t_a < t_f = 30, so t_p + t_a spans 5 to 34 s) on the
processed SDD long-term training windows, and its student is scored on the test split. Beside it,
measured in the same run: the student trained without distillation at the same budget, and
cv-sampled. The paper ran this on inD; ``--dataset synthetic`` (and ``--quick``) use the plaza.

    python -m benchmarks.teacher_length [--data-root R] [--out DIR] [--epochs 15] [--quick]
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

NAME = "teacher_length"
MODULE = "benchmarks.teacher_length"  # where the jobs' functions are (also when run as __main__)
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
    runner: Any = None,
    training_seeds: int = 1,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
    """(one record per anchor, the reference rows: no distillation and cv-sampled, failed jobs).

    Each training and scoring is a job (`jobs`), run by ``runner`` (default: here, one after
    another); the records keep the plan's order. A point trained with several seeds is one
    record (`pool_training_seeds`: std across the seeds).
    """
    planned = jobs(dataset, anchors, budget, data_root, runs, training_seeds)
    grid = run_jobs(planned, runs, runner, progress, "teacher length sweep")
    done = grid.results

    def pooled(name: str) -> dict[str, Any] | None:
        scored = [done[n] for n in (seeded(name, s) for s in range(training_seeds)) if n in done]
        return pool_training_seeds(scored) if scored else None

    records = []
    for anchor in anchors:
        scored = pooled(f"anchor {anchor} s")
        if scored is not None:
            records.append({"anchor_s": anchor, "teacher_obs_s": OBS_S + anchor, **scored})
    references = []
    for name, method in REFERENCES.items():
        scored = pooled(name) if name != "cv-sampled" else done.get(name)
        if scored is not None:
            references.append({"method": method, **scored})
    return records, references, grid.failed


#: Reference job name -> its row's method.
REFERENCES = {"no distillation": "Di-Long w/o distillation", "cv-sampled": "cv-sampled"}


def jobs(
    dataset: str,
    anchors: list[int],
    budget: SweepBudget,
    data_root: str | None,
    runs: Path,
    training_seeds: int = 1,
) -> list[Job]:
    """A training and a scoring job per anchor and training seed, then the no-distillation pairs
    and cv-sampled."""
    _, train_dataset = DATASETS[dataset]
    where = {"dataset": dataset, "budget": scoring(budget), "data_root": data_root}
    cpus = Resources.for_device(budget.threads, "cpu")
    planned = []
    points = [(f"anchor {a} s", f"anchor_{a}s", {"anchor": a, "distillation": "full"}) for a in anchors]
    points.append(("no distillation", "no_distillation", {"distillation": "none"}))
    # every point's seed 0 first, then seed 1 ...: a sweep stopped early has whole curves of fewer seeds
    for seed in range(training_seeds):
        for name, folder, model in points:
            point = seeded(name, seed)
            train = training_job(f"{point}: training", runs / seeded(folder, seed, "-"), train_dataset,
                                 budget, data_root, model=model, seed=seed)  # fmt: skip
            planned += [
                train,
                Job(point, f"{MODULE}:score_student", where, cpus, (train.name,), SETUP_ERRORS),
            ]
    planned.append(Job("cv-sampled", f"{MODULE}:score_cv_sampled", where, permanent=SETUP_ERRORS))
    return planned


def _test(dataset: str, budget: SweepBudget, data_root: str | None) -> Any:
    from predictors.data import catalog

    windows_of, _ = DATASETS[dataset]
    return cap(catalog.load_windows(windows_of, "long", "test", data_root), budget.max_test_windows)


def score_student(
    dataset: str, budget: dict[str, Any], data_root: str | None, inputs: dict[str, Any]
) -> dict[str, Any]:
    """The student its training job (the one input) trained, calibrated on its validation windows,
    scored on the test windows (a job)."""
    from predictors.registry import make_predictor

    scored = SweepBudget(**budget)
    (trained,) = inputs.values()
    path, fields = calibrated_point(trained["checkpoint"], scored, data_root)
    predictor = make_predictor("dilong", checkpoint=str(path))
    test = _test(dataset, scored, data_root)
    return {"checkpoint": str(path), **fields,
            **score(predictor, test, scored, data_root, dataset == "sdd")}  # fmt: skip


def score_cv_sampled(dataset: str, budget: dict[str, Any], data_root: str | None) -> dict[str, Any]:
    """cv-sampled fitted on the training windows, scored on the test windows (a job)."""
    from predictors.baselines import ConstantVelocitySampled
    from predictors.data import catalog

    scored = SweepBudget(**budget)
    windows_of, _ = DATASETS[dataset]
    train = catalog.load_windows(windows_of, "long", "train", data_root)
    predictor = ConstantVelocitySampled.fit(train.obs, train.fut, fps=1.0)
    return score(predictor, _test(dataset, scored, data_root), scored, data_root, dataset == "sdd")


def markdown(payload: dict[str, Any]) -> str:
    """Student ADE / FDE per teacher observation length, then the reference rows."""
    records, refs = payload["records"], payload["references"]
    unit = (records or refs)[0]["unit"] if (records or refs) else "m"

    def cell(r: dict, m: str) -> str:
        return f"{r[m]:.2f} +- {r[f'{m}_std']:.2f}"

    def trained(r: dict) -> list[str]:
        return [temperatures_cell(r), convergence_cell(r)]

    rows = [[f"{r['teacher_obs_s']} s", f"{r['anchor_s']} s", cell(r, "ade"), cell(r, "fde"), *trained(r)]
            for r in records]  # fmt: skip
    rows += [[r["method"], "-", cell(r, "ade"), cell(r, "fde"), *trained(r)] for r in refs]
    seeds = max((r.get("training_seeds", 1) for r in [*records, *refs]), default=1)
    spread = (f"mean over {seeds} training seeds +- the std across them (each scored over "
              f"{payload['seeds']} sampling seeds)" if seeds > 1 else
              f"mean +- std over {payload['seeds']} sampling seeds of one trained model per row")  # fmt: skip
    head = (
        f"**Student ADE / FDE vs the teacher's observation t_p + t_a** ({payload['data']}; "
        f"best of {payload['samples']}, {unit}, {spread})\n\n"
    )
    columns = [
        "teacher observes",
        "t_a",
        "ADE",
        "FDE",
        "T",
        "epochs (best), training wall, last-quarter val gain",
    ]
    return head + format_table(columns, rows, markdown=True) + "\n"


def plot(
    records: list[dict[str, Any]], references: list[dict[str, Any]], path: Path, samples: int, title: str = ""
) -> None:
    """ADE and FDE of the student against the teacher's observation, references as lines."""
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
        ax.set_title(f"{metric.upper()} vs teacher observation length")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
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
    dataset, anchors, budget, data_root, runs, runner = sweep_setup(parser, args, NAME, args.anchors, [0, 15])
    records, references, failed = run(
        dataset, anchors, budget, data_root, runs, not args.quiet, runner, args.training_seeds
    )
    if not records and not references:
        return report_failures(NAME, failed) or 1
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
        f"{OBS_S + max(anchors)} s because t_a < t_f; {spread(args.training_seeds)}",
        records=records,
        references=references,
        **({"failed_jobs": {job: str(why) for job, why in failed.items()}} if failed else {}),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    plot(records, references, args.out / f"{NAME}.png", budget.samples,
         title=f"{dataset} long term, cpu preset, {budget.epochs} epochs per anchor, "
               f"{spread(args.training_seeds)}")  # fmt: skip
    publish(args.out, NAME, payload, markdown(payload))
    return report_failures(NAME, failed)


if __name__ == "__main__":
    sys.exit(main())
