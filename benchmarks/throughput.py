"""Throughput, latency and memory on this machine, each beside a baseline measured in the same run.

- **env**: single-process env steps/s (random actions, resets timed apart) with no forecasts,
  cv online (computed at each 1 s update), cv from the forecast cache and Di-Long online;
  each relative to ``none``. Targets: >= 2,000 steps/s cv online, >= 3,000 cached.
- **vec_env**: total steps/s of a SubprocVecEnv with 1, 2, ... up to the usable cores workers
  (cv cached), relative to x1 (and x1 relative to the single process).
- **latency**: median ms of one ``predict`` call (S = 20 samples, 30 s horizon, the scene's map
  as context) against the number of agents, for the baselines and Di-Long, relative to
  cv-sampled at the same count. Targets: Di-Long <= 50 ms for 20 pedestrians, cv-sampled
  <= 5 ms for 200 agents.
- **training**: windows/s of the ``cpu`` Di-Long preset (loss + backward + Adam step, batch 16,
  x8 augmentation) at 1 torch thread and at all cores, relative to 1 thread.
- **peak_rss_mb**: max RSS of this process (after each phase in ``memory_by_phase_mb``) and of
  the largest SubprocVecEnv worker.

Scene: ``sdd:nexus/video3`` (>= 20 pedestrians present) and the processed SDD long-term windows
with a data root; the embedded plaza without one. ``--quick`` (for CI) always uses the plaza,
budgets of a few hundred steps and batches, one torch thread and ``fork`` workers: a smoke run,
not a measurement.

    python -m benchmarks.throughput [--data-root R] [--out DIR] [--steps 3000] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import dilong_latency, env_throughput, predictor_latency
from benchmarks.machine import describe_machine, machine_info, peak_rss_mb, save_figure, write_results
from dilong_env.tables import format_table

NAME = "throughput"
SAMPLES = 20  # forecast samples per agent (the env's forecast.samples)
HORIZON_S = 30  # long-term protocol: 30 steps at 1 fps
#: (case, predictor, cached) of the single-process env runs; the first is every case's baseline.
ENV_CASES = (
    ("none", "none", False),
    ("cv online", "cv", False),
    ("cv cached", "cv", True),
    ("dilong online", "dilong", False),
)
ENV_TARGETS = {"cv online": 2000.0, "cv cached": 3000.0}  # steps/s, at least
LATENCY_PREDICTORS = (*predictor_latency.PREDICTORS, "dilong")
LATENCY_BASELINE = "cv-sampled"
#: (predictor, agents) -> ms, at most
LATENCY_TARGETS = {("dilong", 20): dilong_latency.TARGET_MS, ("cv-sampled", 200): predictor_latency.TARGET_MS}
PLOTS = (f"{NAME}_env.png", f"{NAME}_latency.png")


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much of each measurement to run."""

    env_steps: int = 3000
    env_warmup: int = 200
    dilong_env_steps: int = 1000  # Di-Long online forecasts cost ~100x cv: fewer steps
    dilong_env_warmup: int = 50
    vec_steps: int = 3000
    vec_warmup: int = 50
    vec_start_method: str = "forkserver"  # what agents.training uses
    agents: tuple[int, ...] = (1, 5, 20, 50, 100, 200)
    dilong_max_agents: int = 200
    repeats: int = 50
    dilong_repeats: int = 10
    warmup_calls: int = 3
    train_batches: int = 8

    @classmethod
    def quick(cls) -> Budget:
        return cls(
            env_steps=300,
            env_warmup=50,
            dilong_env_steps=40,
            dilong_env_warmup=10,
            vec_steps=100,
            vec_warmup=10,
            vec_start_method="fork",
            agents=(1, 20, 200),
            dilong_max_agents=20,
            repeats=5,
            dilong_repeats=1,
            warmup_calls=1,
            train_batches=2,
        )


def _vec_counts(cores: int, quick: bool) -> list[int]:
    if quick:
        return [1, 2]
    return sorted({n for n in (1, 2, 4, 8, 16, 32, 64) if n <= cores} | {max(cores, 1)})


def _verdict(met: bool) -> str:
    return "ok" if met else "MISSED"


