"""The physical world: obstacle extraction from label maps, robot contacts, kinematic agents, determinism."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dilong_env.world import Contact, World, WorldConfig, extract_obstacles
from predictors.data.synthetic import PlazaConfig, make_plaza_scene

MPP = 0.05


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def _distance_inside(poly: np.ndarray, point: np.ndarray) -> float:
    """Signed distance (m) of ``point`` to ``poly``'s boundary: + inside, - outside."""
    return cv2.pointPolygonTest(poly.astype(np.float32), (float(point[0]), float(point[1])), True)


def _synthetic_labels() -> np.ndarray:
    labels = np.full((200, 300), 1, np.uint8)  # 15 x 10 m of pavement
    labels[20:60, 40:100] = 3  # structure: x 2..5 m, y 1..3 m
    cv2.circle(labels, (200, 120), 30, 5, thickness=-1)  # tree: centre (10.025, 6.025) m, r 1.5 m
    labels[150:152, 30:32] = 3  # 2x2 px speckle, removed by the opening
    labels[160:168, 250:258] = 3  # 0.4 x 0.4 m = 0.16 m^2 block, below the minimum area
    labels[100:140, 20:60] = 4  # terrain: not blocking
    return labels


# --------------------------------------------------------------------------- extraction
def test_extract_rectangle_and_disc_in_metres():
    polys = extract_obstacles(_synthetic_labels(), MPP)
    assert len(polys) == 2
    assert all(p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 2 for p in polys)
    rect = min(polys, key=lambda p: p[:, 0].min())
    disc = max(polys, key=lambda p: p[:, 0].min())
    assert _area(rect) == pytest.approx(6.0, rel=0.1)
    assert _area(disc) == pytest.approx(math.pi * 1.5**2, rel=0.1)
    # Pixel (col, row) spans [col, col + 1) * mpp: the block's outer edges are at 2 and 5 m, 1 and 3 m.
    np.testing.assert_allclose(rect.min(axis=0), [2.0, 1.0], atol=0.03)
    np.testing.assert_allclose(rect.max(axis=0), [5.0, 3.0], atol=0.03)
    np.testing.assert_allclose(disc.mean(axis=0), [10.025, 6.025], atol=0.1)
    assert _distance_inside(disc, np.array([10.025, 6.025])) == pytest.approx(1.5, abs=0.2)


def test_extract_respects_classes_and_min_area():
    labels = _synthetic_labels()
    only_trees = extract_obstacles(labels, MPP, classes=(5,))
    assert len(only_trees) == 1 and _area(only_trees[0]) == pytest.approx(math.pi * 1.5**2, rel=0.1)
    # Lowering the minimum area brings back the 0.16 m^2 block, never the opened-away speckle.
    small = extract_obstacles(labels, MPP, min_area_m2=0.1)
    assert len(small) == 3
    assert any(_area(p) == pytest.approx(0.16, rel=0.15) for p in small)
    assert extract_obstacles(labels, MPP, classes=(2,)) == []


def test_extract_matches_plaza_metadata():
    scene = make_plaza_scene(config=PlazaConfig(duration_s=1.0, warmup_s=0.0))
    polys = extract_obstacles(scene.semantic_labels, scene.meters_per_pixel)
    # The 8 wall pieces join at the corners into 4 pieces, plus the fountain, 6 pillars and 4 planters.
    assert len(polys) == 15
    for ob in scene.metadata["obstacles"]:
        centre = ob["polygon_m"].mean(axis=0)
        best = max(_distance_inside(p, centre) for p in polys)
        assert best >= -0.3, f"{ob['kind']} at {centre} is {-best:.2f} m from every extracted polygon"
        if ob["kind"] != "wall":
            area = _area(ob["polygon_m"])
            match = max(polys, key=lambda p, c=centre: _distance_inside(p, c))
            assert _area(match) == pytest.approx(area, rel=0.2), ob["kind"]


# --------------------------------------------------------------------------- robot and obstacles
def _box_world(**config) -> World:
    """A 20 x 10 m scene with a 1 m thick wall obstacle spanning x in [5, 6]."""
    wall = np.array([[5.0, 0.0], [6.0, 0.0], [6.0, 10.0], [5.0, 10.0]])
    return World([wall], (20.0, 10.0), WorldConfig(**config))


def test_robot_stops_at_wall_and_reports_obstacle_contact():
    world = _box_world()
    world.reset_robot(np.array([3.0, 5.0]))
    radius = world.config.robot_radius
    contacts: list[Contact] = []
    for _ in range(25):
        contacts += world.step(0.2, np.array([1.5, 0.2]), substeps=4)
        assert 5.0 - world.robot_position[0] >= radius - 0.05
    obstacle = [c for c in contacts if c.kind == "obstacle"]
    assert obstacle and all(c.other_id == -1 for c in obstacle)
    assert sum(c.began for c in obstacle) == 1  # pressing on keeps the same contact
    first = next(c for c in obstacle if c.began)
    assert first.impulse > 0
    assert first.relative_speed == pytest.approx(1.5, abs=0.3)
    assert first.position[0] == pytest.approx(5.0, abs=0.1)
    # The robot slides along the wall: its y keeps growing while x is blocked.
    assert world.robot_position[1] > 5.0 + 0.2 * 25 * 0.2 * 0.9
    assert abs(world.robot_velocity[0]) < 1e-6


