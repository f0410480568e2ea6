"""Learning curves of training runs, from each run's ``logs/episodes.csv`` (`agents.callbacks`).

Per run, finished training episodes are binned by env steps: success rate, collision rate by
kind (pedestrian, other agent, obstacle or wall), timeout rate, mean return, episode length and
action saturation; and, where the run evaluated itself (``eval/evaluations.npz`` of its
`agents.callbacks.ManifestEvalCallback`), the deterministic success rate on its held-apart
manifest at each evaluation. Runs that share a label (training seeds of one setup) are drawn as
their mean with a band from the lowest to the highest seed.

A source may also be ``FILE.json#GROUP``: the curves of GROUP in a JSON this tool wrote before,
so a figure can set new runs beside runs whose folders are gone (the bins must be the same).
Sources are separated by commas; a comma followed by a space is part of a group's label.

    python -m benchmarks.learning_curves LABEL=SOURCE[,SOURCE...] [LABEL=...] [--bin 25000]
        [--out DIR] [--name learning_curves]
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.integrity import sign_json, verify_json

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
    out.update(load_evaluations(run))
    return out


def load_saved(source: str, bin_steps: int) -> list[dict[str, Any]]:
    """The curves of one group of a JSON this tool wrote: ``source`` is ``FILE.json#GROUP``."""
    file, _, group = source.partition("#")
    path = Path(file)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing (from {source!r}: expected FILE.json#GROUP)")
    try:
        data = verify_json(json.loads(path.read_text(encoding="utf-8")), path, required=False)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not JSON ({exc})") from None
    groups = data.get("groups")
    if not isinstance(groups, dict) or "bin_steps" not in data:
        raise ValueError(f"{path} is not a learning-curves JSON (no 'bin_steps' and 'groups')")
    if group not in groups:
        raise ValueError(f"{path} has no group {group!r}; it has {', '.join(map(repr, groups))}")
    if data["bin_steps"] != bin_steps:
        raise ValueError(
            f"{path} was binned at {data['bin_steps']} env steps, not {bin_steps}: "
            f"pass --bin {data['bin_steps']}"
        )
    return list(groups[group])


def load_evaluations(run: str | Path) -> dict[str, list]:
    """``{"eval_steps", "eval_success", "eval_episodes"}`` from a run's evaluations (empty lists if none)."""
    path = Path(run) / "eval" / "evaluations.npz"
    if not path.is_file():
        return {"eval_steps": [], "eval_success": [], "eval_episodes": []}
    try:
        with np.load(path) as data:
            steps, successes = data["timesteps"], data["successes"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{path} is not an SB3 evaluations file with successes ({exc})") from None
    return {
        "eval_steps": [int(t) for t in steps],
        "eval_success": [float(np.mean(s)) for s in successes],
        "eval_episodes": [int(np.size(s)) for s in successes],
    }


def last_full_bin(curves: Sequence[dict[str, Any]]) -> int:
    """Index of the last bin all runs reached that is not a stub: the rollout that overshoots the
    step budget leaves a last bin of a few episodes, which would stand for the run's end."""
    n = min(len(c["steps"]) for c in curves)
    floors = [0.25 * np.median(c["episodes"][:n]) for c in curves]
    for i in range(n - 1, -1, -1):
        if all(c["episodes"][i] >= floor for c, floor in zip(curves, floors, strict=True)):
            return i
    return n - 1


def band(curves: Sequence[dict[str, Any]], measure: str, steps: str = "steps") -> dict[str, list[float]]:
    """Mean, lowest and highest of ``measure`` over runs, at the ``steps`` (the training bins up to
    the last full one, or ``"eval_steps"`` for the evaluations) all of them reached."""
    n = min(len(c[steps]) for c in curves) if steps != "steps" else last_full_bin(curves) + 1
    values = np.array([c[measure][:n] for c in curves], dtype=np.float64)
    return {
        "steps": list(curves[0][steps][:n]),
        "mean": values.mean(axis=0).tolist(),
        "low": values.min(axis=0).tolist(),
        "high": values.max(axis=0).tolist(),
    }


def summary_text(b: dict[str, list[float]], i: int, n_runs: int) -> str:
    """Bin ``i`` of a `band` as printed: the mean and, over several runs, their range (the runs'
    lowest and highest, not a confidence interval); one run has no range to show."""
    if n_runs == 1:
        return f"{b['mean'][i]:.2f} (1 run)"
    return f"{b['mean'][i]:.2f} (range {b['low'][i]:.2f}-{b['high'][i]:.2f} over {n_runs} runs)"


def plot(groups: dict[str, list[dict[str, Any]]], path: Path, title: str = "") -> Path:
    """Success and pedestrian / obstacle collision rates of training episodes vs env steps, one line
    per label, and the held-apart success of the runs' evaluations where they have them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks.machine import save_figure

    # bikers, skaters and carts (SDD's other agents) make half of SDD's collisions: drawn dashed
    # beside the pedestrians, whom the plaza alone has
    panels = (("success", "success rate"),
              ("collision_pedestrian", "pedestrian collisions\n(dashed: other agents)"),
              ("collision_obstacle", "obstacle and wall collisions"))  # fmt: skip
    evaluated = any(c["eval_steps"] for curves in groups.values() for c in curves)
    n_panels = len(panels) + evaluated
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 3.8), sharex=True)
    colours = {label: f"C{i}" for i, label in enumerate(groups)}
    for ax, (measure, name) in zip(axes, panels, strict=False):
        for label, curves in groups.items():
            b = band(curves, measure)
            x = np.array(b["steps"]) / 1e3
            ax.plot(x, b["mean"], color=colours[label],
                    label=f"{label} ({len(curves)} seed{'s' * (len(curves) > 1)})")  # fmt: skip
            if len(curves) > 1:
                ax.fill_between(x, b["low"], b["high"], color=colours[label], alpha=0.2)
            if measure == "collision_pedestrian" and any(any(c["collision_agent"]) for c in curves):
                ax.plot(x, band(curves, "collision_agent")["mean"], color=colours[label], ls="--")
        ax.set_title(f"training episodes: {name}", fontsize=10)
    if evaluated:
        ax = axes[-1]
        for label, curves in groups.items():
            if not all(c["eval_steps"] for c in curves):
                continue
            b = band(curves, "eval_success", steps="eval_steps")
            x = np.array(b["steps"]) / 1e3
            ax.plot(x, b["mean"], marker="o", ms=3, color=colours[label], label=label)
            if len(curves) > 1:
                ax.fill_between(x, b["low"], b["high"], color=colours[label], alpha=0.2)
        episodes = sorted({n for curves in groups.values() for c in curves for n in c["eval_episodes"]})
        ax.set_title(
            f"held-apart success, deterministic ({'/'.join(map(str, episodes))} episodes)", fontsize=10
        )
    for ax in axes:
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("rate")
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
        "runs", nargs="+",
        help="LABEL=SOURCE[,SOURCE...]: training run folders (or FILE.json#GROUP, the curves of a "
        "group in a JSON this tool wrote), seeds of one setup",
    )  # fmt: skip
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
            parser.error(f"expected LABEL=SOURCE[,SOURCE...], got {spec!r}")
        curves: list[dict[str, Any]] = []
        for source in re.split(r",(?! )", runs):  # "a, b" in a group's label stays one
            try:
                if "#" in source and source.partition("#")[0].endswith(".json"):
                    curves.extend(load_saved(source, args.bin))
                else:
                    curves.append(load_curve(source, args.bin))
            except (OSError, ValueError) as exc:  # a ChecksumError is a ValueError
                parser.error(str(exc))
        groups[label] = curves
    args.out.mkdir(parents=True, exist_ok=True)
    png = plot(groups, args.out / f"{args.name}.png", args.title)
    atomic_write_json(args.out / f"{args.name}.json", sign_json({"bin_steps": args.bin, "groups": groups}))
    for label, curves in groups.items():
        b = band(curves, "success")
        i = last_full_bin(curves)
        summary = summary_text(b, i, len(curves))
        print(f"{label}: success in the last full bin ({b['steps'][i]} steps) {summary}")
    print(f"wrote {png} and {args.out / (args.name + '.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