def _target(op: str, value: float, unit: str, measured: float) -> dict[str, Any]:
    met = measured >= value if op == ">=" else measured <= value
    return {"op": op, "value": value, "unit": unit, "met": bool(met)}


# --------------------------------------------------------------------------- measurements
def run_env(
    scene: str, data_root: str | None, cache_dir: str, budget: Budget, dilong: bool, say, bar
) -> dict:
    """Single-process env steps/s per case, relative to ``none``."""
    cases = []
    for case, predictor, cached in ENV_CASES:
        if predictor == "dilong" and not dilong:
            say(f"{case:14s} skipped (no Di-Long checkpoint)")
            bar.update()
            continue
        steps, warmup = (
            (budget.dilong_env_steps, budget.dilong_env_warmup)
            if predictor == "dilong"
            else (budget.env_steps, budget.env_warmup)
        )
        bar.set_postfix_str(f"env {case}")
        config = env_throughput.env_config(scene, data_root, predictor, cached, cache_dir)
        r = env_throughput.single_process(config, steps, warmup=warmup)
        entry = {"case": case, "predictor": predictor, "cached": cached, "steps": steps, **r}
        base = cases[0]["steps_per_s"] if cases else r["steps_per_s"]
        entry["ratio"] = r["steps_per_s"] / base
        if case in ENV_TARGETS:
            entry["target"] = _target(">=", ENV_TARGETS[case], "steps/s", r["steps_per_s"])
        cases.append(entry)
        say(_env_line(entry))
        bar.update()
    return {"scene": scene, "baseline": ENV_CASES[0][0], "cases": cases}


def _env_line(e: dict) -> str:
    extra = f"; target >= {e['target']['value']:.0f}: {_verdict(e['target']['met'])}" if "target" in e else ""
    return (
        f"{e['case']:14s} {e['steps_per_s']:7.0f} steps/s  ({e['ratio']:.2f}x none{extra})  "
        f"{e['us_per_step']:.0f} us/step, {e['mean_agents_present']:.1f} agents present"
    )


def run_vec_env(
    scene: str,
    data_root: str | None,
    cache_dir: str,
    budget: Budget,
    counts: list[int],
    single: float | None,
    say,
    bar,
) -> dict:
    """SubprocVecEnv total steps/s over worker counts (cv cached), relative to x1."""
    config = env_throughput.env_config(scene, data_root, "cv", True, cache_dir)
    cases: list[dict] = []
    for n in counts:
        bar.set_postfix_str(f"SubprocVecEnv x{n}")
        r = env_throughput.vec_env_stats(
            config, n, budget.vec_steps, budget.vec_start_method, budget.vec_warmup
        )
        base = cases[0]["steps_per_s"] if cases else r["steps_per_s"]
        entry = {**r, "ratio": r["steps_per_s"] / base}
        if single:
            entry["vs_single_process"] = r["steps_per_s"] / single
        cases.append(entry)
        say(_vec_line(entry))
        bar.update()
    return {
        "config": "cv cached",
        "start_method": budget.vec_start_method,
        "baseline": "x1",
        "single_process_steps_per_s": single,
        "cases": cases,
    }


def _vec_line(e: dict) -> str:
    single = f"; {e['vs_single_process']:.2f}x single process" if "vs_single_process" in e else ""
    return f"SubprocVecEnv x{e['envs']:<3d} {e['steps_per_s']:7.0f} steps/s  ({e['ratio']:.2f}x x1{single})"


