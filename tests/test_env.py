"""DiLongCrowd-v0: registration, API checks, determinism, replay fidelity, collisions, reactive mode."""

from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dilong_env
from dilong_env.config import ConfigError
from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode, read_manifest, write_manifest

FAST = {"forecast": {"cache": False}}


@pytest.fixture(scope="module")
def plaza_env() -> DiLongCrowdEnv:
    return DiLongCrowdEnv(config=FAST)


def test_registration_is_idempotent_and_string_entry_point() -> None:
    import importlib

    importlib.reload(dilong_env)
    spec = gym.spec("DiLongCrowd-v0")
    assert spec.entry_point == "dilong_env.env:DiLongCrowdEnv"
    env = gym.make("dilong_env:DiLongCrowd-v0", config=FAST)
    assert isinstance(env.unwrapped, DiLongCrowdEnv)
    env.close()


def test_gymnasium_and_sb3_check_env_pass_without_warnings() -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(DiLongCrowdEnv(config=FAST), skip_render_check=True)
        sb3_check_env(DiLongCrowdEnv(config=FAST), warn=True)


@pytest.mark.parametrize("guidance", ["direct", "path"])
def test_check_env_on_sdd_scene(data_root: Path, tmp_path: Path, guidance: str) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    cfg = {"scene": "sdd:hyang/video8", "data_root": str(data_root), "forecast": {"cache_dir": str(tmp_path)},
           "guidance": {"type": guidance}}  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(DiLongCrowdEnv(config=cfg), skip_render_check=True)
        sb3_check_env(DiLongCrowdEnv(config=cfg), warn=True)


def _rollout(env: DiLongCrowdEnv, seed: int, steps: int) -> list:
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append((obs, r, term, trunc, {k: v for k, v in info.items() if k != "contacts"}))
        if term or trunc:
            obs, info = env.reset()
            out.append(obs)
    return out


