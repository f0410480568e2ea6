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
import math
import re
from pathlib import Path

import numpy as np
import yaml

from predictors.data.errors import DataFormatError, DataNotFoundError, read_text
from predictors.data.images import image_size, read_image, read_label_map
from predictors.data.root import require_folder
from predictors.data.scene import AGENT_CLASSES, SEMANTIC_CLASSES, Scene, Track

SDD_FPS = 30.0
ANNOTATION_FORMAT = (
    '10 space-separated fields: track_id xmin ymin xmax ymax frame lost occluded generated "Label" '
    f"with integer fields and Label one of {', '.join(AGENT_CLASSES)}"
)
_INT_LIMIT = 2**53  # integers above this are not exact in float64 (the fast parser's type)
_LABEL_RE = re.compile(rb'"([^"\n]*)"[ \t\r]*$', re.MULTILINE)
#: An integer as numpy's parser reads one (Python's int() also takes '1_000' and non-ASCII digits).
_INT_RE = re.compile(r"[+-]?[0-9]+", re.ASCII)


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
SCALES_FORMAT = "<scene>: <videoN>: {scale: <metres per pixel, a positive number>, certainty: ...}"


def load_scales(root: Path) -> dict[str, float]:
    """Metres per pixel per video id from ``sdd/estimated_scales.yaml``."""
    path = require_folder(root, "sdd") / "estimated_scales.yaml"
    if not path.is_file():
        raise DataNotFoundError(f"{path} is missing: SDD needs it for metres per pixel")
    text = read_text(path, what="UTF-8 YAML")
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        message, line = _yaml_error(text, exc)
        raise DataFormatError(path, f"not valid YAML: {message}", line=line, expected=SCALES_FORMAT) from None
    return parse_scales(path, text, raw)


def _yaml_error(text: str, exc: yaml.YAMLError) -> tuple[str, int | None]:
    """One sentence for a PyYAML error (whose own message spans several lines) and its 1-based line."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        parts = [p for p in (exc.problem, exc.context) if p]
        message = ", ".join(parts) if parts else type(exc).__name__
        if mark is not None:
            message += f" at column {mark.column + 1}"
        line = None if mark is None else mark.line + 1
    elif isinstance(exc, yaml.reader.ReaderError):
        char = exc.character if isinstance(exc.character, int) else ord(exc.character[:1] or "\0")
        message = f"unacceptable character #x{char:04x} ({exc.reason})"
        line = text.count("\n", 0, exc.position) + 1
    else:
        message, line = str(exc), None
    return " ".join(message.split()), line


def parse_scales(path: Path, text: str, raw: object) -> dict[str, float]:
    """Check the ``scene -> videoN -> {scale}`` structure of a loaded scales YAML and flatten it."""

    def fail(message: str, keys: tuple = ()) -> DataFormatError:
        return DataFormatError(path, message, line=_yaml_key_line(text, keys), expected=SCALES_FORMAT)

    if raw is None:
        raise fail("empty file: no scenes")
    if not isinstance(raw, dict):
        raise fail(f"top level is a {type(raw).__name__}, not a mapping of scenes")
    scales: dict[str, float] = {}
    for scene, videos in raw.items():
        if not isinstance(videos, dict):
            raise fail(f"scene {scene!r} maps to {videos!r}, not to its videos", (scene,))
        for video, entry in videos.items():
            key = f"{scene}/{video}"
            if not (isinstance(video, str) and re.fullmatch(r"video\d+", video)):
                raise fail(f"{scene}: key {video!r} is not a video name", (scene, video))
            if not isinstance(entry, dict) or "scale" not in entry:
                raise fail(f"{key} has no 'scale' entry (found {entry!r})", (scene, video))
            value = entry["scale"]
            try:
                if isinstance(value, bool):
                    raise TypeError
                value = float(value)
            except (TypeError, ValueError):
                raise fail(
                    f"{key} scale {entry['scale']!r} is not a number", (scene, video, "scale")
                ) from None
            if not (math.isfinite(value) and value > 0):
                raise fail(f"{key} scale {value} is not a positive finite number", (scene, video, "scale"))
            scales[key] = value
    return scales


def _yaml_key_line(text: str, keys: tuple) -> int | None:
    """1-based line of the nested mapping key ``keys`` in a YAML text (None if not found)."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return None
    line = None
    for key in keys:
        if not isinstance(node, yaml.MappingNode):
            break
        for k, v in node.value:
            if k.value == str(key):
                line, node = k.start_mark.line + 1, v
                break
        else:
            break
    return line


