"""A simulated range scan of the static obstacles around the robot (the observation's ``obstacles`` key).

Obstacle polygons and the scene bounds are rasterised once per scene into an occupancy grid,
padded with occupied cells beyond the bounds. Each ray is sampled every grid cell; the samples'
flat grid offsets from the robot's cell are precomputed, so a scan is one gather and an argmax
(a few microseconds; 16 pymunk segment queries cost ~100 us). The robot position is snapped to
its grid cell, so ranges carry up to one cell (``resolution``) of error.
"""

from __future__ import annotations

import cv2
import numpy as np


class RangeScanner:
    """Ranges (m, from the robot's surface) along ``n_rays`` directions to static obstacles or walls."""

    def __init__(
        self,
        obstacles: list[np.ndarray],
        extent_m: tuple[float, float],
        n_rays: int = 16,
        max_range: float = 5.0,
        resolution: float = 0.1,
        robot_radius: float = 0.3,
    ):
        self.n_rays = int(n_rays)
        self.max_range = float(max_range)
        self.resolution = float(resolution)
        self.robot_radius = float(robot_radius)
        reach = self.robot_radius + self.max_range
        self.pad = int(np.ceil(reach / resolution)) + 1
        w, h = extent_m
        cols, rows = int(np.ceil(w / resolution)), int(np.ceil(h / resolution))
        grid = np.ones((rows + 2 * self.pad, cols + 2 * self.pad), np.uint8)
        inner = np.zeros((rows, cols), np.uint8)
        for poly in obstacles:
            pts = np.round(np.asarray(poly) / resolution - 0.5).astype(np.int32)
            cv2.fillPoly(inner, [pts], 1)
        grid[self.pad : self.pad + rows, self.pad : self.pad + cols] = inner
        self.grid = grid.astype(bool)
        self._flat = self.grid.reshape(-1)
        self._shape = (rows, cols)
        self._dist = np.arange(self.robot_radius, reach + 1e-9, resolution)
        self._angles = np.arange(self.n_rays) * (2 * np.pi / max(self.n_rays, 1))
        self._offsets = self._ray_offsets(0.0)
        self._offsets_heading = 0.0

    def _ray_offsets(self, heading: float) -> np.ndarray:
        ang = self._angles + heading
        dx = np.round(np.cos(ang)[:, None] * self._dist[None, :] / self.resolution).astype(np.int64)
        dy = np.round(np.sin(ang)[:, None] * self._dist[None, :] / self.resolution).astype(np.int64)
        return dy * self.grid.shape[1] + dx

    def scan(self, position: np.ndarray, heading: float = 0.0) -> np.ndarray:
        """(n_rays,) ranges; ray k points at ``heading + 2 pi k / n_rays`` (world angles, y down)."""
        if self.n_rays == 0:
            return np.zeros(0)
        if heading != self._offsets_heading:
            self._offsets = self._ray_offsets(heading)
            self._offsets_heading = heading
        col = min(max(int(position[0] / self.resolution), 0), self._shape[1] - 1) + self.pad
        row = min(max(int(position[1] / self.resolution), 0), self._shape[0] - 1) + self.pad
        hit = self._flat[self._offsets + (row * self.grid.shape[1] + col)]
        first = hit.argmax(axis=1)
        ranges = self._dist[first] - self.robot_radius
        ranges[~hit[np.arange(self.n_rays), first]] = self.max_range
        return np.minimum(ranges, self.max_range)
