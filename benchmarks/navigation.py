"""Navigation: agents x forecasts on fixed episode manifests, and what a forecast is worth.

Rows are (agent, forecast) pairs run on the same episodes of each manifest (the shipped
``sdd-test``, every admissible replaced pedestrian of the SDD TrajNet test videos held apart
from training, ``sdd-test-random``, random start/goal pairs on those videos, and ``plaza-5``, the
embedded scene's held-apart seed): goal and social-force (no forecasts), forecast-MPC with none / cv /
oracle / dilong, and every trained SB3 policy given with ``--policy LABEL=PATH.zip`` (its
forecast and observation layout come from the model's saved run config). Per row: success,
collision and timeout rates, time to goal and path length (over successes), personal-space
share, each with a 95 % interval (rates: Wilson; means: BCa bootstrap over episodes;
`agents.intervals`).

"Value of prediction": paired per-episode differences of success and collision between two rows
on the same episodes (forecast-MPC dilong - cv, oracle - cv, oracle - dilong, cv - none, cv -
goal; trained policies of one algorithm, and of one residual planner if any, dilong - cv, cv -
none, dilong - none), the mean with a paired 95 % interval (Tango's score interval for rates, a
BCa bootstrap over episodes, both rows together, otherwise).

Forecast-MPC with forecast "none" sees the kinematics observation only: the planner then
extrapolates every agent at its observed velocity, so that row is the "no prediction beyond
constant velocity now" reference. Without a data root the SDD manifests are skipped with a note.

Writes ``navigation.json``, ``navigation.md``, ``navigation_rates.png`` and
``navigation_deltas.png`` into ``--out``. ``--quick``: plaza-5 only, 4 episodes, goal and
forecast-MPC with cv and oracle (no data needed; for CI).

    python -m benchmarks.navigation [--data-root R] [--out DIR] [--max-episodes N]
        [--policy LABEL=PATH.zip ...] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.grid import Job, Resources, add_backend_arguments, fingerprint, run_grid, runner_from_args
from benchmarks.machine import describe_machine, machine_info, read_results, save_figure, write_results
from predictors.atomic import atomic_write_json
from predictors.data.root import DataRoot
from predictors.tables import format_table

NAME = "navigation"
DEFAULT_MANIFESTS = ("sdd-test", "sdd-test-random", "plaza-5")
#: Planner rows of a full run, in table order.
PLANNER_ROWS = (
    ("goal", "none"),
    ("social-force", "none"),
    ("forecast-mpc", "none"),
    ("forecast-mpc", "cv"),
    ("forecast-mpc", "oracle"),
    ("forecast-mpc", "dilong"),
)
QUICK_ROWS = (("goal", "none"), ("forecast-mpc", "cv"), ("forecast-mpc", "oracle"))
QUICK_EPISODES = 4
#: Paired planner comparisons (a - b), by row label.
PLANNER_DELTAS = (
    ("forecast-mpc+dilong", "forecast-mpc+cv"),
    ("forecast-mpc+oracle", "forecast-mpc+cv"),
    ("forecast-mpc+oracle", "forecast-mpc+dilong"),
    ("forecast-mpc+cv", "forecast-mpc+none"),
    ("forecast-mpc+cv", "goal"),
)
#: Forecast pairs (a - b) compared among trained policies of the same algorithm.
TRAINED_DELTAS = (("dilong", "cv"), ("cv", "none"), ("dilong", "none"), ("oracle", "cv"))
DELTA_METRICS = ("success", "collision")
#: Aggregate keys a record carries (each with ``<key>_ci``) and the per-episode keys kept.
METRICS = ("success_rate", "collision_rate", "timeout_rate", "time_to_goal", "path_length")
METRICS += ("personal_share", "intimate_share", "min_distance")
EPISODE_KEYS = ("success", "collision", "timeout", "time_to_goal", "path_length", "personal_share")


@dataclass(frozen=True)
class Row:
    """One benchmark row: an agent (planner name or trained model) with its forecast."""

    label: str
    agent: str
    forecast: str
    path: str | None = None  # trained model .zip / run folder
    algo: str | None = None  # trained: ppo / sac
    total_steps: int | None = None  # trained: its training budget
    checkpoint: str | None = None  # trained with dilong: the checkpoint its run forecast with
    residual: str | None = None  # trained as a residual on this planner (agents.residual)
    guidance: str | None = None  # trained: the env guidance it saw, the only one it runs under
    seed: int | None = None  # trained by --train: its training seed (deltas pair the same seed)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def row_label(agent: str, forecast: str) -> str:
    """``goal``, ``social-force`` (their forecast is always none) or ``forecast-mpc+cv``."""
    return agent if agent in ("goal", "social-force") else f"{agent}+{forecast}"


def planner_rows(quick: bool) -> list[Row]:
    return [Row(row_label(a, f), a, f) for a, f in (QUICK_ROWS if quick else PLANNER_ROWS)]


def trained_row(label: str, path: str) -> Row:
    """A row for a trained SB3 model; its forecast is the one of its training run."""
    from agents.sb3_policy import trained_forecast_checkpoint, trained_run_config
    from agents.train_config import FORECASTS

    run = trained_run_config(path)  # FileNotFoundError when absent
    if run is None:
        raise ValueError(
            f"{path}: no train_config.json beside the model, so its forecast is unknown "
            "(evaluate it with `dilong agent eval --forecast ...` instead)"
        )
    if run["forecast"] not in FORECASTS:
        raise ValueError(f"{path}: unknown forecast {run['forecast']!r} in its run config")
    checkpoint = trained_forecast_checkpoint(path)  # the Di-Long weights it trained with, if any
    return Row(
        label, label, run["forecast"], str(path), run.get("algo"), run.get("total_steps"), checkpoint,
        run.get("residual"), (run.get("env_config") or {}).get("guidance", {}).get("type", "direct"),
    )  # fmt: skip


# --------------------------------------------------------------------------- statistics
def paired_delta(
    a: Sequence[dict[str, Any]],
    b: Sequence[dict[str, Any]],
    metric: str,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, Any]:
    """Mean of ``a[metric] - b[metric]`` over the episodes both ran, with a paired 95 % interval.

    Episodes are matched by ``(scene, index)``; episodes where either value is missing are left
    out. A boolean metric (success, collision) gets Tango's score interval for paired rates,
    which stays honest when the pairs agree; others a BCa bootstrap of the per-episode
    differences seeded by ``seed`` (`agents.intervals`). Returns ``{"delta", "delta_ci", "n"}``
    (None and None without common episodes).
    """
    from agents.intervals import mean_interval, paired_rate_difference

    by_key = {(r.get("scene"), r["index"]): r for r in b}
    pairs = []
    for r in a:
        other = by_key.get((r.get("scene"), r["index"]))
        if other is None or r.get(metric) is None or other.get(metric) is None:
            continue
        pairs.append((r[metric], other[metric]))
    if not pairs:
        return {"delta": None, "delta_ci": None, "n": 0}
    if all(isinstance(v, bool) for pair in pairs for v in pair):
        delta, ci = paired_rate_difference([p[0] for p in pairs], [p[1] for p in pairs], level)
        return {"delta": float(delta), "delta_ci": ci, "n": len(pairs)}
    diffs = [float(x) - float(y) for x, y in pairs]
    ci = mean_interval(diffs, level, seed, n_boot)
    return {"delta": float(np.mean(diffs)), "delta_ci": ci, "n": len(diffs)}


def delta_pairs(rows: Sequence[Row]) -> list[tuple[str, Row, Row]]:
    """(name, a, b) comparisons available among ``rows``: planners, then trained policies by algorithm."""
    by_label = {r.label: r for r in rows}
    out = []
    for la, lb in PLANNER_DELTAS:
        if la in by_label and lb in by_label:
            out.append((f"{la} - {lb}", by_label[la], by_label[lb]))
    trained = [r for r in rows if r.path is not None]
    for fa, fb in TRAINED_DELTAS:
        for ra in trained:
            for rb in trained:
                same_method = ra.algo == rb.algo and ra.residual == rb.residual and ra.seed == rb.seed
                if ra.forecast == fa and rb.forecast == fb and same_method:
                    out.append((f"{ra.label} ({fa}) - {rb.label} ({fb})", ra, rb))
    return out


def compute_deltas(
    manifest: str, rows: Sequence[Row], episodes: dict[str, list[dict]], seed: int = 0
) -> list[dict[str, Any]]:
    """One delta record per available comparison whose two rows both ran on ``manifest``."""
    out = []
    for name, a, b in delta_pairs(rows):
        if a.label not in episodes or b.label not in episodes:
            continue
        rec: dict[str, Any] = {"manifest": manifest, "comparison": name, "a": a.label, "b": b.label}
        for metric in DELTA_METRICS:
            d = paired_delta(episodes[a.label], episodes[b.label], metric, seed=seed)
            rec[metric], rec[f"{metric}_ci"], rec["n_episodes"] = d["delta"], d["delta_ci"], d["n"]
        out.append(rec)
    return out


# --------------------------------------------------------------------------- running
def cap_episodes(episodes: Sequence[Any], n: int | None) -> list[Any]:
    """At most ``n`` episodes, taken round-robin over the scenes (so a cap still covers every scene),
    in manifest order."""
    if n is None or n >= len(episodes):
        return list(episodes)
    queues: dict[str, list[int]] = {}
    for i, e in enumerate(episodes):
        queues.setdefault(e.scene, []).append(i)
    chosen: list[int] = []
    while len(chosen) < n:
        for q in queues.values():
            if q and len(chosen) < n:
                chosen.append(q.pop(0))
    return [episodes[i] for i in sorted(chosen)]


def _policy(row: Row) -> Any:
    from agents.policies import resolve_policy

    return resolve_policy(row.agent) if row.path is None else resolve_policy(row.path, name=row.label)


def run_row(
    row: Row,
    episodes: list,
    data_root: str | None,
    seed: int,
    mode: str = "replay",
    checkpoint: str | None = None,
    guidance: str = "direct",
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Aggregate and per-episode records of one row on ``episodes`` (the `dilong agent eval` path)."""
    from agents.evaluation import aggregate, eval_env_config, run_episodes
    from dilong_env.env import DiLongCrowdEnv

    config = eval_env_config(
        episodes,
        row.forecast,
        data_root=data_root,
        mode=mode,
        checkpoint=(row.checkpoint or checkpoint) if row.forecast == "dilong" else None,
        overrides={"guidance": {"type": guidance}},
        trained_policy=row.path,
    )
    policy = _policy(row)
    env = DiLongCrowdEnv(config=config)
    try:
        records = run_episodes(env, policy, episodes, seed=seed, progress=False)
    finally:
        env.close()
    return aggregate(records, seed=seed), records


