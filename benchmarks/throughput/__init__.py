"""Throughput, latency and memory on this machine, each beside a baseline measured in the same run.

Phases (``--only`` picks a subset; all by default):

- **env**: single-process env steps/s (random actions, resets timed apart) with no forecasts,
  cv online (computed at each 1 s update), oracle online, cv from the forecast cache and Di-Long
  online; each relative to ``none``.
- **vec_env**: total steps/s of a SubprocVecEnv with 1, 2, ... up to the usable cores workers
  (cv cached), relative to x1 (and x1 relative to the single process).
- **latency**: median ms of one ``predict`` call (S = 20 samples, 30 s horizon, the scene's map
  as context) against the number of agents, for the baselines and Di-Long, relative to
  cv-sampled at the same count.
- **training**: windows/s of the ``cpu`` Di-Long preset (loss + backward + Adam step, batch 16,
  x8 augmentation) at 1 torch thread and at all cores, relative to 1 thread.
- **learn**: PPO ``learn()`` env steps/s with cv forecasts (rollouts and updates, 2048 steps a
  rollout): one env, 16 envs stepped in this process, 16 envs over one worker process a core
  (`agents.vec_env`), relative to one env.

Peak memory: max RSS of this process after each phase (``memory_by_phase_mb``) and of the largest
SubprocVecEnv worker. Every target is in `TARGETS`.

Scene: ``sdd:nexus/video3`` (>= 20 pedestrians present) and the processed SDD long-term windows
with a data root; the embedded plaza without one. ``--quick`` (for CI) always uses the plaza,
budgets of a few hundred steps and batches, one torch thread and ``fork`` workers: a smoke run,
not a measurement. The measuring code is in `.env`, `.latency` and `.training`, the report
(Markdown, plots) in `.report`.

    python -m benchmarks.throughput [--only env vec_env latency training] [--quick]
        [--data-root R] [--out DIR] [--steps 3000] [--threads N] [--checkpoint P] [--quiet]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.machine import machine_info, peak_rss_mb, read_results, write_results
from benchmarks.throughput.env import env_config, single_process, vec_env_stats
from benchmarks.throughput.latency import latency_request, latency_windows, time_predict
from benchmarks.throughput.report import markdown, plot, ratio_text, targets, verdict
from benchmarks.throughput.training import train_throughput, training_data
from predictors.data.root import DataRoot

__all__ = ["NAME", "PHASES", "TARGETS", "Budget", "Target", "main", "markdown", "plot", "targets"]

NAME = "throughput"
PHASES = ("env", "vec_env", "latency", "training", "learn")
SAMPLES = 20  # forecast samples per agent (the env's forecast.samples)
HORIZON_S = 30  # long-term protocol: 30 steps at 1 fps
#: (case, predictor, cached, mode) of the single-process env runs; the first is every case's
#: baseline. "dilong reactive": pedestrians avoid the robot, so no forecast can come from a cache.
ENV_CASES = (
    ("none", "none", False, "replay"),
    ("cv online", "cv", False, "replay"),
    ("oracle online", "oracle", False, "replay"),
    ("cv cached", "cv", True, "replay"),
    ("dilong online", "dilong", False, "replay"),
    ("dilong reactive", "dilong", False, "reactive"),
)
LATENCY_BASELINE = "cv-sampled"
#: Timed in this order (the baseline first, so every row's ratio is known when it is measured).
LATENCY_PREDICTORS = (LATENCY_BASELINE, "cv", "linear", "oracle", "dilong")


@dataclasses.dataclass(frozen=True)
class Target:
    """A figure's goal: the measured value ``op`` (``>=`` or ``<=``) ``value``, in ``unit``."""

    op: str
    value: float
    unit: str

    def check(self, measured: float) -> dict[str, Any]:
        """The ``target`` entry of a JSON row: op, value, unit and whether ``measured`` meets it."""
        met = measured >= self.value if self.op == ">=" else measured <= self.value
        return {"op": self.op, "value": self.value, "unit": self.unit, "met": bool(met)}