def run_latency(source: str, data_root: str | None, budget: Budget, dilong: bool, say, bar) -> dict:
    """Median ms per ``predict`` call against the number of agents, relative to cv-sampled."""
    from predictors.protocol import LONG_TERM
    from predictors.registry import make_predictor

    windows, rows, context, scene = dilong_latency.latency_windows(data_root, source)
    rows_out: list[dict] = []
    base: dict[int, float] = {}
    order = [LATENCY_BASELINE] + [p for p in LATENCY_PREDICTORS if p != LATENCY_BASELINE]
    for name in order:
        if name == "dilong" and not dilong:
            say("dilong latency skipped (no Di-Long checkpoint)")
            bar.update()
            continue
        bar.set_postfix_str(f"latency {name}")
        if name == "dilong":
            from predictors.dilong.serving import DiLongPredictor

            predictor = DiLongPredictor()
            counts = [n for n in budget.agents if n <= budget.dilong_max_agents]
            repeats = budget.dilong_repeats
        else:
            predictor = make_predictor(name, setting=LONG_TERM)
            counts, repeats = list(budget.agents), budget.repeats
        for n in counts:
            request = dilong_latency.latency_request(windows, rows, context, n)
            t = predictor_latency.time_predict(predictor, request, repeats, budget.warmup_calls, SAMPLES)
            if name == LATENCY_BASELINE:
                base[n] = t["median_ms"]
            entry = {"predictor": name, "agents": n, **t, "ratio": t["median_ms"] / base[n]}
            if (name, n) in LATENCY_TARGETS:
                entry["target"] = _target("<=", LATENCY_TARGETS[(name, n)], "ms", t["median_ms"])
            rows_out.append(entry)
            if name in ("dilong", LATENCY_BASELINE) or "target" in entry:
                say(_latency_line(entry))
        bar.update()
    import torch

    return {
        "scene": scene,
        "samples": SAMPLES,
        "horizon_s": HORIZON_S,
        "threads": torch.get_num_threads(),
        "baseline": LATENCY_BASELINE,
        "rows": rows_out,
    }


def _latency_line(e: dict) -> str:
    t = e.get("target")
    extra = f"; target <= {t['value']:g} ms: {_verdict(t['met'])}" if t else ""
    return (
        f"latency {e['predictor']:10s} {e['agents']:3d} agents {e['median_ms']:8.2f} ms  "
        f"({_x(e['ratio'])} {LATENCY_BASELINE}{extra})"
    )


def _training_data(source: str, data_root: str | None):
    """(windows, maps, description) for training throughput."""
    from predictors.data import catalog
    from predictors.dilong.crops import SceneMaps

    if source == "synthetic":
        from predictors.data.windows import WindowConfig

        windows = catalog.load_scene_windows("synthetic:plaza", WindowConfig.preset("long"))
        maps = SceneMaps.from_scenes([catalog.load_scene("synthetic:plaza")])
        return windows, maps, "the embedded plaza's long-term windows"
    windows = catalog.load_windows(source, "long", "train", data_root)
    return windows, SceneMaps.for_windows(windows, data_root), "processed SDD long-term train windows"


def run_training(source: str, data_root: str | None, budget: Budget, threads: list[int], say, bar) -> dict:
    """Windows/s of the ``cpu`` preset's training step per torch thread count, relative to the first."""
    import torch

    from predictors.dilong.dataset import WindowDataset
    from predictors.dilong.model import DiLongNet
    from predictors.dilong.training import TrainConfig, crop_spec, model_config, resolve_config

    windows, maps, what = _training_data(source, data_root)
    config = resolve_config(TrainConfig(preset="cpu", setting="long", data_root=data_root))
    spec = crop_spec(config)
    dataset = WindowDataset(windows, maps, spec, augment=config.augment, seed=0)
    before = torch.get_num_threads()
    cases: list[dict] = []
    try:
        for n in threads:
            bar.set_postfix_str(f"training, {n} thread(s)")
            torch.set_num_threads(n)
            torch.manual_seed(0)
            net = DiLongNet(model_config(config, windows.obs_len, windows.pred_len))
            r = dilong_latency.train_throughput(
                net, dataset, config.batch_size, budget.train_batches, lr=config.lr
            )
            base = cases[0]["windows_per_s"] if cases else r["windows_per_s"]
            entry = {
                "threads": n,
                **r,
                "ratio": r["windows_per_s"] / base,
                "epoch_s_estimate": len(windows) / r["windows_per_s"],
            }
            cases.append(entry)
            say(_training_line(entry, threads[0], len(windows)))
            bar.update()
    finally:
        torch.set_num_threads(before)
    return {
        "preset": "cpu",
        "data": what,
        "windows": len(windows),
        "baseline": f"{threads[0]} thread(s)",
        "cases": cases,
    }


