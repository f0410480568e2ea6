"""Agent-centred, low-resolution crops of a scene's semantic map, and the cell frame they define.

The paper feeds Y-Net's U-Net the whole scene at 256x256; a CPU cannot afford that per window.
Di-Long here sees, per window, a ``grid`` x ``grid`` crop at ``meters_per_cell`` centred on the
agent's last observed position, or ``lookahead_m`` ahead of it along its observed heading. The
default 64 cells of 1 m cover +-32 m, what a pedestrian walks in the 30 s long-term horizon at
~1.1 m/s; but SDD's walkers are faster: 28 % of the Y-Net split's training goals (25 % of its
test goals) lie more than 32 m from the last observed position along x or y, outside such a
crop, where the heatmaps cannot place them (the encoder clamps them to the border; the
coordinates themselves are kept). The future lies ahead, so a crop centred 16 m ahead of the
agent (``lookahead_m=16``, the same cells) leaves 2.3 % of the training goals outside and still
holds the observation (16 m behind the centre, 16 m inside the crop's back edge). An agent that
barely moved has no heading and keeps a crop centred on itself.

Cell frame: float coordinates, x = column, y = row, origin at the crop's top-left cell corner,
so cell (r, c) spans [c, c + 1) x [r, r + 1) and the crop centre is (G/2, G/2). One cell is
``meters_per_cell`` metres; before augmentation the axes are the world's (x right, y down).

Heading-aligned crops (``CropSpec.heading_aligned``): the crop is turned so that the agent's
observed heading (its displacement over the observation, when at least
`HEADING_MIN_DISPLACEMENT_M`) points up the crop (-y, row 0's side), as map-based forecasters of
single agents do (Trajectron++, MultiPath): the U-Net then need not read the direction of travel
from the three or four cells an observation spans at 2 m a cell, and "ahead" is one place in
every crop. An agent that barely moved keeps the world's axes. The turn acts on coordinates
before any augmentation, and the augmentations of such crops are only the identity and the
mirror (a quarter turn would undo the alignment).

Augmentation: the 8 dihedral transforms of Y-Net (rotations by 0/90/180/270 degrees, each with or
without a horizontal flip), coded ``a = k + 4 * flip``: turn the crop ``k`` quarter turns as
``np.rot90`` does (counter-clockwise as displayed, row 0 on top), then mirror its columns if
``flip``. The same transform acts on crops and on cell coordinates, so a point on a map feature
stays on that feature.

Downsampling (once per scene and resolution): each crop cell takes the *mode* of the
full-resolution labels it covers, computed exactly by area (per-class fractions by
``cv2.INTER_AREA``, then the argmax), not the one pixel ``INTER_NEAREST`` would sample. Nearest
sampling aliases: a 1-3 m walkway, kerb or wall appears or vanishes depending on which pixel a cell
happens to hit, so crops centred 10 cm apart disagree; the area mode keeps every feature where it
covers the largest share of a cell (one narrower than about half a cell can still lose its cells
to its surroundings). Ties go to the lower label. So that crops can be centred on any point, the
mode is precomputed over a cell-sized window slid at a stride of ``1 / subcell`` cell; a crop is
then a strided slice, aligned with the exact cell frame to within half a stride (0.125 m by
default).

Scenes without a semantic map (and every scene of an empty `SceneMaps()`) give all-``unlabeled``
(class 0) crops, as do the parts of a crop outside the scene's map.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from predictors.data import catalog, sdd, sdd_processed
from predictors.data.errors import DataNotFoundError
from predictors.data.root import DataRoot, DataRootLike, resolve_data_root
from predictors.data.scene import SEMANTIC_CLASSES, Scene
from predictors.data.windows import Windows

UNLABELED = 0
N_AUGMENTATIONS = 8
#: An observed displacement shorter than this (metres) gives no heading: the crop keeps the
#: world's axes (an agent standing still has no direction to align with; its jitter would pick one).
HEADING_MIN_DISPLACEMENT_M = 0.5

#: A loaded map: (H, W) uint8 labels and metres per pixel; None where the scene has no map.
MapSource = tuple[np.ndarray, float] | None


@dataclass(frozen=True)
class CropSpec:
    """Size and resolution of the agent-centred crops (see the module docstring for the frame)."""

    grid: int = 64  # G, cells per side; a multiple of 32 for the U-Net's 5 poolings
    meters_per_cell: float = 1.0  # 64 x 1 m = +-32 m around the agent: a 30 s walk at ~1.1 m/s
    n_classes: int = len(SEMANTIC_CLASSES)
    subcell: int = 4  # strides of the precomputed mode map per cell: alignment within 1/(2 subcell)
    heading_aligned: bool = False  # turn each crop so the observed heading points up (docstring)
    lookahead_m: float = 0.0  # centre each crop this far ahead along the observed heading (docstring)

    def __post_init__(self) -> None:
        if not isinstance(self.grid, int | np.integer) or self.grid < 32 or self.grid % 32:
            raise ValueError(f"CropSpec.grid must be a positive multiple of 32, got {self.grid!r}")
        if not (self.meters_per_cell > 0 and np.isfinite(self.meters_per_cell)):
            raise ValueError(f"CropSpec.meters_per_cell must be positive, got {self.meters_per_cell!r}")
        if not isinstance(self.n_classes, int | np.integer) or not 1 <= self.n_classes <= 255:
            raise ValueError(f"CropSpec.n_classes must be in 1..255, got {self.n_classes!r}")
        if not isinstance(self.subcell, int | np.integer) or self.subcell < 1:
            raise ValueError(f"CropSpec.subcell must be a positive integer, got {self.subcell!r}")
        if not isinstance(self.heading_aligned, bool | np.bool_):
            raise ValueError(f"CropSpec.heading_aligned must be true or false, got {self.heading_aligned!r}")
        half = self.extent_m / 2
        la = self.lookahead_m
        number = isinstance(la, int | float | np.number) and not isinstance(la, bool)
        if not (number and np.isfinite(la) and 0 <= la < half):
            raise ValueError(
                f"CropSpec.lookahead_m must be at least 0 and below half the crop side ({half:g} m, so the "
                f"agent stays inside its crop), got {la!r}"
            )

    @property
    def extent_m(self) -> float:
        """Side of the crop in metres."""
        return self.grid * self.meters_per_cell

    @property
    def centre_cell(self) -> float:
        """Cell coordinate (x and y) of the crop centre, G/2."""
        return self.grid / 2


# --------------------------------------------------------------------------- augmentation
def _dihedral_matrices() -> np.ndarray:
    # np.rot90 by one quarter turn sends cell (x, y) to (y, G - x): on centred coordinates
    # (x, y) -> (y, -x). The flip mirrors columns: (x, y) -> (-x, y).
    rot = np.array([[0, 1], [-1, 0]], np.int64)
    flip = np.array([[-1, 0], [0, 1]], np.int64)
    mats = [np.linalg.matrix_power(rot, a % 4) for a in range(N_AUGMENTATIONS)]
    return np.stack([flip @ m if a >= 4 else m for a, m in enumerate(mats)]).astype(np.float64)


def _inverse_table(mats: np.ndarray) -> np.ndarray:
    return np.array([next(b for b in range(len(mats)) if np.array_equal(m.T, mats[b])) for m in mats])


class Augmentation:
    """The 8 dihedral transforms as ints 0..7 (``k + 4 * flip``), for crops and coordinates."""

    COUNT = N_AUGMENTATIONS
    IDENTITY = 0
    #: (8, 2, 2) matrices acting on centred cell coordinates (x, y); entries 0 and +-1, so exact.
    MATRICES = _dihedral_matrices()
    #: The code of each transform's inverse.
    INVERSE = _inverse_table(MATRICES)

    @staticmethod
    def validate(aug: np.ndarray | int) -> np.ndarray:
        """``aug`` as an int64 array, checked to lie in 0..7."""
        a = np.asarray(aug)
        if a.dtype.kind not in "iu" or (a.size and (a.min() < 0 or a.max() >= N_AUGMENTATIONS)):
            raise ValueError(f"augmentations must be integers in 0..{N_AUGMENTATIONS - 1}, got {aug!r}")
        return a.astype(np.int64, copy=False)

    @staticmethod
    def apply_image(image: np.ndarray, aug: int) -> np.ndarray:
        """Transform the last two axes (rows, columns) of ``image``; a view, not a copy."""
        a = int(aug)
        out = np.rot90(image, a % 4, axes=(-2, -1))
        return out[..., ::-1] if a >= 4 else out

    @staticmethod
    def apply_vectors(uv: np.ndarray, aug: np.ndarray | int) -> np.ndarray:
        """Transform centred (..., 2) vectors; ``aug`` broadcasts against ``uv.shape[:-1]``."""
        m = Augmentation.MATRICES[Augmentation.validate(aug)]
        x, y = uv[..., 0], uv[..., 1]
        return np.stack([m[..., 0, 0] * x + m[..., 0, 1] * y, m[..., 1, 0] * x + m[..., 1, 1] * y], axis=-1)

    @staticmethod
    def draw(rng: np.random.Generator, size: int | tuple[int, ...], mirror_only: bool = False) -> np.ndarray:
        """Uniformly random transforms; ``mirror_only``: the identity or the mirror (turned crops)."""
        if mirror_only:
            return 4 * rng.integers(0, 2, size=size, dtype=np.int64)
        return rng.integers(0, N_AUGMENTATIONS, size=size, dtype=np.int64)


# --------------------------------------------------------------------------- heading frame
def observed_headings(obs_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit headings (B, 2) of observed tracks (B, K_p, 2) and whether each agent moved (B,).

    The heading is the displacement from the first to the last observed point; an agent that
    moved less than `HEADING_MIN_DISPLACEMENT_M` (or whose track is not finite) has none, and
    gets (0, -1) with ``moved`` False.
    """
    obs = np.asarray(obs_m, np.float64)
    d = obs[:, -1] - obs[:, 0]
    norm = np.linalg.norm(d, axis=-1)
    moved = np.isfinite(norm) & (norm >= HEADING_MIN_DISPLACEMENT_M)
    f = np.where(moved[:, None], d / np.where(moved, norm, 1.0)[:, None], np.array([0.0, -1.0]))
    return f, moved


