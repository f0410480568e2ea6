"""The embedded default scene: a walled plaza with pedestrians simulated by the social-force model.

Users without a dataset get a `Scene` of the same structure as the real readers produce: tracks in
metres at a native frame rate, a 6-class semantic map and a top-down reference image (rendered
from the map). Pedestrians arrive at the entrances as a Poisson process, visit 1-3 points of
interest, sometimes pause there, and leave by another entrance; a few bikers ride along the road.

Layout (world frame of `predictors.data.scene`: metres, origin top-left, x right, y down): an
unlabeled margin, an outer wall with four entrances (north, south, and west/east where the road
crosses), a pavement floor with lawns (terrain), a fountain and pillars (structure) and planters
(tree). Structure and tree block; pavement, road and terrain are walkable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from predictors.data.scene import (
    BLOCKING_CLASSES,
    PEDESTRIAN,
    SEMANTIC_CLASSES,
    WALKABLE_CLASSES,
    Scene,
    Track,
)
from predictors.social_force import SocialForceConfig, step

UNLABELED, PAVEMENT, ROAD, STRUCTURE, TERRAIN, TREE = range(len(SEMANTIC_CLASSES))
BIKER = "Biker"

#: BGR colour of each semantic class in the rendered reference image.
CLASS_COLOURS_BGR: tuple[tuple[int, int, int], ...] = (
    (78, 92, 104),  # unlabeled: bare ground outside the walls
    (176, 186, 192),  # pavement: light stone
    (74, 74, 78),  # road: asphalt
    (112, 122, 140),  # structure: walls, pillars, fountain rim
    (70, 150, 86),  # terrain: lawn
    (44, 98, 46),  # tree: planter canopies
)

_SIDES = ("north", "south", "west", "east")


@dataclass(frozen=True)
class PlazaConfig:
    """Layout, population and simulation settings of the synthetic plaza (metres, seconds)."""

    width_m: float = 48.0  # image width; the walls sit ``margin_m`` inside it
    height_m: float = 36.0  # image height
    meters_per_pixel: float = 0.05
    fps: float = 10.0  # native frame rate of the recorded tracks
    duration_s: float = 300.0  # recorded time; frames 0 .. duration_s * fps - 1
    warmup_s: float = 45.0  # simulated before frame 0 so the plaza is already populated
    substeps: int = 1  # social-force steps per native frame
    margin_m: float = 1.5  # unlabeled ground between the image border and the outer wall
    wall_thickness_m: float = 0.8
    # Entrances: (name, side, centre along the wall in m, width in m). West/east are the road's ends.
    entrances: tuple[tuple[str, str, float, float], ...] = (
        ("north", "north", 14.0, 4.0),
        ("south", "south", 33.0, 4.0),
        ("west", "west", 22.0, 4.0),
        ("east", "east", 22.0, 4.0),
    )
    entrance_weights: tuple[float, ...] = (0.35, 0.35, 0.15, 0.15)  # share of pedestrians per entrance
    road_y_m: tuple[float, float] = (20.0, 24.0)  # the road strip spans the full width between these y
    lawns: tuple[tuple[float, float, float, float], ...] = (  # (x0, y0, x1, y1) rectangles of terrain
        (4.5, 12.0, 12.5, 17.5),
        (32.0, 3.5, 43.5, 7.0),
        (26.0, 26.5, 36.0, 31.5),
    )
    fountain: tuple[float, float, float] = (24.0, 10.5, 2.0)  # (x, y, radius), structure
    pillars: tuple[tuple[float, float], ...] = (  # centres of square pillars, structure
        (17.0, 6.0),
        (31.0, 6.0),
        (17.0, 15.0),
        (31.0, 15.0),
        (10.0, 29.5),
        (41.0, 27.0),
    )
    pillar_size_m: float = 0.8
    planters: tuple[tuple[float, float, float], ...] = (  # (x, y, radius) round planters, tree
        (8.0, 7.0, 1.4),
        (40.0, 13.5, 1.4),
        (19.0, 29.5, 1.2),
        (42.5, 31.0, 1.0),
    )
    polygon_sides: int = 12  # round obstacles are regular polygons, the same for the map and the physics
    arrival_rate: float = 0.35  # pedestrians per second over all entrances (Poisson)
    biker_rate: float = 1.0 / 45.0  # bikers per second riding the road west <-> east (needs both gates)
    waypoints: tuple[int, int] = (1, 3)  # points of interest per pedestrian, inclusive range
    min_path_m: float = 60.0  # waypoints are redrawn (a few tries) until the walk is at least this long
    poi_clearance_m: float = 1.0  # points of interest keep this distance from blocking cells
    leg_clearance_m: float = 0.6  # straight legs between waypoints keep this distance from blocking cells
    waypoint_radius_m: float = 1.0  # a waypoint counts as reached within this distance
    dwell_probability: float = 0.25  # chance to pause at each point of interest
    dwell_s: tuple[float, float] = (2.0, 8.0)  # uniform range of a pause
    pedestrian_speed: tuple[float, float] = (1.3, 0.15)  # m/s, mean and std of desired speeds
    pedestrian_speed_range: tuple[float, float] = (0.9, 1.75)  # m/s, desired speeds are clipped here
    pedestrian_radius_m: float = 0.3
    biker_speed: tuple[float, float] = (4.0, 0.4)  # m/s, mean and std
    biker_radius_m: float = 0.6
    stuck_s: float = 20.0  # an agent that gets no closer to its waypoint for this long skips it
    min_clearance_m: float = 0.1  # agent centres are pushed out to at least this far from blocking cells
    social_force: SocialForceConfig = field(default_factory=lambda: SocialForceConfig(noise=0.2))

    def __post_init__(self) -> None:
        if len(self.entrances) < 2:
            raise ValueError(
                f"the plaza needs at least 2 entrances to walk between, got {len(self.entrances)}"
            )
        if len(self.entrance_weights) != len(self.entrances) or min(self.entrance_weights) < 0:
            raise ValueError("entrance_weights must give one non-negative weight per entrance")
        if not 1 <= self.waypoints[0] <= self.waypoints[1]:
            raise ValueError(f"waypoints must be a range (lo, hi) with 1 <= lo <= hi, got {self.waypoints}")
        if self.substeps < 1 or not (self.fps > 0 and self.duration_s > 0 and self.warmup_s >= 0):
            raise ValueError("fps and duration_s must be positive, warmup_s non-negative, substeps >= 1")


@dataclass(frozen=True)
class _Layout:
    """Rasterised plaza: labels, signed distance to blocking cells, obstacles and entrances."""

    labels: np.ndarray  # (H, W) uint8
    clearance: np.ndarray  # (H, W) float32, m: + in free space, - inside blocking cells
    grad: np.ndarray  # (2, H, W) float32: unit gradient (x, y) of ``clearance``
    segments: np.ndarray  # (M, 2, 2) obstacle edges, m
    obstacles: list[dict]
    entrances: list[dict]
    outer: tuple[float, float, float, float]  # (x0, y0, x1, y1) outer face of the wall
    inner: tuple[float, float, float, float]  # inner face of the wall


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _ngon(x: float, y: float, radius: float, sides: int) -> np.ndarray:
    angles = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides
    return np.stack([x + radius * np.cos(angles), y + radius * np.sin(angles)], axis=1)


def _fill(labels: np.ndarray, polygon_m: np.ndarray, value: int, mpp: float) -> None:
    """Paint a polygon given in metres; pixel (i, j) covers [j, j+1) x [i, i+1) * mpp."""
    shift = 4
    pts = np.round((polygon_m / mpp - 0.5) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(labels, [pts], int(value), lineType=cv2.LINE_8, shift=shift)


def _build_layout(cfg: PlazaConfig) -> _Layout:
    mpp = cfg.meters_per_pixel
    h, w = round(cfg.height_m / mpp), round(cfg.width_m / mpp)
    m, t = cfg.margin_m, cfg.wall_thickness_m
    outer = (m, m, cfg.width_m - m, cfg.height_m - m)
    inner = (m + t, m + t, cfg.width_m - m - t, cfg.height_m - m - t)
    labels = np.zeros((h, w), np.uint8)
    _fill(labels, _rect(*outer), PAVEMENT, mpp)

    entrances: list[dict] = []
    gaps: dict[str, list[tuple[float, float]]] = {s: [] for s in _SIDES}
    for name, side, centre, width in cfg.entrances:
        if side not in _SIDES:
            raise ValueError(f"entrance {name!r}: side must be one of {_SIDES}, got {side!r}")
        lo, hi = centre - width / 2, centre + width / 2
        gaps[side].append((lo, hi))
        # Walkway through the gap out to the image border, so the entrance reads as a way out.
        if side == "north":
            walkway, inward = _rect(lo, 0.0, hi, inner[1]), (0.0, 1.0)
            mouth = ((lo, outer[1]), (hi, outer[1]))
        elif side == "south":
            walkway, inward = _rect(lo, inner[3], hi, cfg.height_m), (0.0, -1.0)
            mouth = ((lo, outer[3]), (hi, outer[3]))
        elif side == "west":
            walkway, inward = _rect(0.0, lo, inner[0], hi), (1.0, 0.0)
            mouth = ((outer[0], lo), (outer[0], hi))
        else:
            walkway, inward = _rect(inner[2], lo, cfg.width_m, hi), (-1.0, 0.0)
            mouth = ((outer[2], lo), (outer[2], hi))
        _fill(labels, walkway, PAVEMENT, mpp)
        entrances.append(
            {
                "name": name,
                "side": side,
                "width_m": float(width),
                "mouth_m": np.array(mouth, dtype=np.float64),  # the gap on the wall's outer face
                "inward": np.array(inward, dtype=np.float64),  # unit normal pointing into the plaza
            }
        )

    y0, y1 = cfg.road_y_m
    _fill(labels, _rect(0.0, y0, cfg.width_m, y1), ROAD, mpp)
    for lawn in cfg.lawns:
        _fill(labels, _rect(*lawn), TERRAIN, mpp)

    obstacles: list[dict] = []

    def wall_pieces(side: str, start: float, end: float) -> None:
        cuts = sorted(gaps[side])
        edges = [start] + [v for gap in cuts for v in gap] + [end]
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a <= 1e-9:
                continue
            if side == "north":
                poly = _rect(a, outer[1], b, inner[1])
            elif side == "south":
                poly = _rect(a, inner[3], b, outer[3])
            elif side == "west":
                poly = _rect(outer[0], a, inner[0], b)
            else:
                poly = _rect(inner[2], a, outer[2], b)
            obstacles.append({"kind": "wall", "label": "structure", "polygon_m": poly})

    wall_pieces("north", outer[0], outer[2])
    wall_pieces("south", outer[0], outer[2])
    wall_pieces("west", inner[1], inner[3])
    wall_pieces("east", inner[1], inner[3])
    fx, fy, fr = cfg.fountain
    obstacles.append(
        {"kind": "fountain", "label": "structure", "polygon_m": _ngon(fx, fy, fr, cfg.polygon_sides)}
    )
    half = cfg.pillar_size_m / 2
    for px, py in cfg.pillars:
        obstacles.append(
            {
                "kind": "pillar",
                "label": "structure",
                "polygon_m": _rect(px - half, py - half, px + half, py + half),
            }
        )
    for px, py, pr in cfg.planters:
        obstacles.append(
            {"kind": "planter", "label": "tree", "polygon_m": _ngon(px, py, pr, cfg.polygon_sides)}
        )
    for ob in obstacles:
        _fill(labels, ob["polygon_m"], STRUCTURE if ob["label"] == "structure" else TREE, mpp)

    segments = np.concatenate(
        [np.stack([p, np.roll(p, -1, axis=0)], axis=1) for p in (ob["polygon_m"] for ob in obstacles)]
    )

    blocked = np.isin(labels, BLOCKING_CLASSES)
    dist_free = cv2.distanceTransform((~blocked).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    dist_blocked = cv2.distanceTransform(blocked.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    clearance = ((dist_free - dist_blocked) * mpp).astype(np.float32)
    gy, gx = np.gradient(clearance)
    norm = np.maximum(np.hypot(gx, gy), 1e-12)
    grad = np.stack([gx / norm, gy / norm]).astype(np.float32)
    return _Layout(labels, clearance, grad, segments, obstacles, entrances, outer, inner)


def _lookup(layout: _Layout, xy_px: np.ndarray, field_: np.ndarray) -> np.ndarray:
    """Per-pixel field (..., H, W) at (..., 2) points in pixels (the pixel containing each, clipped)."""
    h, w = layout.labels.shape
    rows = np.minimum(np.maximum(xy_px[..., 1].astype(np.int64), 0), h - 1)
    cols = np.minimum(np.maximum(xy_px[..., 0].astype(np.int64), 0), w - 1)
    return field_[..., rows, cols]


class _Sampler:
    """Draws pedestrian and biker itineraries: entrance, points of interest, exit."""

    def __init__(self, cfg: PlazaConfig, layout: _Layout, rng: np.random.Generator):
        self.cfg, self.layout, self.rng = cfg, layout, rng
        self.mpp = cfg.meters_per_pixel
        # Candidate points of interest: pavement or lawn (nobody lingers on the road), clear of obstacles.
        x0, y0, x1, y1 = layout.inner
        ok = layout.clearance >= cfg.poi_clearance_m
        ok &= np.isin(layout.labels, (PAVEMENT, TERRAIN))
        rows, cols = np.nonzero(ok)
        xy = (np.stack([cols, rows], axis=1) + 0.5) * self.mpp
        inside = (xy[:, 0] > x0 + 1) & (xy[:, 0] < x1 - 1) & (xy[:, 1] > y0 + 1) & (xy[:, 1] < y1 - 1)
        self.candidates = xy[inside]

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        return _lookup(self.layout, np.asarray(xy) / self.mpp, self.layout.clearance)

    def clear_paths(self, paths: np.ndarray) -> np.ndarray:
        """(B,) whether every leg of each polyline (B, K, 2) keeps ``leg_clearance_m`` from obstacles."""
        a, b = paths[:, :-1], paths[:, 1:]
        spacing = 0.25  # m; well under the clearance, so no obstacle corner slips between samples
        n = max(2, int(np.ceil(np.max(np.linalg.norm(b - a, axis=-1)) / spacing)) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        samples = a[:, :, None, :] + s * (b - a)[:, :, None, :]
        return np.all(self.clearance_at(samples) >= self.cfg.leg_clearance_m, axis=(1, 2))

    def gate(self, entrance: dict, lateral_margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point on the mouth, point 1 m inside the wall, point 1 m outside) at a random lateral offset."""
        mouth = entrance["mouth_m"]
        half = entrance["width_m"] / 2 - lateral_margin
        u = 0.5 + self.rng.uniform(-half, half) / entrance["width_m"]
        on_mouth = mouth[0] + u * (mouth[1] - mouth[0])
        inward = entrance["inward"]
        inner = on_mouth + inward * (self.cfg.wall_thickness_m + 1.0)
        return on_mouth, inner, on_mouth - inward * 1.0

    def pedestrian(self) -> dict:
        cfg, rng = self.cfg, self.rng
        weights = np.asarray(cfg.entrance_weights, dtype=np.float64)
        weights = weights / weights.sum()
        n_gates = len(self.layout.entrances)
        start = int(rng.choice(n_gates, p=weights))
        exit_weights = weights.copy()
        exit_weights[start] = 0.0
        end = int(rng.choice(n_gates, p=exit_weights / exit_weights.sum()))
        margin = cfg.pedestrian_radius_m + 0.3
        spawn, enter, _ = self.gate(self.layout.entrances[start], margin)
        _, leave, outside = self.gate(self.layout.entrances[end], margin)
        k = int(rng.integers(cfg.waypoints[0], cfg.waypoints[1] + 1))
        tries = 32
        pois = self.candidates[rng.integers(0, len(self.candidates), size=(tries, k))]
        paths = np.concatenate(
            [np.broadcast_to(enter, (tries, 1, 2)), pois, np.broadcast_to(leave, (tries, 1, 2))], 1
        )
        ok = self.clear_paths(paths)
        length = np.where(ok, np.linalg.norm(np.diff(paths, axis=1), axis=-1).sum(axis=1), -1.0)
        long_enough = np.flatnonzero(length >= cfg.min_path_m)
        pick = int(long_enough[0]) if long_enough.size else int(np.argmax(length))
        # With no clear itinerary at all, cross straight through (every gate faces open floor).
        best = paths[pick] if ok[pick] else np.stack([enter, leave])
        waypoints = np.concatenate([best, outside[None]])
        dwell = np.zeros(len(waypoints))
        pause = rng.random(len(waypoints)) < cfg.dwell_probability
        pause[[0, -2, -1]] = False  # only points of interest, never the gates
        dwell[pause] = rng.uniform(*cfg.dwell_s, size=int(pause.sum()))
        mean, std = cfg.pedestrian_speed
        speed = float(np.clip(rng.normal(mean, std), *cfg.pedestrian_speed_range))
        return {
            "label": PEDESTRIAN,
            "spawn": spawn + self.layout.entrances[start]["inward"] * 0.3,
            "waypoints": waypoints,
            "dwell": dwell,
            "speed": speed,
            "radius": cfg.pedestrian_radius_m,
        }

    def biker(self) -> dict | None:
        cfg, rng = self.cfg, self.rng
        names = [e["side"] for e in self.layout.entrances]
        if "west" not in names or "east" not in names:
            return None
        eastbound = bool(rng.random() < 0.5)
        west, east = (self.layout.entrances[names.index(s)] for s in ("west", "east"))
        start, end = (west, east) if eastbound else (east, west)
        # Ride in the right-hand lane (y grows downward, so eastbound riders keep to larger y).
        y0, y1 = cfg.road_y_m
        lane = y0 + (0.72 if eastbound else 0.28) * (y1 - y0) + rng.normal(0.0, 0.15)
        spawn = np.array([start["mouth_m"][0, 0], lane]) + start["inward"] * 0.3
        outside = np.array([end["mouth_m"][0, 0], lane]) - end["inward"] * 1.0
        mean, std = cfg.biker_speed
        return {
            "label": BIKER,
            "spawn": spawn,
            "waypoints": outside[None],
            "dwell": np.zeros(1),
            "speed": float(max(2.5, rng.normal(mean, std))),
            "radius": cfg.biker_radius_m,
        }