def _training_line(e: dict, base_threads: int, windows: int) -> str:
    return (
        f"training cpu preset, {e['threads']} thread(s) {e['windows_per_s']:7.1f} windows/s  "
        f"({e['ratio']:.2f}x {base_threads} thread(s))  {e['ms_per_batch']:.0f} ms "
        f"per batch of {e['batch_size']} ({e['data_ms_per_batch']:.0f} ms building it), "
        f"~{e['epoch_s_estimate']:.0f} s per epoch of {windows} windows"
    )


# --------------------------------------------------------------------------- report
def targets(payload: dict) -> list[dict]:
    """Every measured figure that has a target: what, value, unit, op, target, met."""
    out = []
    for e in payload.get("env", {}).get("cases", []):
        if "target" in e:
            out.append({"what": f"env steps/s, {e['case']}", "measured": e["steps_per_s"], **e["target"]})
    for e in payload.get("latency", {}).get("rows", []):
        if "target" in e:
            what = f"{e['predictor']} latency, {e['agents']} agents"
            out.append({"what": what, "measured": e["median_ms"], **e["target"]})
    return out


def _x(ratio: float | None) -> str:
    if ratio is None:
        return "-"
    return f"{ratio:.2f}x" if ratio < 100 else f"{ratio:.0f}x"


def markdown(payload: dict) -> str:
    """The payload's tables (env, vec env, latency, training, memory, targets), from the JSON alone."""
    out: list[str] = []
    machine = payload.get("machine")
    if machine:
        out += [f"Measured on {describe_machine(machine)}; torch threads {payload.get('threads', '-')}.", ""]
    env = payload.get("env") or {}
    if env.get("cases"):
        out.append(
            f"**Env steps/s**, single process, scene `{env.get('scene')}` (random actions, resets "
            f"timed apart; ratio vs `{env.get('baseline', 'none')}`)\n"
        )
        rows = []
        for e in env["cases"]:
            t = e.get("target")
            rows.append(
                [
                    e["case"],
                    round(e["steps_per_s"]),
                    round(e["us_per_step"]),
                    _x(e.get("ratio")),
                    round(e["mean_agents_present"], 1),
                    f">= {t['value']:.0f}: {_verdict(t['met'])}" if t else "-",
                ]
            )
        headers = ["case", "steps/s", "us/step", "vs none", "agents present", "target"]
        out += [format_table(headers, rows, markdown=True), ""]
    vec = payload.get("vec_env") or {}
    if vec.get("cases"):
        out.append(
            f"**SubprocVecEnv** ({vec.get('config')}, start method {vec.get('start_method')}; "
            f"ratio vs {vec.get('baseline', 'x1')})\n"
        )
        rows = [
            [
                f"x{e['envs']}",
                round(e["steps_per_s"]),
                _x(e.get("ratio")),
                _x(e.get("vs_single_process")),
                e.get("worker_peak_rss_mb") and round(e["worker_peak_rss_mb"]),
            ]
            for e in vec["cases"]
        ]
        headers = ["workers", "steps/s (total)", "vs x1", "vs single process", "worker peak RSS (MB)"]
        out += [format_table(headers, rows, markdown=True), ""]
    lat = payload.get("latency") or {}
    if lat.get("rows"):
        counts = sorted({e["agents"] for e in lat["rows"]})
        names = list(dict.fromkeys(e["predictor"] for e in lat["rows"]))
        cell = {(e["predictor"], e["agents"]): e for e in lat["rows"]}
        out.append(
            f"**Predictor latency**, median ms per call (S = {lat.get('samples')}, "
            f"{lat.get('horizon_s')} s horizon, scene `{lat.get('scene')}`; in brackets: ratio vs "
            f"{lat.get('baseline')} at the same number of agents)\n"
        )
        rows = []
        for name in names:
            row: list[Any] = [name]
            for n in counts:
                e = cell.get((name, n))
                row.append("-" if e is None else f"{e['median_ms']:.3g} ({_x(e.get('ratio'))})")
            rows.append(row)
        headers = ["predictor", *(f"{n} agent{'s' if n != 1 else ''}" for n in counts)]
        out += [format_table(headers, rows, markdown=True), ""]
    train = payload.get("training") or {}
    if train.get("cases"):
        out.append(
            f"**Training** of the `{train.get('preset')}` Di-Long preset on {train.get('data')} "
            f"({train.get('windows')} windows; ratio vs {train.get('baseline')})\n"
        )
        rows = [
            [
                e["threads"],
                round(e["windows_per_s"], 1),
                _x(e.get("ratio")),
                round(e["ms_per_batch"]),
                round(e["data_ms_per_batch"], 1),
                round(e["epoch_s_estimate"]),
            ]
            for e in train["cases"]
        ]
        headers = [
            "torch threads",
            "windows/s",
            "vs baseline",
            "ms/batch",
            "of it batch building (ms)",
            "s/epoch (estimate)",
        ]
        out += [format_table(headers, rows, markdown=True), ""]
    if payload.get("peak_rss_mb") is not None:
        phases = payload.get("memory_by_phase_mb") or {}
        rows = [[f"after {k}", round(v)] for k, v in phases.items()]
        rows.append(["peak (this process)", round(payload["peak_rss_mb"])])
        out += ["**Peak memory** (max RSS, MB)\n", format_table(["when", "MB"], rows, markdown=True), ""]
    goals = payload.get("targets") or targets(payload)
    if goals:
        rows = [
            [
                g["what"],
                f"{g['measured']:.4g} {g['unit']}",
                f"{g['op']} {g['value']:g} {g['unit']}",
                _verdict(g["met"]),
            ]
            for g in goals
        ]
        out += [
            "**Targets**\n",
            format_table(["figure", "measured", "target", "verdict"], rows, markdown=True),
            "",
        ]
    for note in payload.get("notes", []):
        out.append(f"- {note}")
    return "\n".join(out).rstrip() + "\n"