#: Every target of the benchmark, per phase: env steps/s by case; latency by (predictor, agents).
TARGETS: dict[str, dict[Any, Target]] = {
    "env": {
        "cv online": Target(">=", 2000.0, "steps/s"),
        "cv cached": Target(">=", 3000.0, "steps/s"),
        "dilong reactive": Target(">=", 150.0, "steps/s"),  # online Di-Long, ~20 pedestrians
    },
    "learn": {
        "16 envs, worker processes": Target(">=", 1000.0, "steps/s"),  # PPO, one worker a core
    },
    "latency": {
        ("dilong", 20): Target("<=", 50.0, "ms"),  # the served student, cpu preset, 20 pedestrians
        ("cv-sampled", 200): Target("<=", 5.0, "ms"),  # the env forecasts every agent every step
    },
}


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much of each measurement to run."""

    env_steps: int = 3000
    env_warmup: int = 200
    dilong_env_steps: int = 1000  # Di-Long online forecasts cost ~100x cv: fewer steps
    dilong_env_warmup: int = 50
    vec_steps: int = 3000
    vec_warmup: int = 50
    vec_start_method: str = "forkserver"  # what agents.envs uses
    agents: tuple[int, ...] = (1, 5, 20, 50, 100, 200)
    dilong_max_agents: int = 200
    repeats: int = 50
    dilong_repeats: int = 10
    warmup_calls: int = 3
    train_batches: int = 8
    learn_rollouts: int = 4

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
            learn_rollouts=1,
        )


def _vec_counts(cores: int, quick: bool) -> list[int]:
    if quick:
        return [1, 2]
    return sorted({n for n in (1, 2, 4, 8, 16, 32, 64) if n <= cores} | {max(cores, 1)})


# --------------------------------------------------------------------------- phases
def run_env(
    scene: str,
    data_root: str | None,
    cache_dir: str,
    budget: Budget,
    dilong: bool,
    say,
    bar,
    checkpoint: str | None = None,
) -> dict:
    """Single-process env steps/s per case, relative to ``none``."""
    cases = []
    for case, predictor, cached, mode in ENV_CASES:
        if predictor == "dilong" and not dilong:
            say(f"{case:15s} skipped (no Di-Long checkpoint)")
            bar.update()
            continue
        steps, warmup = (
            (budget.dilong_env_steps, budget.dilong_env_warmup)
            if predictor == "dilong"
            else (budget.env_steps, budget.env_warmup)
        )
        bar.set_postfix_str(f"env {case}")
        kwargs = {"checkpoint": checkpoint} if predictor == "dilong" and checkpoint else None
        config = env_config(scene, data_root, predictor, cached, cache_dir, kwargs, mode=mode)
        r = single_process(config, steps, warmup=warmup)
        entry = {"case": case, "predictor": predictor, "cached": cached, "mode": mode, "steps": steps, **r}
        base = cases[0]["steps_per_s"] if cases else r["steps_per_s"]
        entry["ratio"] = r["steps_per_s"] / base
        if case in TARGETS["env"]:
            entry["target"] = TARGETS["env"][case].check(r["steps_per_s"])
        cases.append(entry)
        say(_env_line(entry))
        bar.update()
    return {"scene": scene, "baseline": ENV_CASES[0][0], "cases": cases}


def _env_line(e: dict) -> str:
    extra = f"; target >= {e['target']['value']:.0f}: {verdict(e['target']['met'])}" if "target" in e else ""
    return (
        f"{e['case']:15s} {e['steps_per_s']:7.0f} steps/s  ({e['ratio']:.2f}x none{extra})  "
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
    """SubprocVecEnv total steps/s over worker counts (cv cached), relative to x1.

    ``single``: the single-process cv cached steps/s (None when the env phase did not run; the
    forecast cache is then filled here first, so that the workers only read it).
    """
    config = env_config(scene, data_root, "cv", True, cache_dir)
    if single is None:
        single_process(config, 10, warmup=0)
    cases: list[dict] = []
    for n in counts:
        bar.set_postfix_str(f"SubprocVecEnv x{n}")
        r = vec_env_stats(config, n, budget.vec_steps, budget.vec_start_method, budget.vec_warmup)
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


def run_latency(
    source: str,
    data_root: str | None,
    budget: Budget,
    dilong: bool,
    say,
    bar,
    checkpoint: str | None = None,
) -> dict:
    """Median ms per ``predict`` call against the number of agents, relative to cv-sampled."""
    import torch

    from predictors.protocol import LONG_TERM
    from predictors.registry import make_predictor

    windows, rows, context, scene = latency_windows(data_root, source)
    rows_out: list[dict] = []
    base: dict[int, float] = {}
    for name in LATENCY_PREDICTORS:
        if name == "dilong" and not dilong:
            say("dilong latency skipped (no Di-Long checkpoint)")
            bar.update()
            continue
        bar.set_postfix_str(f"latency {name}")
        if name == "dilong":
            from predictors.dilong.serving import DiLongPredictor

            predictor = DiLongPredictor(checkpoint)
            counts = [n for n in budget.agents if n <= budget.dilong_max_agents]
            repeats = budget.dilong_repeats
        else:
            predictor = make_predictor(name, setting=LONG_TERM)
            counts, repeats = list(budget.agents), budget.repeats
        for n in counts:
            request = latency_request(windows, rows, context, n)
            t = time_predict(predictor, request, repeats, budget.warmup_calls, SAMPLES)
            if name == LATENCY_BASELINE:
                base[n] = t["median_ms"]
            entry = {"predictor": name, "agents": n, **t, "ratio": t["median_ms"] / base[n]}
            if (name, n) in TARGETS["latency"]:
                entry["target"] = TARGETS["latency"][(name, n)].check(t["median_ms"])
            rows_out.append(entry)
            if name in ("dilong", LATENCY_BASELINE) or "target" in entry:
                say(_latency_line(entry))
        bar.update()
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
    extra = f"; target <= {t['value']:g} ms: {verdict(t['met'])}" if t else ""
    return (
        f"latency {e['predictor']:10s} {e['agents']:3d} agents {e['median_ms']:8.2f} ms  "
        f"({ratio_text(e['ratio'])} {LATENCY_BASELINE}{extra})"
    )


def run_training(source: str, data_root: str | None, budget: Budget, threads: list[int], say, bar) -> dict:
    """Windows/s of the ``cpu`` preset's training step per torch thread count, relative to the first."""
    import torch

    from predictors.dilong.dataset import WindowDataset
    from predictors.dilong.model import DiLongNet
    from predictors.dilong.training import DiLongTrainConfig, crop_spec, model_config, resolve_config

    windows, maps, what = training_data(source, data_root)
    config = resolve_config(DiLongTrainConfig(preset="cpu", setting="long", data_root=data_root))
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
            r = train_throughput(net, dataset, config.batch_size, budget.train_batches, lr=config.lr)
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


