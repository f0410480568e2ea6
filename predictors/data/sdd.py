"""Stanford Drone Dataset: raw ``annotations.txt`` per video, scales, reference frames, semantic masks.

Layout under the data root (as OpenTraj's ``datasets/SDD`` and the official release unpack)::

    sdd/<scene>/<videoN>/annotations.txt   raw boxes, 10 space-separated columns
    sdd/<scene>/<videoN>/reference.jpg     one frame of the video (pixel frame of the annotations)
    sdd/estimated_scales.yaml              metres per pixel for every <scene>/<videoN>
    sdd/H_SDD.txt                          the measurement table behind the scales ("version A" ratios)
    sdd_semantic/{train,test}_masks/<scene>_<N>_mask.png   Y-Net 6-class label maps

Positions are box centres, converted to metres with the video's scale from
``estimated_scales.yaml``. Rows with ``lost == 1`` are dropped; every class is kept with its label.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import yaml

from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.images import image_size, read_image, read_label_map
from predictors.data.root import require_folder
from predictors.data.scene import AGENT_CLASSES, SEMANTIC_CLASSES, Scene, Track

SDD_FPS = 30.0
ANNOTATION_FORMAT = (
    '10 space-separated fields: track_id xmin ymin xmax ymax frame lost occluded generated "Label" '
    f"with integer fields and Label one of {', '.join(AGENT_CLASSES)}"
)
_LABEL_RE = re.compile(rb'"([^"\n]*)"[ \t\r]*$', re.MULTILINE)


def video_key(video_id: str) -> str:
    """``gates/video2`` -> ``gates_2`` (the key of masks, H_SDD.txt and the processed splits)."""
    scene, video = _split_video_id(video_id)
    return f"{scene}_{video.removeprefix('video')}"


def video_id_from_key(key: str) -> str:
    """``gates_2`` -> ``gates/video2``."""
    scene, _, number = key.rpartition("_")
    if not scene or not number.isdigit():
        raise ValueError(f"not an SDD video key: {key!r} (expected <scene>_<N>, e.g. gates_2)")
    return f"{scene}/video{number}"


def _split_video_id(video_id: str) -> tuple[str, str]:
    parts = video_id.removeprefix("sdd:").strip("/").split("/")
    if len(parts) != 2 or not parts[1].startswith("video"):
        raise ValueError(f"not an SDD video id: {video_id!r} (expected <scene>/video<N>, e.g. gates/video2)")
    return parts[0], parts[1]


def list_videos(root: Path, with_annotations: bool = True) -> list[str]:
    """Video ids (``gates/video2``) under ``root/sdd``, sorted; only annotated ones by default."""
    sdd = require_folder(root, "sdd")
    name = "annotations.txt" if with_annotations else "reference.jpg"
    found = [f"{p.parent.parent.name}/{p.parent.name}" for p in sdd.glob(f"*/video*/{name}")]
    return sorted(found, key=_video_sort_key)


def _video_sort_key(video_id: str) -> tuple[str, int]:
    scene, video = _split_video_id(video_id)
    return scene, int(video.removeprefix("video") or 0)


# --------------------------------------------------------------------------- scales
def load_scales(root: Path) -> dict[str, float]:
    """Metres per pixel per video id from ``sdd/estimated_scales.yaml``."""
    path = require_folder(root, "sdd") / "estimated_scales.yaml"
    if not path.is_file():
        raise DataNotFoundError(f"{path} is missing: SDD needs it for metres per pixel")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DataFormatError(path, f"not valid YAML: {exc}") from None
    scales: dict[str, float] = {}
    if not isinstance(raw, dict):
        raise DataFormatError(
            path, "top level is not a mapping", expected="<scene>: <videoN>: scale: <float>"
        )
    for scene, videos in raw.items():
        for video, entry in (videos or {}).items():
            try:
                value = float(entry["scale"])
            except (TypeError, KeyError, ValueError):
                raise DataFormatError(
                    path, f"{scene}/{video} has no numeric 'scale'", expected="scale: <metres per pixel>"
                ) from None
            if not value > 0:
                raise DataFormatError(path, f"{scene}/{video} scale {value} is not positive")
            scales[f"{scene}/{video}"] = value
    return scales


def load_h_ratios(path: Path) -> dict[str, float]:
    """Version-A metres-per-pixel ratios from an ``H_SDD.txt`` table, keyed ``gates_2``."""
    ratios: dict[str, float] = {}
    lines = path.read_text().splitlines()
    if not lines:
        raise DataFormatError(path, "empty file", expected="a tab-separated table with a header row")
    header = lines[0].split("\t")
    try:
        i_file, i_version, i_ratio = header.index("File"), header.index("Version"), header.index("Ratio")
    except ValueError:
        raise DataFormatError(path, "header lacks File/Version/Ratio columns", line=1) from None
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cols = line.split("\t")
        if len(cols) <= max(i_file, i_version, i_ratio):
            raise DataFormatError(path, f"{len(cols)} columns", line=n, expected=f"{len(header)} columns")
        if cols[i_version].strip() != "A":
            continue
        try:
            ratios[cols[i_file].strip().removesuffix(".jpg")] = float(cols[i_ratio])
        except ValueError:
            raise DataFormatError(path, f"Ratio {cols[i_ratio]!r} is not a number", line=n) from None
    return ratios


# --------------------------------------------------------------------------- annotations
def read_annotations(path: Path) -> dict[str, np.ndarray]:
    """Parse an ``annotations.txt`` into columns (track_id, box, frame, lost, occluded, generated, label).

    ``label`` is an index into ``AGENT_CLASSES``. The fast path is numpy's C parser; when it
    fails, a line-by-line pass finds the first bad line and names it.
    """
    data = path.read_bytes()
    try:
        numeric = np.loadtxt(io.BytesIO(data), usecols=range(9), dtype=np.float64, ndmin=2, comments=None)
        labels = _LABEL_RE.findall(data)
        n_lines = sum(1 for line in data.splitlines() if line.strip())
        if len(labels) != numeric.shape[0] or numeric.shape[0] != n_lines:
            raise ValueError("label count")
        codes = _label_codes(labels)
        if not np.array_equal(numeric, np.round(numeric)):
            raise ValueError("non-integer")
    except (ValueError, KeyError):
        _raise_first_bad_line(path, data)
        raise  # unreachable unless the slow pass disagrees: re-raise the original error
    cols = numeric.astype(np.int64)
    out = {
        "track_id": cols[:, 0],
        "xmin": cols[:, 1],
        "ymin": cols[:, 2],
        "xmax": cols[:, 3],
        "ymax": cols[:, 4],
        "frame": cols[:, 5],
        "lost": cols[:, 6],
        "occluded": cols[:, 7],
        "generated": cols[:, 8],
        "label": codes,
    }
    for flag in ("lost", "occluded", "generated"):
        bad = np.flatnonzero((out[flag] != 0) & (out[flag] != 1))
        if bad.size:
            line = _data_line_number(data, int(bad[0]))
            raise DataFormatError(path, f"{flag} = {out[flag][bad[0]]}", line=line, expected="0 or 1")
    return out


_LABEL_CODE = {name.encode(): i for i, name in enumerate(AGENT_CLASSES)}


def _label_codes(labels: list[bytes]) -> np.ndarray:
    uniq, inverse = np.unique(np.array(labels, dtype=object).astype(bytes), return_inverse=True)
    lut = np.array([_LABEL_CODE[u] for u in uniq], dtype=np.int8)  # KeyError on an unknown label
    return lut[inverse]


def _data_line_number(data: bytes, row: int) -> int:
    """1-based file line of the ``row``-th non-empty line."""
    seen = -1
    for n, line in enumerate(data.splitlines(), start=1):
        if line.strip():
            seen += 1
            if seen == row:
                return n
    return n


def _raise_first_bad_line(path: Path, data: bytes) -> None:
    for n, raw in enumerate(data.splitlines(), start=1):
        line = raw.decode("utf-8", errors="replace").strip()
        if not line:
            continue
        fields = line.split(" ")
        if len(fields) != 10:
            raise DataFormatError(
                path, f"{len(fields)} fields in {line[:80]!r}", line=n, expected=ANNOTATION_FORMAT
            )
        for name, value in zip(
            ("track_id", "xmin", "ymin", "xmax", "ymax", "frame", "lost", "occluded", "generated"),
            fields[:9],
            strict=True,
        ):
            try:
                int(value)
            except ValueError:
                raise DataFormatError(
                    path, f"{name} {value!r} is not an integer", line=n, expected=ANNOTATION_FORMAT
                ) from None
        label = fields[9]
        if not (label.startswith('"') and label.endswith('"')) or label.strip('"') not in AGENT_CLASSES:
            raise DataFormatError(path, f"unknown label {label}", line=n, expected=ANNOTATION_FORMAT)


def tracks_from_annotations(columns: dict[str, np.ndarray], scale: float, path: Path) -> list[Track]:
    """Drop lost rows, take box centres in metres, group rows into per-agent tracks sorted by frame."""
    keep = columns["lost"] == 0
    tid = columns["track_id"][keep]
    frame = columns["frame"][keep]
    label = columns["label"][keep]
    cx = (columns["xmin"][keep] + columns["xmax"][keep]) * 0.5
    cy = (columns["ymin"][keep] + columns["ymax"][keep]) * 0.5
    order = np.lexsort((frame, tid))
    tid, frame, label = tid[order], frame[order], label[order]
    pos = np.stack([cx[order], cy[order]], axis=1) * scale
    if tid.size == 0:
        return []
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ends = np.r_[starts[1:], tid.size]
    tracks = []
    for s, e in zip(starts, ends, strict=True):
        f = frame[s:e]
        if f.size > 1 and np.any(np.diff(f) == 0):
            dup = int(f[np.flatnonzero(np.diff(f) == 0)[0]])
            raise DataFormatError(path, f"track {int(tid[s])} has two rows for frame {dup}")
        labels_here = np.unique(label[s:e])
        if labels_here.size != 1:
            names = [AGENT_CLASSES[i] for i in labels_here]
            raise DataFormatError(path, f"track {int(tid[s])} changes label: {names}")
        tracks.append(Track(int(tid[s]), AGENT_CLASSES[int(label[s])], f.copy(), pos[s:e].copy()))
    return tracks


# --------------------------------------------------------------------------- masks
def semantic_mask_path(root: Path, video_id: str) -> Path | None:
    """The Y-Net mask of a video, in ``train_masks`` or ``test_masks``; None if absent."""
    folder = root / "sdd_semantic"
    key = video_key(video_id)
    for sub in ("train_masks", "test_masks"):
        path = folder / sub / f"{key}_mask.png"
        if path.is_file():
            return path
    return None


def read_semantic_mask(path: Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) uint8 labels in 0..5; checks the size against the reference image."""
    labels = read_label_map(path)
    if expected_size is not None and labels.shape != tuple(expected_size):
        raise DataFormatError(
            path,
            f"mask is {labels.shape[1]}x{labels.shape[0]} px but the reference image is "
            f"{expected_size[1]}x{expected_size[0]} px",
            expected="a mask the size of its reference.jpg",
        )
    if labels.size and labels.max() >= len(SEMANTIC_CLASSES):
        raise DataFormatError(path, f"label value {int(labels.max())}", expected="values 0..5")
    return labels


