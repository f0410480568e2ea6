"""Gaussian heatmaps of points on a square grid, pasted from one precomputed template.

Coordinates are crop cells (float): ``x`` is the column, ``y`` the row, the origin is the top-left
corner of the top-left cell, so cell ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)`` and has its
centre at ``(j + 0.5, i + 0.5)``. Callers convert metres to cells before encoding.

Normalisation: Goal-SAR's, a Gaussian with peak 1 (not Y-Net's sum-to-one maps). A peak-1 map is
directly a per-cell Bernoulli target for the sigmoid outputs of the goal module, and observed
heatmap channels and the student's sigmoid predictions (which replace some of them in the
teacher's ``x^TS`` input) then live on the same scale.

The 2D template is separable (a truncated isotropic Gaussian on a square support is the outer
product of two truncated 1D Gaussians), so pasting it at a point equals the outer product of two
1D profiles sliced from a lookup table: no ``exp`` per point, no loop over points.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

Placement = Literal["bilinear", "round"]


class GaussianTemplate:
    """A precomputed peak-1 Gaussian kernel pasted at points of a ``grid x grid`` map.

    ``radius`` (cells) truncates the kernel to a ``(2r+1) x (2r+1)`` square; it defaults to
    ``ceil(4 sigma)`` (where the Gaussian has fallen to 3e-4; Y-Net's 31x31 kernel at sigma 4 px is
    a similar 3.75 sigma). ``placement="bilinear"`` splits a point over the four cells around it
    (weights from its offset to their centres), keeping sub-cell precision; ``"round"`` pastes
    the exact template at the cell containing the point (peak exactly 1 there).
    """

    def __init__(self, sigma_cells: float, radius: int | None = None, placement: Placement = "bilinear"):
        if not (math.isfinite(sigma_cells) and sigma_cells > 0):
            raise ValueError(f"sigma_cells must be positive, got {sigma_cells}")
        if radius is None:
            radius = math.ceil(4.0 * sigma_cells)
        if int(radius) != radius or radius < 0:
            raise ValueError(f"radius must be a non-negative integer, got {radius}")
        if placement not in ("bilinear", "round"):
            raise ValueError(f"placement must be 'bilinear' or 'round', got {placement!r}")
        self.sigma = float(sigma_cells)
        self.radius = int(radius)
        self.placement: Placement = placement
        offsets = torch.arange(-self.radius, self.radius + 1, dtype=torch.float64)
        self.profile = torch.exp(-0.5 * (offsets / self.sigma) ** 2).float()  # (2r+1,) peak 1
        self._tables: dict[tuple[int, torch.device, torch.dtype], torch.Tensor] = {}

    @property
    def kernel(self) -> torch.Tensor:
        """The 2D template, (2r+1, 2r+1), peak 1 at its centre."""
        return self.profile[:, None] * self.profile[None, :]

    def _table(self, grid: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """1D profile indexed by ``offset + grid`` for offsets in [-grid, grid] (zero past the radius)."""
        key = (grid, device, dtype)
        table = self._tables.get(key)
        if table is None:
            table = torch.zeros(2 * grid + 1, dtype=dtype)
            r = min(self.radius, grid)
            table[grid - r : grid + r + 1] = self.profile[self.radius - r : self.radius + r + 1].to(dtype)
            table = table.to(device)
            self._tables[key] = table
        return table

    def encode(self, points: torch.Tensor, grid: int) -> torch.Tensor:
        """Heatmaps (..., G, G) of finite points (..., 2) in cells; off-grid points clamp to the border.

        A point outside the map is moved to the nearest border cell centre (per axis), so a far-off
        goal still marks the edge it lies beyond instead of vanishing.
        """
        if points.shape[-1] != 2:
            raise ValueError(f"points must be (..., 2) cells, got shape {tuple(points.shape)}")
        if int(grid) != grid or grid < 1:
            raise ValueError(f"grid must be a positive integer, got {grid}")
        dtype = points.dtype if points.dtype.is_floating_point else torch.float32
        table = self._table(grid, points.device, dtype)
        cells = torch.arange(grid, device=points.device)
        # continuous coordinate relative to cell centres, clamped onto the centres' range [0, G-1]
        c = (points.to(dtype) - 0.5).clamp(0.0, grid - 1.0)
        if self.placement == "round":
            c0 = torch.floor(c + 0.5).long()
            profiles = table[cells - c0[..., None] + grid]  # (..., 2, G)
        else:
            c0f = torch.floor(c)
            frac = (c - c0f)[..., None]
            idx = cells - c0f.long()[..., None] + grid  # offsets to cell c0 (idx - 1: to cell c0 + 1)
            profiles = table[idx] * (1.0 - frac) + table[idx - 1] * frac
        return profiles[..., 1, :, None] * profiles[..., 0, None, :]
