"""The env's physical world: obstacles from the semantic map, a robot and replayed agents in pymunk.

Frame and units are those of `predictors.data.scene`: metres, seconds, origin at the reference
image's top-left corner, x right, y down. Headings are radians from +x toward +y (the image's
clockwise sense, since y points down).

* Obstacles are polygons extracted from the blocking classes of the semantic map
  (`extract_obstacles`). Each polygon's boundary becomes a chain of static ``pymunk.Segment`` s of
  radius ``WorldConfig.segment_radius_m``: that handles concave shapes without a convex
  decomposition, at the price of hollow obstacles (a body that gets inside one stays inside) and
  obstacle surfaces inflated by the segment radius.
* The robot is a dynamic circle under velocity control with infinite moment (contacts never spin
  it). Before every pymunk step its commanded velocity loses the component that would push into a
  surface it already touches, so it stops at walls and pedestrians instead of sinking into them;
  pymunk's bias velocity removes the small penetration of the first touch.
* Agents are kinematic circles: their position and velocity are set at each policy step
  (`World.set_agents`) and pymunk moves them linearly in between; nothing pushes them, while a
  walking agent that reaches the robot shoves it. Agents and obstacles only collide with the robot
  (shape filters), so the replay never interacts with itself. Moving kinematic bodies needs no
  ``reindex`` call: pymunk re-indexes every non-static shape at each step anyway.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import pymunk

from predictors.data.scene import PEDESTRIAN

# Collision types (pymunk handler keys).
_CT_ROBOT, _CT_OBSTACLE, _CT_PEDESTRIAN, _CT_AGENT = 1, 2, 3, 4
# Shape-filter categories: agents and obstacles only collide with the robot.
_CAT_ROBOT, _CAT_OBSTACLE, _CAT_AGENT = 0b001, 0b010, 0b100
_ROBOT_FILTER = pymunk.ShapeFilter(categories=_CAT_ROBOT, mask=_CAT_OBSTACLE | _CAT_AGENT)
_OBSTACLE_FILTER = pymunk.ShapeFilter(categories=_CAT_OBSTACLE, mask=_CAT_ROBOT)
_AGENT_FILTER = pymunk.ShapeFilter(categories=_CAT_AGENT, mask=_CAT_ROBOT)
_GHOST_FILTER = pymunk.ShapeFilter(categories=_CAT_AGENT, mask=0)  # collides with nothing
_STATIC_QUERY = pymunk.ShapeFilter(categories=_CAT_ROBOT, mask=_CAT_OBSTACLE)
_WALL_KEY = -1  # obstacle key of the boundary walls (polygons are keyed by their index)
_KIND_ORDER = {"obstacle": 0, "pedestrian": 1, "agent": 2}
# The properties' setters, called directly: pymunk's __setattr__ mixin costs ~0.7 us per assignment,
# a third of `set_agents` with 30 agents.
_SET_POSITION = pymunk.Body.position.fset
_SET_VELOCITY = pymunk.Body.velocity.fset


# --------------------------------------------------------------------------- obstacle extraction
def extract_obstacles(
    labels: np.ndarray,
    meters_per_pixel: float,
    classes: Sequence[int] = (3, 5),
    simplify_tolerance_m: float = 0.15,
    min_area_m2: float = 0.2,
) -> list[np.ndarray]:
    """Polygons (k, 2) float64 in metres of the connected regions of ``classes`` in a label map.

    The mask is opened with a 3x3 kernel (drops speckle and 1-2 px lines), outer contours are
    traced (``RETR_EXTERNAL``: holes are filled, a courtyard inside a building is part of it),
    simplified with ``approxPolyDP`` at ``simplify_tolerance_m`` and regions under ``min_area_m2``
    dropped. Pixel convention of `Scene.to_pixels` (pixel = metres / mpp): pixel (col, row) spans
    [col, col+1) x [row, row+1) * mpp, so its centre is at (col + 0.5, row + 0.5) * mpp; contours
    run through boundary pixel centres and are pushed out half a pixel so each polygon follows the
    outer edges of its pixels (a w x h pixel block gives a w*mpp x h*mpp rectangle).
    """
    if labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got shape {labels.shape}")
    if not (meters_per_pixel > 0 and np.isfinite(meters_per_pixel)):
        raise ValueError(f"meters_per_pixel must be positive, got {meters_per_pixel}")
    if simplify_tolerance_m < 0 or min_area_m2 < 0:
        raise ValueError("simplify_tolerance_m and min_area_m2 must be non-negative")
    lut = np.zeros(256, np.uint8)
    for c in classes:
        if not 0 <= int(c) <= 255:
            raise ValueError(f"class {c} is not a uint8 label")
        lut[int(c)] = 255
    if labels.dtype != np.uint8:
        if labels.size and (labels.min() < 0 or labels.max() > 255):
            raise ValueError("labels must lie in 0..255")
        labels = labels.astype(np.uint8)
    mask = cv2.LUT(np.ascontiguousarray(labels), lut)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    eps_px = simplify_tolerance_m / meters_per_pixel
    min_area_px = min_area_m2 / meters_per_pixel**2
    out: list[np.ndarray] = []
    for contour in contours:
        # Cheap upper bound first: the block's pixel area is at most (w + 1) * (h + 1) of its box.
        _, _, w, h = cv2.boundingRect(contour)
        if (w + 1) * (h + 1) < min_area_px:
            continue
        poly = cv2.approxPolyDP(contour, eps_px, True)[:, 0, :].astype(np.float64)
        if len(poly) < 3:
            # A thin region simplified to a line: keep it as its minimum-area box.
            poly = cv2.boxPoints(cv2.minAreaRect(contour)).astype(np.float64)
        poly = _offset_polygon(poly, 0.5)
        if abs(_signed_area(poly)) < min_area_px:
            continue
        out.append((poly + 0.5) * meters_per_pixel)
    # Deterministic, reading order (top to bottom, then left to right) independent of OpenCV's.
    out.sort(key=lambda p: (float(p[:, 1].min()), float(p[:, 0].min())))
    return out


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _offset_polygon(poly: np.ndarray, delta: float) -> np.ndarray:
    """Move every vertex ``delta`` outward (mitred, the miter capped at 2 * delta)."""
    if len(poly) < 3:
        return poly
    d = np.roll(poly, -1, axis=0) - poly  # edge i: vertex i -> i + 1
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    normal = np.stack([d[:, 1], -d[:, 0]], axis=1) / length[:, None]  # outward when signed area > 0
    if _signed_area(poly) < 0:
        normal = -normal
    n_in, n_out = np.roll(normal, 1, axis=0), normal  # edges entering and leaving each vertex
    denom = np.maximum(1.0 + np.einsum("ij,ij->i", n_in, n_out), 0.5)
    return poly + delta * (n_in + n_out) / denom[:, None]


# --------------------------------------------------------------------------- world
def _default_agent_radii() -> dict[str, float]:
    return {"Pedestrian": 0.3, "Biker": 0.6, "Skater": 0.4, "Cart": 1.0, "Car": 2.0, "Bus": 3.0}


@dataclass(frozen=True)
class WorldConfig:
    """Physical parameters of the world (metres, kilograms, seconds)."""

    robot_radius: float = 0.3  # m
    robot_mass: float = 60.0  # kg; sets the contact impulses (N s) the robot takes and gives
    agent_radii: dict[str, float] = field(default_factory=_default_agent_radii)  # m, by class label
    walls: bool = True  # static walls along the scene bounds (their inner faces on the bounds)
    friction: float = 0.0  # of every shape; velocity control overrides tangential speed anyway
    elasticity: float = 0.0  # of every shape: contacts are perfectly inelastic
    segment_radius_m: float = 0.05  # m, thickness radius of obstacle boundary segments
    collision_slop_m: float = 0.005  # m, overlap pymunk tolerates (its default, 0.1, is for pixels)
    max_substep_displacement_m: float = 0.1  # m, `World.step` adds substeps so no step moves the robot more

    def __post_init__(self) -> None:
        if not (self.robot_radius > 0 and self.robot_mass > 0):
            raise ValueError("robot_radius and robot_mass must be positive")
        if any(not r > 0 for r in self.agent_radii.values()):
            raise ValueError(f"agent radii must be positive, got {self.agent_radii}")
        if self.segment_radius_m <= 0 or self.collision_slop_m < 0 or self.max_substep_displacement_m <= 0:
            raise ValueError("segment_radius_m and max_substep_displacement_m must be positive, slop >= 0")


@dataclass(frozen=True, eq=False)
class Contact:
    """One robot contact during a `World.step` call."""

    kind: str  # "pedestrian", "agent" (any other agent class) or "obstacle" (polygons and walls)
    other_id: int  # agent id, or -1 for obstacles
    impulse: float  # N s, sum over the call's pymunk steps of |arbiter.total_impulse|
    relative_speed: float  # m/s, approach speed along the normal at first touch (0 if separating)
    position: np.ndarray  # (2,) m, contact point at the call's last pymunk step that had it
    began: bool  # the contact started during this call


@dataclass
class _Accum:
    impulse: float = 0.0
    began: bool = False
    speed: float = 0.0  # approach speed at the begin of this call, if it began in it
    position: tuple[float, float] = (0.0, 0.0)


class World:
    """A pymunk space: static obstacles and walls, a velocity-controlled robot, kinematic agents."""

    def __init__(
        self,
        obstacles: Sequence[np.ndarray],
        bounds_m: tuple[float, float],
        config: WorldConfig | None = None,
    ):
        self.config = cfg = config if config is not None else WorldConfig()
        self.bounds_m = (float(bounds_m[0]), float(bounds_m[1]))
        if not all(b > 0 and math.isfinite(b) for b in self.bounds_m):
            raise ValueError(f"bounds_m must be a positive (width, height) in m, got {bounds_m}")
        self.obstacles = [np.asarray(p, dtype=np.float64) for p in obstacles]
        self.space = space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = cfg.collision_slop_m

        # Static geometry: each obstacle's boundary as a closed chain of segments.
        self._obstacle_key: dict[pymunk.Shape, int] = {}
        static = space.static_body
        statics: list[pymunk.Shape] = []
        for index, poly in enumerate(self.obstacles):
            if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 2:
                raise ValueError(f"obstacle {index}: expected a (k>=2, 2) polygon, got shape {poly.shape}")
            pts = poly.tolist()
            # A 2-vertex obstacle is one segment; others are closed chains.
            pairs = [(pts[0], pts[1])] if len(pts) == 2 else list(zip(pts, pts[1:] + pts[:1], strict=True))
            for a, b in pairs:
                if math.dist(a, b) < 1e-9:
                    continue
                seg = pymunk.Segment(static, a, b, cfg.segment_radius_m)
                self._obstacle_key[seg] = index
                statics.append(seg)
        if cfg.walls:
            w, h, r = *self.bounds_m, cfg.segment_radius_m
            # Axes r outside the bounds, so the walls' inner faces lie on them.
            corners = [(-r, -r), (w + r, -r), (w + r, h + r), (-r, h + r)]
            for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
                seg = pymunk.Segment(static, a, b, r)
                self._obstacle_key[seg] = _WALL_KEY
                statics.append(seg)
        for seg in statics:
            seg.friction, seg.elasticity = cfg.friction, cfg.elasticity
            seg.collision_type, seg.filter = _CT_OBSTACLE, _OBSTACLE_FILTER
        space.add(*statics)

        # Robot: infinite moment, so contacts never spin it; heading is set or integrated by `step`.
        self._robot = pymunk.Body(cfg.robot_mass, math.inf)
        self._robot.position = (0.5 * self.bounds_m[0], 0.5 * self.bounds_m[1])  # until `reset_robot`
        self._robot_shape = pymunk.Circle(self._robot, cfg.robot_radius)
        self._robot_shape.friction, self._robot_shape.elasticity = cfg.friction, cfg.elasticity
        self._robot_shape.collision_type, self._robot_shape.filter = _CT_ROBOT, _ROBOT_FILTER
        space.add(self._robot, self._robot_shape)

        # Agents: id -> (body, shape, label); bodies of departed agents wait in per-label pools.
        self._agents: dict[int, tuple[pymunk.Body, pymunk.Circle, str]] = {}
        self._pool: dict[str, list[tuple[pymunk.Body, pymunk.Circle]]] = {}
        self._shape_agent: dict[pymunk.Shape, int] = {}

        # Contact bookkeeping, filled by the collision callbacks.
        self._touching: dict[pymunk.Shape, tuple[float, float]] = {}  # shape -> normal (robot -> shape)
        self._key_count: dict[tuple[str, int], int] = {}  # contact key -> shapes touching
        self._first_speed: dict[tuple[str, int], float] = {}  # contact key -> approach speed at begin
        self._call: dict[tuple[str, int], _Accum] = {}
        for ct in (_CT_OBSTACLE, _CT_PEDESTRIAN, _CT_AGENT):
            space.on_collision(
                _CT_ROBOT,
                ct,
                begin=self._on_begin,
                post_solve=self._on_post_solve,
                separate=self._on_separate,
            )

    # ----------------------------------------------------------------- robot
    def reset_robot(self, position: np.ndarray, heading: float = 0.0) -> None:
        """Place the robot at rest; its contacts are forgotten (they begin anew if it still touches)."""
        pos = np.asarray(position, dtype=np.float64)
        if pos.shape != (2,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"robot position must be a finite (2,) array, got {position!r}")
        # Removing the shape (before its body, see `set_agents`) ends all of its arbiters.
        self.space.remove(self._robot_shape, self._robot)
        self._robot.position = (float(pos[0]), float(pos[1]))
        self._robot.angle = float(heading)
        self._robot.velocity = (0.0, 0.0)
        self._robot.angular_velocity = 0.0
        self.space.add(self._robot, self._robot_shape)
        self._touching.clear()
        self._key_count.clear()
        self._first_speed.clear()

    @property
    def robot_position(self) -> np.ndarray:
        """(2,) m."""
        p = self._robot.position
        return np.array([p.x, p.y])

    @property
    def robot_velocity(self) -> np.ndarray:
        """(2,) m/s after the last pymunk step (contacts have removed any push into surfaces)."""
        v = self._robot.velocity
        return np.array([v.x, v.y])

    @property
    def robot_heading(self) -> float:
        """Radians, wrapped to [-pi, pi)."""
        return float((self._robot.angle + math.pi) % (2.0 * math.pi) - math.pi)

    def robot_clearance(self) -> float:
        """m from the robot's surface to the nearest obstacle or wall surface (negative when overlapping)."""
        p = self._robot.position
        r = self.config.robot_radius
        # Nearby first: the nearest-shape query visits every static shape within max_distance.
        for reach in (r + 5.0, math.inf):
            info = self.space.point_query_nearest(p, reach, _STATIC_QUERY)
            if info is not None:
                return float(info.distance) - r
        return math.inf

    # ----------------------------------------------------------------- agents
    def set_ghosts(self, ids: Sequence[int]) -> None:
        """Make agents ``ids`` pass through the robot (and every other agent collide normally).

        The env uses this for recorded agents that appear on top of the robot: a contact the
        robot could not have avoided is not a collision.
        """
        ghosts = {int(i) for i in ids}
        for agent_id, (_, shape, _) in self._agents.items():
            want = _GHOST_FILTER if agent_id in ghosts else _AGENT_FILTER
            if shape.filter != want:
                shape.filter = want

    def set_agents(
        self, ids: np.ndarray, positions: np.ndarray, velocities: np.ndarray, labels: Sequence[str]
    ) -> None:
        """Make the agents exactly ``ids``: add new ones, drop absent ones, set positions and velocities."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = ids.shape[0]
        positions = np.asarray(positions, dtype=np.float64).reshape(n, 2)
        velocities = np.asarray(velocities, dtype=np.float64).reshape(n, 2)
        if len(labels) != n:
            raise ValueError(f"set_agents: {n} ids but {len(labels)} labels")
        id_list = ids.tolist()
        wanted = set(id_list)
        if len(wanted) != n:
            raise ValueError("set_agents: ids must be unique")
        gone = [i for i in self._agents if i not in wanted]
        if gone:
            removed: list[pymunk.Body | pymunk.Shape] = []
            for i in gone:
                body, shape, label = self._agents.pop(i)
                removed += (shape, body)
                self._pool.setdefault(label, []).append((body, shape))
            # Shapes before bodies: removing a body first drops its arbiters without separate callbacks.
            # Those callbacks look the agents' ids up, so the ids are forgotten afterwards.
            self.space.remove(*removed)
            for shape in removed[0::2]:
                del self._shape_agent[shape]
        added: list[pymunk.Body | pymunk.Shape] = []
        for i, p, v, label in zip(id_list, positions.tolist(), velocities.tolist(), labels, strict=True):
            entry = self._agents.get(i)
            if entry is not None and entry[2] != label:
                body, shape, old = entry
                self.space.remove(shape, body)
                del self._shape_agent[shape]  # after the removal: its separate callback needs the id
                self._pool.setdefault(old, []).append((body, shape))
                entry = None
            if entry is None:
                body, shape = self._new_agent(label)
                self._agents[i] = (body, shape, label)
                self._shape_agent[shape] = i
                added += (body, shape)
            else:
                body = entry[0]
            _SET_POSITION(body, p)
            _SET_VELOCITY(body, v)
        if added:
            self.space.add(*added)

    def _new_agent(self, label: str) -> tuple[pymunk.Body, pymunk.Circle]:
        pool = self._pool.get(label)
        if pool:
            return pool.pop()
        radius = self.config.agent_radii.get(label)
        if radius is None:
            raise ValueError(
                f"no radius for agent label {label!r}; "
                f"WorldConfig.agent_radii knows {sorted(self.config.agent_radii)}"
            )
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        shape = pymunk.Circle(body, radius)
        shape.friction, shape.elasticity = self.config.friction, self.config.elasticity
        shape.collision_type = _CT_PEDESTRIAN if label == PEDESTRIAN else _CT_AGENT
        shape.filter = _AGENT_FILTER
        return body, shape

    @property
    def agent_ids(self) -> np.ndarray:
        """(n,) int64 ids of the agents in the world, in the order they were first added."""
        return np.fromiter(self._agents, dtype=np.int64, count=len(self._agents))

    def agent_positions(self, ids: np.ndarray) -> np.ndarray:
        """(n, 2) m, current positions of agents ``ids`` (KeyError for an unknown id)."""
        out = np.empty((len(ids), 2))
        for k, i in enumerate(np.asarray(ids, dtype=np.int64).tolist()):
            p = self._agents[i][0].position
            out[k] = (p.x, p.y)
        return out

    # ----------------------------------------------------------------- stepping
    def step(
        self,
        dt: float,
        robot_velocity: np.ndarray,
        angular_velocity: float | None = None,
        substeps: int = 1,
        *,
        heading: float | None = None,
    ) -> list[Contact]:
        """Advance ``dt`` s with the robot commanded at ``robot_velocity`` (m/s, world frame).

        ``heading`` (holonomic robots) sets the robot's heading; else ``angular_velocity`` (rad/s,
        unicycle robots) is integrated; else the heading is kept. The call runs at least
        ``substeps`` pymunk steps of equal length, more when needed to keep every step's robot
        displacement under ``max_substep_displacement_m`` (pymunk has no continuous collision
        detection, so a fast robot could otherwise cross a thin segment). Returns the contacts that
        began or persisted during the call, obstacles first, then by agent id.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive, got {dt}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        vx, vy = (float(c) for c in np.asarray(robot_velocity, dtype=np.float64).reshape(2))
        if not (math.isfinite(vx) and math.isfinite(vy)):
            raise ValueError(f"robot_velocity must be finite, got {robot_velocity!r}")
        n = max(int(substeps), math.ceil(math.hypot(vx, vy) * dt / self.config.max_substep_displacement_m))
        h = dt / n
        body = self._robot
        if heading is not None:
            body.angle = float(heading)
            body.angular_velocity = 0.0
        else:
            body.angular_velocity = 0.0 if angular_velocity is None else float(angular_velocity)
        self._call = {}
        for _ in range(n):
            body.velocity = self._blocked(vx, vy)
            self.space.step(h)
        contacts = [
            Contact(
                kind=key[0],
                other_id=-1 if key[0] == "obstacle" else key[1],
                impulse=acc.impulse,
                relative_speed=acc.speed if acc.began else self._first_speed.get(key, 0.0),
                position=np.array(acc.position),
                began=acc.began,
            )
            for key, acc in self._call.items()
        ]
        contacts.sort(key=lambda c: (_KIND_ORDER[c.kind], c.other_id))
        return contacts

    def _blocked(self, vx: float, vy: float) -> tuple[float, float]:
        """The command without the parts that would push into touched surfaces (relative to their motion)."""
        if not self._touching:
            return vx, vy
        # Fixed order (by key) so the result never depends on callback order; a few passes settle corners.
        touching = sorted(self._touching.items(), key=lambda kv: self._sort_key(kv[0]))
        for _ in range(3):
            pushed = False
            for shape, (nx, ny) in touching:
                u = shape.body.velocity
                into = (vx - u.x) * nx + (vy - u.y) * ny
                if into > 1e-12:
                    vx, vy = vx - into * nx, vy - into * ny
                    pushed = True
            if not pushed:
                break
        return vx, vy

    # ----------------------------------------------------------------- collision callbacks
    def _contact_key(self, shape: pymunk.Shape) -> tuple[str, int]:
        if shape.collision_type == _CT_OBSTACLE:
            return ("obstacle", self._obstacle_key[shape])
        kind = "pedestrian" if shape.collision_type == _CT_PEDESTRIAN else "agent"
        return (kind, self._shape_agent.get(shape, -1))

    def _sort_key(self, shape: pymunk.Shape) -> tuple:
        if shape.collision_type == _CT_OBSTACLE:
            a, b = shape.a, shape.b  # type: ignore[attr-defined]
            return (0, self._obstacle_key[shape], a.x, a.y, b.x, b.y)
        return (1, self._shape_agent.get(shape, -1))

    def _other(self, arbiter: pymunk.Arbiter) -> tuple[pymunk.Shape, float]:
        """The non-robot shape and the sign that turns ``arbiter.normal`` into robot -> other."""
        a, b = arbiter.shapes
        # Handler order puts the robot first, except in separate callbacks fired by a removal.
        return (b, 1.0) if a is self._robot_shape else (a, -1.0)

    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        other, sign = self._other(arbiter)
        n = arbiter.normal
        nx, ny = sign * n.x, sign * n.y
        self._touching[other] = (nx, ny)
        key = self._contact_key(other)
        count = self._key_count.get(key, 0)
        self._key_count[key] = count + 1
        if count == 0:
            v, u = self._robot.velocity, other.body.velocity
            speed = max(0.0, (v.x - u.x) * nx + (v.y - u.y) * ny)
            self._first_speed[key] = speed
            acc = self._call.setdefault(key, _Accum())
            if not acc.began:  # a contact that ended and began again in one call keeps its first touch
                acc.began, acc.speed = True, speed
            acc.position = _contact_point(arbiter)

    def _on_post_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        other, sign = self._other(arbiter)
        n = arbiter.normal
        self._touching[other] = (sign * n.x, sign * n.y)
        acc = self._call.setdefault(self._contact_key(other), _Accum())
        acc.impulse += arbiter.total_impulse.length
        acc.position = _contact_point(arbiter)

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        other, _ = self._other(arbiter)
        if self._touching.pop(other, None) is None:
            return
        key = self._contact_key(other)
        count = self._key_count.get(key, 0) - 1
        if count > 0:
            self._key_count[key] = count
        else:
            self._key_count.pop(key, None)
            self._first_speed.pop(key, None)


def _contact_point(arbiter: pymunk.Arbiter) -> tuple[float, float]:
    points = arbiter.contact_point_set.points
    if not points:
        a = arbiter.shapes[0].body.position
        return (a.x, a.y)
    pa, pb = points[0].point_a, points[0].point_b
    return (0.5 * (pa.x + pb.x), 0.5 * (pa.y + pb.y))
