"""Reader of the official inD format (levelXdata, Bock et al. 2019) -> one `Scene` per recording.

A dataset folder (``<root>/ind/`` or ``<root>/ind/data/``, as the official zip unpacks) holds per
recording ``XX`` (two digits) ``XX_recordingMeta.csv``, ``XX_tracksMeta.csv``, ``XX_tracks.csv`` and
``XX_background.png``. Columns are looked up by header name, so extra columns and any column order
are accepted.

Frames: inD's local frame is metres with x right and y **up**; the project frame has y down, so
world ``(x, y) = (xCenter, -yCenter)``. The background is the orthophoto downscaled 12x, so
``meters_per_pixel = orthoPxToMeter * 12`` and ``world / meters_per_pixel`` is exactly the official
visualiser's background pixel ``(xCenter / orthoPxToMeter / 12, -yCenter / orthoPxToMeter / 12)``.
Positions outside the image (a few inD tracks start or end beyond its border) are kept as recorded.
``Track.frames`` are the recording's frame numbers at ``fps = frameRate`` (25).

Class mapping (inD ``class`` -> project label; the inD class of every track stays in
``Scene.metadata["ind_class"]``):

    pedestrian -> Pedestrian        bicycle -> Biker
    car, van -> Car                 motorcycle -> Car (motor vehicle on the road at road speeds)
    truck, bus, truck_bus -> Bus

inD v1.0 itself only uses pedestrian, bicycle, car and truck_bus; the other names come from the
levelXdata tools shared with rounD/exiD. Classes are matched case-insensitively.

Semantic map (optional, a project convention: inD ships none): ``<root>/ind_semantic/XX_mask.png``,
else ``<root>/ind_semantic/location<locationId>_mask.png``, a single-channel PNG of the background's
size with the Y-Net label values 0..5. Without one, ``Scene.load_semantic_labels`` is None.

Split used by Y-Net and Goal-SAR: recordings 00-06 test, 07-32 train (`IND_TEST_RECORDINGS`).
"""

from __future__ import annotations

import csv
import io
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from predictors.data.errors import DataFormatError, DataNotFoundError, read_text
from predictors.data.scene import AGENT_CLASSES, Scene, Track

#: The background PNG is the orthophoto downscaled by this factor (drone-dataset-tools, inD).
IND_SCALE_DOWN = 12

#: inD class -> project label (see the module docstring).
IND_CLASS_MAP: dict[str, str] = {
    "pedestrian": "Pedestrian",
    "bicycle": "Biker",
    "motorcycle": "Car",
    "car": "Car",
    "van": "Car",
    "truck": "Bus",
    "bus": "Bus",
    "truck_bus": "Bus",
}

#: The Y-Net / Goal-SAR inD split.
IND_TEST_RECORDINGS: tuple[str, ...] = tuple(f"{i:02d}" for i in range(0, 7))
IND_TRAIN_RECORDINGS: tuple[str, ...] = tuple(f"{i:02d}" for i in range(7, 33))

TRACKS_COLUMNS = ("trackId", "frame", "xCenter", "yCenter")
TRACKS_META_COLUMNS = ("trackId", "class")
RECORDING_META_COLUMNS = ("frameRate", "orthoPxToMeter")

_FILE_KINDS = ("recordingMeta.csv", "tracksMeta.csv", "tracks.csv", "background.png")
_TRACKS_FILE = re.compile(r"^(\d{2})_tracks\.csv$")
_INT_LIMIT = 2**53  # larger integers are not exact in float64 (the parser's type)
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def ind_split(split: str) -> tuple[str, ...]:
    """Recording ids of the Y-Net/Goal-SAR split: "test" (00-06), "train" (07-32) or "all"."""
    splits = {
        "test": IND_TEST_RECORDINGS,
        "train": IND_TRAIN_RECORDINGS,
        "all": IND_TEST_RECORDINGS + IND_TRAIN_RECORDINGS,
    }
    if split not in splits:
        raise ValueError(f"unknown inD split {split!r}; expected one of {', '.join(splits)}")
    return splits[split]


