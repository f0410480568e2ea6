"""``dilong bench all``: every suite benchmark in turn, one progress display, then the README.

Each benchmark runs in its own process (``python -m benchmarks.<name>`` with ``--out``,
``--data-root`` and ``--quick``), so peak-memory and cold-cache figures are its own; one that
fails is reported (its exit status and the end of its output in ``suite.json``) and the others
still run. With ``--readme`` the Results section is re-rendered from the JSON afterwards; a
benchmark whose last run failed is marked there. ``--quick`` writes to ``<out>/quick`` so CI-sized
runs never overwrite results.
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


def run_suite(
    out: Path,
    quick: bool = False,
    data_root: str | None = None,
    only: list[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the chosen benchmarks (all by default); returns (and writes) the ``suite.json`` record."""
    names = list(only or BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; the suite has {list(BENCHMARKS)}")
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    bar = tqdm(names, desc="benchmarks", unit="benchmark", disable=not progress)
    for name in bar:
        bar.set_postfix(running=name)
        argv = ["--out", str(out), "--quiet"] + (["--quick"] if quick else [])
        if data_root:
            argv += ["--data-root", data_root]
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
    record = {"quick": quick, "machine": machine_info(), "runs": runs}
    atomic_write_json(out / "suite.json", record)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dilong bench all", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="results folder")
    parser.add_argument("--quick", action="store_true", help="CI-sized budgets (not results), into OUT/quick")
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--only", nargs="+", default=None, choices=BENCHMARKS, help="a subset")
    parser.add_argument("--readme", type=Path, default=None, help="re-render this README's Results section")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    out = args.out / "quick" if args.quick else args.out
    data_root = DataRoot.resolve(args.data_root).config_value
    record = run_suite(out, args.quick, data_root, args.only, progress=not args.quiet)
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