def _poisson_times(rng: np.random.Generator, rate: float, t0: float, t1: float) -> np.ndarray:
    if rate <= 0:
        return np.zeros(0)
    n = int(rng.poisson(rate * (t1 - t0)))
    return np.sort(rng.uniform(t0, t1, size=n))


def _simulate(cfg: PlazaConfig, layout: _Layout, rng: np.random.Generator) -> list[Track]:
    sampler = _Sampler(cfg, layout, rng)
    t_start = -cfg.warmup_s
    ped_times = _poisson_times(rng, cfg.arrival_rate, t_start, cfg.duration_s)
    bike_times = _poisson_times(rng, cfg.biker_rate, t_start, cfg.duration_s)
    plans = [(t, sampler.pedestrian()) for t in ped_times]
    plans += [(t, p) for t in bike_times if (p := sampler.biker()) is not None]
    plans.sort(key=lambda tp: tp[0])
    n = len(plans)
    if n == 0:
        return []

    arrival = np.array([t for t, _ in plans])
    labels = [p["label"] for _, p in plans]
    speed = np.array([p["speed"] for _, p in plans])
    radius = np.array([p["radius"] for _, p in plans])
    n_wp = np.array([len(p["waypoints"]) for _, p in plans])
    k_max = int(n_wp.max())
    waypoints = np.zeros((n, k_max, 2))
    dwell = np.zeros((n, k_max))
    for i, (_, p) in enumerate(plans):
        waypoints[i, : n_wp[i]] = p["waypoints"]
        dwell[i, : n_wp[i]] = p["dwell"]
    pos = np.array([p["spawn"] for _, p in plans])
    first_dir = waypoints[:, 0] - pos
    vel = first_dir / np.linalg.norm(first_dir, axis=1, keepdims=True) * speed[:, None]

    state = np.zeros(n, np.int8)  # 0 waiting to enter, 1 walking, 2 gone
    wp = np.zeros(n, np.int64)
    dwell_until = np.full(n, -np.inf)
    best_dist = np.full(n, np.inf)
    best_time = np.zeros(n)
    ox0, oy0, ox1, oy1 = layout.outer
    sf = cfg.social_force
    dt = 1.0 / (cfg.fps * cfg.substeps)
    first_frame = -round(cfg.warmup_s * cfg.fps)
    n_frames = round(cfg.duration_s * cfg.fps)
    rec_agent: list[np.ndarray] = []
    rec_frame: list[np.ndarray] = []
    rec_pos: list[np.ndarray] = []
    next_plan = 0
    mpp = cfg.meters_per_pixel

    for frame in range(first_frame, n_frames):
        for sub in range(cfg.substeps):
            t = (frame + sub / cfg.substeps) / cfg.fps
            # Arrivals enter when their spawn point is free; otherwise they queue at the gate.
            while next_plan < n and arrival[next_plan] <= t:
                next_plan += 1
            waiting = np.flatnonzero(state[:next_plan] == 0)
            if waiting.size:
                for i in waiting:
                    act = np.flatnonzero(state == 1)
                    gap = np.linalg.norm(pos[act] - pos[i], axis=1) - radius[act] - radius[i]
                    if gap.size == 0 or gap.min() > 0.2:
                        state[i] = 1
                        best_time[i] = t

            act = np.flatnonzero(state == 1)
            if act.size == 0:
                continue
            goal = waypoints[act, wp[act]]
            pausing = dwell_until[act] > t
            goal = np.where(pausing[:, None], pos[act], goal)
            want = np.where(pausing, 0.0, speed[act])
            new_pos, new_vel = step(
                pos[act],
                vel[act],
                goal,
                dt,
                sf,
                desired_speed=want,
                radii=radius[act],
                segments=layout.segments,
                max_speed=sf.max_speed_factor * speed[act],
                rng=rng,
            )
            # Safety net: push any centre that came too close to (or into) a blocking cell back out.
            clear = _lookup(layout, new_pos / mpp, layout.clearance)
            bad = np.flatnonzero(clear < cfg.min_clearance_m)
            for _ in range(4):
                if bad.size == 0:
                    break
                g = _lookup(layout, new_pos[bad] / mpp, layout.grad).T
                new_pos[bad] += g * (cfg.min_clearance_m - clear[bad] + 0.5 * mpp)[:, None]
                into = np.einsum("nk,nk->n", new_vel[bad], g)
                new_vel[bad] -= np.minimum(into, 0.0)[:, None] * g
                clear = _lookup(layout, new_pos / mpp, layout.clearance)
                bad = np.flatnonzero(clear < cfg.min_clearance_m)
            pos[act], vel[act] = new_pos, new_vel

            # Waypoints: advance on arrival (after any pause), skip when stuck for stuck_s.
            offset = pos[act] - waypoints[act, wp[act]]
            dist = np.sqrt(offset[:, 0] ** 2 + offset[:, 1] ** 2)
            closer = dist < best_dist[act] - 0.5
            best_dist[act[closer]] = dist[closer]
            best_time[act[closer]] = t
            last = wp[act] >= n_wp[act] - 1
            reached = (dist < cfg.waypoint_radius_m) & ~last & ~pausing
            stuck = (t - best_time[act] > cfg.stuck_s) & ~last & ~pausing
            starts_pause = reached & (dwell[act, wp[act]] > 0) & ~np.isfinite(dwell_until[act])
            hit = act[starts_pause]
            dwell_until[hit] = t + dwell[hit, wp[hit]]
            advance = act[(reached & ~starts_pause) | stuck]
            wp[advance] += 1
            dwell_until[advance] = -np.inf
            best_dist[advance] = np.inf
            best_time[advance] = t
            # An agent that crosses the outer face of the wall has left through an entrance.
            p = pos[act]
            out = (p[:, 0] <= ox0) | (p[:, 0] >= ox1) | (p[:, 1] <= oy0) | (p[:, 1] >= oy1)
            state[act[out]] = 2

        if frame >= 0:
            act = np.flatnonzero(state == 1)
            rec_agent.append(act)
            rec_frame.append(np.full(act.size, frame, np.int64))
            rec_pos.append(pos[act].copy())

    if not rec_agent:
        return []
    agent = np.concatenate(rec_agent)
    frames = np.concatenate(rec_frame)
    xy = np.concatenate(rec_pos)
    # The push-out above guarantees these; a failure here is a bug, not bad luck.
    if not np.all(np.isfinite(xy)):
        raise RuntimeError("synthetic plaza: a simulated position is not finite")
    if np.any(_lookup(layout, xy / mpp, layout.clearance) <= 0.0):
        raise RuntimeError("synthetic plaza: an agent was recorded inside an obstacle")
    inside = (xy[:, 0] > ox0) & (xy[:, 0] < ox1) & (xy[:, 1] > oy0) & (xy[:, 1] < oy1)
    if not np.all(inside):
        raise RuntimeError("synthetic plaza: an agent was recorded outside the walls")
    order = np.lexsort((frames, agent))
    agent, frames, xy = agent[order], frames[order], xy[order]
    ids, starts = np.unique(agent, return_index=True)
    bounds = [*starts[1:], agent.size]
    return [
        Track(int(a), labels[a], frames[s:e].copy(), xy[s:e].copy())
        for a, s, e in zip(ids, starts, bounds, strict=True)
    ]


