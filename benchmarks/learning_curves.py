"""Learning curves of training runs, from each run's ``logs/episodes.csv`` (`agents.callbacks`).

Per run, finished training episodes are binned by env steps: success rate, collision rate by
kind (pedestrian, other agent, obstacle or wall), timeout rate, mean return, episode length and
action saturation. Runs that share a label (training seeds of one setup) are drawn as their mean
with a band from the lowest to the highest seed.

    python -m benchmarks.learning_curves LABEL=RUN[,RUN...] [LABEL=...] [--bin 25000]
        [--out DIR] [--name learning_curves]
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json

#: Binned measures of a curve, as JSON keys.
MEASURES = ("success", "collision_pedestrian", "collision_agent", "collision_obstacle", "timeout",
            "return", "length", "action_saturation")  # fmt: skip


def load_curve(run: str | Path, bin_steps: int = 25_000) -> dict[str, Any]:
    """One run's binned curve: ``{"steps": [...], measure: [...], "episodes": [...]}``."""
    path = Path(run) / "logs" / "episodes.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: is {run} a training run of `dilong agent train`?")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path} holds no finished episode yet")
    steps = np.array([int(r["timesteps"]) for r in rows])
    bins = steps // bin_steps
    out: dict[str, Any] = {"run": str(run), "bin_steps": bin_steps, "steps": [], "episodes": []}
    for m in MEASURES:
        out[m] = []
    for b in np.unique(bins):
        sel = [r for r, k in zip(rows, bins, strict=True) if k == b]
        out["steps"].append(int((b + 1) * bin_steps))
        out["episodes"].append(len(sel))
        kinds = [r["collision_kind"] if r["collision"] == "True" else "" for r in sel]
        out["success"].append(float(np.mean([r["success"] == "True" for r in sel])))
        for kind in ("pedestrian", "agent", "obstacle"):
            out[f"collision_{kind}"].append(float(np.mean([k == kind for k in kinds])))
        out["timeout"].append(float(np.mean([r["timeout"] == "True" for r in sel])))
        for m in ("return", "length", "action_saturation"):
            out[m].append(float(np.mean([float(r[m]) for r in sel])))
    return out


def band(curves: Sequence[dict[str, Any]], measure: str) -> dict[str, list[float]]:
    """Mean, lowest and highest of ``measure`` over runs, on the bins all of them reached."""
    n = min(len(c["steps"]) for c in curves)
    values = np.array([c[measure][:n] for c in curves], dtype=np.float64)
    return {
        "steps": list(curves[0]["steps"][:n]),
        "mean": values.mean(axis=0).tolist(),
        "low": values.min(axis=0).tolist(),
        "high": values.max(axis=0).tolist(),
    }


def plot(groups: dict[str, list[dict[str, Any]]], path: Path, title: str = "") -> Path:
    """Success rate and pedestrian / obstacle collision rates vs env steps, one line per label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks.machine import save_figure

    panels = (("success", "success rate"), ("collision_pedestrian", "pedestrian collisions"),
              ("collision_obstacle", "obstacle and wall collisions"))  # fmt: skip
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), sharex=True)
    for ax, (measure, name) in zip(axes, panels, strict=True):
        for label, curves in groups.items():
            b = band(curves, measure)
            x = np.array(b["steps"]) / 1e3
            (line,) = ax.plot(x, b["mean"], label=f"{label} ({len(curves)} seed{'s' * (len(curves) > 1)})")
            if len(curves) > 1:
                ax.fill_between(x, b["low"], b["high"], color=line.get_color(), alpha=0.2)
        ax.set_title(name)
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of training episodes")
    axes[0].legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.learning_curves", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "runs", nargs="+", help="LABEL=RUN[,RUN...]: training run folders, seeds of one setup"
    )
    parser.add_argument("--bin", type=int, default=25_000, help="env steps a bin (default 25000)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--name", default="learning_curves", help="file name of the JSON and PNG")
    parser.add_argument("--title", default="")
    args = parser.parse_args(argv)
    if args.bin < 1:
        parser.error(f"--bin must be at least 1, got {args.bin}")
    groups: dict[str, list[dict[str, Any]]] = {}
    for spec in args.runs:
        label, sep, runs = spec.partition("=")
        if not sep or not label or not runs:
            parser.error(f"expected LABEL=RUN[,RUN...], got {spec!r}")
        groups[label] = [load_curve(r, args.bin) for r in runs.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    png = plot(groups, args.out / f"{args.name}.png", args.title)
    atomic_write_json(args.out / f"{args.name}.json", {"bin_steps": args.bin, "groups": groups})
    for label, curves in groups.items():
        b = band(curves, "success")
        last = f"{b['mean'][-1]:.2f} [{b['low'][-1]:.2f}, {b['high'][-1]:.2f}]"
        print(f"{label}: success in the last bin ({b['steps'][-1]} steps) {last} over {len(curves)} run(s)")
    print(f"wrote {png} and {args.out / (args.name + '.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