def _ci(rec: dict, key: str, fmt: str = "{:.2f}") -> str:
    v, ci = rec.get(key), rec.get(f"{key}_ci")
    if v is None:
        return "-"
    text = fmt.format(v)
    return text + (f" [{fmt.format(ci[0])}, {fmt.format(ci[1])}]" if ci else "")


def _agent(rec: dict) -> str:
    """The agent column: the planner, or a trained policy's label with its algorithm."""
    if not rec.get("algo"):
        return rec["agent"]
    residual = f", residual on {rec['residual']}" if rec.get("residual") else ""
    return f"{rec['agent']} ({rec['algo']}{residual})"


def summary_line(rec: dict) -> str:
    """One printable line per (manifest, row)."""
    return (
        f"{rec['manifest']}: {rec['label']:<22} success {_ci(rec, 'success_rate')}, "
        f"collision {_ci(rec, 'collision_rate')}, time to goal (s) {_ci(rec, 'time_to_goal', '{:.1f}')} "
        f"({rec['n_episodes']} episodes, {rec['seconds']:.1f} s)"
    )


def delta_line(d: dict) -> str:
    return (
        f"{d['manifest']}: {d['comparison']}: success {_ci(d, 'success', '{:+.2f}')}, "
        f"collision {_ci(d, 'collision', '{:+.2f}')} ({d['n_episodes']} paired episodes)"
    )