def crop_centres(obs_m: np.ndarray, spec: CropSpec) -> np.ndarray:
    """(B, 2) world metres of the crops' centres for observed tracks (B, K_p, 2).

    The last observed position, moved ``spec.lookahead_m`` along the observed heading where the
    agent has one: a crop centred on the agent spends half its area behind it, while a 30 s
    future lies ahead (see `CropSpec`).
    """
    obs = np.asarray(obs_m, np.float64)
    last = obs[:, -1]
    if spec.lookahead_m == 0:
        return last
    f, moved = observed_headings(obs)
    return last + np.where(moved[:, None], spec.lookahead_m * f, 0.0)


def heading_rotations(obs_m: np.ndarray, spec: CropSpec) -> np.ndarray | None:
    """(B, 2, 2) rotations taking world offsets to the crops' axes, from observed tracks (B, K_p, 2).

    None when ``spec`` is not heading-aligned (the world's axes). A rotation sends the unit
    displacement ``f`` (first to last observed point) to (0, -1), up the crop; it is the identity
    where the displacement is shorter than `HEADING_MIN_DISPLACEMENT_M` or not finite.
    """
    if not spec.heading_aligned:
        return None
    f, _ = observed_headings(obs_m)
    fx, fy = f[:, 0], f[:, 1]
    # rows: the crop's x axis (right of the heading) and its y axis (behind it); det = fx^2 + fy^2 = 1
    return np.stack([np.stack([-fy, fx], -1), np.stack([-fx, -fy], -1)], axis=-2)


