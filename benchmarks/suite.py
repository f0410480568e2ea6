"""``dilong bench all``: every suite benchmark in turn, one progress display, then the README.

Each benchmark runs in its own process (``python -m benchmarks.<name>`` with ``--out``,
``--data-root`` and ``--quick``), so peak-memory and cold-cache figures are its own; one that
fails is reported (its exit status and the end of its output in ``suite.json``) and the others
still run. With ``--readme`` the Results section is re-rendered from the JSON afterwards; a
benchmark whose last run failed is marked there. ``--quick`` writes to ``<out>/quick`` so CI-sized
runs never overwrite results.

``--backend ray`` runs the grid-shaped benchmarks' jobs (`GRIDS`: their trainings and
evaluations, `benchmarks.grid`) on Ray: without ``--address`` one local Ray instance is started
for them (and stopped before the throughput measurements), with it the jobs go to that cluster.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from benchmarks.machine import machine_info
from benchmarks.readme import SECTIONS
from predictors.atomic import atomic_write_json
from predictors.data.root import DataRoot

BENCHMARKS: tuple[str, ...] = tuple(SECTIONS)
#: The benchmarks made of independent jobs, which take --backend / --address / --retries.
GRIDS: tuple[str, ...] = ("tradeoff", "ablation", "horizon", "teacher_length", "navigation")


def run_suite(
    out: Path,
    quick: bool = False,
    data_root: str | None = None,
    only: list[str] | None = None,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    retries: int | None = None,
) -> dict[str, Any]:
    """Run the chosen benchmarks (all by default); returns (and writes) the ``suite.json`` record.

    ``backend="ray"``: the `GRIDS` benchmarks send their jobs to the Ray cluster at ``address``,
    or to one Ray instance started here for them (`benchmarks.grid.runners.RayRunner`).
    """
    names = list(only or BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; the suite has {list(BENCHMARKS)}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if backend == "ray":
        from benchmarks.grid.runners import import_ray

        import_ray()  # a missing Ray is one sentence before anything runs
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    last_grid = max((i for i, n in enumerate(names) if n in GRIDS), default=-1) if backend == "ray" else -1
    cluster = _Cluster(address)
    bar = tqdm(names, desc="benchmarks", unit="benchmark", disable=not progress)
    for i, name in enumerate(bar):
        bar.set_postfix(running=name)
        argv = ["--out", str(out), "--quiet"] + (["--quick"] if quick else [])
        if data_root:
            argv += ["--data-root", data_root]
        if name in GRIDS and i <= last_grid:
            argv += ["--backend", "ray", "--address", cluster.address()]
            argv += [] if retries is None else ["--retries", str(retries)]
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", f"benchmarks.{name}", *argv], capture_output=True, text=True
        )
        seconds = round(time.perf_counter() - t0, 1)
        status = "ok" if done.returncode == 0 else "failed"
        error = None
        if done.returncode:
            last = [line for line in done.stderr.splitlines() if line.strip()]
            error = f"exit status {done.returncode}" + (f": {last[-1]}" if last else "")
        runs.append({"benchmark": name, "status": status, "seconds": seconds, "error": error,
                     "output": done.stdout[-4000:], "stderr": done.stderr[-4000:]})  # fmt: skip
        tqdm.write(f"{name:15s} {status:6s} {seconds:8.1f} s" + (f"  ({error})" if error else ""))
        if i == last_grid:
            cluster.close()  # the throughput figures are measured without Ray's processes beside them
    cluster.close()
    record = {"quick": quick, "machine": machine_info(), "backend": backend, "runs": runs}
    atomic_write_json(out / "suite.json", record)
    return record


class _Cluster:
    """The Ray cluster the suite's grid benchmarks connect to: ``address``, or a local instance
    started on first use (and stopped by `close`)."""

    def __init__(self, address: str | None) -> None:
        self._address, self._ray = address, None

    def address(self) -> str:
        if self._address is None:
            from benchmarks.grid.runners import LOCAL_OBJECT_STORE, import_ray, ray_init_kwargs

            self._ray = import_ray()
            self._ray.init(**ray_init_kwargs(None, None, LOCAL_OBJECT_STORE))
            self._address = self._ray.get_runtime_context().gcs_address
        return self._address

    def close(self) -> None:
        if self._ray is not None:
            self._ray.shutdown()
            self._ray, self._address = None, None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dilong bench all", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        parser.error(str(exc))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="results folder")
    parser.add_argument("--quick", action="store_true", help="CI-sized budgets (not results), into OUT/quick")
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--only", nargs="+", default=None, choices=BENCHMARKS, help="a subset")
    parser.add_argument("--readme", type=Path, default=None, help="re-render this README's Results section")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from benchmarks.grid import add_backend_arguments

    add_backend_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from benchmarks.grid.runners import RAY_MISSING, ray_installed

    if args.address is not None and args.backend != "ray":
        raise ValueError("--address names a Ray cluster: pass it with --backend ray")
    if args.retries < 0:
        raise ValueError(f"--retries must be at least 0, got {args.retries}")
    if args.backend == "ray" and not ray_installed():
        raise ValueError(RAY_MISSING)
    out = args.out / "quick" if args.quick else args.out
    data_root = DataRoot.resolve(args.data_root).config_value
    record = run_suite(out, args.quick, data_root, args.only, progress=not args.quiet, backend=args.backend,
                       address=args.address, retries=args.retries)  # fmt: skip
    failed = [r["benchmark"] for r in record["runs"] if r["status"] != "ok"]
    if args.readme is not None:
        from benchmarks import readme

        readme.main(["--results", str(out), "--readme", str(args.readme)])
    print(
        f"results in {out}" + (f"; FAILED: {', '.join(failed)} (see {out / 'suite.json'})" if failed else "")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