def resolve_ind_folder(path: str | os.PathLike[str]) -> Path:
    """The folder holding the ``XX_*`` files: ``path``, ``path/data``, ``path/ind`` or ``path/ind/data``."""
    base = Path(path).expanduser()
    for candidate in (base, base / "data", base / "ind", base / "ind" / "data"):
        if candidate.is_dir() and any(_TRACKS_FILE.match(p.name) for p in candidate.iterdir()):
            return candidate
    if not base.is_dir():
        raise DataNotFoundError(f"inD folder {base} does not exist")
    present = sorted(p.name for p in base.iterdir())
    raise DataNotFoundError(
        f"no inD recordings (XX_tracks.csv) in {base} or its data/, ind/, ind/data/ sub-folders; "
        f"entries in {base}",
        present,
    )


def list_recordings(folder: str | os.PathLike[str]) -> list[str]:
    """Sorted ids ("00", "01", ...) of the recordings whose four files are all present."""
    folder = resolve_ind_folder(folder)
    names = {p.name for p in folder.iterdir()}
    ids = {m.group(1) for n in names if (m := _TRACKS_FILE.match(n))}
    return sorted(i for i in ids if all(f"{i}_{kind}" in names for kind in _FILE_KINDS))


def load_recording(
    folder: str | os.PathLike[str],
    recording_id: str | int,
    classes: Sequence[str] | str | None = ("pedestrian",),
    semantic_folder: str | os.PathLike[str] | None = None,
) -> Scene:
    """Read recording ``recording_id`` into a `Scene` (metres, y down); ``classes=None`` keeps every class.

    ``classes`` holds inD class names ("pedestrian", "bicycle", ...) and/or project labels
    ("Pedestrian", "Car", ...). ``semantic_folder`` defaults to ``<root>/ind_semantic``.
    """
    folder = resolve_ind_folder(folder)
    wanted = _wanted_classes(classes)
    rid = _normalise_id(recording_id, folder)
    paths = {kind: folder / f"{rid}_{kind}" for kind in _FILE_KINDS}
    for path in paths.values():
        if path.is_dir():
            raise DataFormatError(path, "is a folder, not a file", expected=f"inD recording {rid}'s files")
        if not path.is_file():
            raise DataNotFoundError(
                f"inD recording {rid}: {path} is missing; complete recordings in {folder}",
                list_recordings(folder),
            )

    meta = _read_recording_meta(paths["recordingMeta.csv"])
    tracks_meta = _read_tracks_meta(paths["tracksMeta.csv"])
    image_size = _png_size(paths["background.png"])
    tracks = _read_tracks(paths["tracks.csv"], tracks_meta, wanted)

    semantic = _find_semantic_mask(folder, rid, meta.get("locationId"), semantic_folder)
    background = paths["background.png"]
    metadata = dict(meta)
    metadata.update(
        recording_id=rid,
        scale_down_factor=IND_SCALE_DOWN,
        split="test" if rid in IND_TEST_RECORDINGS else "train" if rid in IND_TRAIN_RECORDINGS else None,
        classes=None if wanted is None else sorted(wanted),
        ind_class={tid: row["class"] for tid, row in tracks_meta.items()},
        tracks_meta=tracks_meta,
        background=str(background),
        semantic_mask=None if semantic is None else str(semantic),
    )
    return Scene(
        scene_id=f"ind:{rid}",
        dataset="ind",
        fps=float(meta["frameRate"]),
        meters_per_pixel=float(meta["orthoPxToMeter"]) * IND_SCALE_DOWN,
        tracks=tracks,
        image_size=image_size,
        load_reference_image=lambda: _imread(background, cv2.IMREAD_COLOR),
        load_semantic_labels=None if semantic is None else (lambda: _imread(semantic, cv2.IMREAD_GRAYSCALE)),
        metadata=metadata,
    )