def plot(payload: dict, out: Path) -> list[str]:
    """``throughput_env.png`` (steps/s bars) and ``throughput_latency.png`` (log-log); their names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    env = payload.get("env", {}).get("cases", [])
    vec = payload.get("vec_env", {}).get("cases", [])
    bars = [(e["case"], e["steps_per_s"], "#3b78c4") for e in env]
    bars += [(f"SubprocVecEnv x{e['envs']}\n(cv cached)", e["steps_per_s"], "#7aa95c") for e in vec]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(bars) + 2), 3.6))
    if bars:
        ax.bar(range(len(bars)), [b[1] for b in bars], color=[b[2] for b in bars])
        ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
    for case, value in ENV_TARGETS.items():
        ax.axhline(value, color="#bb4444", lw=0.8, ls="--")
        ax.annotate(f"target {case}", (0, value), fontsize=7, color="#bb4444", va="bottom")
    ax.set_ylabel("env steps/s")
    ax.set_title(f"env throughput, {payload.get('env', {}).get('scene', '')}")
    save_figure(fig, out / PLOTS[0])
    written.append(PLOTS[0])

    rows = payload.get("latency", {}).get("rows", [])
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name in dict.fromkeys(e["predictor"] for e in rows):
        pts = sorted((e["agents"], e["median_ms"]) for e in rows if e["predictor"] == name)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
    for (name, n), ms in LATENCY_TARGETS.items():
        ax.scatter([n], [ms], marker="_", s=300, color="#bb4444", zorder=3)
        ax.annotate(
            f"target {name}", (n, ms), fontsize=7, color="#bb4444", xytext=(4, 2), textcoords="offset points"
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("agents per call")
    ax.set_ylabel("median ms per predict call")
    ax.set_title(f"predictor latency (S = {SAMPLES}, {HORIZON_S} s horizon)")
    if rows:
        ax.legend(fontsize=8)
    save_figure(fig, out / PLOTS[1])
    written.append(PLOTS[1])
    return written


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="results folder")
    parser.add_argument("--scene", default="sdd:nexus/video3", help="env scene (with a data root)")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="timed env steps per case (default 3000; Di-Long online at most 1000)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads for env and latency (default: torch's; --quick: 1)",
    )
    parser.add_argument("--quick", action="store_true", help="embedded plaza, tiny budgets (a smoke run)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    import torch
    from tqdm.auto import tqdm

    from predictors.dilong.serving import DEFAULT_CHECKPOINT

    data_root = args.data_root or os.environ.get("DILONG_DATA_ROOT")
    real = bool(data_root) and not args.quick
    scene = args.scene if real else "synthetic:plaza"
    source = "sdd-processed" if real else "synthetic"
    budget = Budget.quick() if args.quick else Budget()
    if args.steps:
        budget = dataclasses.replace(
            budget,
            env_steps=args.steps,
            vec_steps=args.steps,
            dilong_env_steps=min(budget.dilong_env_steps, args.steps),
        )
    dilong = DEFAULT_CHECKPOINT.is_file()
    threads_before = torch.get_num_threads()
    threads = args.threads or (1 if args.quick else threads_before)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    vec_counts = _vec_counts(cores, args.quick)
    train_threads = [threads] if args.quick else sorted({1, cores})
    n_cases = len(ENV_CASES) + len(vec_counts) + len(LATENCY_PREDICTORS) + len(train_threads)
    if real:
        data = (
            f"SDD {scene} for the env, the processed SDD long-term test windows (latency) and train "
            f"windows (training)"
        )
    else:
        data = "the embedded plaza (synthetic:plaza) for the env, latency and training"
    notes = [] if dilong else [f"no Di-Long checkpoint at {DEFAULT_CHECKPOINT}: its cases were skipped"]
    root = data_root if real else None
    payload: dict[str, Any] = {"benchmark": NAME, "quick": args.quick}
    memory: dict[str, float] = {}
    seconds: dict[str, float] = {}
    torch.set_num_threads(threads)
    try:
        payload |= {"machine": machine_info(), "data": data, "plots": [], "threads": threads}
        bar = tqdm(total=n_cases, desc=NAME, unit="case", disable=args.quiet or None)

        def say(line: str) -> None:
            tqdm.write(line)

        with bar, tempfile.TemporaryDirectory(prefix="dilong-bench-forecasts-") as cache_dir:
            t0 = time.perf_counter()

            def done(phase: str) -> None:
                nonlocal t0
                memory[phase] = peak_rss_mb()
                seconds[phase] = round(time.perf_counter() - t0, 2)
                t0 = time.perf_counter()

            payload["env"] = run_env(scene, root, cache_dir, budget, dilong, say, bar)
            done("env")
            cached = next((e for e in payload["env"]["cases"] if e["case"] == "cv cached"), None)
            single = cached["steps_per_s"] if cached else None
            payload["vec_env"] = run_vec_env(scene, root, cache_dir, budget, vec_counts, single, say, bar)
            done("vec_env")
            payload["latency"] = run_latency(source, root, budget, dilong, say, bar)
            done("latency")
            payload["training"] = run_training(source, root, budget, train_threads, say, bar)
            done("training")
    finally:
        torch.set_num_threads(threads_before)
    workers = [e["worker_peak_rss_mb"] for e in payload["vec_env"]["cases"] if e.get("worker_peak_rss_mb")]
    payload["peak_rss_mb"] = peak_rss_mb()
    payload["memory_by_phase_mb"] = memory
    payload["seconds_by_phase"] = seconds
    payload["vec_env_worker_peak_rss_mb"] = max(workers) if workers else None
    payload["targets"] = targets(payload)
    payload["notes"] = notes
    args.out.mkdir(parents=True, exist_ok=True)
    payload["plots"] = plot(payload, args.out)
    worker = f", largest SubprocVecEnv worker {max(workers):.0f} MB" if workers else ""
    print(f"peak memory (max RSS): {payload['peak_rss_mb']:.0f} MB this process{worker}")
    for g in payload["targets"]:
        print(
            f"target {g['what']}: {g['measured']:.4g} {g['unit']} ({g['op']} {g['value']:g}: "
            f"{_verdict(g['met'])})"
        )
    path = write_results(args.out, NAME, payload, markdown(payload))
    print(f"wrote {path}, {NAME}.md and {', '.join(payload['plots'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