def _assert_same(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("predictor", ["cv-sampled", "oracle"])
def test_same_seed_same_200_step_rollout(predictor: str, tmp_path: Path) -> None:
    cfg = {
        "predictor": predictor,
        "episode": {"terminate_on_collision": False},
        "forecast": {"cache_dir": str(tmp_path)},
    }
    a = _rollout(DiLongCrowdEnv(config=cfg), seed=3, steps=200)
    b = _rollout(DiLongCrowdEnv(config=cfg), seed=3, steps=200)
    _assert_same(a, b)
    c = _rollout(DiLongCrowdEnv(config=cfg), seed=4, steps=5)
    assert not np.array_equal(a[0]["robot"], c[0]["robot"])


def test_replay_fidelity_in_env(data_root: Path, tmp_path: Path) -> None:
    # 30 fps video, 5 Hz policy: every step lands on a recorded frame
    env = DiLongCrowdEnv(
        config={
            "scene": "sdd:gates/video2",
            "data_root": str(data_root),
            "predictor": "none",
            "observation": {"type": "kinematics"},
            "episode": {"terminate_on_collision": False},
        }
    )
    env.reset(seed=1)
    scene = env.episode_state.assets.scene
    by_id = {t.agent_id: t for t in scene.tracks}
    for _ in range(50):
        env.step(np.zeros(2, np.float32))
        frame = round(env.episode_state.t * scene.fps)
        assert abs(env.episode_state.t * scene.fps - frame) < 1e-6
        idx, pos, _ = env.episode_state.agents
        ids = env.episode_state.assets.replay.agent_ids[idx]
        for agent_id, p in zip(ids, pos, strict=True):
            track = by_id[int(agent_id)]
            row = np.flatnonzero(track.frames == frame)
            assert row.size == 1
            np.testing.assert_allclose(p, track.positions[row[0]], atol=1e-6)
        assert env.episode.replaced_agent not in set(ids.tolist())
        # the pymunk bodies sit exactly where the recording says
        np.testing.assert_allclose(env.episode_state.world.agent_positions(ids), pos, atol=1e-6)


def test_constructed_collision_is_reported_with_impulse(plaza_env: DiLongCrowdEnv) -> None:
    env = plaza_env
    env.reset(seed=0)
    _, pos, vel = env.episode_state.agents
    target = pos[int(np.argmin(np.linalg.norm(vel, axis=1)))]
    start = target + np.array([-2.0, 0.0])
    episode = Episode(
        scene=env.episode.scene,
        start_time=env.episode_state.t,
        start=tuple(start),
        goal=tuple(target + np.array([5.0, 0.0])),
        time_limit=20.0,
    )
    env.reset(options={"episode": episode})
    info = {}
    for _ in range(40):
        state = env.episode_state
        positions = state.agents[1]
        target_now = positions[np.argmin(np.linalg.norm(positions - state.robot_pos, axis=1))]
        direction = target_now - state.robot_pos
        _, _, term, trunc, info = env.step(env.action_type.scripted(direction, 1.5, state.heading))
        if term or trunc:
            break
    assert info["collision"] and term
    contact = info["contacts"][0]
    assert contact["kind"] in {"pedestrian", "agent", "obstacle"}
    assert contact["impulse"] > 0 and contact["relative_speed"] > 0
    assert info["rewards"]["collision"] == env.config["reward"]["collision"]


def test_reactive_pedestrians_deviate_and_report_perturbation() -> None:
    env = DiLongCrowdEnv(
        config={
            "mode": "reactive",
            "episode": {"terminate_on_collision": False},
            "reactive": {"trigger_distance": 3.0, "release_distance": 4.0},
        }
    )
    env.reset(seed=2)
    perturbations = []
    for seed in range(3):
        env.reset(seed=seed)
        done = False
        while not done:
            # stand still in the middle of everyone's way: walkers must go around
            _, _, term, trunc, info = env.step(np.zeros(2, np.float32))
            done = term or trunc
        perturbations.append(info["perturbation"])
    assert all(
        {"mean_displacement_m", "max_displacement_m", "extra_time_s", "n_perturbed"} <= set(p)
        for p in perturbations
    )
    assert sum(p["n_perturbed"] for p in perturbations) > 0


def test_observations_stay_in_space_over_random_steps(data_root: Path, tmp_path: Path) -> None:
    scenes = ["synthetic:plaza", "sdd:hyang/video8", "sdd:nexus/video3"]
    env = DiLongCrowdEnv(
        config={
            "scene": scenes,
            "data_root": str(data_root),
            "predictor": "cv",
            "forecast": {"cache_dir": str(tmp_path)},
        }
    )
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(10_000):
        assert env.observation_space.contains(obs)
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        seen.add(info["scene"])
        if term or trunc:
            obs, _ = env.reset()
    assert len(seen) >= 2


def test_manifest_round_trip_replays_the_episode(plaza_env: DiLongCrowdEnv, tmp_path: Path) -> None:
    env = plaza_env
    rng = np.random.default_rng(5)
    episodes = [env.sample_episode(rng) for _ in range(3)]
    path = write_manifest(tmp_path / "episodes.json", episodes)
    back = read_manifest(path)
    assert back == episodes
    obs_a, _ = env.reset(seed=9, options={"episode": back[1]})
    obs_b, _ = env.reset(seed=9, options={"episode": back[1].to_dict()})
    _assert_same(obs_a, obs_b)
    assert env.episode == episodes[1]


def test_bad_config_and_actions_are_rejected(plaza_env: DiLongCrowdEnv) -> None:
    with pytest.raises(ConfigError, match="unknown config key 'speed'"):
        DiLongCrowdEnv(config={"speed": 3})
    with pytest.raises(ConfigError, match=r"'action.max_speed' must be positive"):
        DiLongCrowdEnv(config={"action": {"max_speed": -1.0}})
    with pytest.raises(ConfigError, match=r"'mode' must be one of"):
        DiLongCrowdEnv(config={"mode": "chaos"})
    with pytest.raises(ConfigError, match=r"unknown config key 'action.vmax'"):
        DiLongCrowdEnv(config={"action": {"vmax": 1}})
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'"):
        DiLongCrowdEnv(config={"scene": "kitti:0001"})
    env = plaza_env
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"scenario": 1})


def test_reset_config_override_and_unicycle() -> None:
    env = DiLongCrowdEnv(config={**FAST, "predictor": "none", "observation": {"type": "kinematics"}})
    obs, _ = env.reset(seed=0, options={"config": {"action": {"type": "unicycle"}}})
    assert "forecast" not in obs and env.config["action"]["type"] == "unicycle"
    heading0 = env.episode_state.heading
    env.step(np.array([0.5, 1.0], np.float32))
    assert env.episode_state.heading != heading0