def load_recordings(
    folder: str | os.PathLike[str],
    recording_ids: Iterable[str | int] | str = "all",
    classes: Sequence[str] | str | None = ("pedestrian",),
) -> list[Scene]:
    """Several recordings: explicit ids, or the present ones of a split ("test", "train", "all")."""
    folder = resolve_ind_folder(folder)
    if isinstance(recording_ids, str):
        present = set(list_recordings(folder))
        ids = [r for r in ind_split(recording_ids) if r in present]
        if not ids:
            raise DataNotFoundError(f"no recording of the inD {recording_ids} split in {folder}", present)
    else:
        ids = list(recording_ids)
    return [load_recording(folder, r, classes) for r in ids]


# --------------------------------------------------------------------------------------------- helpers
def _normalise_id(recording_id: str | int, folder: Path) -> str:
    text = str(recording_id).strip()
    if not text.isdigit():
        raise DataNotFoundError(
            f"inD recording id {recording_id!r} is not a number; recordings in {folder}",
            list_recordings(folder),
        )
    return f"{int(text):02d}"


def _wanted_classes(classes: Sequence[str] | str | None) -> frozenset[str] | None:
    if classes is None:
        return None
    if isinstance(classes, str):
        classes = (classes,)
    out: set[str] = set()
    for name in classes:
        # Project labels first: "Bus" means truck, bus and truck_bus, not only inD's "bus".
        if name in AGENT_CLASSES:
            out.update(k for k, v in IND_CLASS_MAP.items() if v == name)
        elif name.lower() in IND_CLASS_MAP:
            out.add(name.lower())
        else:
            raise ValueError(
                f"unknown class {name!r}: expected inD classes ({', '.join(IND_CLASS_MAP)}) "
                f"or project labels ({', '.join(AGENT_CLASSES)})"
            )
    return frozenset(out)


def _convert(text: str) -> int | float | str:
    """A CSV value as int, else float, else the stripped string."""
    text = text.strip()
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _read_csv_rows(
    path: Path, required: Sequence[str], expected: str
) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """(header, [(line number, fields)]) of a small CSV, checking required columns and field counts."""
    text = read_text(path, encoding="utf-8-sig", what="UTF-8 CSV: " + expected)
    reader = csv.reader(io.StringIO(text, newline=""))
    header = [h.strip() for h in next(reader, [])]
    if not header:
        raise DataFormatError(path, "empty file", line=1, expected=expected)
    _check_header(path, header, required, expected)
    rows = list(_checked_rows(reader, header, path, expected))
    return header, rows


def _check_header(path: Path, header: list[str], required: Sequence[str], expected: str) -> None:
    missing = [c for c in required if c not in header]
    if missing:
        raise DataFormatError(path, f"missing column(s) {', '.join(missing)}", line=1, expected=expected)
    duplicated = sorted({c for c in header if header.count(c) > 1 and c in required})
    if duplicated:
        raise DataFormatError(
            path, f"duplicated column(s) {', '.join(duplicated)}", line=1, expected=expected
        )


def _read_recording_meta(path: Path) -> dict[str, int | float | str]:
    expected = "a header and one row with at least " + ", ".join(RECORDING_META_COLUMNS)
    header, rows = _read_csv_rows(path, RECORDING_META_COLUMNS, expected)
    if len(rows) != 1:
        raise DataFormatError(path, f"{len(rows)} data rows", expected=expected)
    line, fields = rows[0]
    meta = {name: _convert(value) for name, value in zip(header, fields, strict=True)}
    for name in RECORDING_META_COLUMNS:
        value = meta[name]
        if not isinstance(value, int | float) or not (np.isfinite(value) and value > 0):
            raise DataFormatError(
                path,
                f"{name} must be a positive number, got {fields[header.index(name)]!r}",
                line=line,
                expected=expected,
            )
    return meta