def run_learn(
    scene: str, data_root: str | None, cache_dir: str, budget: Budget, cores: int, say, bar
) -> dict:
    """PPO learn() steps/s: 1 env, 16 envs in one process, 16 envs over ``cores`` workers; vs 1 env."""
    from benchmarks.throughput.learn import learn_throughput

    config = env_config(scene, data_root, "cv", True, cache_dir)
    workers = max(2, min(cores, 16))
    cases = []
    for label, n_envs, n_workers in (
        ("1 env", 1, 1),
        ("16 envs, 1 process", 16, 1),
        ("16 envs, worker processes", 16, workers),
    ):
        bar.set_postfix_str(f"learn {label}")
        r = learn_throughput(
            config, n_envs, n_workers, budget.learn_rollouts, max(1, cores), budget.vec_start_method
        )
        base = cases[0]["steps_per_s"] if cases else r["steps_per_s"]
        target = TARGETS["learn"].get(label)
        entry = {"case": label, **r, "ratio": r["steps_per_s"] / base}
        if target is not None:
            entry["target"] = target.check(r["steps_per_s"])
        cases.append(entry)
        say(
            f"learn {label:20s} {r['steps_per_s']:7.0f} steps/s  ({entry['ratio']:.2f}x 1 env), "
            f"{100 * r['collect_share']:.0f} % of it collecting rollouts"
        )
        bar.update()
    return {"config": "cv cached", "scene": scene, "baseline": "1 env", "cases": cases}