def load_h_ratios(path: Path) -> dict[str, float]:
    """Version-A metres-per-pixel ratios from an ``H_SDD.txt`` table, keyed ``gates_2``."""
    ratios: dict[str, float] = {}
    lines = read_text(path, what="a UTF-8 tab-separated table").splitlines()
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
            ratio = float(cols[i_ratio])
        except ValueError:
            raise DataFormatError(path, f"Ratio {cols[i_ratio]!r} is not a number", line=n) from None
        if not (math.isfinite(ratio) and ratio > 0):
            raise DataFormatError(path, f"Ratio {cols[i_ratio]!r} is not a positive finite number", line=n)
        ratios[cols[i_file].strip().removesuffix(".jpg")] = ratio
    return ratios


# --------------------------------------------------------------------------- annotations
def read_annotations(path: Path) -> dict[str, np.ndarray]:
    """Parse an ``annotations.txt`` into columns (track_id, box, frame, lost, occluded, generated, label).

    ``label`` is an index into ``AGENT_CLASSES``. The fast path is numpy's C parser; when it
    fails, a line-by-line pass finds the first bad line and names it.
    """
    if path.is_dir():
        raise DataFormatError(path, "is a folder, not a file", expected=ANNOTATION_FORMAT)
    data = path.read_bytes()
    if not data.strip():
        raise DataFormatError(path, "empty file: no annotation rows", line=1, expected=ANNOTATION_FORMAT)
    try:
        numeric = np.loadtxt(io.BytesIO(data), usecols=range(9), dtype=np.float64, ndmin=2, comments=None)
        labels = _LABEL_RE.findall(data)
        n_lines = sum(1 for line in data.splitlines() if line.strip())
        if len(labels) != numeric.shape[0] or numeric.shape[0] != n_lines:
            raise ValueError("label count")
        codes = _label_codes(labels)
        if not np.array_equal(numeric, np.round(numeric)) or np.abs(numeric).max() >= _INT_LIMIT:
            raise ValueError("non-integer or out of range")  # inf, nan, 1.5, 1e30
    except (ValueError, KeyError) as exc:
        _raise_first_bad_line(path, data)
        # Only when the slow pass finds nothing the fast one refused (not expected): still name the file.
        raise DataFormatError(path, f"could not be parsed ({exc})", expected=ANNOTATION_FORMAT) from None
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
    for name in ("track_id", "frame"):
        bad = np.flatnonzero(out[name] < 0)
        if bad.size:
            line = _data_line_number(data, int(bad[0]))
            raise DataFormatError(
                path, f"{name} {out[name][bad[0]]} is negative", line=line, expected=f"{name} >= 0"
            )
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


def _file_line(path: Path, row: int) -> int | None:
    """1-based line of ``path`` holding annotation row ``row`` (None if the file cannot be read)."""
    try:
        return _data_line_number(path.read_bytes(), row)
    except OSError:
        return None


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
            if not _INT_RE.fullmatch(value):
                raise DataFormatError(
                    path, f"{name} {value!r} is not an integer", line=n, expected=ANNOTATION_FORMAT
                )
            number = int(value)
            if abs(number) >= _INT_LIMIT:
                raise DataFormatError(
                    path, f"{name} {value} is out of range", line=n, expected=ANNOTATION_FORMAT
                )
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
    source_row = np.flatnonzero(keep)[order]  # row of ``columns`` behind each sorted row
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ends = np.r_[starts[1:], tid.size]
    tracks = []
    for s, e in zip(starts, ends, strict=True):
        f = frame[s:e]
        if f.size > 1 and np.any(np.diff(f) == 0):
            i = int(np.flatnonzero(np.diff(f) == 0)[0])
            rows = sorted(int(r) for r in source_row[s + i : s + i + 2])
            raise DataFormatError(
                path,
                f"track {int(tid[s])} has two rows for frame {int(f[i])} (the other on line "
                f"{_file_line(path, rows[0])})",
                line=_file_line(path, rows[1]),
                expected="one row per track and frame",
            )
        if np.any(label[s:e] != label[s]):
            rows = source_row[s:e]
            first = int(np.argmin(rows))  # the track's first row in the file
            other = np.flatnonzero(label[s:e] != label[s + first])
            k = int(other[np.argmin(rows[other])])  # its first row in the file with another label
            raise DataFormatError(
                path,
                f"track {int(tid[s])} changes label: {AGENT_CLASSES[int(label[s + k])]} here, "
                f"{AGENT_CLASSES[int(label[s + first])]} on line {_file_line(path, int(rows[first]))}",
                line=_file_line(path, int(rows[k])),
                expected="one label per track",
            )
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
    if ann.is_dir():
        raise DataFormatError(ann, "is a folder, not a file", expected=ANNOTATION_FORMAT)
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
