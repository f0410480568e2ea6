"""`DiLongCrowdEnv`: a robot navigates among real, replayed pedestrians, seeing their forecasts.

The simulation (`world`, `replay`, `forecasting`) is kept apart from what the agent sees
(`observations`), how it acts (`actions`), how it is scored (`rewards`, `episode_stats`) and how
it is drawn (`rendering`). Configuration follows highway-env: `default_config()` merged with the
``config`` passed to ``gymnasium.make`` and with ``reset(options={"config": ...})``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np

from dilong_env.actions import make_action_type
from dilong_env.config import DEFAULT_CONFIG, ConfigError, merge_config, validate_config
from dilong_env.episode_stats import EpisodeStats
from dilong_env.episodes import Episode, replace_episodes, sample_random_episode
from dilong_env.forecasting import ForecastProvider, ForecastSet, fill_invalid, predictor_identity
from dilong_env.guidance import FreeSpaceGraph, Route
from dilong_env.observations import ObservationInputs, make_observation_type
from dilong_env.range_scan import RangeScanner
from dilong_env.replay import ReactiveConfig, ReactiveCrowd, ReplayTracks
from dilong_env.rewards import expected_intrusions, reward_components
from dilong_env.world import World, WorldConfig, extract_obstacles
from predictors.data import catalog
from predictors.data.cache import ArrayCache
from predictors.data.scene import AGENT_CLASSES, PEDESTRIAN, SEMANTIC_CLASSES, Scene
from predictors.protocol import LONG_TERM, SHORT_TERM, SceneContext
from predictors.registry import make_predictor

#: Semantic classes the robot cannot enter (become pymunk obstacles): structure and tree.
BLOCKING_CLASSES = (SEMANTIC_CLASSES.index("structure"), SEMANTIC_CLASSES.index("tree"))
WALKABLE_CLASSES = tuple(i for i in range(len(SEMANTIC_CLASSES)) if i not in BLOCKING_CLASSES and i != 0)
SETTINGS = {"long": LONG_TERM, "short": SHORT_TERM}
CLASS_INDEX = {name: i for i, name in enumerate(AGENT_CLASSES)}


@dataclass
class SceneAssets:
    """Everything built once per scene and reused across episodes."""

    scene: Scene
    replay: ReplayTracks
    obstacles: list[np.ndarray]
    free_space: np.ndarray  # (H, W) bool: walkable pixels with room for the robot
    world: World
    class_index: np.ndarray  # (A,) int
    radii: np.ndarray  # (A,) m
    is_pedestrian: np.ndarray  # (A,) bool
    paths: FreeSpaceGraph | None = None  # shortest free paths (guidance, episode feasibility)
    scanner: RangeScanner | None = None
    forecasts: ForecastProvider | None = None
    renderer: Any = None
    #: The replay with pedestrians that leave the robot no room at start or goal hidden, built
    #: on the first replace-protocol episode of the scene.
    episode_candidates: Any = None


class DiLongCrowdEnv(gym.Env):
    """Crowd navigation among replayed (or reactive) real pedestrians with forecast-aware observations."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, config: dict | None = None, render_mode: str | None = None):
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._assets: dict[str, SceneAssets] = {}
        self._apply_config(merge_config(self.default_config(), config))
        self._episode: Episode | None = None
        #: Set to a dict to accumulate seconds per step phase (benchmarks/env_throughput.py does).
        self.timings: dict[str, float] | None = None

    # ----------------------------------------------------------------- configuration
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The documented defaults (see `dilong_env.config.DEFAULT_CONFIG` for units)."""
        return copy.deepcopy(DEFAULT_CONFIG)

    def _apply_config(self, config: dict[str, Any]) -> None:
        validate_config(config)
        old = getattr(self, "config", None)
        self.config = config
        self.dt = 1.0 / config["policy_hz"]
        self.substeps = round(config["physics_hz"] / config["policy_hz"])
        self.metadata = {**self.metadata, "render_fps": config["policy_hz"]}
        patterns = config["scene"] if isinstance(config["scene"], list | tuple) else [config["scene"]]
        self.scene_ids = [s for p in patterns for s in catalog.expand_scene_pattern(p, config["data_root"])]
        for scene_id in self.scene_ids:
            catalog.check_scene(scene_id, config["data_root"])
        self.setting = SETTINGS[config["forecast"]["setting"]]
        self.predictor = None
        if config["predictor"] != "none":
            self.predictor = make_predictor(
                config["predictor"], setting=self.setting, **config["predictor_kwargs"]
            )
            if config["observation"]["horizon_steps"] > self.predictor.pred_len:
                raise ConfigError(
                    f"config 'observation.horizon_steps' ({config['observation']['horizon_steps']}) exceeds "
                    "the "
                    f"predictor's horizon ({self.predictor.pred_len} steps at {self.predictor.fps:g} fps)"
                )
        self.action_type = make_action_type(config["action"], config["observation"]["frame"])
        self.observation_type = make_observation_type(config["observation"])
        self.action_space = self.action_type.space
        self.observation_space = self.observation_type.space
        if old is not None and _assets_key(old) != _assets_key(config):
            self._assets = {}
        if old is None or _assets_key(old) != _assets_key(config) or _pool_key(old) != _pool_key(config):
            self._replace_pool: dict[str, list[Episode]] = {}  # scene -> its replace episodes

    # ----------------------------------------------------------------- scene assets
    def _scene_assets(self, scene_id: str) -> SceneAssets:
        if scene_id in self._assets:
            return self._assets[scene_id]
        cfg = self.config
        scene = catalog.load_scene(scene_id, cfg["data_root"])
        replay = ReplayTracks(scene)
        world_cfg = WorldConfig(robot_radius=cfg["robot"]["radius"])
        if scene.has_semantic_map:
            labels = scene.semantic_labels
            obstacles = extract_obstacles(labels, scene.meters_per_pixel, classes=BLOCKING_CLASSES)
        else:
            obstacles = []
            labels = np.ones(scene.image_size, np.uint8)
        free = _free_space(labels, scene.meters_per_pixel, cfg["robot"]["radius"] + 0.1)
        # the robot's body plus the obstacle segments' thickness: where its centre can pass
        passable = _clear_of_obstacles(labels, scene.meters_per_pixel, cfg["robot"]["radius"] + 0.05)
        g = cfg["guidance"]
        try:
            paths = FreeSpaceGraph(
                passable, scene.meters_per_pixel, g["cell_size"], g["inflation"], g["inflation_cost"]
            )
        except ValueError as exc:
            raise ValueError(
                f"scene {scene_id!r}: {exc} (guidance.cell_size {g['cell_size']} m, robot radius "
                f"{cfg['robot']['radius']} m); lower them or check the scene's semantic map"
            ) from None
        world = World(obstacles, scene.extent_m, world_cfg)
        labels_arr = np.asarray(replay.labels)
        class_index = np.array([CLASS_INDEX.get(str(lb), 0) for lb in labels_arr], np.int64)
        radii = np.array([world_cfg.agent_radii.get(str(lb), 0.3) for lb in labels_arr], np.float64)
        assets = SceneAssets(
            scene=scene,
            replay=replay,
            obstacles=obstacles,
            free_space=free,
            paths=paths,
            world=world,
            class_index=class_index,
            radii=radii,
            is_pedestrian=labels_arr == PEDESTRIAN,
        )
        if self.predictor is not None:
            use_cache = cfg["mode"] == "replay" and cfg["forecast"]["cache"]
            cache = ArrayCache(cfg["forecast"]["cache_dir"]) if use_cache else None
            identity = {
                "scene": scene_id,
                "files": [str(p) for p in catalog.scene_input_files(scene_id, cfg["data_root"])],
                "predictor_id": predictor_identity(
                    cfg["predictor"], cfg["predictor_kwargs"], getattr(self.predictor, "cache_identity", None)
                ),
            }
            context = None
            if getattr(self.predictor, "needs_context", False):
                context = SceneContext(
                    scene_id,
                    None,
                    scene.meters_per_pixel,
                    semantic_labels=scene.semantic_labels if scene.has_semantic_map else None,
                )
            assets.forecasts = ForecastProvider(
                self.predictor,
                replay,
                samples=cfg["forecast"]["samples"],
                interval=cfg["forecast"]["interval"],
                seed=cfg["forecast"]["seed"],
                cache=cache,
                cache_identity=identity,
                context=context,
            )
        obs_cfg = cfg["observation"]
        assets.scanner = RangeScanner(
            obstacles,
            scene.extent_m,
            obs_cfg["n_rays"],
            obs_cfg["ray_range"],
            robot_radius=cfg["robot"]["radius"],
        )
        self._assets[scene_id] = assets
        return assets

    # ----------------------------------------------------------------- episodes
    def replace_episodes(self, scene_id: str) -> list[Episode]:
        """Every replace-protocol episode of a scene (one per eligible pedestrian track), cached."""
        assets = self._scene_assets(scene_id)
        if assets.episode_candidates is None:
            assets.episode_candidates = _ReplayWithFreeStartGoal(assets)
        if scene_id not in self._replace_pool:
            self._replace_pool[scene_id] = replace_episodes(
                assets.episode_candidates, scene_id, self.config["episode"],
                preferred_speed=self.config["robot"]["preferred_speed"],
                connected=assets.paths.connected,
            )  # fmt: skip
        return self._replace_pool[scene_id]

    def draw_episodes(self, n: int, rng: np.random.Generator, scene_id: str | None = None) -> list[Episode]:
        """``n`` distinct episodes of one scene (or all of the env's), for a manifest.

        Replace protocol: drawn without replacement from every admissible track (fewer than ``n``
        when the scenes hold fewer); a replay is deterministic, so a repeated episode would only
        narrow the bootstrap intervals. Random protocol: ``n`` independent draws.
        """
        if n < 1:
            raise ValueError(f"the number of episodes must be at least 1, got {n}")
        scenes = [scene_id] if scene_id else self.scene_ids
        if self.config["episode"]["protocol"] != "replace":
            return [self.sample_episode(rng, scenes[int(rng.integers(len(scenes)))]) for _ in range(n)]
        pool = [e for s in scenes for e in self.replace_episodes(s)]
        return [pool[i] for i in rng.permutation(len(pool))[:n]]

    def sample_episode(self, rng: np.random.Generator | None = None, scene_id: str | None = None) -> Episode:
        """Draw an episode with the configured protocol (the env's RNG unless ``rng`` is given)."""
        rng = rng if rng is not None else self.np_random
        scene_id = scene_id or self.scene_ids[int(rng.integers(len(self.scene_ids)))]
        assets = self._scene_assets(scene_id)
        ep_cfg = self.config["episode"]
        if ep_cfg["protocol"] == "replace":
            episodes = self.replace_episodes(scene_id)
            return episodes[int(rng.integers(len(episodes)))]
        return sample_random_episode(
            scene_id,
            assets.free_space,
            assets.scene.meters_per_pixel,
            (assets.replay.t_start, max(assets.replay.t_start, assets.replay.t_end - ep_cfg["max_time"])),
            rng,
            ep_cfg,
            self.config["robot"]["preferred_speed"],
            connected=assets.paths.connected,
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"config", "episode"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; expected 'config' and/or 'episode'")
        if options.get("config"):
            self._apply_config(merge_config(self.config, options["config"]))
        episode = options.get("episode")
        if episode is None:
            episode = self.sample_episode()
        elif isinstance(episode, dict):
            episode = Episode.from_dict(episode)
        elif not isinstance(episode, Episode):
            raise ValueError(
                f"reset option 'episode' must be an Episode or a dict, got {type(episode).__name__}"
            )
        self._start_episode(episode)
        return self._observe(), self._info({})

    def _start_episode(self, episode: Episode) -> None:
        assets = self._scene_assets(episode.scene)
        self._episode = episode
        self._a = assets
        replay = assets.replay
        self._exclude = None
        if episode.replaced_agent is not None:
            self._exclude = replay.index_of(episode.replaced_agent)
        self._t0 = episode.start_time
        self.t = episode.start_time
        self._goal = np.array(episode.goal, np.float64)
        start = np.array(episode.start, np.float64)
        guidance = self.config["guidance"]
        self._route: Route | None = assets.paths.route(self._goal) if guidance["type"] == "path" else None
        self._robot_pos = start.copy()
        heading = float(np.arctan2(*(self._target() - start)[::-1]))
        # a fresh pymunk space per episode (a few ms): a reused one keeps internal state (its
        # spatial index, cached contacts) that made the same episode differ after other episodes
        assets.world = World(assets.world.obstacles, assets.world.bounds_m, assets.world.config)
        assets.world.reset_robot(start, heading)
        self._heading = heading
        self._robot_vel = np.zeros(2)
        self._stats = EpisodeStats(start, self._goal, self.dt)
        # m left to the goal from where the robot is, as progress counts them; the observation's
        # goal distance under path guidance (set before every observation)
        self._distance_left = self._progress_distance()
        self._collided = False
        self._done = False
        self._robot_path = [start.copy()]
        self._crowd = None
        if self.config["mode"] == "reactive":
            rc = ReactiveConfig(
                trigger_distance_m=self.config["reactive"]["trigger_distance"],
                release_distance_m=self.config["reactive"]["release_distance"],
                robot_radius_m=self.config["robot"]["radius"],
            )
            segments = _obstacle_segments(assets.obstacles, assets.scene.extent_m)
            self._crowd = ReactiveCrowd(replay, rc, segments)
            self._crowd.reset(self.t, exclude=self._exclude)
        self._forecast_rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        self._forecast_k: int | None = None
        self._forecast: ForecastSet | None = None
        self._forecast_lookup = np.full(len(replay.agent_ids), -1, np.int64)
        self._lut = np.full(len(replay.agent_ids), -1, np.int64)  # scratch index map, kept all -1
        n_steps = int(np.ceil(episode.time_limit / self.dt)) + 2
        self._log = np.zeros((n_steps, len(replay.agent_ids), 2))
        self._log_valid = np.zeros((n_steps, len(replay.agent_ids)), bool)
        self._step_count = 0
        self._dist_cache_step = -1
        self._ghosts: set[int] = set()
        self._seen: set[int] = set()  # agents present at the start are new too: they may overlap it
        self._agents = self._agent_state(self.t)
        self._record_positions()
        self._update_forecast()

    def _clock(self) -> float:
        return time.perf_counter() if self.timings is not None else 0.0

    def _agent_state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._crowd is not None:
            return self._crowd.state()
        return self._a.replay.state(t, exclude=self._exclude)

    def _record_positions(self) -> None:
        idx, pos, _ = self._agents
        self._log[self._step_count, idx] = pos
        self._log_valid[self._step_count, idx] = True

    # ----------------------------------------------------------------- forecasts
    def _update_forecast(self) -> None:
        provider = self._a.forecasts
        if provider is None:
            return
        k = provider.grid_index(self.t)
        if k == self._forecast_k:
            return
        self._forecast_k = k
        if self._crowd is None:
            fs = provider.at(self.t)
        else:
            idx = self._agents[0]
            fs = provider.predict(idx, self._online_history(idx), self.t, self._forecast_rng)
        self._forecast = fs
        self._forecast_lookup[:] = -1
        self._forecast_lookup[fs.idx] = np.arange(len(fs.idx))

    def _online_history(self, idx: np.ndarray) -> np.ndarray:
        """Histories from the simulated positions of this episode, the recording before it."""
        fps, k_p = self.predictor.fps, self.predictor.obs_len
        times = self.t - (k_p - 1 - np.arange(k_p)) / fps
        pos, valid = self._a.replay.positions_at(idx, times)
        steps = np.round((times - self._t0) / self.dt).astype(int)
        inside = (steps >= 0) & (steps <= self._step_count)
        if inside.any():
            s = steps[inside]
            logged = self._log[s][:, idx].transpose(1, 0, 2)
            ok = self._log_valid[s][:, idx].T
            pos[:, inside] = np.where(ok[..., None], logged, pos[:, inside])
            valid[:, inside] = ok | valid[:, inside]
        return fill_invalid(pos, valid, backward=True)

    def _forecasts_for(
        self, idx: np.ndarray, pos: np.ndarray, vel: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(n, S_obs, H, 2) absolute forecasts and (n, S_obs) weights of the given agents."""
        fs = self._forecast
        s, h = self.config["observation"]["samples"], self.config["observation"]["horizon_steps"]
        rows = self._forecast_lookup[idx]
        have = rows >= 0
        if have.all():
            out = fs.samples[rows, :s, :h]
            weights = (
                fs.weights[rows, :s]
                if fs.weights is not None
                else np.full((len(idx), s), 1.0 / s, np.float32)
            )
            return out, weights
        out = np.empty((len(idx), s, h, 2), np.float32)
        weights = np.full((len(idx), s), 1.0 / s, np.float32)
        if have.any():
            out[have] = fs.samples[rows[have], :s, :h]
            if fs.weights is not None:
                weights[have] = fs.weights[rows[have], :s]
        # agents that appeared since the last forecast: constant velocity from now (documented fallback)
        steps = np.arange(1, h + 1) / self.predictor.fps
        cv = pos[~have, None, :] + vel[~have, None, :] * steps[None, :, None]
        out[~have] = cv[:, None]
        return out, weights

    # ----------------------------------------------------------------- step
    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        a = self._a
        clock = self._clock
        t_begin = clock()
        cmd_vel, heading = self.action_type.command(action, self._robot_vel, self._heading, self.dt)
        idx0, pos0, vel0 = self._agents
        t1 = self.t + self.dt
        body_idx, body_pos, body_vel = idx0, pos0, vel0
        if self._crowd is None:
            idx1, pos1, vel1 = a.replay.state(t1, exclude=self._exclude)
            lut = self._lut
            lut[idx1] = np.arange(len(idx1))
            nxt = lut[idx0]
            lut[idx1] = -1
            body_vel = vel0.copy()
            ok = nxt >= 0
            body_vel[ok] = (pos1[nxt[ok]] - pos0[ok]) / self.dt
            # agents that appear during this step stand at their first position from its start on
            lut[idx0] = 0
            new = lut[idx1] < 0
            lut[idx0] = -1
            if new.any():
                body_idx = np.concatenate([idx0, idx1[new]])
                body_pos = np.concatenate([pos0, pos1[new]])
                body_vel = np.concatenate([body_vel, np.zeros((int(new.sum()), 2))])
        t_replay = clock()
        a.world.set_agents(a.replay.agent_ids[body_idx], body_pos, body_vel, a.replay.labels[body_idx])
        self._update_ghosts(body_idx, body_pos)
        contacts = a.world.step(self.dt, cmd_vel, heading=heading, substeps=self.substeps)
        t_physics = clock()
        self._heading = heading
        robot_prev = self._robot_pos
        self._robot_pos = np.asarray(a.world.robot_position, np.float64).copy()
        self._robot_vel = np.asarray(a.world.robot_velocity, np.float64).copy()
        if self._crowd is not None:
            self._crowd.step(t1, self.dt, robot_prev, self._robot_vel)
            self._agents = self._crowd.state()
        else:
            self._agents = (idx1, pos1, vel1)
        self.t = t1
        self._step_count += 1
        self._record_positions()
        self._robot_path.append(self._robot_pos.copy())
        t_crowd = clock()
        self._update_forecast()
        t_forecast = clock()

        first_collision = False
        for c in contacts:
            if c.began or not self._collided:
                self._stats.add_contact(c.kind, c.other_id, c.impulse, c.relative_speed, self.t - self._t0)
            if not self._collided:
                first_collision = True
                self._collided = True
        ped_dist, ped_surface = self._nearest_pedestrian()
        self._stats.update(self._robot_pos, self._robot_vel, ped_dist)
        goal_dist = math.hypot(*(self._goal - self._robot_pos))
        reached = goal_dist < self.config["episode"]["goal_radius"]
        intrusions = self._expected_intrusions()
        progress_dist = self._progress_distance()
        rewards = reward_components(
            self.config["reward"],
            self.dt,
            self._distance_left - progress_dist,
            reached,
            first_collision,
            ped_surface,
            intrusions,
        )
        self._distance_left = progress_dist
        terminated = reached or (self._collided and self.config["episode"]["terminate_on_collision"])
        truncated = not terminated and (self.t - self._t0) >= self._episode.time_limit - 1e-9
        self._done = terminated or truncated
        info = self._info(rewards)
        if self._done:
            info.update(self._stats.summary(success=reached, collision=self._collided, timeout=truncated))
            if self._crowd is not None:
                info["perturbation"] = self._crowd.perturbation()
        t_scoring = clock()
        obs = self._observe()
        if self.timings is not None:
            t_end = clock()
            for key, dt in (
                ("replay", t_replay - t_begin),
                ("physics", t_physics - t_replay),
                ("reactive_and_logging", t_crowd - t_physics),
                ("forecasting", t_forecast - t_crowd),
                ("rewards_and_stats", t_scoring - t_forecast),
                ("observation", t_end - t_scoring),
            ):
                self.timings[key] = self.timings.get(key, 0.0) + dt
        return obs, float(sum(rewards.values())), bool(terminated), bool(truncated), info

    def _update_ghosts(self, idx: np.ndarray, pos: np.ndarray) -> None:
        """Agents that appear overlapping the robot pass through it until they are clear of it.

        Recorded agents appear where the recording starts them (often an entrance the robot is
        standing in); touching one the moment it appears is not the robot's doing.
        """
        reach = self.config["robot"]["radius"] + self._a.radii[idx] + 0.1
        d = np.hypot(*(pos - self._robot_pos).T) if len(idx) else np.zeros(0)
        overlapping = set(idx[d < reach].tolist())
        present = set(idx.tolist())
        ghosts = (self._ghosts & overlapping) | ((present - self._seen) & overlapping)
        self._seen |= present
        if ghosts or ghosts != self._ghosts:
            self._a.world.set_ghosts(self._a.replay.agent_ids[sorted(ghosts)])
        self._ghosts = ghosts

    def _nearest_pedestrian(self) -> tuple[float, float]:
        """(centre distance, surface distance) from the robot to the nearest pedestrian; inf if none."""
        idx = self._agents[0]
        peds = self._a.is_pedestrian[idx]
        if not peds.any():
            return np.inf, np.inf
        d = self._agent_distances()[peds]
        i = int(np.argmin(d))
        surface = float(d[i] - self.config["robot"]["radius"] - self._a.radii[idx[peds][i]])
        return float(d[i]), surface

    def _agent_distances(self) -> np.ndarray:
        """Centre distances robot -> present agents, computed once per step."""
        if self._dist_cache_step != self._step_count:
            diff = self._agents[1] - self._robot_pos
            self._dist_cache = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            self._dist_cache_step = self._step_count
        return self._dist_cache

    def _expected_intrusions(self) -> float:
        if (
            self.config["reward"]["forecast_intrusion"] == 0.0
            or self._forecast is None
            or not len(self._forecast.idx)
        ):
            return 0.0
        fs = self._forecast
        j = int(np.clip(round((self.t - fs.time) * self.predictor.fps), 0, fs.samples.shape[2] - 1))
        return expected_intrusions(
            self._robot_pos, fs.samples[:, :, j], self.config["reward"]["intrusion_radius"]
        )

    # ----------------------------------------------------------------- observation and info
    def _observed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(replay idx, positions, velocities, order) of the N nearest agents within range."""
        idx, pos, vel = self._agents
        if len(idx) == 0:
            return idx, pos, vel, np.zeros(0, np.int64)
        d = self._agent_distances()
        near = np.flatnonzero(d <= self.config["observation"]["max_distance"])
        n = self.config["observation"]["n_agents"]
        order = near[np.argsort(d[near], kind="stable")[:n]]
        return idx[order], pos[order], vel[order], order

    def _observe(self) -> dict[str, np.ndarray]:
        idx, pos, vel, _ = self._observed()
        forecasts = weights = None
        if (
            self.predictor is not None
            and self._forecast is not None
            and self.config["observation"]["type"] == "forecast"
        ):
            forecasts, weights = self._forecasts_for(idx, pos, vel)
        inputs = ObservationInputs(
            robot_position=self._robot_pos,
            robot_velocity=self._robot_vel,
            robot_heading=self._heading,
            goal=self._target(),
            agent_positions=pos,
            agent_velocities=vel,
            agent_classes=self._a.class_index[idx],
            forecasts=forecasts,
            forecast_weights=weights,
            goal_distance=None if self._route is None else self._distance_left,
            ranges=self._a.scanner.scan(
                self._robot_pos, self._heading if self.config["observation"]["frame"] == "robot" else 0.0
            ),
        )
        return self.observation_type.build(inputs)

    def _info(self, rewards: dict[str, float]) -> dict[str, Any]:
        return {
            "scene": self._episode.scene,
            "time": self.t - self._t0,
            "scene_time": self.t,
            "rewards": rewards,
            "goal_distance": math.hypot(*(self._goal - self._robot_pos)),
            "n_agents": len(self._agents[0]),
        }

    @property
    def episode(self) -> Episode | None:
        return self._episode

    # ----------------------------------------------------------------- scripted control and rendering
    def goal_action(self, speed: float | None = None) -> np.ndarray:
        """Drive straight at the observed goal (the path waypoint with path guidance), preferred speed."""
        speed = self.config["robot"]["preferred_speed"] if speed is None else speed
        return self.action_type.scripted(self._target() - self._robot_pos, speed, self._heading)

    def _target(self) -> np.ndarray:
        """Where the observation says to head: the goal, or the path's waypoint with path guidance."""
        if self._route is None:
            return self._goal
        g = self.config["guidance"]
        return self._route.waypoint(self._robot_pos, g["lookahead"], g["sight"])

    def _progress_distance(self) -> float:
        """m left to the goal as the progress reward counts them: straight, or along the path."""
        if self._route is None:
            return math.hypot(*(self._goal - self._robot_pos))
        return self._route.distance(self._robot_pos)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from dilong_env.rendering import Renderer, RenderState

        a = self._a
        if a.renderer is None:
            a.renderer = Renderer(
                a.scene.reference_image, a.scene.meters_per_pixel, self.config["render"]["width"]
            )
        idx, pos, _ = self._agents
        tail_steps = int(self.config["render"]["tail_seconds"] / self.dt)
        lo = max(0, self._step_count - tail_steps)
        tails = []
        for i in idx:
            ok = self._log_valid[lo : self._step_count + 1, i]
            tails.append(self._log[lo : self._step_count + 1, i][ok])
        forecasts = owner = weights = None
        if self.predictor is not None and self._forecast is not None:
            sel, spos, svel, order = self._observed()
            if len(sel):
                forecasts, weights = self._forecasts_for(sel, spos, svel)
                owner = order
        state = RenderState(
            time_s=self.t - self._t0,
            robot_position=self._robot_pos,
            robot_heading=self._heading,
            robot_radius=self.config["robot"]["radius"],
            robot_velocity=self._robot_vel,
            goal=self._goal,
            goal_radius=self.config["episode"]["goal_radius"],
            agent_positions=pos,
            agent_labels=np.asarray(a.replay.labels)[idx],
            agent_radii=a.radii[idx],
            agent_tails=tails,
            forecasts=forecasts,
            forecast_owner=owner,
            forecast_weights=weights,
            robot_path=np.asarray(self._robot_path),
            obstacles=a.obstacles,
            min_distance_m=float(self._stats.min_distance),
            collided=self._collided,
            info_lines=[
                self._episode.scene,
                f"predictor: {self.config['predictor']}",
                f"mode: {self.config['mode']}",
            ],
        )
        return a.renderer.render(state)


# --------------------------------------------------------------------------- helpers
def _pool_key(config: dict) -> tuple:
    """Config parts the replace-protocol episode lists depend on (beyond the scene assets)."""
    return repr(config["episode"]), config["robot"]["preferred_speed"]


def _assets_key(config: dict) -> tuple:
    """Config parts the cached scene assets depend on."""
    return (
        config["data_root"],
        config["robot"]["radius"],
        config["predictor"],
        repr(config["predictor_kwargs"]),
        repr(config["forecast"]),
        config["mode"],
        config["observation"]["n_rays"],
        config["observation"]["ray_range"],
        # the free-space graph (lookahead and sight are read per step)
        tuple(config["guidance"][k] for k in ("cell_size", "inflation", "inflation_cost")),
    )


def _free_space(labels: np.ndarray, meters_per_pixel: float, clearance_m: float) -> np.ndarray:
    """Walkable pixels at least ``clearance_m`` from blocking classes and from the image border."""
    return np.isin(labels, WALKABLE_CLASSES) & _clear_of_obstacles(labels, meters_per_pixel, clearance_m)


def _clear_of_obstacles(labels: np.ndarray, meters_per_pixel: float, clearance_m: float) -> np.ndarray:
    """Pixels at least ``clearance_m`` from blocking classes and from the image border."""
    unblocked = (~np.isin(labels, BLOCKING_CLASSES)).astype(np.uint8)
    unblocked[[0, -1], :] = 0
    unblocked[:, [0, -1]] = 0
    dist = cv2.distanceTransform(unblocked, cv2.DIST_L2, 3) * meters_per_pixel
    return dist >= clearance_m


def _obstacle_segments(obstacles: list[np.ndarray], extent: tuple[float, float]) -> np.ndarray:
    """(M, 2, 2) boundary segments of obstacles and scene bounds, for the social-force walls."""
    segs = []
    for poly in obstacles:
        p = np.asarray(poly)
        segs.append(np.stack([p, np.roll(p, -1, axis=0)], axis=1))
    w, h = extent
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    segs.append(np.stack([corners, np.roll(corners, -1, axis=0)], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


class _ReplayWithFreeStartGoal:
    """A view of a scene's replay that hides pedestrians whose start or goal has no room for the robot."""

    def __init__(self, assets: SceneAssets):
        replay = assets.replay
        self.agent_ids = replay.agent_ids
        self.spans = replay.spans
        self.t_end = replay.t_end
        self._replay = replay
        free = assets.free_space
        mpp = assets.scene.meters_per_pixel
        labels = np.asarray(replay.labels).copy()
        for i in np.flatnonzero(labels == PEDESTRIAN):
            pos, valid = replay.positions_at(np.array([i]), np.asarray(self.spans[i], np.float64))
            if not valid.all() or not all(_is_free(free, p, mpp) for p in pos[0]):
                labels[i] = "blocked"
        self.labels = labels

    def positions_at(self, idx: np.ndarray, times: np.ndarray):
        return self._replay.positions_at(idx, times)


def _is_free(free: np.ndarray, xy: np.ndarray, mpp: float) -> bool:
    col, row = int(xy[0] / mpp), int(xy[1] / mpp)
    return 0 <= row < free.shape[0] and 0 <= col < free.shape[1] and bool(free[row, col])
