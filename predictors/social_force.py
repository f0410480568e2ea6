"""Vectorised Helbing-Molnar social-force model, in metres and seconds (all forces are per unit mass).

Each agent ``i`` relaxes toward its desired velocity and is pushed by the other agents and the
walls (Helbing & Molnár 1995, with the radius-aware exponential interaction of Helbing, Farkas &
Vicsek 2000)::

    f_i = (v0_i e_i - v_i) / tau
        + sum_j w_ij [A exp((r_ij - b_ij) / B) (m_ij + evasion s_ij t_ij) + k max(r_ij - d_ij, 0) n_ij]
        + sum_W [A_w exp((r_i - d_iW) / B_w) + k max(r_i - d_iW, 0)] n_iW
        + noise

``d_ij`` and ``n_ij`` are the distance and unit vector from ``j`` to ``i``; ``b_ij`` and ``m_ij``
the same for the pair's predicted separation at its closest approach within ``anticipation``
seconds (constant velocities; ``b = d`` and ``m = n`` when it is 0). ``r_ij`` is the sum of radii,
``w_ij = lambda + (1 - lambda)(1 + cos phi_ij) / 2`` the anisotropy (phi: angle between i's
heading and the direction to j), ``t_ij`` the perpendicular of ``n_ij`` signed ``s_ij`` toward i's
right-hand side, and ``n_iW`` the unit vector from the closest point of wall segment ``W``.
``step`` integrates with semi-implicit Euler and clamps each speed to ``max_speed_factor`` times
the desired speed.

Shapes: positions, velocities and goals are (N, 2) float arrays in the caller's world frame
(metres); obstacles are (M, 2, 2) line segments (two end points each, metres). "Right" of a
heading (ex, ey) is (-ey, ex): the walker's right in the project's y-down frame, its left in a
y-up frame; nothing else depends on the frame's handedness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class SocialForceConfig:
    """Parameters of the social-force model; accelerations in m/s², lengths in m, times in s."""

    tau: float = 0.5  # s, relaxation time toward the desired velocity
    desired_speed: float = 1.3  # m/s, preferred walking speed when none is given per agent
    max_speed_factor: float = 1.3  # speeds are clamped to this times the desired speed (Helbing-Molnar)
    radius: float = 0.3  # m, body radius when none is given per agent
    agent_strength: float = 3.0  # m/s², A: agent-agent repulsion at contact (d_ij = r_ij)
    agent_range: float = 0.4  # m, B: decay length of the agent-agent repulsion
    anisotropy: float = 0.35  # lambda in [0, 1]: weight of agents straight behind (1 = isotropic)
    anticipation: float = 1.0  # s, look-ahead for the agent-agent repulsion (0 = classic circular form)
    evasion: float = 0.1  # sidestep to the right as a fraction of the repulsion; breaks head-on deadlocks
    wall_strength: float = 10.0  # m/s², A_w: agent-wall repulsion at contact (d_iW = r_i)
    wall_range: float = 0.2  # m, B_w: decay length of the agent-wall repulsion
    contact_stiffness: float = 50.0  # 1/s², extra body push per metre of overlap (agents and walls)
    interaction_cutoff: float = 8.0  # m, agent pairs farther apart than this do not interact
    noise: float = 0.0  # m/s², std of the random fluctuation force added by ``step`` when given an rng


def _per_agent(value: float | np.ndarray | None, default: float, n: int) -> np.ndarray:
    """Broadcast a scalar or (N,) value (or the config default when None) to an (N,) float array."""
    arr = np.asarray(default if value is None else value, dtype=np.float64)
    return arr if arr.shape == (n,) else np.broadcast_to(arr, (n,))


def desired_force(
    pos: np.ndarray,
    vel: np.ndarray,
    goals: np.ndarray,
    desired_speed: float | np.ndarray | None,
    cfg: SocialForceConfig,
) -> np.ndarray:
    """(N, 2) m/s² relaxation toward ``desired_speed`` (m/s, scalar or (N,)) along pos -> goal, over tau."""
    pos = np.asarray(pos, dtype=np.float64)
    to_goal = np.asarray(goals, dtype=np.float64) - pos
    dist = np.sqrt(to_goal[:, 0] ** 2 + to_goal[:, 1] ** 2)
    speed = _per_agent(desired_speed, cfg.desired_speed, pos.shape[0])
    # An agent standing on its goal wants to stand still, not to move in an undefined direction.
    scale = np.where(dist > _EPS, speed / np.maximum(dist, _EPS), 0.0)
    return (to_goal * scale[:, None] - vel) / cfg.tau


def agent_repulsion(
    pos: np.ndarray,
    vel: np.ndarray,
    radii: float | np.ndarray | None,
    cfg: SocialForceConfig,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 2) m/s² summed agent-agent repulsion on each agent.

    ``radii`` are metres (scalar, (N,), or None for ``cfg.radius``). ``mask`` is either (N,) bool
    (inactive agents neither push nor are pushed) or (N, N) bool with ``mask[i, j]`` true when
    ``j`` acts on ``i``. An agent's heading (for the anisotropy and the sidestep) is its velocity.
    """
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    n = pos.shape[0]
    if n < 2:
        return np.zeros((n, 2))
    r = _per_agent(radii, cfg.radius, n)
    # Pairwise (N, N) arrays, one per component: row i is the agent acted on, column j the source.
    dx = pos[:, 0, None] - pos[None, :, 0]
    dy = pos[:, 1, None] - pos[None, :, 1]
    dist = np.sqrt(dx * dx + dy * dy)
    inv = 1.0 / np.maximum(dist, _EPS)
    nx, ny = dx * inv, dy * inv  # unit vector from j to i
    radius_sum = r[:, None] + r[None, :]
    active = dist < cfg.interaction_cutoff
    np.fill_diagonal(active, False)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        active &= (mask[:, None] & mask[None, :]) if mask.ndim == 1 else mask

    # Anticipation: the exponential term sees the pair at its closest approach within the horizon
    # and pushes along that predicted separation, so pedestrians swerve before they are close.
    rvx = vel[:, 0, None] - vel[None, :, 0]  # d(dx)/dt
    rvy = vel[:, 1, None] - vel[None, :, 1]
    t_close = np.minimum(
        np.maximum(-(dx * rvx + dy * rvy) / np.maximum(rvx * rvx + rvy * rvy, _EPS), 0.0), cfg.anticipation
    )
    px, py = dx + rvx * t_close, dy + rvy * t_close
    pred_dist = np.sqrt(px * px + py * py)
    # A predicted head-on hit has no defined direction; the current separation stands in for it.
    apart = pred_dist > 1e-3
    pinv = 1.0 / np.maximum(pred_dist, _EPS)
    pnx, pny = np.where(apart, px * pinv, nx), np.where(apart, py * pinv, ny)
    exp_term = cfg.agent_strength * np.exp((radius_sum - pred_dist) / cfg.agent_range)
    contact = cfg.contact_stiffness * np.maximum(radius_sum - dist, 0.0)

    speed = np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2)
    moving = speed > _EPS
    sinv = np.where(moving, 1.0 / np.maximum(speed, _EPS), 0.0)
    ex, ey = vel[:, 0] * sinv, vel[:, 1] * sinv  # heading, zero for agents at rest
    # n_ij . e_i = -cos(phi), phi being the angle between i's heading and the direction to j.
    n_dot_e = nx * ex[:, None] + ny * ey[:, None]
    weight = np.where(moving[:, None], cfg.anisotropy + (1.0 - cfg.anisotropy) * 0.5 * (1.0 - n_dot_e), 1.0)
    weight = np.where(active, weight, 0.0)
    # Sidestep: t = (-n_y, n_x) signed to i's right-hand side, since sign(t . right(e_i)) = sign(n . e_i).
    side = np.sign(n_dot_e) * cfg.evasion
    fx = exp_term * (pnx - side * ny) + contact * nx
    fy = exp_term * (pny + side * nx) + contact * ny
    return np.stack([(weight * fx).sum(axis=1), (weight * fy).sum(axis=1)], axis=1)