def test_shipped_manifests_load_and_replay(data_root: Path) -> None:
    from dilong_env.manifests import MANIFESTS, SDD_TEST_SCENES, manifest_path

    for name, (scenes, per_scene, protocol) in MANIFESTS.items():
        episodes = read_manifest(manifest_path(name))
        assert {e.scene for e in episodes} == set(scenes)
        assert all(e.protocol == protocol for e in episodes) and len(episodes) <= per_scene * len(scenes)
        # distinct episodes: a replayed episode is deterministic, a repeat adds nothing
        keys = {(e.scene, e.replaced_agent, e.start_time, e.start, e.goal) for e in episodes}
        assert len(keys) == len(episodes), name
    assert len(read_manifest(manifest_path("sdd-test-random"))) == 60
    # the large manifests: a success rate's Wilson half-width at most ~0.07 even at p = 0.5
    big = read_manifest(manifest_path("sdd-test-random-240"))
    assert len(big) == 240 and {sum(e.scene == s for e in big) for s in SDD_TEST_SCENES} == {80}
    plaza = {(e.replaced_agent, e.start_time) for e in read_manifest(manifest_path("plaza-5-all"))}
    assert len(plaza) >= 120  # every admissible track of the held-apart plaza
    assert {(e.replaced_agent, e.start_time) for e in read_manifest(manifest_path("plaza-5"))} <= plaza
    cfg = {"scene": "sdd:hyang/video8", "data_root": str(data_root), "predictor": "none"}
    env = DiLongCrowdEnv(config={**cfg, "observation": {"type": "kinematics"}})
    sdd = [e for e in read_manifest(manifest_path("sdd-test")) if e.scene == "sdd:hyang/video8"]
    _, info = env.reset(options={"episode": sdd[0]})
    assert env.episode == sdd[0] and info["scene"] == "sdd:hyang/video8"


def test_agents_appearing_on_the_robot_pass_through_it() -> None:
    env = DiLongCrowdEnv(config={**FAST, "episode": {"goal_radius": 0.001}})
    env.reset(seed=0)
    # put the robot exactly where a recorded pedestrian will appear a moment later
    replay = env.episode_state.assets.replay
    t_first = replay.spans[:, 0]
    later = np.flatnonzero((t_first > env.episode_state.t + 1.0) & (replay.labels == "Pedestrian"))
    i = int(later[0])
    pos, _ = replay.positions_at(np.array([i]), np.array([t_first[i]]))
    start = tuple(pos[0, 0])
    # the goal only needs to be valid (in free space: reset refuses one inside a wall)
    episode = Episode(scene=env.episode.scene, start_time=float(t_first[i]) - 0.4, start=start,
                      goal=env.episode.goal, time_limit=3.0)  # fmt: skip
    env.reset(options={"episode": episode})
    was_ghost = False
    for _ in range(5):
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        was_ghost |= i in env.episode_state.ghosts
        if term or trunc:
            break
    assert was_ghost
    assert not [c for c in env.episode_state.stats.contacts if c["other_id"] == int(replay.agent_ids[i])]


def test_replace_episodes_are_reachable_at_the_preferred_speed(plaza_env: DiLongCrowdEnv) -> None:
    rng = np.random.default_rng(11)
    speed = plaza_env.config["robot"]["preferred_speed"]
    for episode in (plaza_env.sample_episode(rng) for _ in range(40)):
        dist = float(np.hypot(episode.goal[0] - episode.start[0], episode.goal[1] - episode.start[1]))
        assert episode.time_limit * speed >= dist, episode
    # a robot slower than every walker's need finds no fair episode, and the error says why
    from dilong_env.episodes import replace_episodes

    candidates = plaza_env.episode_candidates(plaza_env.scene_ids[0])
    with pytest.raises(ValueError, match="reachable in its time limit"):
        replace_episodes(candidates, "synthetic:plaza", plaza_env.config["episode"], preferred_speed=1e-3)


def test_an_episode_replays_identically_after_other_episodes() -> None:
    from agents.planners import GoalPolicy

    env = DiLongCrowdEnv(config={"forecast": {"cache": False}})
    episodes = [env.sample_episode(np.random.default_rng(0)) for _ in range(1)]
    episodes += [env.sample_episode(np.random.default_rng(k)) for k in (1, 2)]

    def trajectory(episode) -> list[np.ndarray]:
        obs, _ = env.reset(seed=0, options={"episode": episode})
        policy = GoalPolicy()
        policy.reset(env)
        out, done = [], False
        while not done:  # contacts with walls and walkers happen on the way: they must not leave state
            obs, _, terminated, truncated, _ = env.step(policy.act(obs, env))
            out.append(np.concatenate([obs["robot"], obs["obstacles"]]))
            done = terminated or truncated
        return out

    first = trajectory(episodes[0])
    for other in episodes[1:]:
        trajectory(other)
    again = trajectory(episodes[0])
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_draw_episodes_never_repeats_a_replace_episode(plaza_env: DiLongCrowdEnv) -> None:
    scene = plaza_env.scene_ids[0]
    pool = plaza_env.replace_episodes(scene)
    drawn = plaza_env.draw_episodes(len(pool) + 5, np.random.default_rng(0), scene)
    assert len(drawn) == len(pool)  # all of them, each once, when more are asked for
    assert sorted(e.replaced_agent for e in drawn) == sorted(e.replaced_agent for e in pool)
    few = plaza_env.draw_episodes(3, np.random.default_rng(0), scene)
    assert few == plaza_env.draw_episodes(3, np.random.default_rng(0), scene)  # seeded
    assert len({e.replaced_agent for e in few}) == 3
    with pytest.raises(ValueError, match="at least 1"):
        plaza_env.draw_episodes(0, np.random.default_rng(0))


