"""The social-force model: head-on avoidance, wall push, and vectorised forces against per-pair loops."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from predictors.social_force import (
    SocialForceConfig,
    agent_repulsion,
    closest_points_on_segments,
    desired_force,
    obstacle_repulsion,
    step,
)


def _pair_force(i: int, j: int, pos: np.ndarray, vel: np.ndarray, r: np.ndarray, cfg: SocialForceConfig):
    """The documented agent-agent force of j on i, written out for one pair."""
    d = pos[i] - pos[j]
    dist = math.hypot(*d)
    if dist >= cfg.interaction_cutoff:
        return np.zeros(2)
    n = d / dist
    rel = vel[i] - vel[j]
    rel2 = rel @ rel
    t = 0.0 if rel2 < 1e-12 else min(max(-(d @ rel) / rel2, 0.0), cfg.anticipation)
    pred = d + rel * t
    pd = math.hypot(*pred)
    m = pred / pd if pd > 1e-3 else n
    rsum = r[i] + r[j]
    speed = math.hypot(*vel[i])
    if speed > 1e-9:
        e = vel[i] / speed
        cos_phi = -(n @ e)
        w = cfg.anisotropy + (1 - cfg.anisotropy) * (1 + cos_phi) / 2
        right = np.array([-e[1], e[0]])
        perp = np.array([-n[1], n[0]])
        tangent = perp * np.sign(perp @ right)
    else:
        w, tangent = 1.0, np.zeros(2)
    exp_term = cfg.agent_strength * math.exp((rsum - pd) / cfg.agent_range)
    contact = cfg.contact_stiffness * max(rsum - dist, 0.0)
    return w * (exp_term * (m + cfg.evasion * tangent) + contact * n)


def _walk(pos, goals, cfg, seconds, dt=0.05, segments=None, speed=1.3):
    pos = np.array(pos, dtype=float)
    goals = np.array(goals, dtype=float)
    to_goal = goals - pos
    vel = speed * to_goal / np.linalg.norm(to_goal, axis=1, keepdims=True)
    history = [pos]
    for _ in range(round(seconds / dt)):
        pos, vel = step(pos, vel, goals, dt, cfg, desired_speed=speed, segments=segments)
        history.append(pos)
    return np.stack(history)


def test_head_on_agents_avoid_each_other_and_reach_their_goals() -> None:
    cfg = SocialForceConfig()
    start = [[0.0, 0.0], [12.0, 0.0]]  # exactly head-on: only the sidestep breaks the symmetry
    goals = [[12.0, 0.0], [0.0, 0.0]]
    path = _walk(start, goals, cfg, seconds=25.0)
    gap = np.linalg.norm(path[:, 0] - path[:, 1], axis=1)
    assert gap.min() > 0.8 * 2 * cfg.radius
    assert np.all(np.linalg.norm(path[-1] - np.array(goals), axis=1) < 0.3)
    assert np.abs(path[:, :, 1]).max() > 0.2  # they passed by swerving, not through each other


@pytest.mark.parametrize("offset", [0.15, -0.4])
def test_offset_encounters_also_pass_without_overlap(offset: float) -> None:
    cfg = SocialForceConfig()
    path = _walk([[0.0, 0.0], [12.0, offset]], [[12.0, 0.0], [0.0, offset]], cfg, seconds=25.0)
    gap = np.linalg.norm(path[:, 0] - path[:, 1], axis=1)
    assert gap.min() > 0.8 * 2 * cfg.radius
    assert np.all(np.linalg.norm(path[-1] - np.array([[12.0, 0.0], [0.0, offset]]), axis=1) < 0.3)


def test_wall_pushes_agent_away_along_its_normal() -> None:
    cfg = SocialForceConfig()
    wall = np.array([[[-5.0, 0.0], [5.0, 0.0]]])
    pos = np.array([[0.5, 0.4], [1.0, -0.6]])
    force = obstacle_repulsion(pos, wall, cfg)
    assert force[0, 1] > 0 and force[1, 1] < 0  # away from the wall, on either side
    np.testing.assert_allclose(force[:, 0], 0.0, atol=1e-12)
    assert abs(force[0, 1]) > abs(force[1, 1])  # nearer is stronger

    # An agent standing still next to the wall drifts away from it.
    p, v = np.array([[0.0, 0.35]]), np.zeros((1, 2))
    for _ in range(40):
        p, v = step(p, v, p, 0.05, cfg, desired_speed=0.0, segments=wall)
    assert p[0, 1] > 0.45


def test_agent_walking_into_a_wall_stops_on_its_side() -> None:
    cfg = SocialForceConfig()
    wall = np.array([[[-5.0, 0.0], [5.0, 0.0]]])
    path = _walk([[0.0, 3.0]], [[0.0, -3.0]], cfg, seconds=10.0, segments=wall)
    assert path[:, 0, 1].min() > 0.5 * cfg.radius


def test_vectorised_agent_repulsion_matches_per_pair_loop() -> None:
    rng = np.random.default_rng(7)
    n = 9
    pos = rng.uniform(0.0, 4.0, size=(n, 2))
    vel = rng.normal(0.0, 1.0, size=(n, 2))
    vel[3] = 0.0  # an agent at rest is isotropic
    radii = rng.uniform(0.2, 0.5, size=n)
    cfg = SocialForceConfig(anisotropy=0.3, evasion=0.25, anticipation=0.8, interaction_cutoff=3.0)
    expected = np.array(
        [sum(_pair_force(i, j, pos, vel, radii, cfg) for j in range(n) if j != i) for i in range(n)]
    )
    np.testing.assert_allclose(agent_repulsion(pos, vel, radii, cfg), expected, rtol=1e-10, atol=1e-12)

    # (N,) mask: masked-out agents neither push nor are pushed.
    mask = np.ones(n, bool)
    mask[[1, 5]] = False
    keep = np.flatnonzero(mask)
    got = agent_repulsion(pos, vel, radii, cfg, mask=mask)
    np.testing.assert_allclose(got[~mask], 0.0)
    np.testing.assert_allclose(got[keep], agent_repulsion(pos[keep], vel[keep], radii[keep], cfg), rtol=1e-12)

    # (N, N) mask: mask[i, j] selects who acts on whom.
    pair = rng.random((n, n)) < 0.6
    expected = np.array(
        [
            sum(
                (_pair_force(i, j, pos, vel, radii, cfg) for j in range(n) if j != i and pair[i, j]),
                np.zeros(2),
            )
            for i in range(n)
        ]
    )
    np.testing.assert_allclose(
        agent_repulsion(pos, vel, radii, cfg, mask=pair), expected, rtol=1e-10, atol=1e-12
    )


def test_vectorised_obstacle_repulsion_matches_per_segment_loop() -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(-2.0, 2.0, size=(6, 2))
    segments = rng.uniform(-2.0, 2.0, size=(5, 2, 2))
    radii = rng.uniform(0.2, 0.4, size=6)
    cfg = SocialForceConfig()
    expected = np.zeros((6, 2))
    closest = closest_points_on_segments(pos, segments)
    for i in range(6):
        for m in range(5):
            a, b = segments[m]
            t = np.clip((pos[i] - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            c = a + t * (b - a)
            np.testing.assert_allclose(closest[i, m], c, atol=1e-12)
            d = np.linalg.norm(pos[i] - c)
            overlap = radii[i] - d
            mag = cfg.wall_strength * math.exp(overlap / cfg.wall_range) + cfg.contact_stiffness * max(
                overlap, 0
            )
            expected[i] += mag * (pos[i] - c) / d
    np.testing.assert_allclose(obstacle_repulsion(pos, segments, cfg, radii), expected, rtol=1e-10)


def test_desired_force_and_speed_clamp() -> None:
    cfg = SocialForceConfig()
    pos = np.array([[0.0, 0.0], [1.0, 1.0]])
    vel = np.zeros((2, 2))
    goals = np.array([[3.0, 4.0], [1.0, 1.0]])  # the second agent stands on its goal
    force = desired_force(pos, vel, goals, np.array([1.0, 1.5]), cfg)
    np.testing.assert_allclose(force, [[0.6 / cfg.tau, 0.8 / cfg.tau], [0.0, 0.0]])

    far = np.array([[0.0, 0.0], [50.0, 50.0]])
    fast = np.array([[10.0, 0.0], [0.0, -10.0]])
    _, new_vel = step(far, fast, far + 100.0, 0.1, cfg, desired_speed=np.array([1.0, 2.0]))
    limit = cfg.max_speed_factor * np.array([cfg.desired_speed, 2.0])  # never below the config's speed
    np.testing.assert_allclose(np.linalg.norm(new_vel, axis=1), limit)
    _, new_vel = step(far, fast, far + 100.0, 0.1, cfg, max_speed=np.array([0.5, 3.0]))
    np.testing.assert_allclose(np.linalg.norm(new_vel, axis=1), [0.5, 3.0])


def test_step_is_deterministic_with_a_seeded_rng() -> None:
    cfg = dataclasses.replace(SocialForceConfig(), noise=0.5)
    pos = np.array([[0.0, 0.0], [2.0, 0.5]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]])
    goals = np.array([[5.0, 0.0], [-5.0, 0.0]])
    a = step(pos, vel, goals, 0.1, cfg, rng=np.random.default_rng(1))
    b = step(pos, vel, goals, 0.1, cfg, rng=np.random.default_rng(1))
    c = step(pos, vel, goals, 0.1, cfg, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
