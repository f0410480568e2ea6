"""The ``dilong env`` subcommands: episode manifests and episode videos.

The ``dilong`` command is assembled in `benchmarks.cli.main`; this module only adds the
subcommands that are about the environment, and imports nothing above it. Arguments out of range
(``--n 0``, ``--max-steps -5``, an ``--index`` past the manifest's end, an ``--out`` that is a
folder) are refused as a ValueError, which the ``dilong`` command prints as one sentence with
exit status 2, before any scene is loaded.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from predictors.cli import add_data_root
from predictors.data.root import DataRoot
from predictors.tables import format_table


def _env_config(args: argparse.Namespace, **extra) -> dict:
    config = {"scene": args.scene, "data_root": DataRoot.resolve(args.data_root).config_value, **extra}
    if getattr(args, "predictor", None):
        config["predictor"] = args.predictor
    if getattr(args, "mode", None):
        config["mode"] = args.mode
    if getattr(args, "protocol", None):
        config["episode"] = {"protocol": args.protocol}
    return config


def _at_least(value: int | None, low: int, flag: str) -> None:
    if value is not None and value < low:
        raise ValueError(f"{flag} must be at least {low}, got {value}")


def _not_a_folder(path: Path | None, flag: str, example: str) -> None:
    if path is not None and path.is_dir():
        raise ValueError(f"{flag} {path} is a folder: give a file path, e.g. {path / example}")


def cmd_env_episodes(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.episodes import write_manifest

    _at_least(args.n, 1, "--n")
    _at_least(args.seed, 0, "--seed")
    _not_a_folder(args.out, "--out", "episodes.json")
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

    _at_least(args.max_steps, 1, "--max-steps")
    _at_least(args.seed, 0, "--seed")
    _not_a_folder(args.out, "--out", "episode.mp4")
    _not_a_folder(args.png, "--png", "episode.png")
    episode = None
    if args.episodes:
        episodes = read_manifest(args.episodes)
        if not 0 <= args.index < len(episodes):
            raise ValueError(
                f"--index {args.index} is out of range: {args.episodes} holds {len(episodes)} episode(s) "
                f"(indices 0 to {len(episodes) - 1})"
            )
        episode = episodes[args.index]
    env = DiLongCrowdEnv(config=_env_config(args), render_mode="rgb_array")
    if episode is not None:
        env.check_episode(episode, where=f"{args.episodes}: episode {args.index}")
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


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``env`` to the ``dilong`` command's subparsers."""
    envp = sub.add_parser("env", help="the DiLongCrowd-v0 environment").add_subparsers(
        dest="action", required=True
    )
    p = envp.add_parser(
        "episodes", help="write a versioned manifest of episodes that reset() replays exactly"
    )
    p.add_argument(
        "--scene", default="synthetic:plaza", help="scene id, glob or comma-free id (default: plaza)"
    )
    add_data_root(p)
    p.add_argument("--n", type=int, default=20, help="number of episodes (at least 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--protocol", choices=["replace", "random"], default=None, help="default: replace")
    p.add_argument("--out", type=Path, required=True, help="manifest JSON to write")
    p.set_defaults(func=cmd_env_episodes)
    p = envp.add_parser("video", help="record one episode with a scripted policy as an .mp4")
    p.add_argument("--scene", default="synthetic:plaza")
    add_data_root(p)
    p.add_argument("--predictor", default=None, help="none, cv, cv-sampled, linear, oracle (default: cv)")
    p.add_argument("--mode", choices=["replay", "reactive"], default=None)
    p.add_argument("--policy", choices=["goal", "random"], default="goal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=Path, default=None, help="take the episode from this manifest")
    p.add_argument("--index", type=int, default=0, help="which episode of --episodes (from 0)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (at least 1)")
    p.add_argument("--out", type=Path, required=True, help="video file (.mp4)")
    p.add_argument("--png", type=Path, default=None, help="also save the middle frame as a PNG")
    p.set_defaults(func=cmd_env_video)
