"""Where a trained PPO policy's Gaussian lies against the action bounds, over held-apart episodes.

PPO samples each action component from a Gaussian and the env clips the sample to [-1, 1]. A
component whose mean has drifted past a bound draws the bound's action almost every time: the
policy no longer tries anything else there, and PPO gets no estimate of whether something else
is better (for the robot's forward component, whether braking is). For each policy this runs its
deterministic actions through a manifest's episodes, as ``dilong agent eval`` does, and at every
state reads the Gaussian the policy would sample from. Per action component it prints the
mean's percentiles, the share of states whose mean lies past a bound and past it by more than
one std, and the expected share of samples strictly inside the bounds (what the policy still
explores: 0.5 where the mean sits on a bound, near 0 where it is far past one).

    python -m benchmarks.action_saturation POLICY [POLICY ...] [--episodes plaza-5-all]
        [--limit N] [--json OUT]

POLICY is a shipped trained policy (``ppo-dilong-plaza-v3``), a run folder or a model ``.zip``
of a PPO run; planners and SAC (which squashes its actions) have no such Gaussian.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from scipy.stats import norm
from tqdm.auto import tqdm

from predictors.atomic import atomic_write_json
from predictors.cli import add_data_root
from predictors.data.root import DataRoot
from predictors.integrity import sign_json
from predictors.tables import format_table

PERCENTILES = (10, 50, 90)


def gaussian_states(policy: Any, env: Any, episodes: list, seed: int = 0, progress: bool = True) -> dict:
    """(T, A) means and stds of the policy's Gaussian at every state of its deterministic episodes."""
    model = policy.model
    means: list[np.ndarray] = []
    stds: list[np.ndarray] = []
    for i, episode in enumerate(tqdm(episodes, desc=f"episodes ({policy.name})", disable=not progress)):
        obs, _ = env.reset(seed=seed + i, options={"episode": episode})
        policy.reset(env)
        done = False
        while not done:
            tensor, _ = model.policy.obs_to_tensor(policy.model_input(obs))
            with th.no_grad():
                dist = model.policy.get_distribution(tensor).distribution
            means.append(dist.mean.cpu().numpy()[0])
            stds.append(dist.stddev.cpu().numpy()[0])
            obs, _, terminated, truncated, _ = env.step(policy.act(obs, env))
            done = terminated or truncated
    return {"mean": np.array(means), "std": np.array(stds)}


def saturation(mean: np.ndarray, std: np.ndarray, low: float = -1.0, high: float = 1.0) -> list[dict]:
    """Per action component: the mean's percentiles, shares of states past a bound, samples inside."""
    past = (mean > high) | (mean < low)
    far = (mean > high + std) | (mean < low - std)
    inside = norm.cdf((high - mean) / std) - norm.cdf((low - mean) / std)
    return [
        {
            "component": k,
            "mean_percentiles": {
                str(p): float(v)
                for p, v in zip(PERCENTILES, np.percentile(mean[:, k], PERCENTILES), strict=True)
            },
            "std_median": float(np.median(std[:, k])),
            "past_bound": float(past[:, k].mean()),
            "past_bound_by_std": float(far[:, k].mean()),
            "samples_inside": float(inside[:, k].mean()),
        }
        for k in range(mean.shape[1])
    ]


def _policy_env(spec: str, episodes: list, data_root: str | None) -> tuple[Any, Any]:
    """The PPO policy a spec names and the env that evaluates it (its training run's settings)."""
    from agents.evaluation import eval_env_config
    from agents.policies import resolve_policy, trained_policy_path
    from agents.sb3_policy import trained_run_config
    from dilong_env.env import DiLongCrowdEnv

    trained = trained_policy_path(spec)
    if trained is None:
        raise ValueError(f"{spec!r} is not a trained policy: a planner has no Gaussian to read")
    policy = resolve_policy(spec)
    run = trained_run_config(trained) or {}
    if run.get("algo", "ppo") != "ppo" or policy.residual is not None:
        raise ValueError(f"{spec!r} is not a plain PPO policy (its run: algo {run.get('algo')!r}, residual)")
    config = eval_env_config(episodes, run.get("forecast", "cv"), data_root=data_root, trained_policy=trained)
    return policy, DiLongCrowdEnv(config=config)


def main(argv: list[str] | None = None) -> int:
    from agents.evaluation import resolve_manifest
    from dilong_env.episodes import read_manifest

    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.action_saturation", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "policies", nargs="+", help="shipped trained policies, run folders or model .zip files"
    )
    parser.add_argument("--episodes", default="plaza-5-all", help="manifest: a path or a shipped name")
    parser.add_argument("--limit", type=int, default=None, help="only the manifest's first N episodes")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i, as agent eval")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here (signed JSON)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_data_root(parser)
    args = parser.parse_args(argv)
    if args.limit is not None and args.limit < 1:
        parser.error(f"--limit must be at least 1, got {args.limit}")
    manifest = resolve_manifest(args.episodes)
    try:
        episodes = read_manifest(manifest)[: args.limit]
    except (OSError, ValueError) as exc:
        parser.error(f"--episodes {args.episodes}: {exc}")
    data_root = DataRoot.resolve(args.data_root).config_value
    results: dict[str, Any] = {"episodes": str(manifest), "n_episodes": len(episodes), "policies": {}}
    for spec in args.policies:
        try:
            policy, env = _policy_env(spec, episodes, data_root)
        except (OSError, ValueError) as exc:
            parser.error(str(exc))
        states = gaussian_states(policy, env, episodes, seed=args.seed, progress=not args.quiet)
        env.close()
        rows = saturation(states["mean"], states["std"])
        results["policies"][spec] = {"states": len(states["mean"]), "components": rows}
        print(f"{spec} on {len(episodes)} episodes of {Path(manifest).stem} ({len(states['mean']):,} states)")
        headers = [
            "component",
            *(f"mean p{p}" for p in PERCENTILES),
            "std p50",
            "past bound",
            "past by > std",
            "samples inside",
        ]
        table = [
            [r["component"], *(f"{v:.2f}" for v in r["mean_percentiles"].values()), f"{r['std_median']:.2f}",
             f"{r['past_bound']:.2f}", f"{r['past_bound_by_std']:.2f}", f"{r['samples_inside']:.2f}"]
            for r in rows
        ]  # fmt: skip
        print(format_table(headers, table))
    if args.json is not None:
        atomic_write_json(args.json, sign_json(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
