"""One entry point to every dataset: scene ids -> `Scene`, (dataset, setting, split) -> `Windows`.

Scene ids carry their dataset: ``sdd:gates/video2``, ``ind:07``, ``eth-ucy:biwi_eth``,
``synthetic:plaza`` (the embedded scene; ``synthetic:plaza-3`` for seed 3). Windows are cached
(see `predictors.data.cache`) keyed by the input files' contents and the window config.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import functools
import logging
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from predictors.data import sdd, sdd_processed
from predictors.data.cache import ArrayCache, cache_key
from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.root import DataRoot, DataRootLike, require_folder
from predictors.data.scene import Scene
from predictors.data.splits import IND_TEST_RECORDINGS, SDD_TEST_VIDEOS, SPLIT_NAMES, SplitSpec
from predictors.data.windows import WindowConfig, Windows, concatenate, scene_windows

log = logging.getLogger(__name__)

DATASETS = ("sdd", "sdd-processed", "ind", "eth-ucy", "synthetic")
#: Seeds of the embedded plaza "videos" of the synthetic dataset; the last two are val and test.
SYNTHETIC_SEEDS = tuple(range(6))


def _ind_module():
    from predictors.data import ind

    return ind


def _ind_folder(root: Path) -> Path:
    return _ind_module().resolve_ind_folder(require_folder(root, "ind"))


def _plaza_seed(name: str) -> int:
    """The seed of a plaza "video" name: ``plaza`` is seed 0, ``plaza-<seed>`` the others."""
    if name == "plaza":
        return 0
    if name.startswith("plaza-") and name[6:].isdigit():
        return int(name[6:])
    raise DataNotFoundError(f"unknown synthetic scene {name!r}", ["plaza", "plaza-<seed>"])


@functools.lru_cache(maxsize=8)
def _synthetic_scene(name: str) -> Scene:
    """The embedded plaza by name; built once per process (it is deterministic)."""
    from predictors.data.synthetic import make_plaza_scene

    return make_plaza_scene(seed=_plaza_seed(name))


def scene_semantic_map(scene_id: str, data_root: DataRootLike = None) -> tuple[np.ndarray, float] | None:
    """A scene's (H, W) semantic labels and metres per pixel (None: it has no map).

    The embedded plaza's map comes without simulating its walkers; other scenes are loaded.
    """
    dataset, name = parse_scene_id(scene_id)
    if dataset == "synthetic":
        _plaza_seed(name)  # an unknown name fails as load_scene would
        from predictors.data.synthetic import plaza_semantic_map

        return plaza_semantic_map()
    scene = load_scene(scene_id, data_root)
    return (scene.semantic_labels, scene.meters_per_pixel) if scene.has_semantic_map else None


def list_scenes(dataset: str, data_root: DataRootLike = None) -> list[str]:
    """Scene ids available for ``dataset`` under the data root (synthetic needs none)."""
    if dataset == "synthetic":
        return ["synthetic:plaza" if s == 0 else f"synthetic:plaza-{s}" for s in SYNTHETIC_SEEDS]
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")
    root = DataRoot.resolve(data_root)
    return list(root.remember(("scenes", dataset), lambda: _list_scenes(dataset, root.require())))


def _list_scenes(dataset: str, root: Path) -> list[str]:
    if dataset == "sdd":
        return [f"sdd:{v}" for v in sdd.list_videos(root)]
    if dataset == "ind":
        return [f"ind:{r}" for r in _ind_module().list_recordings(_ind_folder(root))]
    if dataset == "eth-ucy":
        from predictors.data import eth_ucy

        return [f"eth-ucy:{s}" for s in eth_ucy.list_scenes(root)]
    raise ValueError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")


def parse_scene_id(scene_id: str) -> tuple[str, str]:
    """``"sdd:gates/video2"`` -> ``("sdd", "gates/video2")``, or a clear error."""
    dataset, sep, name = scene_id.partition(":")
    if not sep or not name:
        raise ValueError(
            f"scene id {scene_id!r} must be '<dataset>:<name>', e.g. 'sdd:gates/video2', 'ind:07', "
            "'synthetic:plaza'"
        )
    return dataset, name


def load_scene(scene_id: str, data_root: DataRootLike = None) -> Scene:
    """Load a scene by id, e.g. ``sdd:gates/video2``, ``ind:07``, ``synthetic:plaza``."""
    dataset, name = parse_scene_id(scene_id)
    if dataset == "synthetic":
        return _synthetic_scene(name)
    root = DataRoot.resolve(data_root).require()
    if dataset == "sdd":
        return sdd.load_scene(root, name)
    if dataset == "ind":
        return _ind_module().load_recording(_ind_folder(root), name, classes=None)
    if dataset == "eth-ucy":
        from predictors.data import eth_ucy

        return eth_ucy.load_scene(root, name)
    raise ValueError(f"unknown dataset {dataset!r} in scene id {scene_id!r}; expected one of {DATASETS}")


def expand_scene_pattern(pattern: str, data_root: DataRootLike = None) -> list[str]:
    """Scene ids matching a glob such as ``sdd:gates/*`` (a plain id is returned as it is)."""
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    if not any(c in pattern for c in "*?["):
        return [pattern]
    dataset = pattern.partition(":")[0]
    matches = [s for s in list_scenes(dataset, data_root) if fnmatch.fnmatchcase(s, pattern)]
    if not matches:
        raise DataNotFoundError(f"no scene matches {pattern!r}", list_scenes(dataset, data_root))
    return matches


def scene_input_files(scene_id: str, data_root: DataRootLike = None) -> list[Path]:
    """The files a scene is built from, known without reading them (for cache keys).

    The synthetic scenes are built from code, so their "input files" are the generator modules.
    """
    dataset, _, name = scene_id.partition(":")
    if dataset == "synthetic":
        from predictors import social_force
        from predictors.data import synthetic

        return [Path(synthetic.__file__), Path(social_force.__file__)]
    root = DataRoot.resolve(data_root).require()
    if dataset == "sdd":
        folder = root / "sdd" / name.strip("/")
        return [folder / "annotations.txt", root / "sdd" / "estimated_scales.yaml"]
    if dataset == "ind":
        folder = _ind_folder(root)
        return sorted(folder.glob(f"{name}_*.csv"))
    if dataset == "eth-ucy":
        from predictors.data import eth_ucy

        return [eth_ucy.resolve_sgan_folder(root) / "all_data" / f"{name}.txt"]
    raise ValueError(f"unknown dataset {dataset!r} in scene id {scene_id!r}; expected one of {DATASETS}")


def check_scene(scene_id: str, data_root: DataRootLike = None) -> None:
    """Raise a clear error now if ``scene_id`` cannot be loaded (unknown dataset, missing files)."""
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    dataset, name = parse_scene_id(scene_id)
    if dataset not in DATASETS or dataset == "sdd-processed":
        raise ValueError(
            f"unknown dataset {dataset!r} in scene id {scene_id!r}; expected sdd, ind, eth-ucy, synthetic"
        )
    if dataset == "synthetic":
        if name != "plaza" and not (name.startswith("plaza-") and name[6:].isdigit()):
            raise DataNotFoundError(f"unknown synthetic scene {name!r}", ["plaza", "plaza-<seed>"])
        return
    files = scene_input_files(scene_id, data_root)
    folders = [f for f in files if f.is_dir()]
    if folders:
        raise DataFormatError(
            folders[0], "is a folder, not a file", expected=f"an input file of scene {scene_id!r}"
        )
    missing = [f for f in files if not f.is_file()]
    if not files or missing:
        detail = f" ({missing[0]} is missing)" if missing else ""
        raise DataNotFoundError(
            f"scene {scene_id!r} is not under the data root{detail}", list_scenes(dataset, data_root)
        )


def load_scene_windows(
    scene_id: str,
    config: WindowConfig,
    data_root: DataRootLike = None,
    cache: ArrayCache | None = None,
) -> Windows:
    """Windows of one scene through the cache; the scene is only read on a cache miss."""
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    files = [f for f in scene_input_files(scene_id, data_root) if f.is_file()]
    if not files:
        raise DataNotFoundError(f"scene {scene_id!r} has no input files under the data root")
    cache = cache or ArrayCache()
    key = cache_key("scene-windows", files, {"scene": scene_id, "window": config.to_dict()})

    def build() -> tuple[dict[str, np.ndarray], dict]:
        return scene_windows(load_scene(scene_id, data_root), config).to_arrays(), {"scene": scene_id}

    arrays, meta, _ = cache.get_or_build("scene-windows", key, build)
    return Windows.from_arrays(arrays, meta)


def processed_windows(
    data_root: DataRootLike,
    setting: str,
    split: str,
    split_spec: SplitSpec | None = None,
    config: WindowConfig | None = None,
    cache: ArrayCache | None = None,
) -> Windows:
    """The literature's SDD windows: Y-Net long-term or TrajNet short-term, train/val/test.

    ``test`` is the published test split; ``train`` and ``val`` divide the published training
    split by video (``split_spec``: its ``test`` list is ignored here, the files define test).
    The files fix the windows; ``config`` may only shorten ``pred_len``, which cuts each
    window's future (the same windows, a shorter horizon: e.g. Y-Net's 1,064 training windows
    for every t_f <= 30 s), and, for train and val, set a shorter ``stride``: each track's
    back-to-back windows stitched and cut again that often (`sdd_processed.recut_tracks`).
    """
    if split not in SPLIT_NAMES:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLIT_NAMES}")
    root = DataRoot.resolve(data_root).require()
    preset = WindowConfig.preset(setting)
    config = config or preset
    cut = None
    recut = config.stride if config.stride != preset.stride else None
    if config != preset:
        if (
            dataclasses.replace(config, pred_len=preset.pred_len, stride=preset.stride) != preset
            or config.pred_len > preset.pred_len
        ):
            raise ValueError(
                f"the processed SDD {setting}-term windows are fixed ({preset.obs_len} + {preset.pred_len} "
                f"steps at {preset.fps:g} fps); only a shorter pred_len, cut from their future, and a "
                f"training stride may differ (got {config.to_dict()})"
            )
        if recut is not None and setting != "long":
            raise ValueError(
                f"only the long-term windows may be re-cut (Y-Net's are back to back on a track); the "
                f"TrajNet {setting}-term files overlap and number one person's windows apart, so their "
                f"stride stays {preset.stride} (got {recut})"
            )
        if recut is not None and split == "test":
            raise ValueError(
                f"the processed SDD test windows are never re-cut: a stride of {recut} steps (not the "
                f"files' {preset.stride}) is for the train and val splits only"
            )
        cut, config = (config.pred_len if config.pred_len != preset.pred_len else None), preset
    source = "test" if split == "test" else "train"
    files = sdd_processed.input_files(root, setting, source)
    cache = cache or ArrayCache()
    key = cache_key(f"sdd-processed-{setting}-{source}", files, {"window": config.to_dict()})

    def build() -> tuple[dict[str, np.ndarray], dict]:
        return sdd_processed.read_split(root, setting, source, config).to_arrays(), {}

    arrays, meta, _ = cache.get_or_build(f"sdd-processed-{setting}-{source}", key, build)
    windows = Windows.from_arrays(arrays, meta)
    if recut is not None:  # stitched and cut again (sdd_processed.recut_tracks), before any future cut
        windows = sdd_processed.recut_tracks(windows, recut)
    if cut is not None:
        windows = windows.truncated(cut)
    if split == "test":
        return windows
    spec = split_spec or SplitSpec()
    spec = SplitSpec(test=(), val_fraction=spec.val_fraction, seed=spec.seed, val=spec.val)
    chosen = spec.select(windows.scene_ids, split)
    out = windows.in_scenes(chosen)
    if len(out) == 0:
        raise DataNotFoundError(f"SDD {setting}-term {split} split is empty", windows.scene_ids)
    return out


def default_split_spec(dataset: str) -> SplitSpec:
    if dataset == "ind":
        return SplitSpec(test=IND_TEST_RECORDINGS)
    if dataset == "synthetic":
        return SplitSpec(test=("plaza-5",), val=("plaza-4",))
    return SplitSpec(test=SDD_TEST_VIDEOS)


def load_windows(
    dataset: str,
    setting: str,
    split: str,
    data_root: DataRootLike = None,
    split_spec: SplitSpec | None = None,
    config: WindowConfig | None = None,
    cache: ArrayCache | None = None,
    progress: bool = False,
) -> Windows:
    """Windows of one split. ``sdd-processed`` reads the literature's files; the others cut scenes."""
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")
    if split not in SPLIT_NAMES:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLIT_NAMES}")
    if dataset == "sdd-processed":
        return processed_windows(data_root, setting, split, split_spec, config, cache)
    config = config or WindowConfig.preset(setting)
    spec = split_spec or default_split_spec(dataset)
    ids = list_scenes(dataset, data_root)
    chosen = spec.select(ids, split)
    if not chosen:
        raise DataNotFoundError(
            f"the {split} split of {dataset} is empty under this data root (split by video: "
            f"test = {list(spec.test)})",
            ids,
        )
    parts = []
    for scene_id in tqdm(chosen, desc=f"{dataset} {setting} {split}", disable=not progress, unit="scene"):
        parts.append(load_scene_windows(scene_id, config, data_root, cache))
    parts = [p for p in parts if len(p)]
    if not parts:
        raise DataNotFoundError(f"no {setting}-term windows in the {split} split of {dataset}", chosen)
    return concatenate(parts)


# --------------------------------------------------------------------------- scene lists and splits
#: Held-apart evaluation scene of the embedded dataset (plaza seed 5, the synthetic test "video").
SYNTHETIC_EVAL_SCENE = "synthetic:plaza-5"
#: The embedded dataset's validation scene (plaza seed 4): neither the training scene nor the test
#: scene, so what is chosen on it (a run's best/ model, a study's hyperparameters) is not chosen
#: on the numbers that are reported.
SYNTHETIC_VAL_SCENE = "synthetic:plaza-4"


def validation_scenes(dataset: str) -> list[str] | None:
    """Default validation scenes of a dataset, apart from its `scene_split` training and test scenes.

    ``synthetic``: ``plaza-4``. None for SDD and inD, whose default splits train on every video
    that is not a test video (TrajNet's and the inD protocol's splits have no validation videos).
    """
    return [SYNTHETIC_VAL_SCENE] if dataset == "synthetic" else None


def expand_scenes(patterns: str | list[str] | tuple[str, ...], data_root: DataRootLike = None) -> list[str]:
    """Scene ids matched by one id / glob or a list of them, in order, without duplicates."""
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    if isinstance(patterns, str):
        patterns = [patterns]
    out: list[str] = []
    for pattern in patterns:
        out += [s for s in expand_scene_pattern(pattern, data_root) if s not in out]
    return out


def scene_split(dataset: str, data_root: DataRootLike = None) -> tuple[list[str], list[str]]:
    """Default (train, eval) scene ids of a dataset, split by video so they never overlap.

    ``synthetic``: ``plaza`` / ``plaza-5`` (another seed of the generator, i.e. another "video");
    ``sdd``: the TrajNet training videos under the data root / its test videos (`SDD_TEST_VIDEOS`);
    ``ind``: recordings 07+ / 00-06 (`IND_TEST_RECORDINGS`). Other datasets have no default.
    """
    data_root = DataRoot.resolve(data_root)  # once, for every call below
    if dataset == "synthetic":
        return ["synthetic:plaza"], [SYNTHETIC_EVAL_SCENE]
    if dataset == "sdd":
        spec = SplitSpec(test=SDD_TEST_VIDEOS, val_fraction=0.0)
    elif dataset == "ind":
        spec = SplitSpec(test=IND_TEST_RECORDINGS, val_fraction=0.0)
    else:
        raise ValueError(f"no default train/eval split for dataset {dataset!r}; pass eval_scenes explicitly")
    ids = list_scenes(dataset, data_root)
    train, test = spec.select(ids, "train"), spec.select(ids, "test")
    if not train or not test:
        raise ValueError(
            f"{dataset}: the default split needs training and test scenes under the data root; "
            f"found {len(train)} train and {len(test)} test"
        )
    return train, test