def _training_line(e: dict, base_threads: int, windows: int) -> str:
    return (
        f"training cpu preset, {e['threads']} thread(s) {e['windows_per_s']:7.1f} windows/s  "
        f"({e['ratio']:.2f}x {base_threads} thread(s))  {e['ms_per_batch']:.0f} ms "
        f"per batch of {e['batch_size']} ({e['data_ms_per_batch']:.0f} ms building it), "
        f"~{e['epoch_s_estimate']:.0f} s per epoch of {windows} windows"
    )


# --------------------------------------------------------------------------- main
def _earlier_results(out: Path, phases: list[str], quick: bool) -> dict[str, Any] | None:
    """The results a partial run (``--only``) keeps the other phases of: ``out/throughput.json``,
    checked against its signature; None for a whole run or when there are none."""
    path = out / f"{NAME}.json"
    if phases == list(PHASES) or not path.is_file():
        return None
    earlier = read_results(path, NAME)
    if bool(earlier.get("quick")) != quick:
        kind = "--quick" if earlier.get("quick") else "full"
        raise ValueError(
            f"{path} holds a {kind} run, and a partial run of the other kind would mix the two in one "
            "file: run every phase, or pass another --out"
        )
    return earlier


def _keep_earlier_phases(payload: dict[str, Any], earlier: dict[str, Any], phases: list[str]) -> str | None:
    """Copy the phases this run did not measure from ``earlier`` into ``payload``; the note saying so."""
    kept = [p for p in PHASES if p not in phases and p in earlier]
    for phase in kept:
        payload[phase] = earlier[phase]
        for key in ("memory_by_phase_mb", "seconds_by_phase"):
            if phase in earlier.get(key, {}):
                payload[key][phase] = earlier[key][phase]
    payload["phases"] = [p for p in PHASES if p in phases or p in kept]
    payload["kept_phases"] = kept
    if not kept:
        return None
    machine = earlier.get("machine")
    where = "" if machine == payload["machine"] else ", on another machine or setup"
    return f"{', '.join(kept)} kept from the earlier results in {NAME}.json (not rerun{where})"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.throughput", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--only", nargs="+", choices=PHASES, default=None, metavar="PHASE",
        help=f"run only these phases, of {', '.join(PHASES)} (default: all)",
    )  # fmt: skip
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
    parser.add_argument(
        "--checkpoint", default=None, help="Di-Long checkpoint for its cases (default: the shipped one)"
    )
    parser.add_argument("--quick", action="store_true", help="embedded plaza, tiny budgets (a smoke run)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    phases = [p for p in PHASES if p in (args.only or PHASES)]
    import torch
    from tqdm.auto import tqdm

    from predictors.dilong.serving import DEFAULT_CHECKPOINT

    if args.checkpoint and not Path(args.checkpoint).is_file():
        parser.error(f"no Di-Long checkpoint at {args.checkpoint}")
    checkpoint = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    data_root = DataRoot.resolve(args.data_root).config_value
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
    dilong = checkpoint.is_file()
    threads_before = torch.get_num_threads()
    threads = args.threads or (1 if args.quick else threads_before)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    vec_counts = _vec_counts(cores, args.quick)
    train_threads = [threads] if args.quick else sorted({1, cores})
    sizes = {
        "env": len(ENV_CASES),
        "vec_env": len(vec_counts),
        "latency": len(LATENCY_PREDICTORS),
        "training": len(train_threads),
        "learn": 3,
    }
    if real:
        data = (
            f"SDD {scene} for the env, the processed SDD long-term test windows (latency) and train "
            f"windows (training)"
        )
    else:
        data = "the embedded plaza (synthetic:plaza) for the env, latency and training"
    notes = [] if dilong else [f"no Di-Long checkpoint at {checkpoint}: its cases were skipped"]
    if phases != list(PHASES):
        notes.append(f"a partial run: only {', '.join(phases)} (--only)")
    root = data_root if real else None
    ckpt = str(checkpoint) if args.checkpoint else None
    try:
        earlier = _earlier_results(args.out, phases, args.quick)  # before the measuring, not after
    except ValueError as exc:
        parser.error(str(exc))
    payload: dict[str, Any] = {"benchmark": NAME, "quick": args.quick, "phases": phases}
    memory: dict[str, float] = {}
    seconds: dict[str, float] = {}
    torch.set_num_threads(threads)
    try:
        payload |= {"machine": machine_info(), "data": data, "plots": [], "threads": threads}
        bar = tqdm(total=sum(sizes[p] for p in phases), desc=NAME, unit="case", disable=args.quiet or None)

        def say(line: str) -> None:
            tqdm.write(line)

        with bar, tempfile.TemporaryDirectory(prefix="dilong-bench-forecasts-") as cache_dir:
            t0 = time.perf_counter()

            def done(phase: str) -> None:
                nonlocal t0
                memory[phase] = peak_rss_mb()
                seconds[phase] = round(time.perf_counter() - t0, 2)
                t0 = time.perf_counter()

            if "env" in phases:
                payload["env"] = run_env(scene, root, cache_dir, budget, dilong, say, bar, ckpt)
                done("env")
            if "vec_env" in phases:
                env_cases = payload.get("env", {}).get("cases", [])
                cached = next((e for e in env_cases if e["case"] == "cv cached"), None)
                single = cached["steps_per_s"] if cached else None
                payload["vec_env"] = run_vec_env(scene, root, cache_dir, budget, vec_counts, single, say, bar)
                done("vec_env")
            if "latency" in phases:
                payload["latency"] = run_latency(source, root, budget, dilong, say, bar, ckpt)
                done("latency")
            if "training" in phases:
                payload["training"] = run_training(source, root, budget, train_threads, say, bar)
                done("training")
            if "learn" in phases:
                payload["learn"] = run_learn(scene, root, cache_dir, budget, cores, say, bar)
                done("learn")
    finally:
        torch.set_num_threads(threads_before)
    vec = payload.get("vec_env", {}).get("cases", [])
    workers = [e["worker_peak_rss_mb"] for e in vec if e.get("worker_peak_rss_mb")]
    payload["peak_rss_mb"] = peak_rss_mb()
    payload["memory_by_phase_mb"] = memory
    payload["seconds_by_phase"] = seconds
    payload["vec_env_worker_peak_rss_mb"] = max(workers) if workers else None
    kept = _keep_earlier_phases(payload, earlier, phases) if earlier is not None else None
    if kept:
        notes.append(kept)
    payload["targets"] = targets(payload)
    payload["notes"] = notes
    args.out.mkdir(parents=True, exist_ok=True)
    payload["plots"] = plot(payload, args.out)
    worker = f", largest SubprocVecEnv worker {max(workers):.0f} MB" if workers else ""
    print(f"peak memory (max RSS): {payload['peak_rss_mb']:.0f} MB this process{worker}")
    for g in payload["targets"]:
        print(
            f"target {g['what']}: {g['measured']:.4g} {g['unit']} ({g['op']} {g['value']:g}: "
            f"{verdict(g['met'])})"
        )
    path = write_results(args.out, NAME, payload, markdown(payload))
    print(f"wrote {path}, {NAME}.md and {', '.join(payload['plots'])}")
    return 0
