"""The ``dilong`` command. Thin: each subcommand parses its arguments and calls one package function.

Errors in the user's input (a missing data root, a malformed file, an unknown option value) are
printed as one plain sentence and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from dilong_env.tables import format_table

log = logging.getLogger("dilong")


def _add_data_root(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-root",
        default=None,
        help="folder holding sdd/, sdd_processed/, sdd_semantic/, ind/ ... (default: $DILONG_DATA_ROOT)",
    )


# --------------------------------------------------------------------------- data
def cmd_data_summary(args: argparse.Namespace) -> int:
    from predictors.atomic import atomic_write_json
    from predictors.data.summary import summarize

    summary = summarize(args.dataset, args.data_root, progress=not args.quiet)
    classes = sorted({c for s in summary.values() for c in s["agents_by_class"]})
    rows = [
        [
            sid,
            *(s["agents_by_class"].get(c, 0) for c in classes),
            s["pedestrian_tracks"],
            s["windows_long"],
            s["windows_short"],
        ]
        for sid, s in summary.items()
    ]
    if rows:
        total = ["total", *(sum(r[1 + i] for r in rows) for i in range(len(classes)))]
        total += [sum(r[-3] or 0 for r in rows), sum(r[-2] for r in rows), sum(r[-1] for r in rows)]
        rows.append(total)
    headers = ["scene", *classes, "ped tracks", "windows long", "windows short"]
    print(f"{args.dataset}: {len(summary)} scenes")
    print(format_table(headers, rows))
    if args.json:
        atomic_write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0


# --------------------------------------------------------------------------- predict
def cmd_predict_eval(args: argparse.Namespace) -> int:
    from predictors.atomic import atomic_write_json
    from predictors.evaluation import EvalConfig, evaluate

    config = EvalConfig(
        predictor=args.predictor,
        dataset=args.dataset,
        setting=args.setting,
        split=args.split,
        samples=args.samples,
        seeds=args.seeds,
        checkpoint=args.checkpoint,
        data_root=args.data_root,
    )
    result = evaluate(config, progress=not args.quiet)
    print(format_eval_result(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def cmd_predict_train(args: argparse.Namespace) -> int:
    from predictors.dilong.training import TrainConfig, resolve_config, train

    explicit = {k: getattr(args, k) for k in ("epochs", "batch_size", "lr") if getattr(args, k) is not None}
    config = TrainConfig(
        preset=args.config,
        dataset=args.dataset,
        setting=args.setting,
        out=str(args.out),
        seed=args.seed,
        data_root=args.data_root,
        device=args.device,
        threads=args.threads,
        max_train_windows=args.max_train_windows,
        val_max_windows=args.val_max_windows,
        model=_json_arg(args.model_overrides, "--model-overrides"),
        crop=_json_arg(args.crop_overrides, "--crop-overrides"),
        window=_json_arg(args.window_overrides, "--window-overrides"),
        **explicit,
    )
    config = resolve_config(config, explicit)
    out = train(config, resume=args.resume, progress=not args.quiet)
    print(f"checkpoints and metrics in {out} (best: {out / 'best.pt'})")
    return 0


def _json_arg(text: str | None, flag: str) -> dict:
    import json

    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{flag} must be a JSON object, e.g. '{{\"n_layers\": 1}}': {exc}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{flag} must be a JSON object, got {type(value).__name__}")
    return value


def format_eval_result(result: dict) -> str:
    """The table `dilong predict eval` prints: metrics with mean +- std over seeds."""

    def cell(metric: str) -> str:
        mean, std = result.get(metric), result.get(f"{metric}_std")
        if mean is None:
            return "n/a"
        return f"{mean:.3f} +- {std:.3f}"

    unit = result["unit"]
    headers = [
        "predictor",
        f"ADE ({unit})",
        f"FDE ({unit})",
        f"KDE-NLL ({unit})",
        f"miss rate (>{result['miss_threshold']:g} {unit})",
        "agents",
    ]
    row = [
        result["predictor"],
        cell("ade"),
        cell("fde"),
        cell("kde_nll"),
        cell("miss_rate"),
        result["n_agents"],
    ]
    if unit == "px":
        headers[4:4] = ["ADE (m)", "FDE (m)"]
        row[4:4] = [cell("ade_m"), cell("fde_m")]
    title = (
        f"{result['dataset']} {result['setting']}-term {result['split']} split, best of {result['samples']}, "
        f"{result['seeds']} seeds"
    )
    notes = []
    if result.get("kde_nll") is None:
        notes.append("KDE-NLL is undefined for a deterministic predictor (all samples equal)")
    if "fitted_on" in result:
        notes.append(f"noise scales fitted on: {result['fitted_on'] or 'nothing (published defaults)'}")
    return "\n".join([title, format_table(headers, [row]), *notes])


# --------------------------------------------------------------------------- env
def _env_config(args: argparse.Namespace, **extra) -> dict:
    config = {"scene": args.scene, "data_root": args.data_root, **extra}
    if getattr(args, "predictor", None):
        config["predictor"] = args.predictor
    if getattr(args, "mode", None):
        config["mode"] = args.mode
    if getattr(args, "protocol", None):
        config["episode"] = {"protocol": args.protocol}
    return config


def cmd_env_episodes(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.episodes import write_manifest

    env = DiLongCrowdEnv(config=_env_config(args, predictor="none", observation={"type": "kinematics"}))
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    episodes = [dataclasses.replace(e, seed=args.seed) for e in env.draw_episodes(args.n, rng)]
    if len(episodes) < args.n:
        print(
            f"note: {args.scene} admits only {len(episodes)} distinct replace episodes; writing all of them"
        )
    write_manifest(args.out, episodes, meta={"scene": args.scene, "seed": args.seed, "n": args.n,
                                             "protocol": env.config["episode"]["protocol"]})  # fmt: skip
    rows = [
        [i, e.scene, f"{e.start_time:.1f}", f"{e.time_limit:.1f}", e.replaced_agent]
        for i, e in enumerate(episodes)
    ]
    print(format_table(["#", "scene", "start (s)", "limit (s)", "replaced agent"], rows[:20]))
    if len(rows) > 20:
        print(f"... {len(rows) - 20} more")
    print(f"wrote {len(episodes)} episodes to {args.out}")
    return 0


def cmd_env_video(args: argparse.Namespace) -> int:
    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.episodes import read_manifest
    from dilong_env.recording import record_episode

    env = DiLongCrowdEnv(config=_env_config(args), render_mode="rgb_array")
    episode = read_manifest(args.episodes)[args.index] if args.episodes else None
    summary = record_episode(env, args.out, policy=args.policy, seed=args.seed, episode=episode,
                             max_steps=args.max_steps, still=args.png)  # fmt: skip
    keys = [
        "success",
        "collision",
        "timeout",
        "time",
        "path_length",
        "min_distance",
        "personal_share",
        "frames",
    ]
    print(format_table(["", "value"], [[k, summary.get(k)] for k in keys]))
    print(f"wrote {summary['path']}" + (f" and {args.png}" if args.png else ""))
    return 0


# --------------------------------------------------------------------------- agents
def cmd_agent_train(args: argparse.Namespace) -> int:
    from agents.evaluation import resolve_manifest
    from agents.training import TrainConfig, train

    fields = {
        "algo": args.algo,
        "forecast": args.forecast,
        "scenes": args.scenes,
        "eval_episodes": str(resolve_manifest(args.eval_episodes)) if args.eval_episodes else None,
        "n_envs": args.n_envs,
        "total_steps": args.steps,
        "seed": args.seed,
        "out": str(args.out) if args.out else None,
        "data_root": args.data_root,
        "env_config": _json_arg(args.env_config, "--env-config"),
        "residual": args.residual,
        "residual_scale": args.residual_scale,
    }
    overrides = _json_arg(args.overrides, "--overrides")
    clash = sorted(set(overrides) & set(fields))
    if clash:
        raise ValueError(f"--overrides may not set {clash}: use their own flags")
    config = TrainConfig.from_dict({**fields, **overrides})
    out = train(config, progress=not args.quiet)
    print(f"model, logs and stats in {out}")
    return 0


def _policy(spec: str, forecast: str):
    from agents.planners import POLICIES, make_policy

    if spec in POLICIES:
        return make_policy(spec)
    path = Path(spec)
    if path.suffix == ".zip" or path.is_dir():
        from agents.training import SB3Policy

        if not (path.is_file() or (path / "model.zip").is_file()):
            raise FileNotFoundError(f"trained policy {path} does not exist")
        return SB3Policy.from_path(path)
    raise ValueError(f"unknown policy {spec!r}; expected one of {sorted(POLICIES)} or a trained model .zip")


def cmd_agent_eval(args: argparse.Namespace) -> int:
    from agents.evaluation import aggregate, eval_env_config, resolve_manifest, run_episodes, write_results
    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.episodes import read_manifest

    args.episodes = resolve_manifest(args.episodes)
    episodes = read_manifest(args.episodes)
    scenes = sorted({e.scene for e in episodes})
    policy = _policy(args.policy, args.forecast)
    config = eval_env_config(
        episodes,
        args.forecast,
        data_root=args.data_root,
        mode=args.mode,
        checkpoint=args.checkpoint,
        overrides=_json_arg(args.env_config, "--env-config"),
        trained_policy=args.policy if hasattr(policy, "model") else None,
    )
    env = DiLongCrowdEnv(config=config)
    records = run_episodes(env, policy, episodes, seed=args.seed, progress=not args.quiet)
    agg = aggregate(records, seed=args.seed)
    agg |= {
        "policy": args.policy,
        "forecast": args.forecast,
        "episodes": str(args.episodes),
        "mode": args.mode,
    }
    out = args.json or Path(args.episodes).with_suffix(f".{Path(args.policy).stem}-{args.forecast}.json")
    write_results(records, agg, out.with_suffix(".jsonl"), out)
    rows = []
    keys = ["success_rate", "collision_rate", "timeout_rate", "time_to_goal", "path_length"]
    for key in [*keys, "min_distance", "personal_share", "jerk"]:
        ci = agg.get(f"{key}_ci")
        rows.append([key, agg.get(key), "-" if ci is None else f"[{ci[0]:.3g}, {ci[1]:.3g}]"])
    print(f"{args.policy} with {args.forecast} forecasts on {len(episodes)} episodes ({', '.join(scenes)})")
    print(format_table(["metric", "value", "95% CI"], rows))
    print(f"wrote {out} and {out.with_suffix('.jsonl')}")
    return 0


# --------------------------------------------------------------------------- bench
def cmd_bench_all(args: argparse.Namespace) -> int:
    from benchmarks.suite import run

    return run(args)


# --------------------------------------------------------------------------- demo
def cmd_demo(args: argparse.Namespace) -> int:
    from benchmarks.demo import run_demo

    run_demo(args.out, data_root=args.data_root, seed=args.seed, episodes=args.episodes)
    return 0


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dilong", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument("--version", action="version", version=f"dilong-crowd {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    data = sub.add_parser("data", help="inspect datasets").add_subparsers(dest="action", required=True)
    p = data.add_parser("summary", help="per-scene agents by class, pedestrian tracks and window counts")
    _add_data_root(p)
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "sdd-processed", "ind", "eth-ucy", "synthetic"],
        help="which dataset to summarise (default: sdd)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data_summary)

    predict = sub.add_parser("predict", help="evaluate forecasters").add_subparsers(
        dest="action", required=True
    )
    p = predict.add_parser("eval", help="best-of-K ADE/FDE, KDE-NLL and miss rate on the literature's splits")
    p.add_argument("--predictor", required=True, help="cv, cv-sampled, linear, oracle, dilong")
    p.add_argument(
        "--checkpoint", default=None, help="model weights (dilong) or fitted parameters (cv-sampled)"
    )
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "ind", "synthetic"],
        help="sdd = the processed SDD splits; synthetic = the embedded plaza (no data needed)",
    )
    p.add_argument(
        "--setting", default="long", choices=["long", "short"], help="long: 1 fps 5+30; short: 2.5 fps 8+12"
    )
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    _add_data_root(p)
    p.add_argument("--samples", type=int, default=20, help="K of best-of-K (default 20)")
    p.add_argument("--seeds", type=int, default=3, help="sampling runs; mean and std over them (default 3)")
    p.add_argument("--json", type=Path, default=None, help="also write the result record to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predict_eval)
    p = predict.add_parser("train", help="train the Di-Long teacher/student pair on the processed SDD splits")
    p.add_argument("--config", default="cpu", choices=["cpu", "paper"], help="size preset (default: cpu)")
    p.add_argument(
        "--dataset",
        default="sdd",
        choices=["sdd", "sdd-raw", "ind", "synthetic"],
        help="sdd: the processed splits (default); sdd-raw / ind / synthetic: windows cut from scenes",
    )
    p.add_argument("--setting", default="long", choices=["long", "short"])
    _add_data_root(p)
    p.add_argument(
        "--window-overrides",
        default=None,
        help="WindowConfig fields as JSON for sdd-raw/ind/synthetic, e.g. '{\"pred_len\": 60}'",
    )
    p.add_argument(
        "--out", type=Path, default=Path("runs/dilong"), help="output folder (default: runs/dilong)"
    )
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--lr", type=float, default=None, help="default: the preset's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt exactly")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument(
        "--model-overrides", default=None, help="DiLongConfig fields as JSON, e.g. '{\"n_layers\": 1}'"
    )
    p.add_argument("--crop-overrides", default=None, help="CropSpec fields as JSON, e.g. '{\"grid\": 32}'")
    p.add_argument(
        "--max-train-windows", type=int, default=None, help="use only the first N training windows"
    )
    p.add_argument("--val-max-windows", type=int, default=512, help="validation subset size (default 512)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predict_train)

    envp = sub.add_parser("env", help="the DiLongCrowd-v0 environment").add_subparsers(
        dest="action", required=True
    )
    p = envp.add_parser(
        "episodes", help="write a versioned manifest of episodes that reset() replays exactly"
    )
    p.add_argument(
        "--scene", default="synthetic:plaza", help="scene id, glob or comma-free id (default: plaza)"
    )
    _add_data_root(p)
    p.add_argument("--n", type=int, default=20, help="number of episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--protocol", choices=["replace", "random"], default=None, help="default: replace")
    p.add_argument("--out", type=Path, required=True, help="manifest JSON to write")
    p.set_defaults(func=cmd_env_episodes)
    p = envp.add_parser("video", help="record one episode with a scripted policy as an .mp4")
    p.add_argument("--scene", default="synthetic:plaza")
    _add_data_root(p)
    p.add_argument("--predictor", default=None, help="none, cv, cv-sampled, linear, oracle (default: cv)")
    p.add_argument("--mode", choices=["replay", "reactive"], default=None)
    p.add_argument("--policy", choices=["goal", "random"], default="goal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=Path, default=None, help="take the episode from this manifest")
    p.add_argument("--index", type=int, default=0, help="which episode of --episodes")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--out", type=Path, required=True, help="video file (.mp4)")
    p.add_argument("--png", type=Path, default=None, help="also save the middle frame as a PNG")
    p.set_defaults(func=cmd_env_video)

    agent = sub.add_parser("agent", help="navigation policies").add_subparsers(dest="action", required=True)
    p = agent.add_parser("train", help="train an SB3 policy on forecast-aware observations")
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    p.add_argument("--forecast", choices=["none", "cv", "cv-sampled", "oracle", "dilong"], default="cv")
    p.add_argument("--scenes", nargs="+", default=["synthetic:plaza"], help="training scene ids or globs")
    p.add_argument(
        "--eval-episodes",
        default=None,
        help="held-apart manifest: a path or a shipped name (sdd-test, plaza-5; default: generated)",
    )
    p.add_argument("--n-envs", type=int, default=1, help="SubprocVecEnv workers (1: DummyVecEnv)")
    p.add_argument("--steps", type=int, default=200_000, help="total env steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--residual",
        choices=["goal", "social-force", "forecast-mpc"],
        default=None,
        help="learn a correction to this planner's action instead of the whole action (residual RL)",
    )
    p.add_argument(
        "--residual-scale", type=float, default=1.0, help="the correction's scale, in [-1, 1] action units"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="run folder (default: runs/<algo>-<forecast>-seed<S>)"
    )
    p.add_argument("--env-config", default=None, help="env config overrides as JSON")
    p.add_argument(
        "--overrides",
        default=None,
        help='TrainConfig fields as JSON (see agents.training), e.g. {"learning_rate": 1e-4}',
    )
    _add_data_root(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_agent_train)
    p = agent.add_parser(
        "eval", help="run a policy on a fixed episode manifest; per-episode JSONL + aggregate"
    )
    p.add_argument("--policy", required=True, help="goal, social-force, forecast-mpc or a trained model .zip")
    p.add_argument(
        "--forecast", choices=["none", "cv", "cv-sampled", "linear", "oracle", "dilong"], default="cv"
    )
    p.add_argument("--checkpoint", type=Path, default=None, help="Di-Long checkpoint for --forecast dilong")
    p.add_argument(
        "--episodes",
        type=Path,
        required=True,
        help="episode manifest (dilong env episodes), or a shipped one: plaza-5, sdd-test",
    )
    p.add_argument("--mode", choices=["replay", "reactive"], default="replay")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-config", default=None, help="env config overrides as JSON")
    p.add_argument("--json", type=Path, default=None, help="aggregate JSON (the JSONL goes beside it)")
    _add_data_root(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_agent_eval)

    p = sub.add_parser("demo", help="the main job on the embedded scene (no data needed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("--episodes", type=int, default=6, help="held-apart episodes per planner")
    p.add_argument("--out", type=Path, default=Path("results/demo"), help="folder for the demo's files")
    _add_data_root(p)
    p.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="the benchmark suite").add_subparsers(dest="action", required=True)
    p = bench.add_parser("all", help="run every benchmark (or --only some), then optionally the README")
    from benchmarks.suite import add_arguments

    add_arguments(p)
    p.set_defaults(func=cmd_bench_all)
    return parser


def _version() -> str:
    from dilong_env import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    from predictors.data.errors import DataError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.debug else logging.WARNING, format="%(levelname)s %(message)s"
    )
    try:
        return int(args.func(args) or 0)
    except (DataError, ValueError, FileNotFoundError) as exc:
        if args.debug:
            raise
        print(f"dilong: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dilong: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