def _read_tracks_meta(path: Path) -> dict[int, dict[str, int | float | str]]:
    expected = "columns trackId (integer) and class (one of " + ", ".join(IND_CLASS_MAP) + ")"
    header, rows = _read_csv_rows(path, TRACKS_META_COLUMNS, expected)
    out: dict[int, dict[str, int | float | str]] = {}
    for line, fields in rows:
        row = {name: _convert(value) for name, value in zip(header, fields, strict=True)}
        tid = row["trackId"]
        if not isinstance(tid, int):
            raise DataFormatError(
                path,
                f"trackId {fields[header.index('trackId')]!r} is not an integer",
                line=line,
                expected=expected,
            )
        cls = str(row["class"]).strip().lower()
        if cls not in IND_CLASS_MAP:
            raise DataFormatError(
                path, f"unknown class {row['class']!r} of track {tid}", line=line, expected=expected
            )
        if tid in out:
            raise DataFormatError(path, f"track {tid} is listed twice", line=line, expected=expected)
        row["class"] = cls
        out[tid] = row
    return out


def _read_tracks(path: Path, tracks_meta: dict[int, dict], wanted: frozenset[str] | None) -> list[Track]:
    cols = _read_numeric_columns(path, TRACKS_COLUMNS)
    tid, frame, x, y = (cols[c] for c in TRACKS_COLUMNS)
    for name, values in (("trackId", tid), ("frame", frame)):
        bad = np.flatnonzero((values != np.round(values)) | ~(np.abs(values) < _INT_LIMIT))
        if bad.size:
            raise DataFormatError(
                path, f"{name} {float(values[bad[0]]):g} is not an integer", line=_row_line(path, bad[0])
            )
    bad = np.flatnonzero(frame < 0)
    if bad.size:
        raise DataFormatError(
            path, f"frame {frame[bad[0]]:g} is negative", line=_row_line(path, bad[0]), expected="frame >= 0"
        )
    bad = np.flatnonzero(~(np.isfinite(x) & np.isfinite(y)))
    if bad.size:
        raise DataFormatError(path, "xCenter/yCenter is not finite", line=_row_line(path, bad[0]))
    tid = tid.astype(np.int64)
    frame = frame.astype(np.int64)

    known = np.fromiter(tracks_meta, dtype=np.int64, count=len(tracks_meta))
    unknown = np.flatnonzero(~np.isin(tid, known))
    if unknown.size:
        raise DataFormatError(
            path, f"track {tid[unknown[0]]} is not in the tracksMeta file", line=_row_line(path, unknown[0])
        )
    if wanted is not None:
        keep_ids = np.array([t for t, row in tracks_meta.items() if row["class"] in wanted], dtype=np.int64)
        rows = np.flatnonzero(np.isin(tid, keep_ids))
    else:
        rows = np.arange(tid.size)
    # inD stores each track's rows contiguously and in frame order; sorting makes no such assumption.
    order = rows[np.lexsort((frame[rows], tid[rows]))]
    tid, frame = tid[order], frame[order]
    positions = np.column_stack([x[order], -y[order]])
    same = tid[1:] == tid[:-1]
    dup = np.flatnonzero(same & (frame[1:] == frame[:-1]))
    if dup.size:
        raise DataFormatError(
            path,
            f"track {tid[dup[0]]} has frame {frame[dup[0]]} twice",
            line=_row_line(path, order[dup[0] + 1]),
        )
    if tid.size == 0:
        return []
    starts = np.concatenate([[0], np.flatnonzero(~same) + 1])
    ends = np.append(starts[1:], tid.size)
    return [
        Track(int(tid[s]), IND_CLASS_MAP[tracks_meta[int(tid[s])]["class"]], frame[s:e], positions[s:e])
        for s, e in zip(starts, ends, strict=True)
    ]