def closest_points_on_segments(pos: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(N, M, 2) closest point of each of M segments (M, 2, 2) to each of N points (N, 2), metres."""
    cx, cy = _closest_components(np.asarray(pos, dtype=np.float64), np.asarray(segments, dtype=np.float64))
    return np.stack([cx, cy], axis=-1)


def _closest_components(pos: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ax, ay = seg[:, 0, 0], seg[:, 0, 1]
    abx, aby = seg[:, 1, 0] - ax, seg[:, 1, 1] - ay
    inv_len2 = 1.0 / np.maximum(abx * abx + aby * aby, _EPS)
    t = ((pos[:, 0, None] - ax) * abx + (pos[:, 1, None] - ay) * aby) * inv_len2
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    return ax + t * abx, ay + t * aby


def obstacle_repulsion(
    pos: np.ndarray,
    segments: np.ndarray,
    cfg: SocialForceConfig,
    radii: float | np.ndarray | None = None,
) -> np.ndarray:
    """(N, 2) m/s² repulsion of wall segments (M, 2, 2) in metres, from each segment's closest point.

    Every segment pushes independently (Helbing-Molnar sum over walls), so a polygon's corner pushes
    from both of its edges. ``radii`` are metres (scalar, (N,), or None for ``cfg.radius``).
    """
    pos = np.asarray(pos, dtype=np.float64)
    n = pos.shape[0]
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if n == 0 or seg.shape[0] == 0:
        return np.zeros((n, 2))
    r = _per_agent(radii, cfg.radius, n)
    cx, cy = _closest_components(pos, seg)
    dx, dy = pos[:, 0, None] - cx, pos[:, 1, None] - cy
    dist = np.sqrt(dx * dx + dy * dy)
    overlap = r[:, None] - dist
    magnitude = cfg.wall_strength * np.exp(overlap / cfg.wall_range) + cfg.contact_stiffness * np.maximum(
        overlap, 0.0
    )
    # A point exactly on a segment has no defined normal; it gets no push from that segment.
    coeff = np.where(dist > _EPS, magnitude / np.maximum(dist, _EPS), 0.0)
    return np.stack([(coeff * dx).sum(axis=1), (coeff * dy).sum(axis=1)], axis=1)


def clamp_speed(vel: np.ndarray, max_speed: float | np.ndarray) -> np.ndarray:
    """Scale each (N, 2) velocity (m/s) down to at most ``max_speed`` (m/s, scalar or (N,))."""
    speed = np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2)
    scale = np.minimum(1.0, np.asarray(max_speed, dtype=np.float64) / np.maximum(speed, _EPS))
    return vel * scale[:, None]


def total_force(
    pos: np.ndarray,
    vel: np.ndarray,
    goals: np.ndarray,
    cfg: SocialForceConfig,
    *,
    desired_speed: float | np.ndarray | None = None,
    radii: float | np.ndarray | None = None,
    segments: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 2) m/s² deterministic social force: desired + agent repulsion + obstacle repulsion."""
    force = desired_force(pos, vel, goals, desired_speed, cfg) + agent_repulsion(pos, vel, radii, cfg, mask)
    if segments is not None:
        force += obstacle_repulsion(pos, segments, cfg, radii)
    return force


def step(
    pos: np.ndarray,
    vel: np.ndarray,
    goals: np.ndarray,
    dt: float,
    cfg: SocialForceConfig,
    *,
    desired_speed: float | np.ndarray | None = None,
    radii: float | np.ndarray | None = None,
    segments: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    max_speed: float | np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance positions (m) and velocities (m/s) by ``dt`` seconds; returns new (pos, vel).

    Semi-implicit Euler: v' = clamp(v + dt f(x, v)), x' = x + dt v'. ``max_speed`` (m/s) defaults
    to ``cfg.max_speed_factor`` times the larger of the agent's and the config's desired speed, so
    an agent that wants to stand still can still be pushed. With ``rng`` a Gaussian fluctuation of
    std ``cfg.noise`` (m/s²) is added to the force.
    """
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    force = total_force(
        pos, vel, goals, cfg, desired_speed=desired_speed, radii=radii, segments=segments, mask=mask
    )
    if rng is not None and cfg.noise > 0:
        force = force + rng.normal(0.0, cfg.noise, size=force.shape)
    if max_speed is None:
        wanted = _per_agent(desired_speed, cfg.desired_speed, pos.shape[0])
        max_speed = cfg.max_speed_factor * np.maximum(wanted, cfg.desired_speed)
    new_vel = clamp_speed(vel + dt * force, max_speed)
    return pos + dt * new_vel, new_vel
