"""Cold and warm load of all SDD data: parse + window every raw video and every processed split.

Each phase runs in its own process so its peak memory (max RSS) is its own. Cold starts from an
empty cache; warm reuses the cache the cold phase wrote. Targets (issue: foundation): cold <= 20 s,
warm <= 1 s on the 2-core development machine.

    python -m benchmarks.data_loading [--data-root R] [--json PATH] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.machine import peak_rss_mb
from predictors.atomic import atomic_write_json

TARGETS_S = {"cold": 20.0, "warm": 1.0}


def load_everything(data_root: Path, cache_dir: Path) -> dict:
    """Every window of raw SDD (long + short, all videos) and of the processed splits."""
    from predictors.data import catalog, sdd_processed
    from predictors.data.cache import ArrayCache
    from predictors.data.windows import WindowConfig

    cache = ArrayCache(cache_dir)
    counts: dict[str, int] = {}
    t0 = time.perf_counter()
    for setting in ("long", "short"):
        config = WindowConfig.preset(setting)
        total = 0
        for scene_id in catalog.list_scenes("sdd", data_root):
            total += len(catalog.load_scene_windows(scene_id, config, data_root, cache))
        counts[f"sdd_raw_{setting}"] = total
        for source in sdd_processed.available_splits(data_root, setting):
            splits = ("test",) if source == "test" else ("train", "val")
            counts[f"sdd_processed_{setting}_{source}"] = sum(
                len(catalog.processed_windows(data_root, setting, split, cache=cache)) for split in splits
            )
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "windows": counts}


def _phase(args: argparse.Namespace) -> int:
    result = load_everything(Path(args.data_root), Path(args.cache_dir))
    result["max_rss_mb"] = peak_rss_mb()
    print(json.dumps(result))
    return 0


def _run_phase(data_root: Path, cache_dir: Path) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.data_loading", "--phase", "--data-root", str(data_root),
           "--cache-dir", str(cache_dir)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark phase failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument(
        "--repeats", type=int, default=3, help="cold/warm pairs to run; the median is reported"
    )
    parser.add_argument("--phase", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    from predictors.data.root import resolve_data_root

    args.data_root = str(resolve_data_root(args.data_root))
    if args.phase:
        return _phase(args)
    runs: dict[str, list[dict]] = {"cold": [], "warm": []}
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="dilong-bench-cache-") as tmp:
            runs["cold"].append(_run_phase(Path(args.data_root), Path(tmp)))
            runs["warm"].append(_run_phase(Path(args.data_root), Path(tmp)))
    out = {"data_root": args.data_root, "repeats": args.repeats}
    for phase, results in runs.items():
        secs = sorted(r["seconds"] for r in results)
        out[phase] = {
            "seconds_median": secs[len(secs) // 2],
            "seconds_all": secs,
            "max_rss_mb": max(r["max_rss_mb"] for r in results),
            "target_s": TARGETS_S[phase],
            "windows": results[0]["windows"],
        }
    if out["cold"]["windows"] != out["warm"]["windows"]:
        raise SystemExit("warm load returned different window counts than cold load")
    print(f"windows: {json.dumps(out['cold']['windows'])}")
    for phase in ("cold", "warm"):
        r = out[phase]
        verdict = "ok" if r["seconds_median"] <= r["target_s"] else "MISSED"
        print(
            f"{phase:4s} load: {r['seconds_median']:.2f} s median of {args.repeats} "
            f"(target <= {r['target_s']:g} s: {verdict}), peak RSS {r['max_rss_mb']:.0f} MB"
        )
    print(f"warm/cold speed-up: {out['cold']['seconds_median'] / out['warm']['seconds_median']:.1f}x")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
