"""Classical planners: valid actions, a constructed crossing pedestrian, unicycle conversion, timing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.planners import (
    POLICIES,
    ForecastMPCPolicy,
    GoalPolicy,
    Policy,
    SocialForcePolicy,
    make_policy,
    unicycle_action,
)
from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode, read_manifest
from dilong_env.manifests import manifest_path
from predictors.data import catalog
from predictors.data.scene import PEDESTRIAN, Scene, Track

FAST = {"forecast": {"cache": False}}

# The crossing: the robot drives from START to GOAL along y = 30; one pedestrian walks down the
# line x = CROSS_X at 1.3 m/s (+y) and reaches the robot's line exactly when a robot going straight
# at the preferred speed (1.2 m/s, after its 0.6 s ramp at 2 m/s^2) arrives there.
CROSSING_ID = "synthetic:crossing"
START, GOAL, CROSS_X = (10.0, 30.0), (25.0, 30.0), 17.5
START_TIME = 10.0
ARRIVAL = START_TIME + (CROSS_X - START[0]) / 1.2 + 0.3  # scene time the straight robot reaches CROSS_X


def crossing_scene() -> Scene:
    """A 40 m x 60 m empty scene (no map: no obstacles) with one pedestrian crossing the robot's path."""
    fps = 10.0
    frames = np.arange(0, int((START_TIME + 30.0) * fps))
    t = frames / fps
    positions = np.stack([np.full_like(t, CROSS_X), 30.0 + 1.3 * (t - ARRIVAL)], axis=1)
    track = Track(agent_id=1, label=PEDESTRIAN, frames=frames, positions=positions)
    return Scene(
        scene_id=CROSSING_ID,
        dataset="synthetic",
        fps=fps,
        meters_per_pixel=0.1,
        tracks=[track],
        image_size=(600, 400),
    )


CROSSING_EPISODE = Episode(scene=CROSSING_ID, start_time=START_TIME, start=START, goal=GOAL, time_limit=30.0)


@pytest.fixture()
def crossing(monkeypatch: pytest.MonkeyPatch):
    """A factory of envs that can run `CROSSING_EPISODE`.

    The env loads scenes by id through ``predictors.data.catalog.load_scene`` when an episode
    names one (``_scene_assets``), and builds the world, replay and forecasts from the `Scene` as
    for any dataset; so patching that one function is enough to run the real env step on a
    constructed scene. The env's configured scene stays the embedded plaza (``check_scene``
    only runs on configured scenes), and the synthetic prefix gives the forecast cache identity
    its input files (the cache itself is off).
    """
    original = catalog.load_scene
    scene = crossing_scene()

    def load_scene(scene_id: str, data_root=None) -> Scene:
        return scene if scene_id == CROSSING_ID else original(scene_id, data_root)

    monkeypatch.setattr(catalog, "load_scene", load_scene)

    def make(predictor: str = "oracle", **config) -> DiLongCrowdEnv:
        return DiLongCrowdEnv(config={**FAST, "predictor": predictor, **config})

    return make


def run(env: DiLongCrowdEnv, policy: Policy, episode: Episode | None = None, seed: int = 0):
    """Run one episode; the final info and the per-step actions."""
    obs, info = env.reset(seed=seed, options={"episode": episode} if episode else None)
    policy.reset(env)
    actions, done = [], False
    while not done:
        action = policy.act(obs, env)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return info, actions


