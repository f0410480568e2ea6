"""The ``dilong agent`` subcommands: train an SB3 policy, evaluate any policy on a manifest.

The ``dilong`` command is assembled in `benchmarks.cli.main`; this module only adds the
subcommands that are about agents, and imports nothing above it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from predictors.cli import add_data_root, json_object
from predictors.data.root import DataRoot
from predictors.tables import format_table

if TYPE_CHECKING:
    from agents.train_config import TrainConfig


#: ``dilong agent train`` flags that fix a run's settings: a resumed run takes them from its folder.
RUN_SETTING_FLAGS = ("algo", "forecast", "scenes", "eval_episodes", "n_envs", "seed", "residual",
                     "residual_scale", "env_config")  # fmt: skip
#: TrainConfig fields ``dilong agent train`` sets from its own flags (so --overrides may not).
TRAIN_FLAGS = {"algo": "--algo", "forecast": "--forecast", "scenes": "--scenes",
               "eval_episodes": "--eval-episodes", "n_envs": "--n-envs", "workers": "--workers",
               "total_steps": "--steps", "seed": "--seed", "out": "--out", "data_root": "--data-root",
               "env_config": "--env-config", "residual": "--residual",
               "residual_scale": "--residual-scale"}  # fmt: skip


def cmd_agent_train(args: argparse.Namespace) -> int:
    from agents.train import train

    overrides = json_object(args.overrides, "--overrides", '{"learning_rate": 1e-4}')
    saved = args.out / "train_config.json" if args.resume and args.out else None
    if args.resume and args.out is None:
        raise ValueError("--resume needs --out, the folder of the run to continue")
    if saved is not None and saved.is_file():
        config = _resumed_config(args, saved, overrides)
    else:
        config = _new_config(args, overrides)
    out = train(config, progress=not args.quiet, resume=args.resume)
    print(f"model, logs and stats in {out}")
    return 0


def _resumed_config(args: argparse.Namespace, saved: Path, overrides: dict) -> TrainConfig:
    """The saved config of the run in ``--out``, with the new --steps / --workers / --data-root and
    --overrides (`agents.train` refuses any that a resumed run may not change)."""
    import json

    from agents.train_config import TrainConfig

    given = [f"--{dest.replace('_', '-')}" for dest in RUN_SETTING_FLAGS if getattr(args, dest) is not None]
    if given:
        raise ValueError(
            f"--resume continues the run in {args.out} with the settings in {saved}; drop {given} "
            "(--steps, --workers, --data-root and --overrides may change)"
        )
    fields = json.loads(saved.read_text())["config"]
    if args.steps is not None:
        fields["total_steps"] = args.steps
    if args.workers is not None:
        fields["workers"] = args.workers
    if args.data_root is not None:
        fields["data_root"] = DataRoot.resolve(args.data_root).config_value
    return TrainConfig.from_dict({**fields, **overrides, "out": str(args.out)})


def _new_config(args: argparse.Namespace, overrides: dict) -> TrainConfig:
    """The config of a new run: the flags, the --overrides, TrainConfig's defaults for the rest."""
    from agents.evaluation import resolve_manifest
    from agents.train_config import TrainConfig

    fields = {
        "algo": args.algo,
        "forecast": args.forecast,
        "scenes": args.scenes,
        "eval_episodes": str(resolve_manifest(args.eval_episodes)) if args.eval_episodes else None,
        "n_envs": args.n_envs,
        "workers": args.workers,
        "total_steps": args.steps,
        "seed": args.seed,
        "out": str(args.out) if args.out else None,
        "data_root": DataRoot.resolve(args.data_root).config_value,
        "env_config": json_object(args.env_config, "--env-config", '{"mode": "reactive"}'),
        "residual": args.residual,
        "residual_scale": args.residual_scale,
    }
    clash = sorted(set(overrides) & set(fields))
    if clash:
        raise ValueError(f"--overrides may not set {clash}: use their own flags")
    # flags left out take TrainConfig's documented defaults
    fields = {k: v for k, v in fields.items() if v is not None}
    return TrainConfig.from_dict({**fields, **overrides})


