"""Global guidance: the shortest free-space path to the goal, as a waypoint a few metres ahead.

Replayed scenes have buildings, trees and walls between many starts and goals; a local planner
or policy that sees only a 5 m range scan and is told where the goal lies walks into the first
building on the straight line. SocNavBench and the iGibson social-navigation task give the robot
a global path for this reason. With ``config["guidance"]["type"] = "path"`` the observation's
goal offset is a waypoint ``lookahead`` metres toward the farthest point of the shortest path
(within ``sight`` metres of it) that is in line of sight, the goal itself once it is nearer,
and the progress reward counts metres of path distance. Whatever the guidance, episodes whose
start and goal no free path joins are not drawn (`FreeSpaceGraph.connected`): in SDD's semantic
masks some recorded pedestrians cross thin "structure" regions that the world turns into walls,
and no robot could follow them.

`FreeSpaceGraph` is built once per scene: a grid of ``cell_size`` metre cells (a cell is free
when at least half of its pixels are clear of obstacles by the robot's radius), 8-connected.
An edge costs its length times ``1 + inflation_cost * max(0, 1 - room / inflation)``, ``room``
being the metres to the nearest blocked cell: as a costmap's inflation layer does, this keeps
paths off walls where there is space, and the waypoint's line of sight must keep half of
``inflation`` from them. `FreeSpaceGraph.route` runs one Dijkstra from the goal (scipy's
csgraph, a few ms on an SDD scene), measures the cheapest paths in metres, and returns a
`Route` whose distance and waypoint queries are cheap enough for every env step. Positions
outside the free cells (the robot may pass closer to an obstacle than the clearance) are
mapped to their nearest free cell.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

#: (row, col) steps of the four edge directions that, with their reverses, make 8-connectivity.
_STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))


class Route:
    """Shortest paths from anywhere in a scene to one goal (metres, world frame)."""

    def __init__(self, graph: FreeSpaceGraph, goal: np.ndarray, distances: np.ndarray, parents: np.ndarray):
        self.graph = graph
        self.goal = np.asarray(goal, np.float64)
        self._dist = distances  # (n_nodes,) m along the cheapest path from each cell's centre to the goal's
        self._parent = parents  # (n_nodes,) next node toward the goal, -9999 at the goal / unreachable
        self.goal_node = graph.node_of(self.goal)
        # from the goal cell's centre, where the cell distances end, to the goal itself
        self._goal_offset = math.hypot(*(self.goal - graph.centres[self.goal_node]))

    def reachable(self, position: np.ndarray) -> bool:
        """Whether the goal can be reached from ``position`` through free cells."""
        return bool(np.isfinite(self._dist[self.graph.node_of(position)]))

    def distance(self, position: np.ndarray) -> float:
        """Path distance (m) from ``position`` to the goal; the straight distance where unreachable.

        The smallest ``|p - c| + D(c)`` over the free cells ``c`` of the 3 x 3 block around the
        position (its nearest free cell when the block has none), so the distance falls steadily
        as the robot moves along the path instead of rising inside each cell; within two cells of
        the goal it is the straight distance.
        """
        p = np.asarray(position, np.float64)
        graph = self.graph
        straight = float(math.hypot(*(self.goal - p)))
        if straight <= 2.0 * graph.cell:
            return straight
        nodes = graph.nodes_around(p)
        dist = self._dist[nodes]
        finite = np.isfinite(dist)
        if not finite.any():
            return straight
        nodes, dist = nodes[finite], dist[finite]
        to_cell = np.hypot(*(graph.centres[nodes] - p).T)
        return float((to_cell + dist).min() + self._goal_offset)

    def waypoint(self, position: np.ndarray, lookahead: float, sight: float) -> np.ndarray:
        """The point to head for: ``lookahead`` metres toward the farthest point of the path within
        ``sight`` metres that is in line of sight (the goal itself once it is nearer than that).

        Aiming at the farthest visible point straightens the grid path's 45-degree zig-zags in the
        open and still turns at corners. Unreachable goals give the goal itself: the robot is then
        told where the goal is, as without guidance.
        """
        p = np.asarray(position, np.float64)
        graph = self.graph
        node = graph.node_of(p)
        if not np.isfinite(self._dist[node]):
            return self.goal.copy()
        chain = [node]
        while self._dist[node] - self._dist[chain[-1]] < sight and self._parent[chain[-1]] >= 0:
            chain.append(int(self._parent[chain[-1]]))
        points = graph.centres[chain]
        if self._parent[chain[-1]] < 0:  # the path ends within sight: its last point is the goal
            points[-1] = self.goal
        seen = np.flatnonzero(graph.visible_from(p, points))
        # the farthest visible point of the path; at least the next one
        aim = points[max(min(1, len(points) - 1), int(seen[-1]) if len(seen) else 0)]
        gap = float(math.hypot(*(aim - p)))
        if gap <= lookahead:
            return np.array(aim, np.float64)
        return p + (aim - p) * (lookahead / gap)


class FreeSpaceGraph:
    """The 8-connected grid graph of a scene's free space, with a cache of routes by goal."""

    def __init__(
        self,
        free_space: np.ndarray,
        meters_per_pixel: float,
        cell_size: float,
        inflation: float = 1.0,
        inflation_cost: float = 3.0,
        max_routes: int = 64,
    ):
        free_space = np.asarray(free_space, bool)
        if free_space.ndim != 2:
            raise ValueError(f"free_space must be a 2-D (H, W) mask, got shape {free_space.shape}")
        if not (cell_size > 0 and meters_per_pixel > 0):
            raise ValueError(
                f"cell_size and meters_per_pixel must be positive, got {cell_size}, {meters_per_pixel}"
            )
        if inflation < 0 or inflation_cost < 0:
            raise ValueError(
                f"inflation and inflation_cost must be >= 0, got {inflation} and {inflation_cost}"
            )
        self.cell = float(cell_size)
        self.inflation = float(inflation)
        self.inflation_cost = float(inflation_cost)
        h, w = free_space.shape
        rows = max(1, round(h * meters_per_pixel / cell_size))
        cols = max(1, round(w * meters_per_pixel / cell_size))
        share = cv2.resize(free_space.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
        self.free = share >= 0.5
        if not self.free.any():
            raise ValueError("the scene has no free cell to plan a path through")
        self.shape = (rows, cols)
        # each cell's nearest free cell, for positions in blocked cells
        _, (near_r, near_c) = ndimage.distance_transform_edt(~self.free, return_indices=True)
        self._node_index = np.full(self.shape, -1, np.int64)
        cells = np.flatnonzero(self.free.ravel())
        self._node_index.ravel()[cells] = np.arange(len(cells))
        self._nearest = self._node_index[near_r, near_c]
        self._cells = np.stack(np.unravel_index(cells, self.shape), axis=1)  # (n, 2) row, col
        # the grid spans the image exactly, so its cells are cell_size up to rounding, per axis
        self.cell_xy = np.array([w * meters_per_pixel / cols, h * meters_per_pixel / rows])
        self.centres = (self._cells[:, ::-1] + 0.5) * self.cell_xy  # (n, 2) x, y in metres
        # m from each free cell to the nearest blocked one: the room the path leaves beside it
        room = ndimage.distance_transform_edt(self.free, sampling=self.cell_xy[::-1])
        self.clearance = room[self.free]
        self._open = self.free & (room >= 0.5 * self.inflation)  # cells a line of sight may cross
        self.graph = self._edges()
        self._component, _ = ndimage.label(self.free, structure=np.ones((3, 3), bool))
        self._routes: OrderedDict[tuple[float, float], Route] = OrderedDict()
        self.max_routes = int(max_routes)

    def _edges(self):
        """The symmetric sparse matrix of edge lengths (m) between neighbouring free cells."""
        rows, cols = self.shape
        r, c = self._cells[:, 0], self._cells[:, 1]
        src, dst, length = [], [], []
        for dr, dc in _STEPS:
            r2, c2 = r + dr, c + dc
            ok = (r2 < rows) & (c2 >= 0) & (c2 < cols)
            ok[ok] = self.free[r2[ok], c2[ok]]
            a, b = np.flatnonzero(ok), self._node_index[r2[ok], c2[ok]]
            src.append(a)
            dst.append(b)
            room = 0.5 * (self.clearance[a] + self.clearance[b])
            penalty = self._penalty(room)
            length.append(math.hypot(dr * self.cell_xy[1], dc * self.cell_xy[0]) * (1.0 + penalty))
        n = len(self._cells)
        edges = (np.concatenate(length), (np.concatenate(src), np.concatenate(dst)))
        return coo_matrix(edges, shape=(n, n)).tocsr()

    def _penalty(self, room: np.ndarray) -> np.ndarray:
        """Extra cost per metre of an edge with ``room`` metres beside it (a costmap's inflation)."""
        if self.inflation == 0:
            return np.zeros_like(room)
        return self.inflation_cost * np.maximum(0.0, 1.0 - room / self.inflation)

    def node_of(self, position: np.ndarray) -> int:
        """The free cell holding ``position`` (m), or the nearest free cell to it."""
        r = min(max(int(position[1] / self.cell_xy[1]), 0), self.shape[0] - 1)
        c = min(max(int(position[0] / self.cell_xy[0]), 0), self.shape[1] - 1)
        return int(self._nearest[r, c])

    def connected(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether a path through free cells joins positions ``a`` and ``b`` (m)."""
        (ra, ca), (rb, cb) = self._cells[self.node_of(a)], self._cells[self.node_of(b)]
        return bool(self._component[ra, ca] == self._component[rb, cb])

    def visible_from(self, a: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(K,) whether each segment from ``a`` to ``targets[k]`` (m) keeps half the inflation
        distance from obstacles.

        Sampled every half cell of the longest segment; the robot's own position does not count,
        so a robot already close to an obstacle can still see the way out.
        """
        a = np.asarray(a, np.float64)
        delta = np.asarray(targets, np.float64).reshape(-1, 2) - a
        n = max(2, int(np.sqrt((delta * delta).sum(axis=1).max()) / (0.5 * self.cell)) + 2)
        t = np.linspace(0.0, 1.0, n)[1:, None]  # (n - 1, 1)
        xs = ((a[0] + t.T * delta[:, :1]) / self.cell_xy[0]).astype(np.int64)  # (K, n - 1)
        ys = ((a[1] + t.T * delta[:, 1:]) / self.cell_xy[1]).astype(np.int64)
        np.clip(xs, 0, self.shape[1] - 1, out=xs)
        np.clip(ys, 0, self.shape[0] - 1, out=ys)
        return self._open[ys, xs].all(axis=1)

    def visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the segment from ``a`` to ``b`` (m) keeps half the inflation distance from obstacles."""
        return bool(self.visible_from(a, np.asarray(b, np.float64)[None])[0])

    def nodes_around(self, position: np.ndarray) -> np.ndarray:
        """The free cells of the 3 x 3 block around ``position`` (m); its nearest free cell if none."""
        r = int(position[1] / self.cell_xy[1])
        c = int(position[0] / self.cell_xy[0])
        block = self._node_index[max(r - 1, 0) : max(r + 2, 0), max(c - 1, 0) : max(c + 2, 0)].ravel()
        block = block[block >= 0]
        return block if len(block) else np.array([self.node_of(position)])

    def _path_lengths(self, cost: np.ndarray, parent: np.ndarray) -> np.ndarray:
        """Metres along the cheapest paths (the costs include the inflation penalty); inf if unreachable."""
        n = len(cost)
        reached = np.isfinite(cost)
        up = np.where(reached & (parent >= 0), parent, np.arange(n))  # the root points at itself
        step = np.hypot(*(self.centres - self.centres[up]).T)
        # pointer jumping: after k rounds each node holds the length of its first 2^k steps
        total, anc = step.copy(), up.copy()
        while not np.array_equal(anc, anc[anc]):  # until every pointer is at its root
            total, anc = total + total[anc], anc[anc]
        return np.where(reached, total, np.inf)

    def route(self, goal: np.ndarray) -> Route:
        """Shortest paths to ``goal`` (m), computed once per goal and kept for the next episodes."""
        key = (round(float(goal[0]), 6), round(float(goal[1]), 6))
        if key in self._routes:
            self._routes.move_to_end(key)
            return self._routes[key]
        source = self.node_of(np.asarray(goal, np.float64))
        cost, parent = dijkstra(self.graph, directed=False, indices=source, return_predecessors=True)
        # float32 / int32 halve a route's memory (~0.15 MB on an SDD scene); metres stay exact to 1e-5
        lengths = self._path_lengths(cost, parent).astype(np.float32)
        route = Route(self, np.asarray(goal, np.float64), lengths, parent.astype(np.int32))
        self._routes[key] = route
        if len(self._routes) > self.max_routes:
            self._routes.popitem(last=False)
        return route
