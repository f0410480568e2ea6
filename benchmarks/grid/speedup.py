"""The speed-up of the Ray backend over the local runner on this machine, for one small real grid.

The grid is a seeds sweep of the embedded plaza: ``--trainings`` tiny Di-Long trainings (the
quick sweep model, ``--epochs`` epochs of ``--windows`` windows, seeds 0, 1, ...), each followed
by the scoring of its student. It runs with the local runner, then (in the same folder, from
scratch) on a Ray instance started here with one CPU a core; both times are printed, the Ray one
with and without starting Ray, with their ratio and whether the results are identical.

    python -m benchmarks.grid.speedup [--trainings 4] [--epochs 2] [--windows 96]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def grid(folder: Path, trainings: int, epochs: int, windows: int) -> list[Any]:
    """``trainings`` (training, scoring) job pairs of the plaza, seeds 0, 1, ..."""
    from benchmarks.grid import Job, Resources
    from benchmarks.sweeps import SweepBudget, scoring, training_job

    quick = SweepBudget.quick()
    budget = SweepBudget(epochs=epochs, max_train_windows=windows, max_test_windows=48, val_max_windows=8,
                         seeds=1, samples=5, model=quick.model)  # fmt: skip
    where = {"dataset": "synthetic", "budget": scoring(budget), "data_root": None}
    jobs = []
    for seed in range(trainings):
        train = training_job(
            f"seed {seed}: training", folder / f"seed_{seed}", "synthetic", budget, None, seed=seed
        )
        jobs += [train, Job(f"seed {seed}", "benchmarks.teacher_length:score_student", where, Resources(),
                            after=(train.name,))]  # fmt: skip
    return jobs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trainings", type=int, default=4, help="Di-Long trainings (each then scored)")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--windows", type=int, default=96, help="training windows of each")
    args = parser.parse_args(argv)
    if min(args.trainings, args.epochs, args.windows) < 1:
        parser.error("--trainings, --epochs and --windows must be at least 1")
    from benchmarks.grid import LocalRunner, RayRunner, run_grid
    from benchmarks.grid.runners import LOCAL_OBJECT_STORE, import_ray, ray_init_kwargs
    from benchmarks.machine import describe_machine, machine_info
    from predictors.data import catalog

    try:
        ray = import_ray()
    except RuntimeError as exc:
        parser.error(str(exc))
    for split in ("train", "val", "test"):  # a warm window cache for both runs
        catalog.load_windows("synthetic", "long", split, None)
    machine = machine_info()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"grid: {args.trainings} Di-Long trainings ({args.epochs} epochs of {args.windows} plaza windows, "
          f"seeds 0-{args.trainings - 1}), each then scored; 1 CPU a job")  # fmt: skip
    print(f"machine: {describe_machine(machine)}; load average {load:.1f} before the runs")
    with tempfile.TemporaryDirectory(prefix="grid-speedup-") as tmp:
        folder = Path(tmp) / "runs"
        t0 = time.perf_counter()
        local = run_grid(
            grid(folder, args.trainings, args.epochs, args.windows), LocalRunner(), progress=False
        )
        local_s = time.perf_counter() - t0
        shutil.rmtree(folder)
        t0 = time.perf_counter()
        ray.init(**ray_init_kwargs(None, machine["cores"], LOCAL_OBJECT_STORE))
        start_s = time.perf_counter() - t0
        try:
            remote = run_grid(
                grid(folder, args.trainings, args.epochs, args.windows), RayRunner(), progress=False
            )
        finally:
            ray_s = time.perf_counter() - t0
            ray.shutdown()
    n = len(local.order)
    same = not local.failed and not remote.failed and local.results == remote.results
    print(f"local runner: {n} jobs in {local_s:.1f} s")
    print(f"ray runner:   {n} jobs in {ray_s:.1f} s ({start_s:.1f} s starting Ray with "
          f"{machine['cores']} CPUs, then {ray_s - start_s:.1f} s)")  # fmt: skip
    print(f"speed-up: {local_s / ray_s:.2f}x ({local_s / (ray_s - start_s):.2f}x once Ray is up); "
          f"results identical: {'yes' if same else 'NO'}")  # fmt: skip
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