def _render(labels: np.ndarray, cfg: PlazaConfig, seed: int) -> np.ndarray:
    """Top-down "photo" of the semantic map: class colours, paving joints, lane marks, texture noise."""
    rng = np.random.default_rng([seed, 0x5CE7E])
    h, w = labels.shape
    mpp = cfg.meters_per_pixel
    img = np.asarray(CLASS_COLOURS_BGR, dtype=np.float32)[labels]

    # Paving joints every metre on pavement; a dashed centre line on the road.
    yy, xx = np.mgrid[0:h, 0:w]
    joints = ((xx * mpp) % 1.0 < mpp) | ((yy * mpp) % 1.0 < mpp)
    img[(labels == PAVEMENT) & joints] *= 0.88
    y0, y1 = cfg.road_y_m
    centre = np.abs((yy + 0.5) * mpp - 0.5 * (y0 + y1)) < 0.06
    dashes = ((xx * mpp) % 3.0) < 1.5
    img[(labels == ROAD) & centre & dashes] = (215, 220, 222)

    def blotches(scale_px: int, amplitude: float) -> np.ndarray:
        small = rng.normal(0.0, 1.0, size=(h // scale_px + 2, w // scale_px + 2)).astype(np.float32)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[..., None] * amplitude

    texture = blotches(24, 6.0) + blotches(4, 4.0) + rng.normal(0.0, 4.0, size=(h, w, 1)).astype(np.float32)
    img += texture
    # Canopies and lawns are lumpier than stone.
    foliage = np.isin(labels, (TERRAIN, TREE))[..., None]
    img += np.where(foliage, blotches(6, 10.0), 0.0)
    img = cv2.GaussianBlur(img, (3, 3), 0.8)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def plaza_semantic_map(config: PlazaConfig | None = None) -> tuple[np.ndarray, float]:
    """The plaza's (H, W) semantic labels and metres per pixel, without simulating walkers.

    The layout depends on the config only, so every seed of the plaza shares this map.
    """
    cfg = config if config is not None else PlazaConfig()
    return _build_layout(cfg).labels, float(cfg.meters_per_pixel)


def make_plaza_scene(seed: int = 0, config: PlazaConfig | None = None) -> Scene:
    """Build the synthetic plaza `Scene`: social-force tracks at the native fps, semantic map and image."""
    cfg = config if config is not None else PlazaConfig()
    layout = _build_layout(cfg)
    tracks = _simulate(cfg, layout, np.random.default_rng(seed))
    labels = layout.labels

    def load_labels() -> np.ndarray:
        return labels.copy()

    def load_image() -> np.ndarray:
        return _render(labels, cfg, seed)

    metadata = {
        "seed": seed,
        "obstacles": [
            {"kind": ob["kind"], "label": ob["label"], "polygon_m": ob["polygon_m"].copy()}
            for ob in layout.obstacles
        ],
        "segments_m": layout.segments.copy(),
        "entrances": [
            {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in e.items()}
            for e in layout.entrances
        ],
        "outer_wall_m": layout.outer,
        "inner_wall_m": layout.inner,
        "walkable_classes": [SEMANTIC_CLASSES[c] for c in WALKABLE_CLASSES],
        "blocking_classes": [SEMANTIC_CLASSES[c] for c in BLOCKING_CLASSES],
        "config": dataclasses.asdict(cfg),
    }
    return Scene(
        scene_id="synthetic:plaza" if seed == 0 else f"synthetic:plaza-{seed}",
        dataset="synthetic",
        fps=float(cfg.fps),
        meters_per_pixel=float(cfg.meters_per_pixel),
        tracks=tracks,
        image_size=labels.shape,
        load_reference_image=load_image,
        load_semantic_labels=load_labels,
        metadata=metadata,
    )