# --------------------------------------------------------------------------- scene
def load_scene(root: Path, video_id: str, scales: dict[str, float] | None = None) -> Scene:
    """Read one SDD video (``gates/video2`` or ``sdd:gates/video2``) into a `Scene` in metres."""
    scene_name, video = _split_video_id(video_id)
    vid = f"{scene_name}/{video}"
    folder = require_folder(root, "sdd") / scene_name / video
    ann = folder / "annotations.txt"
    if not ann.is_file():
        raise DataNotFoundError(f"SDD video {vid!r} has no annotations at {ann}", list_videos(root))
    scales = load_scales(root) if scales is None else scales
    if vid not in scales:
        raise DataNotFoundError(f"no metres-per-pixel scale for {vid} in estimated_scales.yaml", scales)
    scale = scales[vid]
    tracks = tracks_from_annotations(read_annotations(ann), scale, ann)
    ref = folder / "reference.jpg"
    if not ref.is_file():
        raise DataNotFoundError(f"{ref} is missing: SDD scenes need their reference frame")
    size = image_size(ref)
    mask = semantic_mask_path(root, vid)
    return Scene(
        scene_id=f"sdd:{vid}",
        dataset="sdd",
        fps=SDD_FPS,
        meters_per_pixel=scale,
        tracks=tracks,
        image_size=size,
        load_reference_image=lambda: read_image(ref),
        load_semantic_labels=None if mask is None else (lambda: read_semantic_mask(mask, size)),
        metadata={"annotations": str(ann), "reference_image": str(ref), "semantic_mask": str(mask or "")},
    )