def run(
    manifests: Sequence[str],
    rows: Sequence[Row],
    data_root: str | None,
    seed: int = 0,
    max_episodes: int | None = None,
    mode: str = "replay",
    checkpoint: str | None = None,
    progress: bool = True,
    guidances: Sequence[str] = ("direct",),
    runner: Any = None,
    records_dir: Path | None = None,
) -> dict[str, Any]:
    """Run every row on every manifest; the payload's ``records``, ``deltas``, ``data`` and ``notes``.

    Each (manifest, row) is a grid job (`row_job`) run by ``runner`` (default: here, one after
    another; `benchmarks.grid`), recorded in ``records_dir`` (if given) so a rerun skips it.
    ``failed`` names the jobs that failed otherwise than by a missing file or a bad config.

    Each guidance (``direct``, ``path``: `dilong_env.guidance`) runs the manifests again; results
    under path guidance are labelled ``<manifest> (path guidance)``. A trained policy runs only
    under the guidance it was trained with.
    """
    from tqdm.auto import tqdm

    from agents.evaluation import resolve_manifest
    from dilong_env.episodes import read_manifest

    notes: list[str] = []
    plan = []
    for name in manifests:
        path = resolve_manifest(name)
        episodes = cap_episodes(read_manifest(path), max_episodes)
        if any(e.scene.split(":", 1)[0] != "synthetic" for e in episodes) and not data_root:
            notes.append(f"{name}: skipped, its scenes need a data root (--data-root or $DILONG_DATA_ROOT)")
            print(f"note: {notes[-1]}")
            continue
        plan.append((name, episodes))
    records: list[dict[str, Any]] = []
    blocks = [(g, manifest_label(name, g), eps) for g in guidances for name, eps in plan]
    per_episode: dict[str, dict[str, list[dict]]] = {label: {} for _, label, _ in blocks}
    pairs = [(g, label, eps, row) for g, label, eps in blocks for row in rows if row.guidance in (None, g)]
    sources = {manifest_label(n, g): n for g in guidances for n, _ in plan}
    jobs = [row_job(f"{name}: {row.label}", row, sources[name], max_episodes, data_root, seed, mode,
                    checkpoint, guidance) for guidance, name, _, row in pairs]  # fmt: skip
    grid = run_grid(jobs, runner, records_dir, progress, desc="navigation")
    failed = []
    for (guidance, name, _, row), job in zip(pairs, jobs, strict=True):
        why = grid.failed.get(job.name)
        if why is not None:  # FileNotFoundError, ValueError, RuntimeError: as before; others fail the run
            notes.append(f"{name}: {row.label} left out ({why.message if why.permanent else why})")
            failed += [] if why.permanent else [job.name]
            tqdm.write(f"note: {notes[-1]}")
            continue
        done = grid.results[job.name]
        agg, eps = done["aggregate"], done["episodes"]
        per_episode[name][row.label] = eps
        rec = {"manifest": name, **row.to_dict(), "guidance": guidance, "n_episodes": agg["n_episodes"]}
        for key in METRICS:
            rec[key], rec[f"{key}_ci"] = agg.get(key), agg.get(f"{key}_ci")
        rec["seconds"] = done["seconds"]
        rec["episodes"] = {k: [e.get(k) for e in eps] for k in ("scene", "index", *EPISODE_KEYS)}
        records.append(rec)
        tqdm.write(summary_line(rec))
    deltas = [d for _, name, _ in blocks for d in compute_deltas(name, rows, per_episode[name], seed)]
    parts = [f"{n}: {len(eps)} episodes of {', '.join(sorted({e.scene for e in eps}))}" for n, eps in plan]
    data = "; ".join(parts) + f" ({mode} mode, episode i reset with seed {seed} + i)"
    if not plan:
        data = "no manifest ran"
    return {"records": records, "deltas": deltas, "data": data, "notes": notes, "failed": failed}