def test_robot_reaches_walls_at_scene_bounds():
    world = World([], (10.0, 8.0))
    world.reset_robot(np.array([5.0, 4.0]))
    contacts = []
    for _ in range(20):
        contacts += world.step(0.2, np.array([0.0, -1.5]), substeps=4)
    assert world.robot_position[1] >= world.config.robot_radius - 0.05
    assert any(c.kind == "obstacle" and c.began for c in contacts)
    free = World([], (10.0, 8.0), WorldConfig(walls=False))
    assert len(free.space.shapes) == 1  # just the robot
    free.reset_robot(np.array([5.0, 0.5]))
    for _ in range(5):
        assert free.step(0.2, np.array([0.0, -1.5]), substeps=4) == []
    assert free.robot_position[1] < 0


def test_robot_clearance():
    world = _box_world()
    world.reset_robot(np.array([3.0, 5.0]))
    # Obstacle surfaces are the polygon boundary inflated by the segment radius.
    expected = 2.0 - world.config.robot_radius - world.config.segment_radius_m
    assert world.robot_clearance() == pytest.approx(expected, abs=1e-9)
    world.reset_robot(np.array([12.0, 1.0]))  # nearest: the boundary wall at y = 0
    assert world.robot_clearance() == pytest.approx(1.0 - world.config.robot_radius, abs=1e-9)


def test_free_motion_and_heading():
    world = World([], (20.0, 20.0))
    world.reset_robot(np.array([5.0, 5.0]), heading=0.5)
    assert world.robot_heading == pytest.approx(0.5)
    world.step(0.2, np.array([1.0, -0.5]), angular_velocity=1.0, substeps=4)
    np.testing.assert_allclose(world.robot_position, [5.2, 4.9], atol=1e-12)
    np.testing.assert_allclose(world.robot_velocity, [1.0, -0.5], atol=1e-12)
    assert world.robot_heading == pytest.approx(0.7, abs=1e-12)
    world.step(0.2, np.array([0.0, 0.0]), heading=-2.0)
    assert world.robot_heading == pytest.approx(-2.0)
    world.step(0.2, np.array([0.0, 0.0]))
    assert world.robot_heading == pytest.approx(-2.0)


def test_fast_robot_does_not_tunnel_through_thin_obstacle():
    wall = np.array([[5.0, 0.0], [5.0, 10.0]])  # a 2-vertex obstacle: a single segment
    world = World([wall], (20.0, 10.0))
    world.reset_robot(np.array([3.0, 5.0]))
    for _ in range(5):
        world.step(0.5, np.array([6.0, 0.0]), substeps=1)  # 3 m per call without extra substeps
    assert world.robot_position[0] < 5.0 - world.config.robot_radius + 0.05


# --------------------------------------------------------------------------- robot and agents
def test_robot_hits_standing_pedestrian():
    world = World([], (20.0, 10.0))
    world.reset_robot(np.array([2.0, 5.0]))
    world.set_agents(np.array([42]), np.array([[4.0, 5.0]]), np.zeros((1, 2)), ["Pedestrian"])
    contacts: list[Contact] = []
    for _ in range(10):
        contacts += world.step(0.2, np.array([1.5, 0.0]), substeps=4)
    hits = [c for c in contacts if c.kind == "pedestrian"]
    assert hits and all(c.other_id == 42 for c in hits)
    first = hits[0]
    assert first.began and sum(c.began for c in hits) == 1
    assert first.impulse > 0
    assert first.relative_speed == pytest.approx(1.5, abs=0.3)
    np.testing.assert_allclose(first.position, [3.7, 5.0], atol=0.1)
    # The robot is stopped by the pedestrian rather than passing through.
    assert world.robot_position[0] < 4.0 - 0.6 + 0.05
    np.testing.assert_allclose(world.agent_positions(np.array([42])), [[4.0, 5.0]])


def test_other_agent_contact_kind_and_walking_pedestrian_pushes_robot():
    world = World([], (20.0, 10.0))
    world.reset_robot(np.array([5.0, 5.0]))
    world.set_agents(np.array([7, 8]), np.array([[8.0, 5.0], [5.0, 9.0]]), [[-1.0, 0.0], [0.0, 0.0]],
                     ["Biker", "Pedestrian"])  # fmt: skip
    contacts: list[Contact] = []
    for _ in range(15):
        contacts += world.step(0.2, np.zeros(2), substeps=4)
    biker = [c for c in contacts if c.other_id == 7]
    assert biker and biker[0].kind == "agent" and biker[0].began
    assert biker[0].relative_speed == pytest.approx(1.0, abs=0.2)
    assert not [c for c in contacts if c.other_id == 8]
    # The biker (r 0.6) rides on at 1 m/s and shoves the robot ahead of it.
    biker_x = world.agent_positions(np.array([7]))[0, 0]
    assert biker_x == pytest.approx(8.0 - 3.0, abs=1e-9)
    assert world.robot_position[0] == pytest.approx(biker_x - 0.9, abs=0.05)


