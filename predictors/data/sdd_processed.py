"""The literature's processed SDD splits: Y-Net long-term windows and TrajNet short-term windows.

- Long term (Y-Net): ``sdd_processed/ynet_pickles_pixels/{train,test}_longterm.csv``, columns
  ``trackId, frame, x, y, sceneId, metaId`` in pixels of the original frame, 35 rows per
  ``metaId`` at 1 fps (frames 30 apart): 5 observed + 30 predicted.
- Short term (TrajNet, SocialVAE copy): ``sdd_processed/ynet_trajnet_split_socialvae_metres/
  {train,test}/<scene>_<N>.txt``, whitespace-separated ``frame id x y`` in metres, 20 rows per id
  at 2.5 fps (frames 12 apart): 8 observed + 12 predicted. Pixels = metres / the video's
  version-A ratio in ``H_SDD.txt``; long-term pixels become metres with the same ratio, so both
  settings round-trip exactly.

Each window's neighbours are the other windows of the same video recorded at the same frames.

Re-cut training windows (`recut_tracks`, a ``stride`` below the windows' length in the training
split's `WindowConfig`): Y-Net cut each track into back-to-back, non-overlapping windows (292 of
the long-term training windows start the frame after another of the same track ends), so the
pieces of one track are stitched back together and cut again every ``stride`` steps: the same
tracks and frames, every start a window could have had (2,872 long-term training windows at a
5 s stride, against 1,120). The test split's windows are never re-cut.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from predictors.data.errors import DataFormatError, DataNotFoundError, read_text
from predictors.data.root import require_folder
from predictors.data.scene import FrameIndex, Track
from predictors.data.sdd import SDD_FPS, load_h_ratios, video_id_from_key
from predictors.data.windows import MAX_COORDINATE_M, WindowConfig, Windows, concatenate, gather_neighbours

LONG_DIR = "ynet_pickles_pixels"
SHORT_DIR = "ynet_trajnet_split_socialvae_metres"
SPLITS = ("train", "test")
_INT_LIMIT = 2**53  # larger integers are not exact in float64


def h_ratio_file(root: Path) -> Path:
    """The H_SDD.txt the ratios are read from: the SocialVAE copy's, else ``sdd/H_SDD.txt``."""
    for path in (root / "sdd_processed" / SHORT_DIR / "H_SDD.txt", root / "sdd" / "H_SDD.txt"):
        if path.exists():
            return path
    raise DataNotFoundError(
        f"no H_SDD.txt under {root}/sdd_processed/{SHORT_DIR} or {root}/sdd: the processed SDD splits need "
        "it for the metres-per-pixel ratio of each video (copy it from the SDD release's H_SDD.txt)"
    )


def h_ratios(root: Path) -> dict[str, float]:
    """Version-A ratios (metres per pixel) keyed ``gates_2``, from the first H_SDD.txt found."""
    return load_h_ratios(h_ratio_file(root))


def available_splits(root: Path, setting: str) -> list[str]:
    """Which of train/test exist for a setting under this data root."""
    base = root / "sdd_processed"
    if setting == "long":
        return [s for s in SPLITS if (base / LONG_DIR / f"{s}_longterm.csv").exists()]
    if setting == "short":
        return [s for s in SPLITS if any((base / SHORT_DIR / s).glob("*.txt"))]
    raise ValueError(f"unknown setting {setting!r}; expected 'long' or 'short'")


def input_files(root: Path, setting: str, split: str) -> list[Path]:
    """The files a processed split is read from (for cache keys)."""
    base = require_folder(root, "sdd_processed")
    if setting == "long":
        files = [base / LONG_DIR / f"{split}_longterm.csv"]
    elif setting == "short":
        files = sorted((base / SHORT_DIR / split).glob("*.txt"))
    else:
        raise ValueError(f"unknown setting {setting!r}; expected 'long' or 'short'")
    files = [f for f in files if f.exists()]  # a folder in a file's place is reported when read
    if not files:
        raise DataNotFoundError(
            f"no SDD {setting}-term {split} split under {base}",
            [f"{setting}/{s}" for s in available_splits(root, setting)],
        )
    return [*files, h_ratio_file(root)]