@pytest.mark.parametrize("name", sorted(POLICIES))
@pytest.mark.parametrize(
    "config",
    [
        {},
        {"action": {"type": "unicycle"}},
        {"predictor": "none", "observation": {"type": "kinematics"}},
        {"observation": {"frame": "robot"}, "action": {"type": "unicycle"}},
        {"observation": {"frame": "goal"}},
        {"observation": {"frame": "goal"}, "action": {"type": "unicycle"}},
    ],
    ids=["holonomic", "unicycle", "kinematics", "robot-frame-unicycle", "goal-frame", "goal-frame-unicycle"],
)
def test_every_policy_returns_valid_actions(name: str, config: dict) -> None:
    env = DiLongCrowdEnv(config={**FAST, **config})
    policy = make_policy(name)
    assert isinstance(policy, Policy) and policy.name == name
    obs, _ = env.reset(seed=3)
    policy.reset(env)
    for _ in range(40):
        action = policy.act(obs, env)
        assert action.shape == (2,) and action.dtype == np.float32
        assert np.isfinite(action).all() and env.action_space.contains(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
            policy.reset(env)


def test_make_policy_and_frame_checks() -> None:
    with pytest.raises(ValueError, match="unknown policy 'astar'"):
        make_policy("astar")
    assert isinstance(make_policy("forecast-mpc", margin=0.5), ForecastMPCPolicy)
    assert make_policy("forecast-mpc", margin=0.5).cfg.margin == 0.5
    # robot frame + holonomic: the action is read in the robot's frame too, so the goal is reachable
    env = DiLongCrowdEnv(config={**FAST, "observation": {"frame": "robot"}})
    obs, info = env.reset(seed=0)
    policy = GoalPolicy()
    policy.reset(env)
    start = info["goal_distance"]
    for _ in range(10):
        obs, _, term, trunc, info = env.step(policy.act(obs, env))
        if term or trunc:
            break
    assert info["goal_distance"] < start - 1.0
    with pytest.raises(RuntimeError, match="call reset"):
        GoalPolicy().act(env.reset(seed=0)[0], env)


def test_goal_hits_the_crossing_pedestrian_and_forecast_mpc_avoids_it(crossing) -> None:
    env = crossing("oracle")
    info, _ = run(env, GoalPolicy(), CROSSING_EPISODE)
    assert info["collision"] and not info["success"]
    assert info["contacts"][0]["kind"] == "pedestrian"

    mpc = ForecastMPCPolicy()
    info, _ = run(env, mpc, CROSSING_EPISODE)
    assert info["success"] and not info["collision"] and not info["contacts"]
    assert info["min_distance"] > 0.6  # centre distance above the two radii: it never touched
    # the detour costs little: well within the time limit and a short path
    assert info["time_to_goal"] < 20.0 and info["path_length_ratio"] < 1.3


def test_forecast_mpc_falls_back_to_constant_velocity_without_forecasts(crossing) -> None:
    # A straight walker is exactly what constant velocity predicts, so the fallback also avoids it.
    env = crossing("none", observation={"type": "kinematics"})
    obs, _ = env.reset(seed=0, options={"episode": CROSSING_EPISODE})
    assert "forecast" not in obs
    info, _ = run(env, ForecastMPCPolicy(), CROSSING_EPISODE)
    assert info["success"] and not info["collision"]


def test_forecast_mpc_with_unicycle_avoids_the_crossing(crossing) -> None:
    env = crossing("oracle", action={"type": "unicycle"})
    info, _ = run(env, ForecastMPCPolicy(), CROSSING_EPISODE)
    assert info["success"] and not info["collision"]


def test_social_force_reacts_to_the_crossing_pedestrian_but_is_caught(crossing) -> None:
    # What it really does: about 3 m before the crossing the anticipatory repulsion starts to push
    # the robot sideways, but along the walker's own direction of travel (+y) and without slowing,
    # so the walker (1.3 m/s) catches it from the side: a later contact than `goal`'s, after a swerve.
    env = crossing("oracle")
    goal_info, _ = run(env, GoalPolicy(), CROSSING_EPISODE)
    obs, _ = env.reset(seed=0, options={"episode": CROSSING_EPISODE})
    policy = SocialForcePolicy()
    policy.reset(env)
    lateral, done = [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, env))
        lateral.append(GOAL[1] - obs["robot"][1] - START[1])  # robot y - start y, from the goal offset
        done = terminated or truncated
    assert info["collision"] and info["contacts"][0]["kind"] == "pedestrian"
    assert info["time"] > goal_info["time"]
    assert max(lateral) > 0.5  # it swerved toward +y, with the walker