def test_set_agents_adds_moves_and_removes_bodies():
    world = World([], (50.0, 50.0))
    world.reset_robot(np.array([1.0, 1.0]))
    base = len(world.space.bodies)
    ids = np.array([3, 1, 2], dtype=np.int64)
    pos = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0]])
    vel = np.array([[1.0, 0.5], [-0.3, 0.0], [0.0, 0.0]])
    world.set_agents(ids, pos, vel, ["Pedestrian", "Car", "Biker"])
    assert len(world.space.bodies) == base + 3
    assert sorted(world.agent_ids.tolist()) == [1, 2, 3]
    dt = 0.4
    world.step(dt, np.zeros(2), substeps=8)
    np.testing.assert_allclose(world.agent_positions(ids), pos + vel * dt, rtol=0, atol=1e-9)

    # New positions and velocities at the next policy step; agent 1 leaves and 9 arrives.
    pos2 = np.array([[12.0, 11.0], [31.0, 30.0], [40.0, 5.0]])
    vel2 = np.array([[0.0, 1.0], [2.0, 0.0], [-1.0, -1.0]])
    ids2 = np.array([3, 2, 9])
    world.set_agents(ids2, pos2, vel2, ["Pedestrian", "Biker", "Skater"])
    assert len(world.space.bodies) == base + 3
    assert sorted(world.agent_ids.tolist()) == [2, 3, 9]
    with pytest.raises(KeyError):
        world.agent_positions(np.array([1]))
    world.step(dt, np.zeros(2), substeps=3)
    np.testing.assert_allclose(world.agent_positions(ids2), pos2 + vel2 * dt, rtol=0, atol=1e-9)
    radii = sorted(s.radius for s in world.space.shapes if s.body.body_type == s.body.KINEMATIC)
    assert radii == [0.3, 0.4, 0.6]

    world.set_agents(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), [])
    assert len(world.space.bodies) == base and world.agent_ids.size == 0
    with pytest.raises(ValueError, match="unique"):
        world.set_agents(np.array([1, 1]), np.zeros((2, 2)), np.zeros((2, 2)), ["Pedestrian"] * 2)
    with pytest.raises(ValueError, match="no radius"):
        world.set_agents(np.array([1]), np.zeros((1, 2)), np.zeros((1, 2)), ["Unicorn"])


def test_removing_a_touching_agent_ends_its_contact():
    world = World([], (20.0, 10.0))
    world.reset_robot(np.array([5.0, 5.0]))
    world.set_agents(np.array([1]), np.array([[5.5, 5.0]]), np.zeros((1, 2)), ["Pedestrian"])
    assert [c.other_id for c in world.step(0.1, np.zeros(2))] == [1]
    world.set_agents(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), [])
    assert world.step(0.1, np.zeros(2)) == []
    world.set_agents(np.array([1]), np.array([[5.5, 5.0]]), np.zeros((1, 2)), ["Pedestrian"])
    again = world.step(0.1, np.zeros(2))
    assert len(again) == 1 and again[0].began


# --------------------------------------------------------------------------- determinism
def _scripted_run() -> list:
    rng = np.random.default_rng(3)
    obstacles = [np.array([[0.0, 3.0], [12.0, 3.0], [12.0, 3.5], [0.0, 3.5]]),
                 np.array([[6.0, 6.0], [8.0, 6.0], [7.0, 8.0]])]  # fmt: skip
    world = World(obstacles, (14.0, 10.0))
    world.reset_robot(np.array([2.0, 5.0]), heading=0.0)
    ids = np.arange(12)
    labels = ["Pedestrian"] * 9 + ["Biker"] * 3
    out = []
    for k in range(80):
        if k % 8 == 0:  # a new crowd converging on the robot, some agents swapped out
            keep = np.sort(rng.choice(12, size=8, replace=False))
            pos = world.robot_position + rng.uniform(-3.0, 3.0, size=(12, 2))
            vel = (world.robot_position - pos) * rng.uniform(0.2, 0.6, size=(12, 1))
        world.set_agents(ids[keep], pos[keep], vel[keep], [labels[i] for i in keep])
        command = rng.uniform(-1.5, 1.5, size=2)
        contacts = world.step(0.2, command, angular_velocity=0.4, substeps=4)
        pos = pos + vel * 0.2
        out.append(
            (
                world.robot_position.tolist(),
                world.robot_velocity.tolist(),
                world.robot_heading,
                world.robot_clearance(),
                [
                    (c.kind, c.other_id, c.impulse, c.relative_speed, c.position.tolist(), c.began)
                    for c in contacts
                ],
            )
        )
    return out


def test_identical_runs_give_identical_results():
    first = _scripted_run()
    kinds = {c[0] for step in first for c in step[4]}
    assert kinds == {"obstacle", "pedestrian", "agent"}  # the script exercises every contact kind
    assert _scripted_run() == first