def read_longterm_csv(path: Path, ratios: dict[str, float], config: WindowConfig) -> Windows:
    """Y-Net long-term windows (pixels) -> `Windows` in metres."""
    text = read_text(path, what="UTF-8 CSV with a header trackId,frame,x,y,sceneId,metaId")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise DataFormatError(
            path, "empty file", expected="a header trackId,frame,x,y,sceneId,metaId"
        ) from None
    need = ("trackId", "frame", "x", "y", "sceneId", "metaId")
    missing = [c for c in need if c not in header]
    if missing:
        raise DataFormatError(path, f"header lacks {missing}", line=1, expected=f"columns {', '.join(need)}")
    col = [header.index(c) for c in need]
    track, frame, xy, scene, meta, line = [], [], [], [], [], []
    for n, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise DataFormatError(
                path, f"{len(row)} fields", line=n, expected=f"{len(header)} comma-separated"
            )
        try:
            values = [float(row[c]) for c in col[:4]] + [float(row[col[5]])]
        except ValueError:
            raise DataFormatError(
                path,
                f"non-numeric field in {row!r}",
                line=n,
                expected="numeric trackId, frame, x, y, metaId",
            ) from None
        for name, value in zip(("trackId", "frame", "metaId"), values[:2] + values[4:], strict=True):
            if not (value.is_integer() and abs(value) < _INT_LIMIT):
                raise DataFormatError(
                    path, f"{name} {value:g} is not an integer", line=n, expected="integer ids and frames"
                )
        track.append(int(values[0]))
        frame.append(int(values[1]))
        xy.append((values[2], values[3]))
        meta.append(int(values[4]))
        scene.append(row[col[4]])
        line.append(n)
    px = np.asarray(xy, np.float64).reshape(-1, 2)
    scene_arr = np.asarray(scene)
    line_arr = np.asarray(line, np.int64)
    scale = _scene_scales(path, scene_arr, ratios, line_arr)
    return rows_to_windows(
        path,
        scene_arr,
        np.asarray(track, np.int64),
        np.asarray(meta, np.int64),
        np.asarray(frame, np.int64),
        px * scale[:, None],
        scale,
        line_arr,
        config,
    )


def read_trajnet_folder(folder: Path, ratios: dict[str, float], config: WindowConfig) -> Windows:
    """TrajNet windows (metres, one txt per video) -> `Windows`."""
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataNotFoundError(f"no TrajNet .txt files in {folder}")
    parts = []
    for path in files:
        key = path.stem
        if path.is_dir():
            raise DataFormatError(path, "is a folder, not a file", expected="4 numeric columns: frame id x y")
        if not path.read_bytes().strip():
            raise DataFormatError(
                path, "empty file: no rows", line=1, expected="4 numeric columns: frame id x y"
            )
        try:
            arr = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as exc:
            _raise_bad_txt_line(path)
            raise DataFormatError(path, str(exc), expected="4 numeric columns: frame id x y") from None
        if arr.shape[1] != 4:
            raise DataFormatError(path, f"{arr.shape[1]} columns", line=1, expected="4 columns: frame id x y")
        n = arr.shape[0]
        scene_arr = np.full(n, key)
        scale = _scene_scales(path, scene_arr, ratios)
        ids = arr[:, 1]
        for name, values in (("frame", arr[:, 0]), ("id", ids)):
            bad = np.flatnonzero((values != np.round(values)) | ~(np.abs(values) < _INT_LIMIT))
            if bad.size:
                raise DataFormatError(
                    path,
                    f"{name} {values[bad[0]]:g} is not an integer",
                    line=_txt_line_number(path, int(bad[0])),
                    expected="integer frame and id: frame id x y",
                )
        parts.append(
            rows_to_windows(
                path,
                scene_arr,
                ids.astype(np.int64),
                ids.astype(np.int64),
                arr[:, 0].astype(np.int64),
                arr[:, 2:4],
                scale,
                np.arange(1, n + 1),
                config,
            )
        )
    return concatenate(parts)


def _txt_line_number(path: Path, row: int) -> int:
    """1-based file line of data row ``row`` (0-based) of a txt read by ``np.loadtxt``."""
    seen = -1
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if line.split("#", 1)[0].strip():
            seen += 1
            if seen == row:
                return n
    return row + 1


def _raise_bad_txt_line(path: Path) -> None:
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        fields = line.split("#", 1)[0].split()  # np.loadtxt drops '#' comments
        if not fields:
            continue
        if len(fields) != 4:
            raise DataFormatError(path, f"{len(fields)} fields", line=n, expected="4 columns: frame id x y")
        if not all(_is_number(f) for f in fields):
            raise DataFormatError(path, f"non-numeric field in {line!r}", line=n, expected="frame id x y")


