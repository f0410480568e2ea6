"""Policies trained over several seeds, compared on one manifest: pooled rates and their differences.

Each source is the per-episode JSONL that ``dilong agent eval --json X.json`` writes beside its
aggregate (``X.jsonl``): one training seed of a setup scored on a manifest. All sources must hold
the same episodes in the same order (checked by scene and index). For each group it prints every
seed's success rate with its Wilson interval and the seeds pooled; for each group against the
reference (the first group unless ``--reference`` names another) the pooled difference with
Newcombe's interval (`agents.intervals.rate_difference`: the seeds' episodes as independent
samples, so wider than a paired interval) and, seed by seed where both have seed i, the paired
difference on the shared episodes with Tango's interval.

    python -m benchmarks.seed_comparison "no forecast=a.jsonl,b.jsonl,c.jsonl" "Di-Long=d.jsonl,e.jsonl"
        [--reference LABEL] [--metric success] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from agents.intervals import paired_rate_difference, rate_difference, wilson_interval
from predictors.atomic import atomic_write_json
from predictors.integrity import sign_json

METRICS = ("success", "collision", "timeout")


def load_outcomes(path: str | Path, metric: str = "success") -> tuple[list[tuple[str, int]], list[bool]]:
    """(episode keys, outcomes) of one per-episode JSONL; a malformed line fails naming its number."""
    keys: list[tuple[str, int]] = []
    outcomes: list[bool] = []
    with open(path, encoding="utf-8") as fh:
        for number, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                keys.append((str(rec["scene"]), int(rec["index"])))
                value = rec[metric]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise ValueError(
                    f"{path}, line {number}: expected an episode record of `dilong agent eval` with scene, "
                    f"index and {metric!r} ({exc})"
                ) from None
            if not isinstance(value, bool):
                raise ValueError(f"{path}, line {number}: {metric!r} must be true or false, got {value!r}")
            outcomes.append(value)
    if not outcomes:
        raise ValueError(f"{path} holds no episode")
    return keys, outcomes


def _interval(ci: list[float] | None) -> list[float] | None:
    return None if ci is None else [round(ci[0], 4), round(ci[1], 4)]


def compare(groups: dict[str, list[list[bool]]], reference: str, level: float = 0.95) -> dict[str, Any]:
    """Per-group seed and pooled rates; each other group's pooled and per-seed differences."""
    out: dict[str, Any] = {"reference": reference, "groups": {}, "differences": {}}
    for label, seeds in groups.items():
        k, n = sum(sum(s) for s in seeds), sum(len(s) for s in seeds)
        out["groups"][label] = {
            "seeds": [
                {
                    "rate": sum(s) / len(s),
                    "ci": _interval(wilson_interval(sum(s), len(s), level)),
                    "n": len(s),
                }
                for s in seeds
            ],
            "pooled": {"rate": k / n, "ci": _interval(wilson_interval(k, n, level)), "k": k, "n": n},
        }
    ref = out["groups"][reference]["pooled"]
    for label, seeds in groups.items():
        if label == reference:
            continue
        pooled = out["groups"][label]["pooled"]
        diff, ci = rate_difference(pooled["k"], pooled["n"], ref["k"], ref["n"], level)
        paired = []
        for a, b in zip(seeds, groups[reference], strict=False):
            d, pci = paired_rate_difference(a, b, level)
            paired.append({"diff": d, "ci": _interval(pci)})
        out["differences"][label] = {"pooled": {"diff": diff, "ci": _interval(ci)}, "paired_by_seed": paired}
    return out


def _fmt(rate: float, ci: list[float] | None, signed: bool = False) -> str:
    f = "{:+.2f}" if signed else "{:.2f}"
    return f.format(rate) + ("" if ci is None else f" [{f.format(ci[0])}, {f.format(ci[1])}]")


def report(result: dict[str, Any], metric: str) -> list[str]:
    """The comparison as printed lines."""
    lines = []
    for label, g in result["groups"].items():
        p = g["pooled"]
        seeds = ", ".join(_fmt(s["rate"], None) for s in g["seeds"])
        lines.append(f"{label}: {metric} {_fmt(p['rate'], p['ci'])} of {p['n']} pooled (seeds: {seeds})")
    ref = result["reference"]
    for label, d in result["differences"].items():
        pooled = _fmt(d["pooled"]["diff"], d["pooled"]["ci"], signed=True)
        paired = "; ".join(_fmt(p["diff"], p["ci"], signed=True) for p in d["paired_by_seed"])
        lines.append(f"{label} - {ref}: {pooled} pooled (Newcombe); seed by seed, paired (Tango): {paired}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.seed_comparison", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "groups", nargs="+",
        help="LABEL=FILE.jsonl[,FILE.jsonl...]: per-episode results of `dilong agent eval`, one a seed",
    )  # fmt: skip
    parser.add_argument(
        "--reference", default=None, help="the group the others are compared with (default: the first)"
    )
    parser.add_argument("--metric", choices=METRICS, default="success")
    parser.add_argument("--level", type=float, default=0.95, help="confidence level (default 0.95)")
    parser.add_argument(
        "--json", type=Path, default=None, help="also write the comparison here (signed JSON)"
    )
    args = parser.parse_args(argv)
    if not 0 < args.level < 1:
        parser.error(f"--level must be in (0, 1), got {args.level}")
    groups: dict[str, list[list[bool]]] = {}
    episodes: tuple[str, list[tuple[str, int]]] | None = None
    for spec in args.groups:
        label, sep, files = spec.partition("=")
        if not sep or not label or not files:
            parser.error(f"expected LABEL=FILE.jsonl[,FILE.jsonl...], got {spec!r}")
        if label in groups:
            parser.error(f"group {label!r} is given twice")
        groups[label] = []
        for path in re.split(r",(?! )", files):  # "a, b" in a group's label stays one
            try:
                keys, outcomes = load_outcomes(path, args.metric)
            except (OSError, ValueError) as exc:
                parser.error(str(exc))
            if episodes is None:
                episodes = (path, keys)
            elif keys != episodes[1]:
                parser.error(
                    f"{path} holds other episodes than {episodes[0]} ({len(keys)} against "
                    f"{len(episodes[1])}, or in another order): compare policies on one manifest"
                )
            groups[label].append(outcomes)
    reference = args.reference or next(iter(groups))
    if reference not in groups:
        parser.error(f"--reference {reference!r} is not one of the groups {sorted(groups)}")
    result = compare(groups, reference, args.level)
    result["metric"] = args.metric
    result["sources"] = {spec.partition("=")[0]: spec.partition("=")[2] for spec in args.groups}
    for line in report(result, args.metric):
        print(line)
    if args.json is not None:
        atomic_write_json(args.json, sign_json(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