def _read_numeric_columns(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Named numeric columns of a large CSV, parsed by numpy; any problem is reported with its line."""
    raw = path.read_bytes()
    first = raw.find(b"\n")
    header_line = (raw if first < 0 else raw[:first]).decode("utf-8-sig", errors="replace")
    header = [h.strip() for h in next(csv.reader([header_line]), [])]
    expected = f"{len(header)} comma-separated fields per row as in the header, numeric " + ", ".join(names)
    if not header:
        raise DataFormatError(path, "empty file", line=1, expected="a header naming " + ", ".join(names))
    _check_header(path, header, names, "a header naming " + ", ".join(names))
    body = b"" if first < 0 else raw[first + 1 :]
    n_lines = body.count(b"\n") + (1 if body and not body.endswith(b"\n") else 0)
    # A cheap whole-file count; a mismatch (a row with too few or too many fields, or blank lines) is
    # located by the slow scan, which tolerates blank lines.
    if body.count(b",") != (len(header) - 1) * n_lines:
        _scan_for_error(path, header, names, expected)
    del raw, body
    usecols = [header.index(n) for n in names]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data" for a header-only file
            data = np.loadtxt(
                path,
                delimiter=",",
                skiprows=1,
                usecols=usecols,
                comments=None,
                quotechar='"',
                encoding="utf-8-sig",
                ndmin=2,
                dtype=np.float64,
            )
    except ValueError as err:
        _scan_for_error(path, header, names, expected)
        raise DataFormatError(path, f"could not be parsed: {err}", expected=expected) from err
    return {n: data[:, i] for i, n in enumerate(names)}


def _checked_rows(reader, header: list[str], path: Path, expected: str):
    """(line number, fields) of each non-blank row; a row with the wrong field count is an error."""
    for fields in reader:
        if not fields or all(not x.strip() for x in fields):
            continue
        if len(fields) != len(header):
            raise DataFormatError(
                path,
                f"{len(fields)} fields, the header has {len(header)}",
                line=reader.line_num,
                expected=expected,
            )
        yield reader.line_num, fields


def _scan_for_error(path: Path, header: list[str], names: Sequence[str], expected: str) -> None:
    """Raise a DataFormatError for the first malformed line, if any (slow; only on the error path)."""
    try:
        _scan_lines(path, header, names, expected)
    except UnicodeDecodeError:
        read_text(path, encoding="utf-8-sig", what="UTF-8 CSV")  # raises, naming the line
        raise


def _scan_lines(path: Path, header: list[str], names: Sequence[str], expected: str) -> None:
    idx = [(n, header.index(n)) for n in names]
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        next(reader, None)
        for _, fields in _checked_rows(reader, header, path, expected):
            for name, i in idx:
                try:
                    float(fields[i])
                except ValueError:
                    raise DataFormatError(
                        path,
                        f"column {name}: {fields[i]!r} is not a number",
                        line=reader.line_num,
                        expected=expected,
                    ) from None


def _row_line(path: Path, row: int) -> int:
    """File line number (1-based, header = 1) of data row ``row`` (0-based, blank lines skipped)."""
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        next(reader, None)
        n = -1
        for fields in reader:
            if fields and any(x.strip() for x in fields):
                n += 1
                if n == row:
                    return reader.line_num
    return row + 2


def _png_size(path: Path) -> tuple[int, int]:
    """(height, width) from the PNG header, without decoding the image."""
    with path.open("rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DataFormatError(path, "not a PNG file", expected="a PNG image (the 12x downscaled orthophoto)")
    width = int.from_bytes(head[16:20], "big")
    height = int.from_bytes(head[20:24], "big")
    if width <= 0 or height <= 0:
        raise DataFormatError(path, f"PNG header gives an empty image {width}x{height}")
    return height, width


def _imread(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataFormatError(path, "OpenCV could not decode the image", expected="a readable PNG")
    return img


def _find_semantic_mask(
    folder: Path, rid: str, location_id: object, semantic_folder: str | os.PathLike[str] | None
) -> Path | None:
    if semantic_folder is None:
        # <root>/ind/XX_* or <root>/ind/data/XX_*: the semantic folder sits beside <root>/ind.
        ind_dir = folder.parent if folder.name == "data" and folder.parent.name == "ind" else folder
        semantic_folder = ind_dir.parent / "ind_semantic"
    base = Path(semantic_folder)
    for name in (f"{rid}_mask.png", f"location{location_id}_mask.png"):
        if (base / name).is_file():
            return base / name
    return None