#: Errors of a row that are its answer (a missing model, a bad config), noted and not retried.
LEFT_OUT = ("FileNotFoundError", "ValueError", "RuntimeError")


def row_job(
    name: str,
    row: Row,
    manifest: str,
    max_episodes: int | None,
    data_root: str | None,
    seed: int,
    mode: str,
    checkpoint: str | None,
    guidance: str,
) -> Job:
    """The grid job of one row on one manifest (`evaluate_row`); its key covers the manifest's,
    the trained model's and the Di-Long checkpoint's files, so a changed file reruns it."""
    from agents.evaluation import resolve_manifest

    dilong = None
    if row.forecast == "dilong":
        from predictors.dilong.serving import resolve_checkpoint

        # a shipped checkpoint's name (what trained runs record) keys on its file's bytes too
        dilong = resolve_checkpoint(row.checkpoint or checkpoint)
    files = {"manifest": fingerprint(resolve_manifest(manifest)), "policy": fingerprint(row.path),
             "checkpoint": fingerprint(dilong)}  # fmt: skip
    config = {"row": row.to_dict(), "manifest": manifest, "max_episodes": max_episodes,
              "data_root": data_root, "seed": seed, "mode": mode, "checkpoint": checkpoint,
              "guidance": guidance, "files": files}  # fmt: skip
    return Job(name, "benchmarks.navigation:evaluate_row", config, Resources(cpus=1), permanent=LEFT_OUT)