def _is_number(field: str) -> bool:
    """Whether numpy's text parser reads ``field`` as a float (Python's float() also takes '1_000'
    and non-ASCII digits, which numpy refuses)."""
    if not field.isascii() or "_" in field:
        return False
    try:
        float(field)
    except ValueError:
        return False
    return True


def _scene_scales(
    path: Path, scene: np.ndarray, ratios: dict[str, float], line: np.ndarray | None = None
) -> np.ndarray:
    """Each row's metres-per-pixel ratio; with ``line`` (each row's file line), an unknown scene is a
    `DataFormatError` naming the first line that holds it."""
    keys = np.unique(scene)
    missing = [str(k) for k in keys if k not in ratios]
    if missing and line is not None:
        row = int(np.flatnonzero(np.isin(scene, missing))[0])
        raise DataFormatError(
            path,
            f"sceneId {str(scene[row])!r} has no metres-per-pixel ratio in H_SDD.txt",
            line=int(line[row]),
            expected="a video key of H_SDD.txt's version-A rows, e.g. gates_2",
        )
    if missing:
        raise DataNotFoundError(f"{path}: no metres-per-pixel ratio in H_SDD.txt for {missing}", ratios)
    lut = {k: ratios[k] for k in keys}
    return np.vectorize(lut.__getitem__, otypes=[np.float64])(scene)


def rows_to_windows(
    path: Path,
    scene: np.ndarray,
    track: np.ndarray,
    window_id: np.ndarray,
    frame: np.ndarray,
    xy_m: np.ndarray,
    scale: np.ndarray,
    line: np.ndarray,
    config: WindowConfig,
) -> Windows:
    """Group rows by (scene, window id) into windows and check each has the configured shape."""
    step = round(SDD_FPS / config.fps)
    parts = []
    for key in np.unique(scene):
        sel = np.flatnonzero(scene == key)
        order = sel[np.lexsort((frame[sel], window_id[sel]))]
        wid = window_id[order]
        starts = np.flatnonzero(np.r_[True, wid[1:] != wid[:-1]])
        sizes = np.diff(np.r_[starts, wid.size])
        bad = np.flatnonzero(sizes != config.window)
        if bad.size:
            b = starts[bad[0]]
            raise DataFormatError(
                path,
                f"window {int(wid[b])} of {key} has {int(sizes[bad[0]])} rows",
                line=int(line[order[b]]),
                expected=f"{config.window} rows ({config.obs_len} observed + {config.pred_len} predicted)",
            )
        rows = order.reshape(-1, config.window)
        f = frame[rows]
        gaps = np.flatnonzero(np.any(np.diff(f, axis=1) != step, axis=1))
        if gaps.size:
            g = gaps[0]
            raise DataFormatError(
                path,
                f"window {int(wid[starts[g]])} of {key} has frames {f[g, :4].tolist()}...",
                line=int(line[rows[g, 0]]),
                expected=f"frames {step} apart ({config.fps:g} fps at {SDD_FPS:g} fps video)",
            )
        pos = xy_m[rows]
        bad = ~(np.abs(pos) <= MAX_COORDINATE_M)  # NaN, inf, and sizes no scene has (1e308 m)
        if bad.any():
            g, k = (int(v) for v in np.argwhere(bad.any(axis=2))[0])
            value = float(pos[g, k][bad[g, k]][0])
            what = "non-finite coordinate" if not np.isfinite(value) else f"coordinate {value:g} m"
            raise DataFormatError(
                path,
                f"{what} in window {int(wid[starts[g]])}",
                line=int(line[rows[g, k]]),
                expected=f"finite coordinates within ±{MAX_COORDINATE_M:g} m",
            )
        agents = track[rows[:, 0]]
        tracks = [Track(int(a), "Pedestrian", fr, p) for a, fr, p in zip(agents, f, pos, strict=True)]
        parts.append(
            _scene_windows(
                f"sdd:{video_id_from_key(str(key))}", FrameIndex(tracks), agents, agents, f, pos,
                scale[rows[:, 0]], config.fps, config.obs_len, config.max_neighbours,
                {"config": config.to_dict(), "source": str(path)},
            )
        )  # fmt: skip
    if not parts:
        raise DataFormatError(path, "no windows", expected="at least one window")
    return concatenate(parts)