def test_social_force_is_pushed_off_scanned_walls() -> None:
    env = DiLongCrowdEnv(config=FAST)
    obs, _ = env.reset(seed=0)
    policy = SocialForcePolicy()
    policy.reset(env)
    n_rays, reach = len(obs["obstacles"]), env.config["observation"]["ray_range"]
    free = dict(obs, agents_mask=np.zeros_like(obs["agents_mask"]), agents=np.zeros_like(obs["agents"]))
    free["robot"] = np.array([10.0, 0.0, 10.0, 1.2, 0.0, 1.0, 0.0], np.float32)  # goal 10 m ahead (+x)
    free["obstacles"] = np.full(n_rays, reach, np.float32)  # nothing in reach
    clear = policy.desired_velocity(policy._view(free))
    ahead, left = np.full(n_rays, reach, np.float32), np.full(n_rays, reach, np.float32)
    angles = np.arange(n_rays) * 2 * np.pi / n_rays
    ahead[np.cos(angles) > 0.9] = 0.15  # a wall just ahead, across the way to the goal
    left[np.sin(angles) > 0.9] = 0.15  # a wall along the +y side
    blocked = policy.desired_velocity(policy._view(dict(free, obstacles=ahead)))
    beside = policy.desired_velocity(policy._view(dict(free, obstacles=left)))
    assert blocked[0] < clear[0] - 0.5  # braked hard in front of the wall
    assert beside[1] < -0.2 and abs(clear[1]) < 1e-9  # pushed away from the side wall
    # one point per obstacle face: the wall ahead is one face, however many rays see it
    assert len(policy._scan_points(ahead, nearest_only=True)) == 1
    assert len(policy._scan_points(ahead)) == int((np.cos(angles) > 0.9).sum())


def test_social_force_goes_around_the_obstacle_goal_runs_into() -> None:
    # plaza-5's episode 3 starts beside an obstacle that the straight line to the goal crosses
    episode = read_manifest(manifest_path("plaza-5"))[3]
    env = DiLongCrowdEnv(config={**FAST, "scene": episode.scene, "predictor": "none",
                                 "observation": {"type": "kinematics"}})  # fmt: skip
    goal_info, _ = run(env, GoalPolicy(), episode)
    assert goal_info["collision"] and goal_info["contacts"][0]["kind"] == "obstacle"
    sf_info, _ = run(env, SocialForcePolicy(), episode)
    assert sf_info["success"] and not sf_info["collision"]


def test_forecast_age_is_estimated_from_the_observation(crossing) -> None:
    env = crossing("oracle")
    obs, _ = env.reset(seed=0, options={"episode": CROSSING_EPISODE})
    mpc = ForecastMPCPolicy()
    mpc.reset(env)
    interval = env.config["forecast"]["interval"]
    errors = []
    for _ in range(20):
        age = mpc.estimate_forecast_age(mpc._view(obs), env.predictor.fps)
        # the test may read the env's clock: the forecast in force was made at the last grid time
        true_age = env.episode_state.t - math.floor(env.episode_state.t / interval + 1e-9) * interval
        errors.append(abs(age - true_age))
        obs, *_ = env.step(mpc.act(obs, env))
    assert max(errors) < 0.05


