"""The ``dilong`` command: every layer's subcommands under one parser, plain-words errors.

Errors in the user's input (a missing data root, a malformed file, an unknown option value) are
printed as one plain sentence and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import agents.cli
import dilong_env.cli
import predictors.cli
from predictors.cli import add_data_root


def cmd_bench_all(args: argparse.Namespace) -> int:
    from benchmarks.suite import run

    return run(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from benchmarks.cli.demo import run_demo

    run_demo(args.out, data_root=args.data_root, seed=args.seed, episodes=args.episodes)
    return 0


def _add_top_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job on the embedded scene (no data needed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("--episodes", type=int, default=6, help="held-apart episodes per planner")
    p.add_argument("--out", type=Path, default=Path("results/demo"), help="folder for the demo's files")
    add_data_root(p)
    p.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="the benchmark suite").add_subparsers(dest="action", required=True)
    p = bench.add_parser("all", help="run every benchmark (or --only some), then optionally the README")
    from benchmarks.suite import add_arguments

    add_arguments(p)
    p.set_defaults(func=cmd_bench_all)


def build_parser() -> argparse.ArgumentParser:
    """The whole ``dilong`` parser: data, predict, env, agent, demo, bench."""
    parser = argparse.ArgumentParser(prog="dilong", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument("--version", action="version", version=f"dilong-crowd {predictors.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    predictors.cli.add_commands(sub)
    dilong_env.cli.add_commands(sub)
    agents.cli.add_commands(sub)
    _add_top_commands(sub)
    return parser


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
