"""The main job (`dilong demo`, the README's first command): the whole pipeline in a few minutes.

On the embedded plaza, with no data: the scene's summary; forecast accuracy of the baselines
(and of the shipped Di-Long checkpoint, when the install has one) on the plaza's test split;
the goal, social-force and forecast-MPC planners and the shipped trained policies of the scene
(`agents.policies.shipped_policies`) on the same held-apart episodes; a video of a forecast-MPC
episode; a printed summary and ``summary.json``. With a data root (``--data-root`` or
``$DILONG_DATA_ROOT``) the forecast evaluation and the episodes run on SDD as well.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.data.root import DataRoot, DataRootLike
from predictors.tables import format_table


def _forecast_rows(dataset: str, data_root: DataRoot, predictors: list[tuple[str, str | None]]) -> list[dict]:
    from predictors.evaluation import EvalConfig, evaluate

    rows = []
    for name, checkpoint in predictors:
        cfg = EvalConfig(predictor=name, dataset=dataset, setting="long", seeds=1, checkpoint=checkpoint,
                         data_root=data_root)  # fmt: skip
        rows.append(evaluate(cfg, progress=False))
    return rows


def _navigation_rows(env_config: dict, n_episodes: int, seed: int) -> tuple[list[dict], list]:
    from agents.evaluation import aggregate, run_episodes
    from agents.planners import make_policy
    from dilong_env.env import DiLongCrowdEnv

    env = DiLongCrowdEnv(config=env_config)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    episodes = [env.sample_episode(rng) for _ in range(n_episodes)]
    rows = []
    for policy in ("goal", "social-force", "forecast-mpc"):
        agg = aggregate(
            run_episodes(env, make_policy(policy), episodes, seed=seed, progress=False), seed=seed
        )
        rows.append({"policy": policy, **agg})
    return rows, episodes


def _trained_rows(dataset: str, episodes: list, data_root: str | None, seed: int) -> list[dict]:
    """The shipped trained policies of ``dataset``'s scenes on the planners' episodes, each in its
    training run's env setting (observation frame, guidance) with its own forecasts."""
    from agents.evaluation import aggregate, eval_env_config, run_episodes
    from agents.policies import resolve_policy, shipped_policies
    from agents.sb3_policy import trained_run_config
    from dilong_env.env import DiLongCrowdEnv

    rows = []
    for name, path in shipped_policies().items():
        run = trained_run_config(path) or {}
        if not run.get("scenes") or not all(s.startswith(f"{dataset}:") for s in run["scenes"]):
            continue
        # online forecasts: a replay cache would forecast the whole scene first (minutes for
        # Di-Long on a fresh machine), the demo's few episodes need a few seconds of them
        online = {"forecast": {"cache": False}}
        config = eval_env_config(
            episodes, run["forecast"], data_root=data_root, overrides=online, trained_policy=path
        )
        env = DiLongCrowdEnv(config=config)
        records = run_episodes(env, resolve_policy(name), episodes, seed=seed, progress=False)
        rows.append({"policy": f"{name} ({run['forecast']})", **aggregate(records, seed=seed)})
    return rows


def run_demo(out: str | Path, data_root: DataRootLike = None, seed: int = 0, episodes: int = 6) -> dict:
    """Run the demo, write its files into ``out`` and return the summary."""
    from dilong_env.env import DiLongCrowdEnv
    from dilong_env.recording import record_episode
    from predictors.data.summary import scene_summary
    from predictors.data.synthetic import make_plaza_scene
    from predictors.dilong.serving import DEFAULT_CHECKPOINT

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root = DataRoot.resolve(data_root)  # once; env configs get its folder as a string
    data_root = root.config_value
    t0 = time.perf_counter()
    summary: dict = {"data_root": data_root}

    scene = make_plaza_scene(seed=0)
    summary["scene"] = {"id": scene.scene_id, **scene_summary(scene)}
    print(f"1/4 embedded scene {scene.scene_id}: {summary['scene']['pedestrian_tracks']} pedestrian tracks, "
          f"{summary['scene']['windows_long']} long-term windows")  # fmt: skip

    predictors: list[tuple[str, str | None]] = [("cv", None), ("cv-sampled", None), ("linear", None)]
    if DEFAULT_CHECKPOINT.is_file():
        predictors.append(("dilong", None))
    datasets = ["synthetic"] + (["sdd"] if data_root else [])
    summary["forecasts"] = {}
    for dataset in datasets:
        print(f"2/4 forecast accuracy, {dataset} long-term test split (best of 20)")
        rows = _forecast_rows(dataset, root, predictors)
        summary["forecasts"][dataset] = rows
        unit = rows[0]["unit"]
        print(format_table(
            ["predictor", f"ADE ({unit})", f"FDE ({unit})", "miss rate", "agents"],
            [[r["predictor"], r["ade"], r["fde"], r["miss_rate"], r["n_agents"]] for r in rows],
        ))  # fmt: skip

    scenes = {"synthetic": "synthetic:plaza-5"} | ({"sdd": "sdd:gates/video2"} if data_root else {})
    summary["navigation"] = {}
    for dataset, scene_id in scenes.items():
        print(f"3/4 planners (cv forecasts) and shipped trained policies on {episodes} held-apart "
              f"episodes of {scene_id}")  # fmt: skip
        cfg = {"scene": scene_id, "data_root": data_root, "predictor": "cv"}
        rows, eps = _navigation_rows(cfg, episodes, seed)
        rows += _trained_rows(dataset, eps, data_root, seed)
        summary["navigation"][dataset] = rows
        keys = ["policy", "success_rate", "collision_rate", "time_to_goal", "min_distance"]
        headers = ["policy", "success", "collision", "time to goal (s)", "min distance (m)"]
        print(format_table(headers, [[r[k] for k in keys] for r in rows]))
        if dataset == "synthetic":
            from agents.planners import make_policy

            env = DiLongCrowdEnv(config=cfg, render_mode="rgb_array")
            mpc = make_policy("forecast-mpc")
            still = out / "demo_episode.png"
            video = record_episode(
                env,
                out / "demo_episode.mp4",
                policy=mpc,
                seed=seed,
                episode=eps[0],
                still=still,
                progress=False,
            )
            summary["video"] = video["path"]
            print(f"4/4 forecast-MPC episode video: {video['path']} ({video['frames']} frames, "
                  f"success={video.get('success')}, collision={video.get('collision')})")  # fmt: skip
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_json(out / "summary.json", summary)
    print(f"demo finished in {summary['seconds']} s; files in {out}")
    return summary