def test_unicycle_conversion_turns_toward_the_desired_direction() -> None:
    max_speed, max_omega, dt = 1.5, 2.0, 0.2
    ahead = unicycle_action(np.array([1.2, 0.0]), 0.0, max_speed, max_omega, dt)
    np.testing.assert_allclose(ahead, [0.8, 0.0], atol=1e-6)
    left = unicycle_action(np.array([0.0, 1.0]), 0.0, max_speed, max_omega, dt)
    # a full-rate turn (0.4 rad this step), speed = the desired speed projected on the new heading
    assert left[1] == pytest.approx(1.0)
    assert left[0] == pytest.approx(math.cos(math.pi / 2 - max_omega * dt) / max_speed, rel=1e-5)
    right = unicycle_action(np.array([1.0, -0.2]), 0.0, max_speed, max_omega, dt)
    assert -1.0 < right[1] < 0.0 and right[0] > 0.6
    # a small error is closed in one step (the env turns by omega * max_omega * dt)
    small = unicycle_action(np.array([math.cos(0.1), math.sin(0.1)]), 0.0, max_speed, max_omega, dt)
    assert small[1] * max_omega * dt == pytest.approx(0.1, abs=1e-6)
    back = unicycle_action(np.array([-1.0, 0.0]), 0.0, max_speed, max_omega, dt, allow_reverse=True)
    assert back[0] < 0 and back[1] == pytest.approx(0.0)
    assert not unicycle_action(np.zeros(2), 0.3, max_speed, max_omega, dt).any()

    # in the env, the robot's heading converges on the goal direction
    env = DiLongCrowdEnv(config={**FAST, "predictor": "none", "action": {"type": "unicycle"}})
    obs, _ = env.reset(seed=1)
    for _ in range(5):  # turn on the spot, 2 rad away from the goal (the robot starts facing it)
        obs, *_ = env.step(np.array([0.0, 1.0], np.float32))
    heading = math.atan2(obs["robot"][6], obs["robot"][5])
    goal_dir = math.atan2(obs["robot"][1], obs["robot"][0])
    assert abs((heading - goal_dir + math.pi) % (2 * math.pi) - math.pi) > 1.5
    policy = GoalPolicy()
    policy.reset(env)
    for _ in range(5):
        obs, *_ = env.step(policy.act(obs, env))
    heading = math.atan2(obs["robot"][6], obs["robot"][5])
    goal_dir = math.atan2(obs["robot"][1], obs["robot"][0])
    assert abs((heading - goal_dir + math.pi) % (2 * math.pi) - math.pi) < 0.1


def test_forecast_mpc_handles_a_full_observation() -> None:
    # timing lives in benchmarks/ (shared machines make timed tests flaky); this checks the full-slot path
    env = DiLongCrowdEnv(config=FAST)
    obs, _ = env.reset(seed=0)
    shapes = env.observation_type.shapes()
    assert shapes["forecast"] == (8, 5, 30, 2)
    rng = np.random.default_rng(0)
    # every slot filled: 8 walkers around the robot with spread forecasts
    agents = np.zeros(shapes["agents"], np.float32)
    agents[:, :2] = rng.uniform(-6, 6, (8, 2))
    agents[:, 2:4] = rng.uniform(-1.3, 1.3, (8, 2))
    agents[:, 4] = 1.0
    steps = np.arange(1, 31)[None, None, :, None]
    forecast = (
        agents[:, None, None, :2] + agents[:, None, None, 2:4] * steps + rng.normal(0, 0.3, (8, 5, 30, 2))
    )
    full = dict(obs)
    full["agents"] = agents.reshape(-1)
    full["agents_mask"] = np.ones(8, np.float32)
    full["forecast"] = forecast.astype(np.float32).reshape(-1)
    full["forecast_weights"] = np.full(40, 0.2, np.float32)
    policy = ForecastMPCPolicy()
    policy.reset(env)
    action = policy.act(full, env)
    assert action.shape == env.action_space.shape and env.action_space.contains(action)
    assert 0.0 <= policy.last["risk"] <= 1.0 and np.isfinite(policy.last["score"])
    assert 0.0 <= policy.last["forecast_age"] <= 1.0


def test_a_waypoint_nearer_than_the_path_left_is_not_slowed_for() -> None:
    env = DiLongCrowdEnv(config={**FAST, "predictor": "none", "observation": {"type": "kinematics"}})
    obs, _ = env.reset(seed=0)
    policy = GoalPolicy()
    policy.reset(env)
    obs["robot"][:3] = [0.5, 0.0, 0.5]  # the goal itself, 0.5 m ahead: slow down for it
    slowed = policy.act(obs, env)
    obs["robot"][2] = 12.0  # path guidance: a waypoint 0.5 m ahead with 12 m of path left
    cruising = policy.act(obs, env)
    speed = env.config["robot"]["preferred_speed"] / env.config["action"]["max_speed"]
    np.testing.assert_allclose(cruising, [speed, 0.0], atol=1e-6)
    assert slowed[0] == pytest.approx(0.5 * speed) and slowed[1] == pytest.approx(0.0)