def test_replace_episodes_follow_an_episode_config_change() -> None:
    env = DiLongCrowdEnv(config=FAST)
    scene = env.scene_ids[0]
    every = env.replace_episodes(scene)
    env.reset(seed=0, options={"config": {"episode": {"min_track_duration": 40.0}}})
    longer = env.replace_episodes(scene)
    assert 0 < len(longer) < len(every)
    assert {e.replaced_agent for e in longer} < {e.replaced_agent for e in every}


def test_forecast_cache_keys_on_the_predictors_weights(tmp_path: Path) -> None:
    """New weights behind the same predictor name (a replaced shipped checkpoint) get new forecasts."""
    from predictors.baselines import ConstantVelocity
    from predictors.registry import register_predictor

    class Weighted(ConstantVelocity):
        cache_identity = "weights-1"

    register_predictor("test-weighted", Weighted, overwrite=True)
    cfg = {"predictor": "test-weighted", "forecast": {"cache_dir": str(tmp_path)}}
    DiLongCrowdEnv(config=cfg).reset(seed=0)
    first = set(tmp_path.glob("forecasts-*"))
    assert len(first) == 1
    DiLongCrowdEnv(config=cfg).reset(seed=0)
    assert set(tmp_path.glob("forecasts-*")) == first  # same weights: the cache is reused
    Weighted.cache_identity = "weights-2"
    DiLongCrowdEnv(config=cfg).reset(seed=0)
    assert len(set(tmp_path.glob("forecasts-*"))) == 2


@pytest.mark.parametrize("guidance", ["direct", "path"])
def test_goal_frame_is_the_world_observation_rotated_toward_the_goal(guidance: str) -> None:
    """The goal frame (CrowdNav's rotation) is the world frame turned so x points at the observed
    goal: the goal offset is (d, 0), distances and forecasts are rotated alike, and the holonomic
    action is read in it, so the constant action (1, 0) drives at the goal and the goal planner
    follows the same trajectory in both frames."""
    from agents.planners import GoalPolicy

    base = {**FAST, "guidance": {"type": guidance}}
    runs = {}
    for frame in ("world", "goal"):
        env = DiLongCrowdEnv(config={**base, "observation": {"frame": frame}})
        obs, _ = env.reset(seed=4)
        policy = GoalPolicy()
        policy.reset(env)
        observations, positions = [obs], [env.episode_state.robot_pos.copy()]
        for _ in range(25):
            obs, _, term, trunc, _ = env.step(policy.act(obs, env))
            observations.append(obs)
            positions.append(env.episode_state.robot_pos.copy())
            if term or trunc:
                break
        runs[frame] = observations, np.array(positions)
    (world_obs, world_path), (goal_obs, goal_path) = runs["world"], runs["goal"]
    np.testing.assert_allclose(goal_path, world_path, atol=1e-6)
    for w, g in zip(world_obs, goal_obs, strict=True):
        d = float(np.hypot(*w["robot"][0:2]))
        np.testing.assert_allclose(g["robot"][0:3], [d, 0.0, w["robot"][2]], atol=1e-4)
        # one rotation for every vector: the angle that takes the world goal offset onto +x
        angle = np.arctan2(w["robot"][1], w["robot"][0])
        rot = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
        np.testing.assert_allclose(g["robot"][3:5], rot @ w["robot"][3:5], atol=1e-4)
        agents_w, agents_g = w["agents"].reshape(8, -1), g["agents"].reshape(8, -1)
        np.testing.assert_allclose(agents_g[:, 0:2], agents_w[:, 0:2] @ rot.T, atol=1e-3)
        np.testing.assert_array_equal(agents_g[:, 4:], agents_w[:, 4:])
        np.testing.assert_allclose(
            g["forecast"].reshape(-1, 2), w["forecast"].reshape(-1, 2) @ rot.T, atol=1e-3
        )
        np.testing.assert_array_equal(g["agents_mask"], w["agents_mask"])
    # the constant action "full speed along x" heads straight at the goal in the goal frame: the
    # velocity stays on the frame's x axis and the goal comes nearer by the distance driven
    env = DiLongCrowdEnv(config={**FAST, "observation": {"frame": "goal"}})
    _, info = env.reset(seed=4)
    start, driven = info["goal_distance"], 0.0
    for _ in range(3):
        obs, _, term, _, info = env.step(np.array([1.0, 0.0], np.float32))
        assert not term
        driven += float(np.hypot(*env.episode_state.robot_vel)) * env.dt
        assert obs["robot"][3] > 0.3 and abs(obs["robot"][4]) < 1e-6
    assert info["goal_distance"] == pytest.approx(start - driven, abs=1e-6)