def read_split(root: Path, setting: str, split: str, config: WindowConfig | None = None) -> Windows:
    """Read one processed split (``long``/``short`` x ``train``/``test``) without caching."""
    if split not in SPLITS:
        raise ValueError(f"unknown processed split {split!r}; the files hold {SPLITS}")
    config = config or WindowConfig.preset(setting)
    files = input_files(root, setting, split)
    ratios = h_ratios(root)
    if setting == "long":
        return read_longterm_csv(files[0], ratios, config)
    return read_trajnet_folder(files[0].parent, ratios, config)


def recut_tracks(windows: Windows, stride: int) -> Windows:
    """Stitch each video's windows of one track where they are back to back, then cut every ``stride``.

    A window ``w`` steps long is cut wherever a stitched piece has ``w`` steps from a start that
    is a multiple of ``stride`` steps into the piece; a piece of one window gives that window back.
    Neighbours are gathered again from the stitched pieces (each person once per frame).
    """
    if stride < 1:
        raise ValueError(f"stride must be at least 1 step, got {stride}")
    w = windows.obs_len + windows.pred_len
    step = round(SDD_FPS / windows.fps)
    m = windows.neighbours.shape[1]
    parts = []
    trajectories = windows.trajectories  # (a property that concatenates obs and fut: once)
    for s_index, scene_id in enumerate(windows.scene_ids):
        sel = np.flatnonzero(windows.scene_index == s_index)
        if sel.size == 0:
            continue
        frames = windows.start_frame[sel][:, None] + step * np.arange(w)
        pieces = _stitched_pieces(
            windows.agent_id[sel], frames, trajectories[sel], windows.meters_per_pixel[sel], step
        )
        index = FrameIndex([Track(a, "Pedestrian", f, p) for a, f, p, _ in pieces])
        owner = np.array([a for a, _, _, _ in pieces], np.int64)
        cut_f, cut_p, cut_a, cut_s = [], [], [], []
        for agent, f, p, scale in pieces:
            for start in range(0, len(f) - w + 1, stride):
                cut_f.append(f[start : start + w])
                cut_p.append(p[start : start + w])
                cut_a.append(agent)
                cut_s.append(scale)
        parts.append(
            _scene_windows(
                scene_id, index, owner, np.asarray(cut_a, np.int64), np.stack(cut_f), np.stack(cut_p),
                np.asarray(cut_s, np.float64), windows.fps, windows.obs_len, m,
                {**windows.meta, "recut_stride": int(stride)},
            )
        )  # fmt: skip
    return concatenate(parts)


def _stitched_pieces(
    agents: np.ndarray, frames: np.ndarray, traj: np.ndarray, scales: np.ndarray, step: int
) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
    """(agent, frames, positions, metres per pixel) of each run of one agent's back-to-back windows
    (``step`` native frames between a window's steps)."""
    pieces = []
    for agent in np.unique(agents):
        rows = np.flatnonzero(agents == agent)
        rows = rows[np.argsort(frames[rows, 0], kind="stable")]
        run = [rows[0]]
        for r in rows[1:]:
            if frames[r, 0] == frames[run[-1], -1] + step:
                run.append(r)
                continue
            pieces.append(_piece(int(agent), run, frames, traj, scales))
            run = [r]
        pieces.append(_piece(int(agent), run, frames, traj, scales))
    return pieces


def _piece(
    agent: int, run: list[int], frames: np.ndarray, traj: np.ndarray, scales: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray, float]:
    return agent, np.concatenate(frames[run]), np.concatenate(traj[run]), float(scales[run[0]])


def _scene_windows(
    scene_id: str,
    index: FrameIndex,
    owner: np.ndarray,
    agents: np.ndarray,
    frames: np.ndarray,
    pos: np.ndarray,
    scales: np.ndarray,
    fps: float,
    obs_len: int,
    max_neighbours: int,
    meta: dict,
) -> Windows:
    """One video's windows (N, K) from their frames and positions, with neighbours from ``index``
    (every row of the video, its tracks owned by the agents ``owner``)."""
    nb, nm = gather_neighbours(index, owner, frames, pos, agents, max_neighbours)
    return Windows(
        obs=pos[:, :obs_len].copy(),
        fut=pos[:, obs_len:].copy(),
        scene_index=np.zeros(len(agents), np.int64),
        scene_ids=[scene_id],
        meters_per_pixel=scales,
        agent_id=agents,
        start_frame=frames[:, 0].copy(),
        fps=fps,
        neighbours=nb,
        neighbour_mask=nm,
        meta=meta,
    )
