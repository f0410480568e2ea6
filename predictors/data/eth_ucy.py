"""Reader of the Social-GAN text copy of ETH/UCY (``<root>/eth_ucy/sgan_format_socialimplicit``) -> `Scene`.

Each ``all_data/<scene>.txt`` (and ``train/<scene>_train.txt``, ``val/<scene>_val.txt``) holds
whitespace-separated rows ``frame ped_id x y``: metres, frame numbers stepping by 10 (2.5 fps).

Choices, since this copy has no reference image aligned with these coordinates:

* Time: ``Track.frames = frame // 10`` at ``fps = 2.5``, so consecutive annotations are consecutive
  frames (the windowing splits tracks where frames are not consecutive). ``frame * 10`` is the file's
  frame number; windows can be cut at 2.5 fps (the literature's 8 + 12 protocol), not at 1 fps.
* Space: no flip; world = file (x, y) - ``metadata["origin_m"]``, where the origin is the data's
  minimum minus a 1 m margin, so every point lies on a synthetic canvas of 0.1 m per pixel that
  spans the data plus 1 m on each side (``image_size``). Displacement errors are unchanged by
  the shift; add ``origin_m`` back to compare positions with the files.
* Every agent is labelled "Pedestrian".

Leave-one-scene-out folds (`ETH_UCY_FOLDS`, as in Social-GAN / Social-Implicit): test = the held-out
scenes' ``all_data`` files; train / val = every other scene's ``_train`` / ``_val`` file.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from predictors.data.errors import DataFormatError, DataNotFoundError, read_text
from predictors.data.scene import PEDESTRIAN, Scene, Track
from predictors.data.windows import MAX_COORDINATE_M

SGAN_FOLDER = "sgan_format_socialimplicit"
ETH_UCY_FPS = 2.5
FRAME_STEP = 10  # file frame numbers per annotation step
CANVAS_METERS_PER_PIXEL = 0.1
CANVAS_MARGIN_M = 1.0

#: Held-out (test) scenes of each leave-one-scene-out fold.
ETH_UCY_FOLDS: dict[str, tuple[str, ...]] = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",),
    "zara2": ("crowds_zara02",),
}

_PARTS = {"all": ("all_data", ""), "train": ("train", "_train"), "val": ("val", "_val")}
_INT_LIMIT = 2**53  # larger integers are not exact in float64
_EXPECTED = (
    "4 whitespace-separated numbers per line: frame ped_id x y (frame a multiple of 10, x y in metres)"
)


def resolve_sgan_folder(path: str | os.PathLike[str]) -> Path:
    """The folder holding ``all_data/``: ``path`` or its ``<SGAN_FOLDER>`` or ``eth_ucy/<SGAN_FOLDER>``."""
    base = Path(path).expanduser()
    for candidate in (base, base / SGAN_FOLDER, base / "eth_ucy" / SGAN_FOLDER):
        if (candidate / "all_data").is_dir():
            return candidate
    present = sorted(p.name for p in base.iterdir()) if base.is_dir() else []
    raise DataNotFoundError(
        f"no ETH/UCY Social-GAN copy (all_data/) in {base}, {base / SGAN_FOLDER} or "
        f"{base / 'eth_ucy' / SGAN_FOLDER}; entries in {base}",
        present,
    )


def list_scenes(folder: str | os.PathLike[str], part: str = "all") -> list[str]:
    """Scene names ("biwi_eth", ...) that have a file for ``part`` ("all", "train" or "val")."""
    sub, suffix = _part(part)
    root = resolve_sgan_folder(folder) / sub
    if not root.is_dir():
        return []
    names = (p.stem for p in root.glob("*.txt"))
    return sorted(n[: len(n) - len(suffix)] for n in names if n.endswith(suffix))


def load_scene(folder: str | os.PathLike[str], scene: str, part: str = "all") -> Scene:
    """Read one scene's file for ``part`` into a `Scene` (see the module docstring for the frame)."""
    sub, suffix = _part(part)
    path = resolve_sgan_folder(folder) / sub / f"{scene}{suffix}.txt"
    if not path.is_file():
        raise DataNotFoundError(
            f"{path} is missing; ETH/UCY scenes with a {part!r} file", list_scenes(folder, part)
        )
    frames, ids, xy = _read_rows(path)
    if frames.size:
        origin = np.floor(xy.min(axis=0)) - CANVAS_MARGIN_M
        span = xy.max(axis=0) - origin + CANVAS_MARGIN_M
    else:
        origin, span = np.zeros(2), np.full(2, 2 * CANVAS_MARGIN_M)
    world = xy - origin
    order = np.lexsort((frames, ids))
    frames, ids, world = frames[order], ids[order], world[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if ids.size else np.zeros(0, np.int64)
    ends = np.append(starts[1:], ids.size)
    tracks = [
        Track(int(ids[s]), PEDESTRIAN, frames[s:e], world[s:e]) for s, e in zip(starts, ends, strict=True)
    ]
    width, height = (math.ceil(v / CANVAS_METERS_PER_PIXEL - 1e-9) for v in span)
    return Scene(
        scene_id=f"eth-ucy:{scene}" + ("" if part == "all" else f":{part}"),
        dataset="eth-ucy",
        fps=ETH_UCY_FPS,
        meters_per_pixel=CANVAS_METERS_PER_PIXEL,
        tracks=tracks,
        image_size=(height, width),
        metadata={
            "scene": scene,
            "part": part,
            "file": str(path),
            "origin_m": (float(origin[0]), float(origin[1])),
            "frame_step": FRAME_STEP,
            "rows": int(frames.size),
            "synthetic_canvas": True,
        },
    )


def load_fold(folder: str | os.PathLike[str], fold: str, part: str) -> list[Scene]:
    """Scenes of a leave-one-scene-out fold: ``part="test"`` the held-out scenes, "train"/"val" the others."""
    if fold not in ETH_UCY_FOLDS:
        raise ValueError(f"unknown ETH/UCY fold {fold!r}; expected one of {', '.join(ETH_UCY_FOLDS)}")
    if part == "test":
        return [load_scene(folder, s, "all") for s in ETH_UCY_FOLDS[fold]]
    held_out = set(ETH_UCY_FOLDS[fold])
    return [load_scene(folder, s, part) for s in list_scenes(folder, part) if s not in held_out]


def _part(part: str) -> tuple[str, str]:
    if part not in _PARTS:
        raise ValueError(f"unknown ETH/UCY part {part!r}; expected one of {', '.join(_PARTS)}")
    return _PARTS[part]


def _read_rows(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames // 10, ids, (n, 2) xy) of a file, checked line by line (the files are small)."""
    rows: list[tuple[int, int, float, float]] = []
    seen: set[tuple[int, int]] = set()
    text = read_text(path, what="UTF-8 text: " + _EXPECTED)
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 4:
            raise DataFormatError(path, f"{len(fields)} fields", line=line_no, expected=_EXPECTED)
        try:
            frame, pid, x, y = (float(v) for v in fields)
        except ValueError:
            raise DataFormatError(
                path, f"non-numeric field in {line.strip()!r}", line=line_no, expected=_EXPECTED
            ) from None
        if not (frame.is_integer() and pid.is_integer() and math.isfinite(x) and math.isfinite(y)):
            raise DataFormatError(
                path,
                "frame and ped_id must be integers, x and y finite",
                line=line_no,
                expected=_EXPECTED,
            )
        if frame < 0:
            raise DataFormatError(path, f"frame {frame:g} is negative", line=line_no, expected=_EXPECTED)
        if max(abs(x), abs(y)) > MAX_COORDINATE_M:  # 1e308 would overflow the canvas size
            raise DataFormatError(
                path,
                f"coordinate ({x:g}, {y:g}) m is beyond ±{MAX_COORDINATE_M:g} m",
                line=line_no,
                expected=_EXPECTED,
            )
        if frame >= _INT_LIMIT or abs(pid) >= _INT_LIMIT:
            raise DataFormatError(
                path, f"frame {frame:g} / ped_id {pid:g} is out of range", line=line_no, expected=_EXPECTED
            )
        if int(frame) % FRAME_STEP:
            raise DataFormatError(
                path,
                f"frame {int(frame)} is not a multiple of {FRAME_STEP}",
                line=line_no,
                expected=_EXPECTED,
            )
        key = (int(pid), int(frame))
        if key in seen:
            raise DataFormatError(path, f"ped {key[0]} appears twice at frame {key[1]}", line=line_no)
        seen.add(key)
        rows.append((int(frame) // FRAME_STEP, int(pid), x, y))
    if not rows:
        raise DataFormatError(path, "empty file: no rows", line=1, expected=_EXPECTED)
    frames, ids, xs, ys = zip(*rows, strict=True)
    return np.array(frames, np.int64), np.array(ids, np.int64), np.column_stack([xs, ys]).astype(np.float64)