def evaluate_row(
    row: dict[str, Any],
    manifest: str,
    max_episodes: int | None,
    data_root: str | None,
    seed: int,
    mode: str = "replay",
    checkpoint: str | None = None,
    guidance: str = "direct",
    files: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """`run_row` of ``row`` (a `Row` dict) on ``manifest``'s (capped) episodes, as a grid job:
    ``{"aggregate", "episodes", "seconds"}``. ``files`` (fingerprints) only keys the job."""
    from agents.evaluation import resolve_manifest
    from dilong_env.episodes import read_manifest

    t0 = time.perf_counter()
    episodes = cap_episodes(read_manifest(resolve_manifest(manifest)), max_episodes)
    agg, eps = run_row(Row(**row), episodes, data_root, seed, mode, checkpoint, guidance)
    return {"aggregate": agg, "episodes": eps, "seconds": round(time.perf_counter() - t0, 2)}


def rescore(payload: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """The payload with every interval and delta recomputed from its stored per-episode outcomes.

    What `run` keeps of each episode (`EPISODE_KEYS`) is all the tables show, so a results file
    written with other interval methods can be brought up to date without running an episode.
    """
    from agents.evaluation import aggregate

    # the row metrics the stored outcomes hold (a rate from its outcome, a mean from its value)
    stored = [m for m in METRICS if m.removesuffix("_rate") in EPISODE_KEYS]
    out = dict(payload)
    records, per_manifest = [], {}
    for rec in payload.get("records", []):
        eps = rec["episodes"]
        episodes = [{k: eps[k][i] for k in eps} for i in range(len(eps["index"]))]
        agg = aggregate(episodes, seed=seed)
        new = dict(rec)
        for key in stored:
            new[key], new[f"{key}_ci"] = agg[key], agg[f"{key}_ci"]
        records.append(new)
        per_manifest.setdefault(rec["manifest"], {})[rec["label"]] = episodes
    deltas = []
    for d in payload.get("deltas", []):
        eps = per_manifest.get(d["manifest"], {})
        if d["a"] not in eps or d["b"] not in eps:
            continue
        new = dict(d)
        for metric in DELTA_METRICS:
            p = paired_delta(eps[d["a"]], eps[d["b"]], metric, seed=seed)
            new[metric], new[f"{metric}_ci"], new["n_episodes"] = p["delta"], p["delta_ci"], p["n"]
        deltas.append(new)
    out["records"], out["deltas"] = records, deltas
    note = ("intervals recomputed from the stored per-episode outcomes (`--rescore`): Wilson for rates, "
            "BCa bootstrap for means, Tango's score interval for paired deltas")  # fmt: skip
    out["notes"] = [n for n in payload.get("notes", []) if n != note] + [note]
    return out


def manifest_label(name: str, guidance: str) -> str:
    """A manifest's name in the results: ``sdd-test``, or ``sdd-test (path guidance)``."""
    return name if guidance == "direct" else f"{name} ({guidance} guidance)"


# --------------------------------------------------------------------------- reporting
def markdown(payload: dict[str, Any]) -> str:
    """Tables of the rows per manifest and of the paired deltas, from the payload alone."""
    out = []
    machine = payload.get("machine")
    head = f"Navigation benchmark{' (quick)' if payload.get('quick') else ''}: {payload.get('data', '')}."
    out.append(head + (f" Machine: {describe_machine(machine)}." if machine else "") + "\n")
    headers = ["agent", "forecast", "success", "collision", "timeout", "time to goal (s)",
               "path length (m)", "personal-space share"]  # fmt: skip
    records = payload.get("records", [])
    for manifest in dict.fromkeys(r["manifest"] for r in records):
        rows = [r for r in records if r["manifest"] == manifest]
        n = rows[0].get("n_episodes")
        out.append(
            f"**{manifest}** ({n} episodes; mean [95 % CI: Wilson for rates, BCa bootstrap for means]; "
            "time and path over successes)\n"
        )
        table = [
            [_agent(r), r["forecast"], _ci(r, "success_rate"), _ci(r, "collision_rate"),
             _ci(r, "timeout_rate"), _ci(r, "time_to_goal", "{:.1f}"), _ci(r, "path_length", "{:.1f}"),
             _ci(r, "personal_share")]
            for r in rows
        ]  # fmt: skip
        out.append(format_table(headers, table, markdown=True))
        out.append("")
    deltas = payload.get("deltas", [])
    if deltas:
        out.append("**Value of prediction** (paired per-episode differences a - b on the same episodes; "
                   "mean [95 % paired CI: Tango's score interval])\n")  # fmt: skip
        table = [[d["manifest"], d["comparison"], d["n_episodes"], _ci(d, "success", "{:+.2f}"),
                  _ci(d, "collision", "{:+.2f}")] for d in deltas]  # fmt: skip
        out.append(format_table(["manifest", "a - b", "episodes", "Δ success", "Δ collision"], table,
                                markdown=True))  # fmt: skip
        out.append("")
    for note in payload.get("notes", []):
        out.append(f"- {note}")
    return "\n".join(out).rstrip() + "\n"


def _err(values: list[float | None], cis: list[list[float] | None]) -> np.ndarray:
    lo = [0.0 if v is None or c is None else v - c[0] for v, c in zip(values, cis, strict=True)]
    hi = [0.0 if v is None or c is None else c[1] - v for v, c in zip(values, cis, strict=True)]
    return np.array([lo, hi])


def plot_rates(records: list[dict], path: Path) -> None:
    """Grouped bars of success and collision rate with CI error bars, one panel per manifest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    manifests = list(dict.fromkeys(r["manifest"] for r in records)) or ["(none)"]
    # one panel a row: the method labels are long, and side by side they shrank to unreadable
    width = 2.5 + 0.55 * max([sum(r["manifest"] == m for r in records) for m in manifests] + [1])
    size = (max(width, 7.0), 4.2 * len(manifests))
    fig, axes = plt.subplots(len(manifests), 1, figsize=size, squeeze=False)
    for ax, manifest in zip(axes[:, 0], manifests, strict=True):
        rows = [r for r in records if r["manifest"] == manifest]
        x = np.arange(len(rows))
        for k, (key, colour) in enumerate((("success_rate", "#3b8c4a"), ("collision_rate", "#c4453b"))):
            vals = [r.get(key) for r in rows]
            ax.bar(x + (k - 0.5) * 0.38, [v or 0.0 for v in vals], 0.38, color=colour,
                   yerr=_err(vals, [r.get(f"{key}_ci") for r in rows]), capsize=3,
                   label=key.replace("_rate", ""))  # fmt: skip
        ax.set_xticks(x, [r["label"] for r in rows], rotation=30, ha="right", fontsize=9)
        ax.set_ylim(0, 1.18)
        ax.set_ylabel("rate (95 % CI)")
        ax.grid(axis="y", alpha=0.3)
        n = rows[0]["n_episodes"] if rows else 0
        ax.set_title(f"{manifest} ({n} episodes)")
        ax.legend(fontsize=8, loc="upper right", ncol=2)
    save_figure(fig, path)


def plot_deltas(deltas: list[dict], path: Path) -> None:
    """Horizontal bars of the paired success / collision deltas with their CIs, one panel per manifest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    manifests = list(dict.fromkeys(d["manifest"] for d in deltas)) or ["(none)"]
    counts = [sum(d["manifest"] == m for d in deltas) for m in manifests]
    fig, axes = plt.subplots(
        len(manifests), 1, figsize=(10.0, sum(1.2 + 0.42 * max(c, 1) for c in counts)), squeeze=False,
        height_ratios=[max(c, 1) + 2 for c in counts],
    )  # fmt: skip
    for ax, manifest in zip(axes[:, 0], manifests, strict=True):
        rows = [d for d in deltas if d["manifest"] == manifest]
        y = np.arange(len(rows))
        for k, (key, colour) in enumerate((("success", "#3b8c4a"), ("collision", "#c4453b"))):
            vals = [d.get(key) for d in rows]
            ax.barh(y + (k - 0.5) * 0.38, [v or 0.0 for v in vals], 0.38, color=colour,
                    xerr=_err(vals, [d.get(f"{key}_ci") for d in rows]), capsize=3,
                    label=f"Δ {key}")  # fmt: skip
        ax.set_yticks(y, [d["comparison"] for d in rows], fontsize=9)
        ax.invert_yaxis()
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_xlim(-1.05, 1.05)
        ax.set_xlabel("paired difference a - b (95 % CI)")
        ax.set_title(f"value of prediction, {manifest}")
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    save_figure(fig, path)


def train_rows(args: argparse.Namespace, runner: Any, data_root: str | None) -> list[Row]:
    """Train ``--train`` forecasts x ``--train-seeds`` PPO policies as grid jobs; their rows.

    Each training is one `benchmarks.grid.kinds.agent_training_job` into ``OUT/runs/navigation/
    train/<forecast>-seed<s>``, recorded like every job, so a rerun trains only what is missing.
    """
    from agents.train_config import FORECASTS, TrainConfig
    from benchmarks.grid.kinds import agent_training_job
    from predictors.cli import json_object

    unknown = sorted(set(args.train) - set(FORECASTS))
    if unknown:
        raise ValueError(f"--train: unknown forecast(s) {unknown}; expected some of {sorted(FORECASTS)}")
    if args.train_seeds < 1 or args.train_steps < 1:
        raise ValueError("--train-seeds and --train-steps must be at least 1")
    overrides = json_object(args.train_overrides, "--train-overrides", '{"n_envs": 16}')
    folder = args.out / "runs" / NAME / "train"
    specs, seeds = [], []
    for forecast in args.train:
        for seed in range(args.train_seeds):
            run = str(folder / f"{forecast}-seed{seed}")
            fields = {"forecast": forecast, "seed": seed, "total_steps": args.train_steps, "out": run,
                      "data_root": data_root, **overrides}  # fmt: skip
            config = TrainConfig.from_dict(fields)
            specs.append(
                (f"PPO {forecast} seed {seed}", agent_training_job(f"train {forecast} seed {seed}", config))
            )
            seeds.append(seed)
    grid = run_grid(
        [job for _, job in specs], runner, folder / "jobs", not args.no_progress, desc="trainings"
    )
    failed = [job.name for _, job in specs if job.name in grid.failed]
    if failed:
        raise ValueError(f"trainings failed: {', '.join(failed)} (see {folder / 'jobs'})")
    return [
        dataclasses.replace(trained_row(label, grid.results[job.name]["model"]), seed=seed)
        for (label, job), seed in zip(specs, seeds, strict=True)
    ]


def plot_training_curves(rows: Sequence[Row], path: Path, train_steps: int) -> tuple[Path | None, list[str]]:
    """The learning curves of the ``--train`` rows' runs, one line per forecast with a band over its
    seeds (`benchmarks.learning_curves`): the PNG (a JSON of the curves beside it; None when no run
    finished an episode) and notes on the runs left out."""
    from benchmarks import learning_curves

    bin_steps = max(1, train_steps // 20)
    groups: dict[str, list[dict[str, Any]]] = {}
    notes = []
    for row in rows:
        try:
            curve = learning_curves.load_curve(Path(row.path).parent, bin_steps)
        except ValueError as exc:  # a budget too small to finish an episode
            notes.append(f"no learning curve of {row.label}: {exc}")
            continue
        groups.setdefault(f"PPO {row.forecast}", []).append(curve)
    if not groups:
        return None, notes
    atomic_write_json(path.with_suffix(".json"), {"bin_steps": bin_steps, "groups": groups})
    title = f"PPO from scratch, {train_steps:,} env steps: training episodes and held-apart evaluations"
    return learning_curves.plot(groups, path, title), notes


def _rescore_file(path: Path, out: Path, seed: int) -> int:
    try:
        payload = read_results(path, NAME)
    except OSError as exc:
        raise ValueError(f"{path} is not a readable results file ({exc})") from None
    payload = rescore(payload, seed)
    out.mkdir(parents=True, exist_ok=True)
    plot_rates(payload["records"], out / f"{NAME}_rates.png")
    plot_deltas(payload["deltas"], out / f"{NAME}_deltas.png")
    written = write_results(out, NAME, payload, markdown(payload))
    for d in payload["deltas"]:
        print(delta_line(d))
    print(f"navigation: rescored {len(payload['records'])} rows of {path}; wrote {written}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder for the files")
    parser.add_argument("--quick", action="store_true", help="plaza-5, 4 episodes, 3 rows (for CI)")
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    parser.add_argument("--manifests", nargs="+", default=list(DEFAULT_MANIFESTS),
                        help=f"shipped names or paths (default: {' '.join(DEFAULT_MANIFESTS)})")  # fmt: skip
    parser.add_argument("--max-episodes", type=int, default=None, help="at most N episodes per manifest")
    parser.add_argument("--rows", nargs="+", default=None, choices=[row_label(a, f) for a, f in PLANNER_ROWS],
                        help="planner rows to run (default: all; --quick: 3 of them)")  # fmt: skip
    parser.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="LABEL=PATH.zip",
        help="a trained SB3 model (repeatable); its forecast comes from its run config",
    )
    parser.add_argument("--checkpoint", default=None, help="Di-Long checkpoint (default: the shipped one)")
    parser.add_argument("--mode", choices=["replay", "reactive"], default="replay")
    parser.add_argument("--guidance", nargs="+", choices=["direct", "path"], default=["direct"],
                        help="what the observation's goal is: the goal (direct) or a waypoint on the "
                             "shortest free path (path); each given runs the manifests again")  # fmt: skip
    parser.add_argument(
        "--no-progress", "--quiet", dest="no_progress", action="store_true", help="no progress bar"
    )
    parser.add_argument(
        "--train",
        nargs="+",
        default=[],
        metavar="FORECAST",
        help="train a PPO policy per forecast and seed first (grid jobs, run by --backend), then "
        "evaluate them as rows: e.g. --train none cv dilong --train-seeds 3 --train-steps 1000000",
    )
    parser.add_argument("--train-seeds", type=int, default=1, help="training seeds per forecast (default 1)")
    parser.add_argument("--train-steps", type=int, default=1_000_000, help="env steps per training")
    parser.add_argument(
        "--train-overrides", default=None, help="TrainConfig fields as JSON for every training"
    )
    parser.add_argument(
        "--rescore",
        type=Path,
        default=None,
        metavar="JSON",
        help="recompute the intervals of an earlier navigation.json from its per-episode outcomes "
        "and write the results again (no episode runs)",
    )
    add_backend_arguments(parser)
    args = parser.parse_args(argv)
    if args.rescore is not None:
        try:
            return _rescore_file(args.rescore, args.out, args.seed)
        except ValueError as exc:
            print(f"navigation: error: {exc}", file=sys.stderr)
            return 2
    if args.max_episodes is not None and args.max_episodes < 1:
        parser.error("--max-episodes must be at least 1")
    runner = runner_from_args(parser, args)
    data_root = DataRoot.resolve(args.data_root).config_value
    manifests, max_episodes = args.manifests, args.max_episodes
    rows = planner_rows(args.quick)
    if args.rows is not None:
        rows = [r for r in planner_rows(quick=False) if r.label in args.rows]
    notes: list[str] = []
    if args.quick:
        manifests, max_episodes = ["plaza-5"], min(max_episodes or QUICK_EPISODES, QUICK_EPISODES)
    else:
        from predictors.dilong.serving import DEFAULT_CHECKPOINT

        if args.checkpoint is None and not DEFAULT_CHECKPOINT.is_file():
            rows = [r for r in rows if r.forecast != "dilong"]
            notes.append(f"forecast-mpc+dilong left out: no --checkpoint and no shipped {DEFAULT_CHECKPOINT}")
            print(f"note: {notes[-1]}")
    for item in args.policy:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            parser.error(f"--policy wants LABEL=PATH.zip, got {item!r}")
        try:
            rows.append(trained_row(label, path))
        except (FileNotFoundError, ValueError) as exc:
            parser.error(str(exc))
    trained: list[Row] = []
    if args.train:
        try:
            trained = train_rows(args, runner, data_root)
        except ValueError as exc:
            parser.error(str(exc))
        rows += trained
    budgets = {(r.algo, r.total_steps) for r in rows if r.path is not None}
    if len({a for a, _ in budgets}) < len(budgets):
        notes.append(f"trained policies of one algorithm have different training budgets: {sorted(budgets)}")
        print(f"note: {notes[-1]}")

    t0 = time.perf_counter()
    untested = [r.label for r in rows if r.guidance is not None and r.guidance not in args.guidance]
    if untested:
        notes.append(f"left out, trained with a guidance not run here: {', '.join(untested)}")
        print(f"note: {notes[-1]}")
    result = run(manifests, rows, data_root, args.seed, max_episodes, args.mode, args.checkpoint,
                 progress=not args.no_progress, guidances=args.guidance, runner=runner,
                 records_dir=args.out / "runs" / NAME / "jobs")  # fmt: skip
    for d in result["deltas"]:
        print(delta_line(d))
    rates, deltas = f"{NAME}_rates.png", f"{NAME}_deltas.png"
    args.out.mkdir(parents=True, exist_ok=True)
    plot_rates(result["records"], args.out / rates)
    plot_deltas(result["deltas"], args.out / deltas)
    plots = [rates, deltas]
    if trained:
        figure = args.out / f"{NAME}_learning_curves.png"
        curves, left_out = plot_training_curves(trained, figure, args.train_steps)
        plots += [curves.name] if curves is not None else []
        notes += left_out
    payload = {
        "benchmark": NAME,
        "quick": bool(args.quick),
        "machine": machine_info(),
        "data": result["data"],
        "plots": plots,
        "rows": [r.to_dict() for r in rows],
        "records": result["records"],
        "deltas": result["deltas"],
        "notes": notes + result["notes"],
        "seed": args.seed,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    path = write_results(args.out, NAME, payload, markdown(payload))
    print(f"navigation: {len(result['records'])} rows in {payload['seconds']} s; wrote {path}, "
          f"{NAME}.md, {', '.join(plots)}")  # fmt: skip
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
