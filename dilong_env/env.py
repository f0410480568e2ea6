"""`DiLongCrowdEnv`: a robot navigates among real, replayed pedestrians, seeing their forecasts.

The simulation (`world`, `replay`, `forecasting`) is kept apart from what the agent sees
(`observations`), how it acts (`actions`), how it is scored (`rewards`, `episode_stats`) and how
it is drawn (`rendering`); what is built once per scene lives in `scene_assets`, what one episode
changes in `EpisodeState`. Configuration follows highway-env: `default_config()` merged with the
``config`` passed to ``gymnasium.make`` and with ``reset(options={"config": ...})``; ``step``
runs named phases as highway-env's ``AbstractEnv.step`` does.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from dilong_env.actions import make_action_type
from dilong_env.config import DEFAULT_CONFIG, ConfigError, build_predictor, merge_config, validate_config
from dilong_env.episode_stats import EpisodeStats
from dilong_env.episodes import (
    Episode,
    ReplayWithFreeStartGoal,
    check_episode,
    replace_episodes,
    sample_random_episode,
    shorten_episode,
)
from dilong_env.forecasting import ForecastSet, PositionLog, online_history, select_forecasts
from dilong_env.guidance import Route
from dilong_env.observations import ObservationInputs, frame_angle, make_observation_type
from dilong_env.replay import ReactiveConfig, ReactiveCrowd, kinematic_bodies
from dilong_env.rewards import collision_course, expected_intrusions, reward_components
from dilong_env.scene_assets import SceneAssetCache, SceneAssets, SceneAssetSpec
from dilong_env.world import Contact, World
from predictors.data import catalog
from predictors.data.root import DataRoot
from predictors.protocol import SETTINGS

AgentState = tuple[np.ndarray, np.ndarray, np.ndarray]  # replay idx (n,), positions (n, 2), velocities


@dataclass
class EpisodeState:
    """Everything one episode changes; ``reset`` builds a new one. Metres, seconds, radians."""

    episode: Episode
    assets: SceneAssets
    world: World  # a fresh pymunk space per episode
    exclude: int | None  # replay index of the pedestrian the robot replaces
    t0: float  # scene time of the start
    t: float  # scene time now
    goal: np.ndarray
    route: Route | None  # the free-space path to the goal under path guidance
    robot_pos: np.ndarray
    robot_vel: np.ndarray
    heading: float
    stats: EpisodeStats
    crowd: ReactiveCrowd | None  # reactive mode's pedestrians; None: the replay moves them
    forecast_rng: np.random.Generator  # online forecasts (reactive mode)
    log: PositionLog  # every agent's position at each step (online histories, render tails)
    lut: np.ndarray  # (A,) scratch index map, kept all -1
    forecast_lookup: np.ndarray  # (A,) row of each agent in ``forecast``, -1 if none
    agents: AgentState  # the agents present now
    #: m left to the goal as progress counts them (straight or along the path); under path
    #: guidance also the observation's goal distance
    distance_left: float = 0.0
    forecast: ForecastSet | None = None
    forecast_k: int | None = None  # grid index of ``forecast``
    collided: bool = False
    done: bool = False
    step_count: int = 0
    robot_path: list[np.ndarray] = field(default_factory=list)
    ghosts: set[int] = field(default_factory=set)  # agents passing through the robot (see _update_ghosts)
    seen: set[int] = field(default_factory=set)  # agents present at the start are new too
    distances: np.ndarray | None = None  # robot -> present agents, of step ``distances_step``
    distances_step: int = -1
    #: world angle of the last observation's frame (`dilong_env.observations.frame_angle`): the
    #: frame the next action is read in
    frame_angle: float = 0.0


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
        self._assets = SceneAssetCache()
        self._renderers: dict[tuple[str, int], Any] = {}
        self.config: dict[str, Any] = {}
        self._apply_config(merge_config(self.default_config(), config))
        self._state: EpisodeState | None = None
        #: Set to a dict to accumulate seconds per step phase (benchmarks/throughput does).
        self.timings: dict[str, float] | None = None
        self._lap_start = 0.0

    # ----------------------------------------------------------------- configuration
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The documented defaults (see `dilong_env.config.DEFAULT_CONFIG` for units)."""
        return copy.deepcopy(DEFAULT_CONFIG)

    def _apply_config(self, config: dict[str, Any]) -> None:
        """Use ``config`` from now on, all or nothing: everything is built and checked first, so a
        refused config (a `ConfigError` or other ValueError) leaves the env exactly as it was."""
        validate_config(config)
        old = self.config
        #: the config's data root, resolved once here and handed to everything below
        data_root = DataRoot.resolve(config["data_root"])
        scene_ids = catalog.expand_scenes(config["scene"], data_root)
        for scene_id in scene_ids:
            catalog.check_scene(scene_id, data_root)
        setting = SETTINGS[config["forecast"]["setting"]]
        predictor = None
        if config["predictor"] != "none":
            predictor = build_predictor(config["predictor"], setting, config["predictor_kwargs"])
            if config["observation"]["horizon_steps"] > predictor.pred_len:
                raise ConfigError(
                    f"config 'observation.horizon_steps' ({config['observation']['horizon_steps']}) exceeds "
                    "the "
                    f"predictor's horizon ({predictor.pred_len} steps at {predictor.fps:g} fps)"
                )
        action_type = make_action_type(config["action"], config["observation"]["frame"])
        observation_type = make_observation_type(config["observation"])
        spec = SceneAssetSpec.from_config(config, data_root)
        # all checked: from here on nothing can refuse the config
        self.config = config
        self.dt = 1.0 / config["policy_hz"]
        self.substeps = round(config["physics_hz"] / config["policy_hz"])
        self.metadata = {**self.metadata, "render_fps": config["policy_hz"]}
        self.data_root = data_root
        self.scene_ids = scene_ids
        self.setting = setting
        self.predictor = predictor
        self.action_type = action_type
        self.observation_type = observation_type
        self.action_space = self.action_type.space
        self.observation_space = self.observation_type.space
        assets_changed = self._assets.configure(spec)
        if assets_changed or not old or _pool_key(old) != _pool_key(config):
            self._replace_pool: dict[str, list[Episode]] = {}  # scene -> its replace episodes
            self._episode_candidates: dict[str, ReplayWithFreeStartGoal] = {}

    def _scene_assets(self, scene_id: str) -> SceneAssets:
        return self._assets.get(scene_id, self.predictor)

    # ----------------------------------------------------------------- episodes
    def replace_episodes(self, scene_id: str) -> list[Episode]:
        """Every replace-protocol episode of a scene (one per eligible pedestrian track), cached."""
        assets = self._scene_assets(scene_id)
        if scene_id not in self._replace_pool:
            self._replace_pool[scene_id] = replace_episodes(
                self.episode_candidates(scene_id), scene_id, self.config["episode"],
                preferred_speed=self.config["robot"]["preferred_speed"],
                connected=assets.paths.connected,
            )  # fmt: skip
        return self._replace_pool[scene_id]

    def episode_candidates(self, scene_id: str) -> ReplayWithFreeStartGoal:
        """The scene's replay with pedestrians that leave the robot no room at start or goal hidden."""
        if scene_id not in self._episode_candidates:
            assets = self._scene_assets(scene_id)
            self._episode_candidates[scene_id] = ReplayWithFreeStartGoal(
                assets.replay, assets.free_space, assets.scene.meters_per_pixel
            )
        return self._episode_candidates[scene_id]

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
        if options.get("episode") is not None:
            self.check_episode(episode, where="reset option 'episode'")
        self._state = self._start_episode(episode)
        self._update_forecast()
        return self._observe(), self._info({})

    def shortened_episode(self, episode: Episode, seconds: float) -> Episode:
        """``episode`` cut to its pedestrian's first ``seconds`` (`dilong_env.episodes.shorten_episode`).

        The original comes back when the cut goal leaves the robot no room (it must pass the
        same checks as any explicit episode) or the episode cannot be cut.
        """
        replay = self._scene_assets(episode.scene).replay
        short = shorten_episode(episode, replay, seconds, self.config["episode"])
        if short is episode:
            return episode
        try:
            self.check_episode(short)
        except ValueError:
            return episode
        return short

    def check_episode(self, episode: Episode, where: str = "episode") -> None:
        """Refuse an episode its scene cannot run (`dilong_env.episodes.check_episode`: bounds, free
        space, time range, time limit, replaced agent), a ValueError naming ``where``."""
        check_episode(episode, self._scene_assets(episode.scene), self.config, where)

    def _start_episode(self, episode: Episode) -> EpisodeState:
        cfg = self.config
        assets = self._scene_assets(episode.scene)
        replay = assets.replay
        start = np.array(episode.start, np.float64)
        goal = np.array(episode.goal, np.float64)
        route = assets.paths.route(goal) if cfg["guidance"]["type"] == "path" else None
        heading = float(np.arctan2(*(self._target_of(start, goal, route) - start)[::-1]))
        # a fresh pymunk space per episode (a few ms): a reused one keeps internal state (its
        # spatial index, cached contacts) that made the same episode differ after other episodes
        world = World(assets.obstacles, assets.scene.extent_m, assets.world_config)
        world.reset_robot(start, heading)
        exclude = None if episode.replaced_agent is None else replay.index_of(episode.replaced_agent)
        crowd = None
        if cfg["mode"] == "reactive":
            rc = ReactiveConfig(
                trigger_distance_m=cfg["reactive"]["trigger_distance"],
                release_distance_m=cfg["reactive"]["release_distance"],
                robot_radius_m=cfg["robot"]["radius"],
            )
            crowd = ReactiveCrowd(replay, rc, assets.obstacle_segments)
            crowd.reset(episode.start_time, exclude=exclude)
        n_agents = len(replay.agent_ids)
        agents = crowd.state() if crowd is not None else replay.state(episode.start_time, exclude=exclude)
        state = EpisodeState(
            episode=episode,
            assets=assets,
            world=world,
            exclude=exclude,
            t0=episode.start_time,
            t=episode.start_time,
            goal=goal,
            route=route,
            robot_pos=start.copy(),
            robot_vel=np.zeros(2),
            heading=heading,
            stats=EpisodeStats(start, goal, self.dt),
            crowd=crowd,
            forecast_rng=np.random.default_rng(int(self.np_random.integers(2**63))),
            log=PositionLog(int(np.ceil(episode.time_limit / self.dt)) + 2, n_agents),
            lut=np.full(n_agents, -1, np.int64),
            forecast_lookup=np.full(n_agents, -1, np.int64),
            agents=agents,
            robot_path=[start.copy()],
        )
        state.distance_left = self._progress_distance(state)
        state.log.record(0, *agents[:2])
        return state

    @property
    def episode(self) -> Episode | None:
        return None if self._state is None else self._state.episode

    @property
    def episode_state(self) -> EpisodeState | None:
        """The running episode's state (read it, do not change it); None before the first reset."""
        return self._state

    # ----------------------------------------------------------------- step
    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._state.done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        s = self._state
        if self.timings is not None:
            self._lap_start = time.perf_counter()
        contacts = self._simulate(action)
        self._update_forecast()
        self._lap("forecasting")
        rewards, reached = self._reward(contacts)
        terminated = self._is_terminated(reached)
        truncated = self._is_truncated(terminated)
        s.done = terminated or truncated
        info = self._info(rewards)
        if s.done:
            info.update(s.stats.summary(success=reached, collision=s.collided, timeout=truncated))
            # the key SB3's Monitor, EvalCallback and rl-zoo3 read for a success rate (final step only)
            info["is_success"] = bool(reached)
            if s.crowd is not None:
                info["perturbation"] = s.crowd.perturbation()
        self._lap("rewards_and_stats")
        obs = self._observe()
        self._lap("observation")
        return obs, float(sum(rewards.values())), bool(terminated), bool(truncated), info

    def _lap(self, phase: str) -> None:
        """Add the seconds since the previous lap to ``timings[phase]`` (when timings are on)."""
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[phase] = self.timings.get(phase, 0.0) + now - self._lap_start
            self._lap_start = now

    def _simulate(self, action: np.ndarray) -> list[Contact]:
        """Move the agents and the robot one policy step; the robot's contacts during it."""
        s = self._state
        a = s.assets
        cmd_vel, heading = self.action_type.command(
            action, s.robot_vel, s.heading, self.dt, frame_angle=s.frame_angle
        )
        t1 = s.t + self.dt
        if s.crowd is None:
            nxt = a.replay.state(t1, exclude=s.exclude)
            body_idx, body_pos, body_vel = kinematic_bodies(s.agents, nxt, self.dt, s.lut)
        else:
            body_idx, body_pos, body_vel = s.agents
        self._lap("replay")
        s.world.set_agents(a.replay.agent_ids[body_idx], body_pos, body_vel, a.replay.labels[body_idx])
        self._update_ghosts(body_idx, body_pos)
        contacts = s.world.step(self.dt, cmd_vel, heading=heading, substeps=self.substeps)
        self._lap("physics")
        s.heading = heading
        robot_prev = s.robot_pos
        s.robot_pos = np.asarray(s.world.robot_position, np.float64).copy()
        s.robot_vel = np.asarray(s.world.robot_velocity, np.float64).copy()
        if s.crowd is not None:
            s.crowd.step(t1, self.dt, robot_prev, s.robot_vel)
            s.agents = s.crowd.state()
        else:
            s.agents = nxt
        s.t = t1
        s.step_count += 1
        s.log.record(s.step_count, *s.agents[:2])
        s.robot_path.append(s.robot_pos.copy())
        self._lap("reactive_and_logging")
        return contacts

    def _reward(self, contacts: list[Contact]) -> tuple[dict[str, float], bool]:
        """Score the step (and log its contacts and proximity); (reward components, goal reached)."""
        s = self._state
        first_collision = False
        for c in contacts:
            if c.began or not s.collided:
                s.stats.add_contact(c.kind, c.other_id, c.impulse, c.relative_speed, s.t - s.t0)
            if not s.collided:
                first_collision = True
                s.collided = True
        ped_dist, ped_surface = self._nearest_pedestrian()
        s.stats.update(s.robot_pos, s.robot_vel, ped_dist)
        reached = math.hypot(*(s.goal - s.robot_pos)) < self.config["episode"]["goal_radius"]
        intrusions = self._expected_intrusions()
        course = self._collision_course()
        progress_dist = self._progress_distance(s)
        rewards = reward_components(
            self.config["reward"],
            self.dt,
            s.distance_left - progress_dist,
            reached,
            first_collision,
            ped_surface,
            intrusions,
            course,
        )
        s.distance_left = progress_dist
        return rewards, reached

    def _is_terminated(self, reached: bool) -> bool:
        """The goal is reached, or the robot collided and collisions end episodes."""
        s = self._state
        return reached or (s.collided and self.config["episode"]["terminate_on_collision"])

    def _is_truncated(self, terminated: bool) -> bool:
        """The episode's time limit is up (and it did not end otherwise)."""
        s = self._state
        return not terminated and (s.t - s.t0) >= s.episode.time_limit - 1e-9

    def _update_ghosts(self, idx: np.ndarray, pos: np.ndarray) -> None:
        """Agents that appear overlapping the robot pass through it until they are clear of it.

        Recorded agents appear where the recording starts them (often an entrance the robot is
        standing in); touching one the moment it appears is not the robot's doing.
        """
        s = self._state
        reach = self.config["robot"]["radius"] + s.assets.radii[idx] + 0.1
        d = np.hypot(*(pos - s.robot_pos).T) if len(idx) else np.zeros(0)
        overlapping = set(idx[d < reach].tolist())
        present = set(idx.tolist())
        ghosts = (s.ghosts & overlapping) | ((present - s.seen) & overlapping)
        s.seen |= present
        if ghosts or ghosts != s.ghosts:
            s.world.set_ghosts(s.assets.replay.agent_ids[sorted(ghosts)])
        s.ghosts = ghosts

    def _nearest_pedestrian(self) -> tuple[float, float]:
        """(centre distance, surface distance) from the robot to the nearest pedestrian; inf if none."""
        s = self._state
        idx = s.agents[0]
        peds = s.assets.is_pedestrian[idx]
        if not peds.any():
            return np.inf, np.inf
        d = self._agent_distances()[peds]
        i = int(np.argmin(d))
        surface = float(d[i] - self.config["robot"]["radius"] - s.assets.radii[idx[peds][i]])
        return float(d[i]), surface

    def _agent_distances(self) -> np.ndarray:
        """Centre distances robot -> present agents, computed once per step."""
        s = self._state
        if s.distances_step != s.step_count:
            diff = s.agents[1] - s.robot_pos
            s.distances = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            s.distances_step = s.step_count
        return s.distances

    def _expected_intrusions(self) -> float:
        s = self._state
        fs = s.forecast
        if self.config["reward"]["forecast_intrusion"] == 0.0 or fs is None or not len(fs.idx):
            return 0.0
        j = int(np.clip(round((s.t - fs.time) * self.predictor.fps), 0, fs.samples.shape[2] - 1))
        return expected_intrusions(
            s.robot_pos, fs.samples[:, :, j], self.config["reward"]["intrusion_radius"]
        )

    def _collision_course(self) -> float:
        """`rewards.collision_course` of the present agents (0 when that reward is off)."""
        cfg = self.config["reward"]
        s = self._state
        if cfg["collision_course"] == 0.0 or not len(s.agents[0]):
            return 0.0
        idx, positions, velocities = s.agents
        clearance = self.config["robot"]["radius"] + s.assets.radii[idx] + cfg["collision_course_margin"]
        return collision_course(
            s.robot_pos, s.robot_vel, positions, velocities, clearance, cfg["collision_course_horizon"]
        )

    # ----------------------------------------------------------------- forecasts
    def _update_forecast(self) -> None:
        """Ask for new forecasts when the scene time enters the next grid interval."""
        s = self._state
        provider = s.assets.forecasts
        if provider is None:
            return
        k = provider.grid_index(s.t)
        if k == s.forecast_k:
            return
        s.forecast_k = k
        if s.crowd is None:
            fs = provider.at(s.t)
        else:
            idx = s.agents[0]
            history = online_history(
                s.assets.replay, s.log, idx, s.t, s.t0, self.dt, s.step_count,
                self.predictor.fps, self.predictor.obs_len,
            )  # fmt: skip
            fs = provider.predict(idx, history, s.t, s.forecast_rng)
        s.forecast = fs
        s.forecast_lookup[:] = -1
        s.forecast_lookup[fs.idx] = np.arange(len(fs.idx))

    def _forecasts_for(
        self, idx: np.ndarray, pos: np.ndarray, vel: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(n, S_obs, H, 2) absolute forecasts and (n, S_obs) weights of the given agents."""
        obs = self.config["observation"]
        rows = self._state.forecast_lookup[idx]
        return select_forecasts(
            self._state.forecast, rows, pos, vel, obs["samples"], obs["horizon_steps"], self.predictor.fps
        )

    # ----------------------------------------------------------------- observation and info
    def _observed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(replay idx, positions, velocities, order) of the N nearest agents within range."""
        idx, pos, vel = self._state.agents
        if len(idx) == 0:
            return idx, pos, vel, np.zeros(0, np.int64)
        d = self._agent_distances()
        near = np.flatnonzero(d <= self.config["observation"]["max_distance"])
        n = self.config["observation"]["n_agents"]
        order = near[np.argsort(d[near], kind="stable")[:n]]
        return idx[order], pos[order], vel[order], order

    def _observe(self) -> dict[str, np.ndarray]:
        s = self._state
        idx, pos, vel, _ = self._observed()
        forecasts = weights = None
        if (
            self.predictor is not None
            and s.forecast is not None
            and self.config["observation"]["type"] == "forecast"
        ):
            forecasts, weights = self._forecasts_for(idx, pos, vel)
        target = self._target()
        angle = s.frame_angle = self._frame_angle(target)
        inputs = ObservationInputs(
            robot_position=s.robot_pos,
            robot_velocity=s.robot_vel,
            robot_heading=s.heading,
            goal=target,
            agent_positions=pos,
            agent_velocities=vel,
            agent_classes=s.assets.class_index[idx],
            forecasts=forecasts,
            forecast_weights=weights,
            goal_distance=None if s.route is None else s.distance_left,
            ranges=s.assets.scanner.scan(s.robot_pos, angle),
            frame_angle=angle,
        )
        return self.observation_type.build(inputs)

    def _info(self, rewards: dict[str, float]) -> dict[str, Any]:
        s = self._state
        return {
            "scene": s.episode.scene,
            "time": s.t - s.t0,
            "scene_time": s.t,
            "rewards": rewards,
            "goal_distance": math.hypot(*(s.goal - s.robot_pos)),
            "n_agents": len(s.agents[0]),
        }

    # ----------------------------------------------------------------- scripted control and rendering
    def goal_action(self, speed: float | None = None) -> np.ndarray:
        """Drive straight at the observed goal (the path waypoint with path guidance), preferred speed."""
        s = self._state
        speed = self.config["robot"]["preferred_speed"] if speed is None else speed
        target = self._target()
        return self.action_type.scripted(
            target - s.robot_pos, speed, s.heading, frame_angle=self._frame_angle(target)
        )

    def _frame_angle(self, target: np.ndarray) -> float:
        """World angle of the observation frame's x axis now (``target``: the observed goal)."""
        s = self._state
        return frame_angle(self.config["observation"]["frame"], s.heading, s.robot_pos, target)

    def _target(self) -> np.ndarray:
        """Where the observation says to head: the goal, or the path's waypoint with path guidance."""
        s = self._state
        return self._target_of(s.robot_pos, s.goal, s.route)

    def _target_of(self, position: np.ndarray, goal: np.ndarray, route: Route | None) -> np.ndarray:
        if route is None:
            return goal
        g = self.config["guidance"]
        return route.waypoint(position, g["lookahead"], g["sight"])

    @staticmethod
    def _progress_distance(s: EpisodeState) -> float:
        """m left to the goal as the progress reward counts them: straight, or along the path."""
        if s.route is None:
            return math.hypot(*(s.goal - s.robot_pos))
        return s.route.distance(s.robot_pos)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from dilong_env.rendering import Renderer, RenderState

        s = self._state
        a = s.assets
        width = self.config["render"]["width"]
        key = (s.episode.scene, width)
        if key not in self._renderers:
            self._renderers[key] = Renderer(a.scene.reference_image, a.scene.meters_per_pixel, width)
        idx, pos, _ = s.agents
        lo = max(0, s.step_count - int(self.config["render"]["tail_seconds"] / self.dt))
        tails = [s.log.tail(i, lo, s.step_count) for i in idx]
        forecasts = owner = weights = None
        if self.predictor is not None and s.forecast is not None:
            sel, spos, svel, order = self._observed()
            if len(sel):
                forecasts, weights = self._forecasts_for(sel, spos, svel)
                owner = order
        state = RenderState(
            time_s=s.t - s.t0,
            robot_position=s.robot_pos,
            robot_heading=s.heading,
            robot_radius=self.config["robot"]["radius"],
            robot_velocity=s.robot_vel,
            goal=s.goal,
            goal_radius=self.config["episode"]["goal_radius"],
            agent_positions=pos,
            agent_labels=np.asarray(a.replay.labels)[idx],
            agent_radii=a.radii[idx],
            agent_tails=tails,
            forecasts=forecasts,
            forecast_owner=owner,
            forecast_weights=weights,
            robot_path=np.asarray(s.robot_path),
            obstacles=a.obstacles,
            min_distance_m=float(s.stats.min_distance),
            collided=s.collided,
            info_lines=[
                s.episode.scene,
                f"predictor: {self.config['predictor']}",
                f"mode: {self.config['mode']}",
            ],
        )
        return self._renderers[key].render(state)


def _pool_key(config: dict) -> tuple:
    """Config parts the replace-protocol episode lists depend on (beyond the scene assets)."""
    return repr(config["episode"]), config["robot"]["preferred_speed"]
