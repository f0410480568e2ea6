"""Path guidance: shortest free paths, waypoints, episode feasibility, and the env's use of them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dilong_env.config import ConfigError
from dilong_env.env import DiLongCrowdEnv
from dilong_env.guidance import FreeSpaceGraph

MPP = 0.05  # m per pixel of the constructed masks
SIZE_M = 10.0


def _mask(wall_x: float | None = None, gap: tuple[float, float] | None = None) -> np.ndarray:
    """A 10 m x 10 m free square, optionally with a 0.5 m thick wall at x = wall_x and a gap in y."""
    n = int(SIZE_M / MPP)
    free = np.ones((n, n), bool)
    if wall_x is not None:
        cols = slice(int((wall_x - 0.25) / MPP), int((wall_x + 0.25) / MPP))
        free[:, cols] = False
        if gap is not None:
            free[int(gap[0] / MPP) : int(gap[1] / MPP), cols] = True
    return free


def test_open_space_paths_are_straight() -> None:
    graph = FreeSpaceGraph(_mask(), MPP, cell_size=0.25, inflation=0.0)
    start, goal = np.array([1.0, 2.0]), np.array([8.6, 7.1])
    route = graph.route(goal)
    straight = float(np.hypot(*(goal - start)))
    # the 8-connected grid overestimates by at most ~8 % (22.5-degree worst case)
    assert straight <= route.distance(start) <= 1.09 * straight
    waypoint = route.waypoint(start, lookahead=2.0, sight=8.0)
    assert math.isclose(float(np.hypot(*(waypoint - start))), 2.0, rel_tol=1e-6)
    cos = float((waypoint - start) @ (goal - start)) / (2.0 * straight)
    # the line of sight straightens the grid's zig-zag (up to 22.5 degrees off) to within a cell at 8 m
    assert cos > math.cos(math.radians(3.0))
    near = goal - np.array([0.5, 0.0])
    np.testing.assert_allclose(route.waypoint(near, 2.0, 8.0), goal)  # nearer than lookahead: the goal


def test_the_path_goes_through_the_gap_in_a_wall() -> None:
    graph = FreeSpaceGraph(_mask(wall_x=5.0, gap=(1.0, 2.5)), MPP, cell_size=0.25)
    start, goal = np.array([2.0, 8.0]), np.array([8.0, 8.0])
    assert graph.connected(start, goal)
    route = graph.route(goal)
    via_gap = float(np.hypot(3.0, 6.25) + np.hypot(3.0, 6.25))  # up to the gap's middle and back down
    assert route.distance(start) > 0.95 * via_gap > 2 * 6.0
    waypoint = route.waypoint(start, lookahead=2.0, sight=8.0)
    assert waypoint[1] < start[1] - 1.0  # heads up toward the gap, not right into the wall
    # following the waypoints reaches the goal with the path distance shrinking on the way
    p, last = start.copy(), route.distance(start)
    for _ in range(200):
        w = route.waypoint(p, 2.0, 8.0)
        step = w - p
        p = p + step / max(float(np.hypot(*step)), 1e-9) * min(0.2, float(np.hypot(*step)))
        col, row = int(p[0] / MPP), int(p[1] / MPP)
        assert _mask(wall_x=5.0, gap=(1.0, 2.5))[row, col], f"walked into the wall at {p}"
        d = route.distance(p)
        assert d <= last + 0.3  # cell changes may add a little; never a detour
        last = d
        if np.hypot(*(goal - p)) < 0.3:
            break
    assert np.hypot(*(goal - p)) < 0.3


def test_disconnected_goals_fall_back_to_the_goal_itself() -> None:
    graph = FreeSpaceGraph(_mask(wall_x=5.0), MPP, cell_size=0.25)
    start, goal = np.array([2.0, 8.0]), np.array([8.0, 8.0])
    assert not graph.connected(start, goal)
    route = graph.route(goal)
    assert not route.reachable(start)
    np.testing.assert_allclose(route.waypoint(start, 2.0, 8.0), goal)
    assert route.distance(start) == pytest.approx(6.0)
    inside_wall = np.array([5.0, 5.0])  # maps to its nearest free cell
    assert np.isfinite(route.distance(inside_wall))


def test_routes_are_cached_by_goal() -> None:
    graph = FreeSpaceGraph(_mask(), MPP, cell_size=0.5, max_routes=2)
    a, b, c = (np.array(p) for p in ([1.0, 1.0], [5.0, 5.0], [9.0, 1.0]))
    first = graph.route(a)
    assert graph.route(a) is first
    graph.route(b)
    graph.route(c)  # evicts a, the least recently used
    assert graph.route(a) is not first


def test_bad_masks_and_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="2-D"):
        FreeSpaceGraph(np.ones(5, bool), MPP, 0.25)
    with pytest.raises(ValueError, match="must be positive"):
        FreeSpaceGraph(_mask(), MPP, 0.0)
    with pytest.raises(ValueError, match="no free cell"):
        FreeSpaceGraph(np.zeros((40, 40), bool), MPP, 0.25)
    with pytest.raises(ValueError, match=">= 0"):
        FreeSpaceGraph(_mask(), MPP, 0.25, inflation=-1.0)
    with pytest.raises(ConfigError, match=r"'guidance\.type'"):
        DiLongCrowdEnv(config={"guidance": {"type": "astar"}})
    with pytest.raises(ConfigError, match=r"'guidance\.lookahead' must be positive"):
        DiLongCrowdEnv(config={"guidance": {"lookahead": 0.0}})


def _sdd_env(data_root: Path, guidance: str) -> DiLongCrowdEnv:
    return DiLongCrowdEnv(
        config={"scene": "sdd:gates/video2", "data_root": str(data_root), "predictor": "none",
                "observation": {"type": "kinematics"}, "guidance": {"type": guidance}}
    )  # fmt: skip


def test_sdd_episodes_have_a_free_path(data_root: Path) -> None:
    env = _sdd_env(data_root, "direct")
    assets = env._scene_assets("sdd:gates/video2")
    episodes = env.replace_episodes("sdd:gates/video2")
    assert episodes and all(assets.paths.connected(np.array(e.start), np.array(e.goal)) for e in episodes)
    # pedestrian 55 walks across a thin "structure" strip of the semantic mask that the world makes a
    # wall: no robot can follow it, so its track is no episode
    assert 55 not in {e.replaced_agent for e in episodes}
    rng = np.random.default_rng(0)
    randoms = [env.sample_episode(rng) for _ in range(5)]
    env.close()
    assert all(assets.paths.connected(np.array(e.start), np.array(e.goal)) for e in randoms)


def test_path_guidance_observes_the_waypoint_and_rewards_path_progress(data_root: Path) -> None:
    direct, path = _sdd_env(data_root, "direct"), _sdd_env(data_root, "path")
    episode = path.replace_episodes("sdd:gates/video2")[1]
    obs_d, _ = direct.reset(seed=0, options={"episode": episode})
    obs_p, _ = path.reset(seed=0, options={"episode": episode})
    start, goal = np.array(episode.start), np.array(episode.goal)
    np.testing.assert_allclose(obs_d["robot"][:2], goal - start, atol=1e-5)
    route = path.episode_state.assets.paths.route(goal)
    assert route.distance(start) > np.hypot(*(goal - start)) + 0.5  # this goal is round a corner
    offset = obs_p["robot"][:2]
    assert np.hypot(*offset) <= path.config["guidance"]["lookahead"] + 1e-5
    np.testing.assert_allclose(offset, route.waypoint(start, 2.0, 8.0) - start, atol=1e-5)
    # the distance is the path left, not the waypoint's: it tells a waypoint from the goal
    assert obs_p["robot"][2] == pytest.approx(route.distance(start), rel=1e-6)
    assert obs_d["robot"][2] == pytest.approx(np.hypot(*(goal - start)), rel=1e-6)
    before = route.distance(start)
    _, _, _, _, info = path.step(path.goal_action())
    progress = before - route.distance(path.episode_state.robot_pos)
    assert info["rewards"]["progress"] == pytest.approx(path.config["reward"]["progress"] * progress)
    direct.close()
    path.close()


def test_path_distance_falls_steadily_along_a_straight_run() -> None:
    graph = FreeSpaceGraph(_mask(), MPP, cell_size=0.25, inflation=0.0)
    goal = np.array([9.0, 5.0])
    route = graph.route(goal)
    xs = np.arange(1.0, 8.0, 0.05)
    d = np.array([route.distance(np.array([x, 5.0])) for x in xs])
    steps = np.diff(d)
    assert (steps < 0).all()  # never rises while the robot drives straight at the goal
    np.testing.assert_allclose(steps, -0.05, atol=0.03)
    # at most about a cell diagonal longer than the straight 8 m (from and to the cell centres)
    assert 8.0 <= d[0] <= 8.0 + 0.25 * math.sqrt(2)


def test_zero_inflation_sight_does_not_cross_walls() -> None:
    graph = FreeSpaceGraph(_mask(wall_x=5.0, gap=(1.0, 2.5)), MPP, cell_size=0.25, inflation=0.0)
    assert not graph.visible(np.array([2.0, 8.0]), np.array([8.0, 8.0]))
    waypoint = graph.route(np.array([6.0, 4.0])).waypoint(np.array([4.0, 4.0]), 2.0, 8.0)
    assert waypoint[1] < 3.0  # toward the gap, not through the wall