def cmd_agent_tune(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("optuna") is None:
        raise ValueError('dilong agent tune needs Optuna, which is not installed: pip install -e ".[tune]"')
    from agents.tuning import SPACE, TuneConfig, tune

    base = json_object(args.overrides, "--overrides", '{"n_envs": 16}')
    env_config = json_object(args.env_config, "--env-config", '{"guidance": {"type": "path"}}')
    if env_config:
        base["env_config"] = env_config
    if args.scenes:
        base["scenes"] = args.scenes
    space = list(SPACE) if args.space is None else [s.strip() for s in args.space.split(",") if s.strip()]
    if args.forecast == "none" and args.space is None:
        space.remove("horizon_steps")  # the observed forecast's length: nothing to search without one
    config = TuneConfig(
        out=str(args.out), forecast=args.forecast, base=base, space=space, n_trials=args.trials,
        trial_steps=args.trial_steps, evals_per_trial=args.evals, val_scenes=args.val_scenes,
        n_val_episodes=args.val_episodes, seed=args.seed, jobs=args.jobs,
    )  # fmt: skip
    summary = tune(config, data_root=args.data_root, progress=not args.quiet)
    rows = sorted(
        (t for t in summary["trials"] if t["state"] in ("complete", "pruned")),
        key=lambda t: -1.0 if t["success"] is None else -t["success"],
    )
    head = ["trial", "state", "val success", "train success", "wall (s)", *config.space]
    table = [
        [f"{t['number']} (defaults)" if t.get("defaults") else t["number"], t["state"], t["success"],
         t["train_success"], None if t["wall_s"] is None else round(t["wall_s"]),
         *(t["params"].get(p) for p in config.space)]
        for t in rows
    ]  # fmt: skip
    print(format_table(head, table))
    best = summary["best"]
    if best is None:
        print("no trial completed")
    else:
        print(f"best: trial {best['number']}, validation success {best['success']:.2f}; train it with")
        print(f"  {best['command']}")
    if summary["importance"]:
        print("importance: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["importance"].items()))
    print(f"study and trials in {args.out}")
    return 0


def cmd_agent_eval(args: argparse.Namespace) -> int:
    from agents.evaluation import (
        aggregate,
        eval_env_config,
        resolve_manifest,
        run_episodes,
        write_episode_results,
    )
    from agents.policies import resolve_policy, trained_policy_path
    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.episodes import read_manifest

    args.episodes = resolve_manifest(args.episodes)
    episodes = read_manifest(args.episodes)
    scenes = sorted({e.scene for e in episodes})
    policy = resolve_policy(args.policy)
    trained = trained_policy_path(args.policy)
    if args.forecast is None:
        # a trained policy is evaluated with the forecasts it was trained on unless told otherwise
        from agents.sb3_policy import trained_run_config

        run = trained_run_config(trained) if trained is not None else None
        args.forecast = (run or {}).get("forecast", "cv")
    config = eval_env_config(
        episodes,
        args.forecast,
        data_root=DataRoot.resolve(args.data_root).config_value,
        mode=args.mode,
        checkpoint=args.checkpoint,
        overrides=json_object(args.env_config, "--env-config", '{"mode": "reactive"}'),
        trained_policy=trained,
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
    # by default under ./runs/eval, not beside the manifest: a shipped one lives in the package
    name = f"{Path(args.episodes).stem}.{Path(args.policy).stem}-{args.forecast}.json"
    out = args.json or Path("runs") / "eval" / name
    write_episode_results(records, agg, out.with_suffix(".jsonl"), out)
    rows = []
    keys = ["success_rate", "collision_rate", "timeout_rate", "time_to_goal", "path_length"]
    for key in [*keys, "min_distance", "personal_share", "jerk"]:
        ci = agg.get(f"{key}_ci")
        rows.append([key, agg.get(key), "-" if ci is None else f"[{ci[0]:.3g}, {ci[1]:.3g}]"])
    print(f"{args.policy} with {args.forecast} forecasts on {len(episodes)} episodes ({', '.join(scenes)})")
    print(format_table(["metric", "value", "95% CI"], rows))
    print(f"wrote {out} and {out.with_suffix('.jsonl')}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``agent`` to the ``dilong`` command's subparsers."""
    agent = sub.add_parser("agent", help="navigation policies").add_subparsers(dest="action", required=True)
    p = agent.add_parser("train", help="train an SB3 policy on forecast-aware observations")
    # run settings default to None, i.e. TrainConfig's defaults, so --resume can tell what was given
    p.add_argument("--algo", choices=["ppo", "sac"], default=None, help="default ppo")
    forecasts = ["none", "cv", "cv-sampled", "oracle", "dilong"]
    p.add_argument("--forecast", choices=forecasts, default=None, help="default cv")
    p.add_argument(
        "--scenes", nargs="+", default=None, help="training scene ids or globs (default synthetic:plaza)"
    )
    p.add_argument(
        "--eval-episodes",
        default=None,
        help="manifest evaluated on while training, which picks best/: a path or a shipped name "
        "(default: generated on the validation scenes, synthetic:plaza-4 for the plaza; SDD's test videos)",
    )
    p.add_argument("--n-envs", type=int, default=None, help="envs stepped together (default 16)")
    p.add_argument(
        "--workers", type=int, default=None, help="processes the envs are spread over (default 1: this one)"
    )
    p.add_argument("--steps", type=int, default=None, help="total env steps (default 1,000,000)")
    p.add_argument("--seed", type=int, default=None, help="default 0")
    p.add_argument(
        "--residual",
        choices=["goal", "social-force", "forecast-mpc"],
        default=None,
        help="learn a correction to this planner's action instead of the whole action (residual RL)",
    )
    p.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="the correction's scale, in [-1, 1] action units (default 1.0)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="run folder (default: runs/<algo>-<forecast>-seed<S>)"
    )
    p.add_argument("--env-config", default=None, help="env config overrides as JSON")
    p.add_argument(
        "--overrides",
        default=None,
        help='TrainConfig fields as JSON (see agents.train_config), e.g. {"learning_rate": 1e-4}',
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its newest checkpoint with its own settings (or train a "
        "finished run further to a larger --steps); starts it if --out holds none",
    )
    add_data_root(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_agent_train)
    p = agent.add_parser(
        "tune", help="search PPO hyperparameters with Optuna on validation scenes (resumable, parallel)"
    )
    p.add_argument("--forecast", choices=forecasts, default="dilong", help="default dilong")
    p.add_argument("--out", type=Path, required=True, help="study folder (resumed when it holds one)")
    p.add_argument("--trials", type=int, default=20, help="finished trials the study stops at (default 20)")
    p.add_argument("--trial-steps", type=int, default=300_000, help="env steps a trial (default 300,000)")
    p.add_argument("--evals", type=int, default=3, help="validation evaluations a trial (default 3)")
    p.add_argument("--jobs", type=int, default=1, help="trials run at once, one process and core each")
    p.add_argument(
        "--space",
        default=None,
        help="comma-separated hyperparameters to search (default: all of agents.tuning.SPACE)",
    )
    p.add_argument("--scenes", nargs="+", default=None, help="training scenes (default synthetic:plaza)")
    p.add_argument(
        "--val-scenes", nargs="+", default=None,
        help="validation scenes, apart from training and test (default synthetic:plaza-4 for the plaza)",
    )  # fmt: skip
    p.add_argument("--val-episodes", type=int, default=60, help="validation episodes (default 60)")
    p.add_argument("--seed", type=int, default=0, help="training seed of every trial (default 0)")
    p.add_argument("--env-config", default=None, help="env config overrides every trial shares, as JSON")
    p.add_argument("--overrides", default=None, help="TrainConfig fields every trial shares, as JSON")
    add_data_root(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_agent_tune)
    p = agent.add_parser(
        "eval", help="run a policy on a fixed episode manifest; per-episode JSONL + aggregate"
    )
    p.add_argument(
        "--policy",
        required=True,
        help="goal, social-force, forecast-mpc, a shipped trained policy (see README: Agents), a trained "
        "run folder or model .zip",
    )
    p.add_argument(
        "--forecast",
        choices=["none", "cv", "cv-sampled", "linear", "oracle", "dilong"],
        default=None,
        help="predictor of the observed forecasts (default: a trained policy's own, else cv)",
    )
    p.add_argument("--checkpoint", type=Path, default=None, help="Di-Long checkpoint for --forecast dilong")
    p.add_argument(
        "--episodes",
        type=Path,
        required=True,
        help="episode manifest (dilong env episodes), or a shipped one (plaza-5, plaza-5-all, sdd-test, "
        "sdd-test-random, sdd-test-random-240)",
    )
    p.add_argument("--mode", choices=["replay", "reactive"], default="replay")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-config", default=None, help="env config overrides as JSON")
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        help="aggregate JSON, the JSONL beside it (default: runs/eval/<manifest>.<policy>-<forecast>.json)",
    )
    add_data_root(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_agent_eval)
