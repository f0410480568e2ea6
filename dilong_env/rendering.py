"""Top-down frames of an episode: a plain `RenderState` snapshot drawn over the scene's image.

The renderer knows nothing about the simulation; the environment fills a `RenderState` (world
frame of `predictors.data.scene`: metres, origin at the reference image's top-left, x right, y
down) and gets an RGB uint8 frame back, gymnasium's ``rgb_array`` convention. The background is
resized and converted to RGB once, so a frame is a copy plus a few vectorised OpenCV calls.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from predictors.atomic import atomic_path
from predictors.data.scene import AGENT_CLASSES

RGB = tuple[int, int, int]

#: Agent colours by class label (RGB); labels outside `AGENT_CLASSES` get `OTHER_COLOUR_RGB`.
CLASS_COLOURS_RGB: dict[str, RGB] = {
    "Pedestrian": (66, 140, 255),
    "Biker": (255, 212, 0),
    "Skater": (186, 85, 255),
    "Cart": (0, 214, 190),
    "Car": (255, 128, 24),
    "Bus": (160, 96, 48),
}
OTHER_COLOUR_RGB: RGB = (200, 200, 200)
ROBOT_COLOUR_RGB: RGB = (255, 40, 160)
GOAL_COLOUR_RGB: RGB = (40, 235, 90)
COLLISION_COLOUR_RGB: RGB = (255, 0, 0)
OBSTACLE_COLOUR_RGB: RGB = (30, 30, 40)
TEXT_COLOUR_RGB: RGB = (240, 240, 240)
PANEL_COLOUR_RGB: RGB = (20, 20, 24)

COLLISION_BORDER_PX = 6  # width of the red frame drawn around a collided frame
_SHIFT = 4  # OpenCV fixed-point bits: sub-pixel positions keep anti-aliased shapes where they belong
_ONE = 1 << _SHIFT
_HORIZON_BUCKETS = 5  # alpha levels along a forecast's horizon
_HORIZON_ALPHA = (0.95, 0.2)  # forecast alpha at its start and at its end
_WEIGHT_TIERS = 3  # alpha levels by sample weight (when weights are given)
_WEIGHT_FLOOR = 0.3  # alpha factor of the least likely tier
_OBSTACLE_ALPHA = 0.35
_PANEL_ALPHA = 0.7
_DILATE = np.ones((3, 3), np.uint8)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.45
_LEGEND_LABELS: tuple[str, ...] = (*AGENT_CLASSES, "Robot")


def _empty_points() -> np.ndarray:
    return np.zeros((0, 2))


@dataclass
class RenderState:
    """What one frame shows, in metres and seconds (world frame of `predictors.data.scene`)."""

    time_s: float = 0.0
    robot_position: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,)
    robot_heading: float = 0.0  # rad, 0 along +x, positive turns towards +y (down the image)
    robot_radius: float = 0.3
    robot_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) m/s
    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,)
    goal_radius: float = 0.5
    agent_positions: np.ndarray = field(default_factory=_empty_points)  # (n, 2)
    agent_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=str))  # (n,) class labels
    agent_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,)
    agent_tails: list[np.ndarray] = field(default_factory=list)  # (k_i, 2) recent positions, oldest first
    forecasts: np.ndarray | None = None  # (m, S, H, 2) sampled future positions
    forecast_owner: np.ndarray | None = None  # (m,) index into the agents of each forecast
    forecast_weights: np.ndarray | None = None  # (m, S) sample weights (any positive scale)
    robot_path: np.ndarray = field(default_factory=_empty_points)  # (k, 2) past robot positions
    obstacles: list[np.ndarray] = field(default_factory=list)  # (k, 2) polygons
    min_distance_m: float = math.inf  # robot-to-nearest-agent clearance shown in the HUD
    collided: bool = False
    info_lines: list[str] = field(default_factory=list)  # extra HUD text


class Renderer:
    """Draws `RenderState`s over a background image resized once to ``width`` pixels."""

    def __init__(self, background: np.ndarray, meters_per_pixel: float, width: int = 800):
        background = np.asarray(background)
        if background.dtype != np.uint8 or background.ndim not in (2, 3):
            raise ValueError(
                f"background must be an (H, W, 3) BGR uint8 image, got {background.dtype} {background.shape}"
            )
        if background.ndim == 2:
            background = cv2.cvtColor(background, cv2.COLOR_GRAY2BGR)
        if background.shape[2] != 3 or min(background.shape[:2]) < 1:
            raise ValueError(f"background must be an (H, W, 3) BGR uint8 image, got {background.shape}")
        if not (meters_per_pixel > 0 and math.isfinite(meters_per_pixel)):
            raise ValueError(f"meters_per_pixel must be positive, got {meters_per_pixel}")
        if width < 16:
            raise ValueError(f"width must be at least 16 pixels, got {width}")
        src_h, src_w = background.shape[:2]
        scale = width / src_w
        height = max(1, round(src_h * scale))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        resized = cv2.resize(background, (width, height), interpolation=interp)
        # Converting once here rather than every frame: every colour below is RGB, and OpenCV's
        # drawing does not care which channel is which.
        self._background = np.ascontiguousarray(cv2.cvtColor(resized, cv2.COLOR_BGR2RGB))
        self._px_per_m = scale / meters_per_pixel
        self._legend = _legend_patch()
        self._obstacle_key: tuple | None = None
        self._obstacle_background = self._background

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames, pixels."""
        h, w = self._background.shape[:2]
        return w, h

    @property
    def pixels_per_meter(self) -> float:
        """Output pixels per world metre."""
        return self._px_per_m

    def to_pixels(self, xy_m: np.ndarray) -> np.ndarray:
        """World metres -> continuous output-pixel coordinates; pixel (i, j) spans [i, i+1) x [j, j+1)."""
        return np.asarray(xy_m, dtype=np.float64) * self._px_per_m

    def _fixed(self, xy_m: np.ndarray) -> np.ndarray:
        """World metres -> OpenCV fixed-point coordinates (its integer points are pixel centres)."""
        w, h = self.size
        limit = 8 * max(w, h)  # far outside the frame still draws the right segment, without overflow
        px = np.clip(self.to_pixels(xy_m) - 0.5, -limit, limit)
        return np.rint(px * _ONE).astype(np.int32)

    def _fixed_many(self, polylines: Sequence[np.ndarray]) -> list[np.ndarray]:
        """`_fixed` of each (k_i, 2) array in one vectorised pass; non-finite points are dropped."""
        arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines]
        if not arrays:
            return []
        flat = np.concatenate(arrays)
        finite = np.isfinite(flat).all(axis=1)
        fixed = self._fixed(np.where(finite[:, None], flat, 0.0))
        cuts = np.cumsum([a.shape[0] for a in arrays])[:-1]
        return [f[k] for f, k in zip(np.split(fixed, cuts), np.split(finite, cuts), strict=True)]

    def _length(self, metres: float, minimum_px: float = 1.0) -> int:
        return round(max(metres * self._px_per_m, minimum_px) * _ONE)

    def render(self, state: RenderState) -> np.ndarray:
        """One (H, W, 3) uint8 RGB frame of ``state``."""
        canvas = self._base(state.obstacles).copy()
        positions = np.asarray(state.agent_positions, dtype=np.float64).reshape(-1, 2)
        n = positions.shape[0]
        labels = [str(x) for x in np.asarray(state.agent_labels).reshape(-1)]
        radii = np.asarray(state.agent_radii, dtype=np.float64).reshape(-1)
        if len(labels) != n or radii.shape[0] != n:
            raise ValueError(
                f"{n} agent positions but {len(labels)} labels and {radii.shape[0]} radii; they must match"
            )
        colours = [CLASS_COLOURS_RGB.get(label, OTHER_COLOUR_RGB) for label in labels]

        self._draw_robot_path(canvas, state.robot_path)
        self._draw_goal(canvas, state.goal, state.goal_radius)
        self._draw_tails(canvas, state.agent_tails, colours)
        if state.forecasts is not None:
            self._draw_forecasts(canvas, state, positions, colours)
        self._draw_agents(canvas, positions, radii, colours)
        self._draw_robot(canvas, state)
        if state.collided:
            w, h = self.size
            half = COLLISION_BORDER_PX // 2
            cv2.rectangle(canvas, (half, half), (w - 1 - half, h - 1 - half), COLLISION_COLOUR_RGB, 2 * half)
        self._draw_legend(canvas)
        self._draw_hud(canvas, state)
        return canvas

    # ----------------------------------------------------------------- layers
    def _base(self, obstacles: Sequence[np.ndarray]) -> np.ndarray:
        """The background with the obstacles shaded and outlined (not to be drawn on: copy it)."""
        arrays = [np.ascontiguousarray(p, dtype=np.float64).reshape(-1, 2) for p in obstacles]
        if not arrays:
            return self._background
        # Obstacles rarely change between frames: reuse the shaded background while their coordinates match.
        key = tuple((a.shape[0], a.tobytes()) for a in arrays)
        if self._obstacle_key != key:
            shaded = self._background.copy()
            polys = [p for p in self._fixed_many(arrays) if p.shape[0] >= 2]
            if polys:
                overlay = shaded.copy()
                cv2.fillPoly(overlay, polys, OBSTACLE_COLOUR_RGB, cv2.LINE_AA, _SHIFT)
                cv2.addWeighted(overlay, _OBSTACLE_ALPHA, shaded, 1.0 - _OBSTACLE_ALPHA, 0.0, dst=shaded)
                cv2.polylines(shaded, polys, True, OBSTACLE_COLOUR_RGB, 1, cv2.LINE_AA, _SHIFT)
            self._obstacle_key, self._obstacle_background = key, shaded
        return self._obstacle_background

    def _draw_robot_path(self, canvas: np.ndarray, path: np.ndarray) -> None:
        path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        path = path[np.isfinite(path).all(axis=1)]
        if path.shape[0] >= 2:
            colour = _mix(ROBOT_COLOUR_RGB, (255, 255, 255), 0.3)
            cv2.polylines(canvas, [self._fixed(path)], False, colour, 2, cv2.LINE_AA, _SHIFT)

    def _draw_goal(self, canvas: np.ndarray, goal: np.ndarray, goal_radius: float) -> None:
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        if not np.isfinite(goal).all():
            return
        centre = self._fixed(goal)
        r = self._length(goal_radius, 4.0)
        c = (int(centre[0]), int(centre[1]))
        cv2.circle(canvas, c, r, (0, 0, 0), 4, cv2.LINE_AA, _SHIFT)
        cv2.circle(canvas, c, r, GOAL_COLOUR_RGB, 2, cv2.LINE_AA, _SHIFT)
        arm = round(r * 0.6)
        for dx, dy in ((arm, arm), (arm, -arm)):
            p0, p1 = (c[0] - dx, c[1] - dy), (c[0] + dx, c[1] + dy)
            cv2.line(canvas, p0, p1, GOAL_COLOUR_RGB, 2, cv2.LINE_AA, _SHIFT)

    def _draw_tails(self, canvas: np.ndarray, tails: Sequence[np.ndarray], colours: list[RGB]) -> None:
        if not tails:
            return
        if len(tails) != len(colours):
            raise ValueError(
                f"{len(tails)} agent tails for {len(colours)} agents; give one per agent (or none)"
            )
        groups: dict[RGB, list[np.ndarray]] = {}
        for tail, colour in zip(self._fixed_many(tails), colours, strict=True):
            if tail.shape[0] >= 2:
                groups.setdefault(colour, []).append(tail)
        for colour, polys in groups.items():
            cv2.polylines(canvas, polys, False, _mix(colour, (255, 255, 255), 0.45), 2, cv2.LINE_AA, _SHIFT)

    def _draw_forecasts(
        self, canvas: np.ndarray, state: RenderState, positions: np.ndarray, colours: list[RGB]
    ) -> None:
        forecasts = np.asarray(state.forecasts, dtype=np.float64)
        if forecasts.ndim != 4 or forecasts.shape[-1] != 2:
            raise ValueError(f"forecasts must be (m, S, H, 2), got shape {forecasts.shape}")
        m, s, h, _ = forecasts.shape
        if m == 0 or s == 0 or h == 0:
            return
        if state.forecast_owner is None:
            raise ValueError("forecasts need forecast_owner: the agent index of each forecast")
        owner = np.asarray(state.forecast_owner, dtype=np.int64).reshape(-1)
        if owner.shape[0] != m or owner.min() < 0 or owner.max() >= positions.shape[0]:
            raise ValueError(
                f"forecast_owner must hold {m} indices into the {positions.shape[0]} agents, got {owner}"
            )
        origin = np.broadcast_to(positions[owner][:, None, None, :], (m, s, 1, 2))
        pts = np.concatenate([origin, forecasts], axis=2).reshape(m * s, h + 1, 2)
        valid = np.isfinite(pts).all(axis=(1, 2))
        if not valid.any():
            return
        fixed = self._fixed(np.where(valid[:, None, None], pts, 0.0))

        if state.forecast_weights is not None:
            weights = np.asarray(state.forecast_weights, dtype=np.float64)
            if weights.shape != (m, s):
                raise ValueError(f"forecast_weights must be (m, S) = {(m, s)}, got shape {weights.shape}")
            weights = np.where(np.isfinite(weights), np.maximum(weights, 0.0), 0.0)
            top = weights.max(axis=1, keepdims=True)
            norm = np.divide(weights, top, out=np.ones_like(weights), where=top > 0).reshape(-1)
            tier = np.clip(np.ceil(norm * _WEIGHT_TIERS).astype(np.int64) - 1, 0, _WEIGHT_TIERS - 1)
            tier_factor = np.linspace(_WEIGHT_FLOOR, 1.0, _WEIGHT_TIERS)
        else:
            tier = np.zeros(m * s, dtype=np.int64)
            tier_factor = np.ones(1)
        buckets = min(_HORIZON_BUCKETS, h)
        edges = np.rint(np.linspace(0, h, buckets + 1)).astype(np.int64)
        horizon_alpha = np.linspace(*_HORIZON_ALPHA, buckets)
        # Faint to strong, so that where samples cross the stronger one's alpha wins.
        levels = sorted(
            (horizon_alpha[b] * tier_factor[t], b, t) for b in range(buckets) for t in range(len(tier_factor))
        )

        # Coverage and colour are drawn apart: the anti-aliased alpha mask says where and how strongly;
        # the colour is solid or, for several owner colours, a cheap 8-connected layer dilated by one
        # pixel to cover the mask's anti-aliased fringe.
        fh, fw = canvas.shape[:2]
        alpha = np.zeros((fh, fw), dtype=np.uint8)
        by_tier = [fixed[valid & (tier == t)] for t in range(len(tier_factor))]
        for a, b, t in levels:
            if by_tier[t].shape[0]:
                # Segment j joins points j and j+1: bucket b needs points edges[b] .. edges[b+1].
                polys = by_tier[t][:, edges[b] : edges[b + 1] + 1]
                cv2.polylines(alpha, polys, False, round(255 * a), 1, cv2.LINE_AA, _SHIFT)
        sample_owner = np.repeat(owner, s)
        palette = list(dict.fromkeys(colours[i] for i in np.unique(sample_owner[valid])))

        corners = fixed[valid].reshape(-1, 2) >> _SHIFT
        x0, y0 = np.clip(corners.min(axis=0) - 2, 0, [fw, fh])
        x1, y1 = np.clip(corners.max(axis=0) + 3, 0, [fw, fh])
        if x1 <= x0 or y1 <= y0:
            return
        roi = canvas[y0:y1, x0:x1]
        alpha_roi = alpha[y0:y1, x0:x1]
        if len(palette) == 1:
            colour_roi = np.empty_like(roi)
            colour_roi[:] = palette[0]
        else:
            # Palette indices, not colours, are dilated: a channel-wise max of two colours would mix them.
            index = np.zeros((fh, fw), dtype=np.uint8)
            for k, colour in enumerate(palette, start=1):
                members = [i for i, c in enumerate(colours) if c == colour]
                sel = valid & np.isin(sample_owner, members)
                cv2.polylines(index, fixed[sel], False, k, 1, cv2.LINE_8, _SHIFT)
            index_roi = index[y0:y1, x0:x1]
            # Only empty pixels take a neighbour's index; a line's own pixels keep its colour.
            np.copyto(index_roi, cv2.dilate(index_roi, _DILATE), where=index_roi == 0)
            lut = np.zeros((3, 256), dtype=np.uint8)
            lut[:, 1 : len(palette) + 1] = np.array(palette, dtype=np.uint8).T
            colour_roi = cv2.merge([cv2.LUT(index_roi, lut[c]) for c in range(3)])
            # The two rasterisers disagree on a few pixels where lines leave the frame; those pixels
            # have no colour, so they get no alpha.
            alpha_roi = cv2.bitwise_and(alpha_roi, alpha_roi, mask=index_roi)
        # Integer compositing, roi * (1 - a) + colour * a: half the time of cv2.blendLinear's float path.
        a3 = cv2.merge([alpha_roi] * 3)
        keep = cv2.multiply(roi, cv2.bitwise_not(a3), scale=1.0 / 255.0)
        cv2.add(keep, cv2.multiply(colour_roi, a3, scale=1.0 / 255.0), dst=roi)

    def _draw_agents(
        self, canvas: np.ndarray, positions: np.ndarray, radii: np.ndarray, colours: list[RGB]
    ) -> None:
        fixed = self._fixed(positions)
        for (x, y), r, colour, ok in zip(
            fixed, radii, colours, np.isfinite(positions).all(axis=1), strict=True
        ):
            if not ok:
                continue
            rr = self._length(float(r), 2.5)
            cv2.circle(canvas, (int(x), int(y)), rr, colour, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(canvas, (int(x), int(y)), rr, (15, 15, 15), 1, cv2.LINE_AA, _SHIFT)

    def _draw_robot(self, canvas: np.ndarray, state: RenderState) -> None:
        pos = np.asarray(state.robot_position, dtype=np.float64).reshape(2)
        if not np.isfinite(pos).all():
            return
        x, y = (int(v) for v in self._fixed(pos))
        r = self._length(state.robot_radius, 3.5)
        cv2.circle(canvas, (x, y), r, ROBOT_COLOUR_RGB, -1, cv2.LINE_AA, _SHIFT)
        outline = COLLISION_COLOUR_RGB if state.collided else (255, 255, 255)
        cv2.circle(canvas, (x, y), r, outline, 3 if state.collided else 1, cv2.LINE_AA, _SHIFT)
        heading = float(state.robot_heading)
        if math.isfinite(heading):
            tip = (x + round(1.6 * r * math.cos(heading)), y + round(1.6 * r * math.sin(heading)))
            cv2.line(canvas, (x, y), tip, (255, 255, 255), 2, cv2.LINE_AA, _SHIFT)

    def _draw_legend(self, canvas: np.ndarray) -> None:
        ph, pw = self._legend.shape[:2]
        h, w = canvas.shape[:2]
        margin = COLLISION_BORDER_PX + 2
        if pw + margin > w or ph + margin > h:
            return
        roi = canvas[h - margin - ph : h - margin, margin : margin + pw]
        cv2.addWeighted(self._legend, _PANEL_ALPHA, roi, 1.0 - _PANEL_ALPHA, 0.0, dst=roi)

    def _draw_hud(self, canvas: np.ndarray, state: RenderState) -> None:
        speed = float(np.hypot(*np.asarray(state.robot_velocity, dtype=np.float64).reshape(2)))
        dmin = float(state.min_distance_m)
        lines = [
            f"t {float(state.time_s):7.2f} s",
            f"speed {speed:5.2f} m/s",
            f"min dist {dmin:5.2f} m" if math.isfinite(dmin) else "min dist   -- m",
        ]
        if state.collided:
            lines.append("COLLISION")
        lines.extend(str(s) for s in state.info_lines)
        sizes = [cv2.getTextSize(s, _FONT, _FONT_SCALE, 1) for s in lines]
        step = max(sz[0][1] + sz[1] for sz in sizes) + 4
        h, w = canvas.shape[:2]
        margin = COLLISION_BORDER_PX + 2
        box_w = min(max(sz[0][0] for sz in sizes) + 12, w - 2 * margin)
        box_h = min(step * len(lines) + 8, h - 2 * margin)
        if box_w <= 0 or box_h <= 0:
            return
        roi = canvas[margin : margin + box_h, margin : margin + box_w]
        panel = np.empty_like(roi)
        panel[:] = PANEL_COLOUR_RGB
        cv2.addWeighted(panel, _PANEL_ALPHA, roi, 1.0 - _PANEL_ALPHA, 0.0, dst=roi)
        for i, text in enumerate(lines):
            colour = COLLISION_COLOUR_RGB if state.collided and i == 3 else TEXT_COLOUR_RGB
            org = (margin + 6, margin + 4 + step * (i + 1) - 4)
            cv2.putText(canvas, text, org, _FONT, _FONT_SCALE, colour, 1, cv2.LINE_AA)


def _mix(a: RGB, b: RGB, t: float) -> RGB:
    r, g, b_ = (round((1 - t) * x + t * y) for x, y in zip(a, b, strict=True))
    return r, g, b_


def _legend_patch() -> np.ndarray:
    """The class legend on its panel colour, drawn once and blended into every frame."""
    sizes = [cv2.getTextSize(s, _FONT, _FONT_SCALE, 1)[0] for s in _LEGEND_LABELS]
    step = max(sz[1] for sz in sizes) + 7
    width = 26 + max(sz[0] for sz in sizes) + 8
    height = step * len(_LEGEND_LABELS) + 6
    patch = np.empty((height, width, 3), dtype=np.uint8)
    patch[:] = PANEL_COLOUR_RGB
    for i, label in enumerate(_LEGEND_LABELS):
        colour = ROBOT_COLOUR_RGB if label == "Robot" else CLASS_COLOURS_RGB[label]
        cy = 3 + step * i + step // 2
        cv2.circle(patch, (13, cy), 5, colour, -1, cv2.LINE_AA)
        cv2.putText(
            patch, label, (26, cy + sizes[i][1] // 2), _FONT, _FONT_SCALE, TEXT_COLOUR_RGB, 1, cv2.LINE_AA
        )
    return patch


# --------------------------------------------------------------------- files
_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}


class VideoWriter:
    """Writes RGB frames to an .mp4 (mp4v) or .avi (MJPG) file that appears only once complete.

    Frames go to a temp file next to ``path``, renamed onto it on a clean exit. If this OpenCV
    build cannot write mp4v, the video goes to ``path`` with an .avi suffix (MJPG) and a
    `RuntimeWarning` says so; `path` always names the file actually written.
    """

    def __init__(self, path: str | os.PathLike[str], fps: float, size: tuple[int, int]):
        self.path = Path(path)
        if self.path.suffix.lower() not in _CODECS:
            raise ValueError(f"video path must end in .mp4 or .avi, got {self.path}")
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        width, height = (int(v) for v in size)
        if width < 1 or height < 1:
            raise ValueError(f"size must be (width, height) in pixels, got {size}")
        self.fps = float(fps)
        self.size = (width, height)
        self.frames_written = 0
        self._writer: cv2.VideoWriter | None = None
        self._atomic: AbstractContextManager[Path] | None = None

    def __enter__(self) -> VideoWriter:
        if self._writer is not None:
            raise RuntimeError(f"video writer for {self.path} is already open")
        requested = self.path.suffix.lower()
        for suffix in dict.fromkeys((requested, ".avi")):
            target = self.path.with_suffix(suffix)
            atomic = atomic_path(target, suffix=suffix)
            tmp = atomic.__enter__()
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*_CODECS[suffix]), self.fps, self.size)
            if writer.isOpened():
                if suffix != requested:
                    warnings.warn(
                        f"this OpenCV build cannot write {_CODECS[requested]} {requested} video; "
                        f"writing MJPG to {target} instead of {self.path}",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                self.path, self._writer, self._atomic = target, writer, atomic
                return self
            _abort(atomic, RuntimeError(f"cannot open {tmp} for writing"))
        raise RuntimeError(
            f"OpenCV cannot write video to {self.path}: neither mp4v (.mp4) nor MJPG (.avi) is available "
            "in this build"
        )

    def write(self, frame_rgb: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 RGB frame of the writer's size."""
        if self._writer is None:
            raise RuntimeError(
                "VideoWriter is not open: use it as a context manager (with VideoWriter(...) as v)"
            )
        frame = np.asarray(frame_rgb)
        width, height = self.size
        if frame.shape != (height, width, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"frame must be ({height}, {width}, 3) uint8 RGB for this video, "
                f"got {frame.dtype} {frame.shape}"
            )
        self._writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        self.frames_written += 1

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        writer, atomic = self._writer, self._atomic
        self._writer = self._atomic = None
        if writer is None or atomic is None:
            return
        writer.release()
        if exc is not None:
            _abort(atomic, exc)
            return
        if self.frames_written == 0:
            error = ValueError(f"no frame was written to {self.path}; nothing was saved")
            _abort(atomic, error)
            raise error
        atomic.__exit__(None, None, None)


def _abort(atomic: AbstractContextManager[Path], error: BaseException) -> None:
    """Leave an `atomic_path` block as if ``error`` was raised in it: the temp file is removed."""
    atomic.__exit__(type(error), error, error.__traceback__)


def save_png(path: str | os.PathLike[str], frame_rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB frame to a PNG file atomically."""
    frame = np.asarray(frame_rgb)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be (H, W, 3) uint8 RGB, got {frame.dtype} {frame.shape}")
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise OSError(f"OpenCV could not write a PNG to {tmp}")
    return Path(path)