def test_collision_course_cost_rises_as_a_collision_nears_and_drops_when_the_robot_steps_aside() -> None:
    """The time-to-collision cost: 1 - t / horizon for the soonest agent on a collision course at
    constant velocities, 0 for one passing wide or moving away, and it falls at once when the
    robot's velocity turns off the course (what makes stepping aside pay immediately)."""
    from dilong_env.rewards import collision_course

    robot, clear = np.zeros(2), np.array([0.7])

    def cost(pos, vel, robot_vel=(1.5, 0.0), horizon=2.0):
        return collision_course(robot, np.array(robot_vel, float), np.array([pos], float),
                                np.array([vel], float), clear, horizon)  # fmt: skip

    # head-on at 2.8 m/s closing: contact (0.7 m) after (d - 0.7) / 2.8 s
    far, near = cost((5.0, 0.0), (-1.3, 0.0)), cost((3.0, 0.0), (-1.3, 0.0))
    assert far == pytest.approx(max(0.0, 1 - (5.0 - 0.7) / 2.8 / 2.0))
    assert near == pytest.approx(1 - (3.0 - 0.7) / 2.8 / 2.0) and near > far
    assert cost((0.5, 0.0), (-1.3, 0.0)) == 1.0  # already within the clearance
    assert cost((3.0, 1.0), (-1.3, 0.0)) == 0.0  # passes 1 m to the side
    assert cost((-3.0, 0.0), (-1.3, 0.0)) == 0.0  # behind and falling back
    assert cost((3.0, 0.0), (-1.3, 0.0), robot_vel=(0.9, 1.2)) < near  # stepping aside
    assert collision_course(robot, np.zeros(2), np.zeros((0, 2)), np.zeros((0, 2)), clear[:0], 2.0) == 0.0
    # the env: driving straight on (seed 0 of the plaza) ends in a pedestrian, and the cost is
    # paid in the steps before it, never more than the weight per second
    env = DiLongCrowdEnv(config={**FAST, "reward": {"collision_course": -1.0}})
    env.reset(seed=0)
    costs, info = [], {}
    for _ in range(60):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
        costs.append(info["rewards"]["collision_course"])
        if term or trunc:
            break
    assert info["collision"] and info["contacts"][0]["kind"] == "pedestrian"
    assert all(c < 0.0 for c in costs[-3:]) and min(costs) >= -1.0 * env.dt - 1e-9
    plain = DiLongCrowdEnv(config=FAST)
    plain.reset(seed=0)
    assert plain.step(np.zeros(2, np.float32))[4]["rewards"]["collision_course"] == 0.0


def test_proximity_reward_grows_as_the_gap_to_a_pedestrian_shrinks() -> None:
    """The graded proximity penalty: 0 beyond proximity_distance, then linear in the gap, the full
    weight per second at contact; off (0) by default, as every other component's value shows."""
    from dilong_env.config import DEFAULT_CONFIG
    from dilong_env.rewards import reward_components

    cfg = {**DEFAULT_CONFIG["reward"], "proximity": -2.0, "proximity_distance": 1.0}

    def penalty(gap: float) -> float:
        return reward_components(cfg, 0.2, 0.0, False, False, gap, 0.0)["proximity"]

    assert penalty(np.inf) == 0.0 and penalty(1.0) == 0.0 and penalty(1.5) == 0.0
    assert penalty(0.0) == pytest.approx(-0.4) and penalty(-0.1) == pytest.approx(-0.4)
    assert penalty(0.5) == pytest.approx(-0.2)
    gaps = np.linspace(0.0, 1.0, 11)
    assert np.all(np.diff([penalty(g) for g in gaps]) > 0)  # nearer is always worse
    assert reward_components(DEFAULT_CONFIG["reward"], 0.2, 0.0, False, False, 0.0, 0.0)["proximity"] == 0.0