def _rotate(uv: np.ndarray, rotation: np.ndarray, transpose: bool = False) -> np.ndarray:
    # rotation (B, 2, 2) against vectors (B, ..., 2): one matrix per leading index
    r = np.swapaxes(rotation, -1, -2) if transpose else rotation
    r = r.reshape(r.shape[:-2] + (1,) * (uv.ndim - 1 - (r.ndim - 2)) + (2, 2))
    return (r @ uv[..., None])[..., 0]


# --------------------------------------------------------------------------- coordinates
def _lead_aligned(centres: np.ndarray, ndim: int) -> np.ndarray:
    # Centres (and augmentations) index the leading axes of the points: (B, 2) against (B, K, 2).
    while centres.ndim < ndim:
        centres = centres[..., None, :]
    return centres


def _lead_aligned_aug(aug: np.ndarray | int, ndim: int) -> np.ndarray:
    a = Augmentation.validate(aug)
    return a.reshape(a.shape + (1,) * max(0, ndim - a.ndim))


def to_cells(
    xy_m: np.ndarray,
    centres_m: np.ndarray,
    spec: CropSpec,
    aug: np.ndarray | int | None = None,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """World metres (..., 2) -> float64 cell coordinates of the crops centred at ``centres_m``.

    ``centres_m`` (..., 2), ``aug`` and ``rotation`` (B, 2, 2; `heading_rotations`) align with the
    leading axes of ``xy_m`` (a (B, 2) centre and a (B,) aug serve (B, K, 2) points); ``aug`` and
    ``rotation`` None are the identity. The rotation acts first, then the augmentation.
    """
    xy = np.asarray(xy_m, np.float64)
    uv = (xy - _lead_aligned(np.asarray(centres_m, np.float64), xy.ndim)) / spec.meters_per_cell
    if rotation is not None:
        uv = _rotate(uv, np.asarray(rotation, np.float64))
    if aug is not None:
        uv = Augmentation.apply_vectors(uv, _lead_aligned_aug(aug, xy.ndim - 1))
    return uv + spec.centre_cell


def to_meters(
    cells: np.ndarray,
    centres_m: np.ndarray,
    spec: CropSpec,
    aug: np.ndarray | int | None = None,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """Cell coordinates (..., 2) -> float64 world metres; the inverse of `to_cells`."""
    c = np.asarray(cells, np.float64)
    uv = c - spec.centre_cell
    if aug is not None:
        uv = Augmentation.apply_vectors(uv, Augmentation.INVERSE[_lead_aligned_aug(aug, c.ndim - 1)])
    if rotation is not None:
        uv = _rotate(uv, np.asarray(rotation, np.float64), transpose=True)
    return uv * spec.meters_per_cell + _lead_aligned(np.asarray(centres_m, np.float64), c.ndim)


# --------------------------------------------------------------------------- downsampled maps
@dataclass(frozen=True, eq=False)
class ModeMap:
    """A scene's labels as cell-sized area modes sampled every ``1/subcell`` cell, padded with 0.

    ``labels[i, j]`` is the mode over the cell-sized square whose top-left corner is world point
    ``((j - pad) * stride_m, (i - pad) * stride_m)``; ``pad = subcell * grid`` strides of class 0 on
    every side, so any crop of ``grid`` cells is a plain strided slice.
    """

    labels: np.ndarray  # (H_s + 2 pad, W_s + 2 pad) uint8
    stride_m: float
    pad: int


def mode_map(labels: np.ndarray, meters_per_pixel: float, spec: CropSpec) -> ModeMap:
    """Precompute a scene's `ModeMap` for ``spec`` (see the module docstring for why the mode)."""
    labels = np.asarray(labels)
    if labels.ndim != 2 or labels.dtype != np.uint8:
        raise ValueError(f"semantic labels must be (H, W) uint8, got {labels.shape} {labels.dtype}")
    if labels.size and labels.max() >= spec.n_classes:
        raise ValueError(f"semantic labels must lie in 0..{spec.n_classes - 1}, got max {labels.max()}")
    if not (meters_per_pixel > 0 and np.isfinite(meters_per_pixel)):
        raise ValueError(f"meters_per_pixel must be positive, got {meters_per_pixel!r}")
    s = int(spec.subcell)
    stride = spec.meters_per_cell / s
    scale = meters_per_pixel / stride
    # dsize None keeps OpenCV's scale exactly ``scale`` (a given dsize would re-derive it and drift).
    fractions = [
        cv2.resize((labels == v).astype(np.float32), None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        for v in range(spec.n_classes)
    ]
    h, w = fractions[0].shape
    if h == 0 or w == 0:
        raise ValueError(f"a {labels.shape} map at {meters_per_pixel} m/px is smaller than one stride")
    # Windows starting up to s - 1 strides before the map still overlap it: pad by s - 1 with class 0.
    m = s - 1
    frac = np.zeros((spec.n_classes, h + 2 * m, w + 2 * m), np.float64)
    frac[UNLABELED] = 1.0
    frac[:, m : m + h, m : m + w] = np.stack(fractions)
    box = _window_sum(_window_sum(frac, s, axis=1), s, axis=2)
    core = np.argmax(box, axis=0).astype(np.uint8)  # index j <-> window start j - (s - 1)
    pad = s * int(spec.grid)
    full = np.pad(core, ((pad - m, pad), (pad - m, pad)), constant_values=UNLABELED)
    return ModeMap(labels=full, stride_m=stride, pad=pad)


def _window_sum(a: np.ndarray, n: int, axis: int) -> np.ndarray:
    c = np.cumsum(a, axis=axis)
    zero = np.zeros_like(np.take(c, [0], axis=axis))
    c = np.concatenate([zero, c], axis=axis)
    length = c.shape[axis]
    return np.take(c, np.arange(n, length), axis=axis) - np.take(c, np.arange(0, length - n), axis=axis)


class SceneMaps:
    """Per scene id: its (H, W) uint8 label map and metres per pixel, loaded lazily and cached.

    ``SceneMaps()`` knows no map, so every crop is all ``unlabeled``; build one with `from_sdd`,
    `for_windows`, `from_scenes` or `add`. The per-spec `ModeMap` of each scene is computed once.
    """

    def __init__(self, resolver: Callable[[str], MapSource] | None = None):
        self._resolver = resolver
        self._loaders: dict[str, Callable[[], MapSource]] = {}
        self._sources: dict[str, MapSource] = {}
        self._modes: dict[tuple[str, float, int, int, int], ModeMap | None] = {}

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_sdd(
        cls, data_root: str | Path, scales: Mapping[str, float] | None = None, strict: bool = True
    ) -> SceneMaps:
        """Y-Net masks of ``sdd:<scene>/video<N>`` ids under ``data_root/sdd_semantic``.

        ``scales`` (metres per pixel, keyed by scene id or video id) default to
        ``sdd/estimated_scales.yaml``, else ``H_SDD.txt``. With ``strict`` a missing mask or a
        non-SDD id raises; without, that scene is unlabeled.
        """
        root = Path(data_root)
        given = None if scales is None else {k.removeprefix("sdd:"): float(v) for k, v in scales.items()}
        cache: dict[str, dict[str, float]] = {}

        def scale_of(video_id: str) -> float:
            if given is not None and video_id in given:
                return given[video_id]
            if "default" not in cache:
                cache["default"] = _default_sdd_scales(root)
            if video_id not in cache["default"]:
                raise DataNotFoundError(
                    f"no metres-per-pixel scale for SDD video {video_id}", cache["default"]
                )
            return cache["default"][video_id]

        def resolve(scene_id: str) -> MapSource:
            dataset, _, name = scene_id.partition(":")
            if dataset != "sdd":
                if strict:
                    raise KeyError(f"{scene_id!r} is not an SDD scene id (sdd:<scene>/video<N>)")
                return None
            path = sdd.semantic_mask_path(root, name)
            if path is None:
                if strict:
                    raise DataNotFoundError(
                        f"no semantic mask for {scene_id} under {root / 'sdd_semantic'}/{{train,test}}_masks"
                    )
                return None
            return sdd.read_semantic_mask(path), scale_of(name)

        return cls(resolve)

    @classmethod
    def from_data_root(cls, data_root: DataRootLike = None, strict: bool = True) -> SceneMaps:
        """`from_sdd` on ``data_root`` or ``$DILONG_DATA_ROOT``."""
        return cls.from_sdd(resolve_data_root(data_root), strict=strict)

    @classmethod
    def for_windows(cls, windows: Windows, data_root: DataRootLike, strict: bool = True) -> SceneMaps:
        """SDD masks with the very metres-per-pixel the windows were converted with."""
        scales: dict[str, float] = {}
        for i, scene_id in enumerate(windows.scene_ids):
            mpp = windows.meters_per_pixel[windows.scene_index == i]
            if mpp.size == 0:
                continue
            if not np.allclose(mpp, mpp[0], rtol=1e-9, atol=0):
                raise ValueError(f"windows of {scene_id} disagree on metres per pixel: {np.unique(mpp)}")
            scales[scene_id] = float(mpp[0])
        return cls.from_sdd(resolve_data_root(data_root), scales, strict)

    @classmethod
    def from_catalog(cls, data_root: DataRootLike = None) -> SceneMaps:
        """Any catalog scene id: SDD masks for ``sdd:`` ids, the scene's own map otherwise."""
        data_root = DataRoot.resolve(data_root)
        sdd_maps: list[SceneMaps] = []

        def resolve(scene_id: str) -> MapSource:
            if scene_id.startswith("sdd:"):
                if not sdd_maps:
                    sdd_maps.append(cls.from_data_root(data_root))
                return sdd_maps[0].source(scene_id)
            return catalog.scene_semantic_map(scene_id, data_root)

        return cls(resolve)

    @classmethod
    def from_scenes(cls, scenes: Iterable[Scene]) -> SceneMaps:
        """Maps of `Scene` objects (``scene.semantic_labels``, read on first use); others raise."""
        by_id = {s.scene_id: s for s in scenes}

        def resolve(scene_id: str) -> MapSource:
            if scene_id not in by_id:
                raise KeyError(f"no scene {scene_id!r} in this SceneMaps; known: {sorted(by_id)}")
            scene = by_id[scene_id]
            return (scene.semantic_labels, scene.meters_per_pixel) if scene.has_semantic_map else None

        return cls(resolve)

    def add(self, scene_id: str, labels: np.ndarray | None, meters_per_pixel: float = 1.0) -> None:
        """Register (or replace) one scene's map; ``labels`` None marks it as having none."""
        self._loaders[scene_id] = lambda: None if labels is None else (labels, float(meters_per_pixel))
        self._forget(scene_id)

    def _forget(self, scene_id: str) -> None:
        self._sources.pop(scene_id, None)
        for key in [k for k in self._modes if k[0] == scene_id]:
            del self._modes[key]

    # ----------------------------------------------------------------- access
    def source(self, scene_id: str) -> MapSource:
        """(labels, metres per pixel) of a scene, or None when it has no map; loaded once."""
        if scene_id not in self._sources:
            if scene_id in self._loaders:
                found = self._loaders[scene_id]()
            elif self._resolver is not None:
                found = self._resolver(scene_id)
            else:
                found = None
            self._sources[scene_id] = found
        return self._sources[scene_id]

    def has_map(self, scene_id: str) -> bool:
        """Whether the scene has a semantic map."""
        return self.source(scene_id) is not None

    def labels(self, scene_id: str) -> np.ndarray | None:
        """Full-resolution (H, W) uint8 labels, or None."""
        found = self.source(scene_id)
        return None if found is None else found[0]

    def meters_per_pixel(self, scene_id: str) -> float | None:
        """Metres per pixel of the scene's map, or None."""
        found = self.source(scene_id)
        return None if found is None else found[1]

    def mode_map(self, scene_id: str, spec: CropSpec) -> ModeMap | None:
        """The scene's downsampled, padded `ModeMap` for ``spec`` (None: no map); computed once."""
        key = (scene_id, float(spec.meters_per_cell), int(spec.subcell), int(spec.grid), int(spec.n_classes))
        if key not in self._modes:
            found = self.source(scene_id)
            self._modes[key] = None if found is None else mode_map(found[0], found[1], spec)
        return self._modes[key]


def _default_sdd_scales(root: Path) -> dict[str, float]:
    try:
        return sdd.load_scales(root)
    except DataNotFoundError:
        return {sdd.video_id_from_key(k): v for k, v in sdd_processed.h_ratios(root).items()}


# --------------------------------------------------------------------------- crops
def crop_labels(
    maps: SceneMaps,
    scene_ids: Sequence[str],
    centres_m: np.ndarray,
    spec: CropSpec,
    aug: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """(B, G, G) uint8 label crops centred at ``centres_m`` (B, 2) metres, turned by ``rotation``
    (B, 2, 2; `heading_rotations`, None: the world's axes), then transformed by ``aug``."""
    centres = np.asarray(centres_m, np.float64).reshape(-1, 2)
    b = centres.shape[0]
    if len(scene_ids) != b:
        raise ValueError(f"{len(scene_ids)} scene ids for {b} centres")
    if not np.isfinite(centres).all():
        raise ValueError("crop centres must be finite")
    augs = np.zeros(b, np.int64) if aug is None else Augmentation.validate(aug).reshape(-1)
    if augs.shape[0] != b:
        raise ValueError(f"{augs.shape[0]} augmentations for {b} centres")
    if rotation is not None:
        rotation = np.asarray(rotation, np.float64)
        if rotation.shape != (b, 2, 2):
            raise ValueError(f"rotations must be ({b}, 2, 2), got {rotation.shape}")
    g, s = int(spec.grid), int(spec.subcell)
    out = np.zeros((b, g, g), np.uint8)
    span = s * (g - 1)
    half = s * g // 2
    for i in range(b):
        mm = maps.mode_map(scene_ids[i], spec)
        if mm is None:
            continue
        if rotation is not None and not np.array_equal(rotation[i], np.eye(2)):
            patch = _turned_patch(mm, centres[i], rotation[i], spec)
        else:
            h, w = mm.labels.shape
            # Snap the crop's top-left corner to the nearest stride; beyond the padding the crop is
            # all class 0 anyway, so clipping there changes nothing.
            c0 = int(np.floor(centres[i, 0] / mm.stride_m + 0.5)) - half + mm.pad
            r0 = int(np.floor(centres[i, 1] / mm.stride_m + 0.5)) - half + mm.pad
            c0 = min(max(c0, 0), w - 1 - span)
            r0 = min(max(r0, 0), h - 1 - span)
            patch = mm.labels[r0 : r0 + span + 1 : s, c0 : c0 + span + 1 : s]
        out[i] = Augmentation.apply_image(patch, augs[i]) if augs[i] else patch
    return out


def _turned_patch(mm: ModeMap, centre: np.ndarray, rotation: np.ndarray, spec: CropSpec) -> np.ndarray:
    """A (G, G) crop whose axes are ``rotation``'s: each cell takes the mode of the cell-sized,
    world-aligned square nearest its centre (to half a stride, as the unturned crops)."""
    g = int(spec.grid)
    c = np.arange(g, dtype=np.float64) + 0.5 - g / 2
    uv = np.stack(np.meshgrid(c, c, indexing="xy"), axis=-1)  # (G, G, 2): (x, y) of cell (row, col)
    world = centre + spec.meters_per_cell * (uv @ rotation)  # R^T uv, row-vector form
    corner = (world - spec.meters_per_cell / 2) / mm.stride_m  # the square's top-left, in strides
    idx = np.floor(corner + 0.5).astype(np.int64) + mm.pad
    h, w = mm.labels.shape
    return mm.labels[np.clip(idx[..., 1], 0, h - 1), np.clip(idx[..., 0], 0, w - 1)]


def onehot(labels: np.ndarray, n_classes: int) -> np.ndarray:
    """(..., G, G) integer labels -> (..., C, G, G) float32 one-hot."""
    classes = np.arange(n_classes, dtype=labels.dtype).reshape((n_classes, 1, 1))
    out = np.empty((*labels.shape[:-2], n_classes, *labels.shape[-2:]), np.float32)
    np.equal(labels[..., None, :, :], classes, out=out, casting="unsafe")
    return out


def crop_batch(
    maps: SceneMaps,
    scene_ids: Sequence[str],
    centres_m: np.ndarray,
    spec: CropSpec,
    aug: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """(B, C, G, G) float32 one-hot crops centred at ``centres_m`` (B, 2); outside the map: class 0."""
    return onehot(crop_labels(maps, scene_ids, centres_m, spec, aug, rotation), spec.n_classes)
