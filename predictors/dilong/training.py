"""Training the Di-Long teacher/student pair: presets, the epoch loop, checkpoints, resume, DDP.

``dilong predict train --config cpu|paper --dataset sdd --setting long|short`` calls `train`.
Each epoch: shuffled batches (x8 dihedral augmentation), Adam, a progress bar with the loss
terms; then validation (best-of-20 ADE/FDE of the student on the validation videos, carved from
the training split by video); one CSV row; the checkpoint written atomically with its config
beside it; the best checkpoint by validation FDE kept. Every random draw of an epoch comes from
generators seeded by (seed, epoch), so ``--resume`` continues exactly where an interrupted run
would have been. Under ``torchrun --nproc_per_node N`` the same loop runs with DDP (gloo on CPU,
nccl on GPU), each rank on its share of the batches; rank 0 validates and writes.

One commit per epoch: ``best.pt`` (if the epoch improved), then ``last.pt`` (the truth: it holds
every epoch's metrics row), then ``metrics.csv`` rewritten from those rows. A kill anywhere leaves
a run that ``--resume`` continues to the same weights and CSV as an uninterrupted one. A run folder
that holds files is never trained into again without ``--resume`` (or ``--overwrite``), and
``--resume`` refuses settings other than the run's (see `RESUMABLE_DIFFERENCES`).

Checkpoint format (version 2): a ``torch.save`` zip whose payload carries ``checksums`` (the
`~predictors.integrity.digest_arrays` of the weights and of the optimiser state) and whose zip
comment is ``dilong-sha256:<sha256 of every byte before it>``, so a changed byte anywhere in the
file is a `ChecksumError` on load, never a loaded model. `rewrite_checkpoint` converts version 1.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import shutil
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from predictors.atomic import atomic_path, atomic_write_json, atomic_write_text
from predictors.data import catalog
from predictors.data.root import DataRoot
from predictors.data.windows import WindowConfig, Windows
from predictors.dilong.crops import CropSpec, SceneMaps, to_meters
from predictors.dilong.dataset import WindowDataset
from predictors.dilong.model import _DISTILLATIONS, DiLongConfig, DiLongNet
from predictors.integrity import ChecksumError, digest_arrays, json_digest
from predictors.metrics import displacement_errors

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "dilong-crowd/dilong-checkpoint"
CHECKPOINT_VERSION = 2  # 2: content checksums (payload and file); 1 had none

#: Train-config fields a resumed run may differ in: where it runs, and for how long.
RESUMABLE_DIFFERENCES = ("out", "epochs", "threads", "device", "data_root")

#: Fields added to a stored section after its checkpoints shipped, with the value that reproduces
#: what those checkpoints did (filled in when absent; any other missing field is refused).
ADDED_FIELDS: dict[str, dict[str, Any]] = {
    "model_config": {"goal_coords": False, "use_goal": True},
    "crop": {"heading_aligned": False, "lookahead_m": 0.0},
}

#: What a run writes into its folder (``--overwrite`` removes these, and only these).
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "config.json", "tensorboard")


@dataclass
class DiLongTrainConfig:
    """One training run. ``preset`` fills model, crop and optimiser sizes (see `PRESETS`)."""

    preset: str = "cpu"  # "cpu" (minutes on 2 cores), "cpu-v1" (cpu before its crops looked ahead) or "paper"
    dataset: str = "sdd"  # see TRAIN_DATASETS: the processed SDD splits, raw SDD, inD or the plaza
    setting: str = "long"  # "long" (1 fps, 5 + 30) or "short" (2.5 fps, 8 + 12)
    window: dict = field(default_factory=dict)  # WindowConfig overrides (not for the fixed "sdd" files)
    out: str = "runs/dilong"  # output folder: checkpoints, metrics.csv, config.json
    epochs: int = 30
    batch_size: int = 16
    lr: float = 3e-4
    # "constant": Adam at ``lr`` throughout; "cosine": ``lr`` decayed along a half cosine to
    # ``lr`` x ``lr_final_ratio`` at the last step (`learning_rate`), so the last epochs settle
    # instead of swinging (at a constant 5e-4 the validation FDE swung 100-300 px between epochs)
    lr_schedule: str = "constant"
    lr_final_ratio: float = 0.01
    # an exponential moving average of the weights after each step (0: none), which validation,
    # best.pt and so serving use: at a constant rate the weights swing (validation FDE 100-300 px
    # from one epoch to the next) and their average sits in the middle of the swing (Polyak
    # averaging, as timm's ModelEmaV2 and diffusion models' EMA); 0.999 averages ~1,000 steps
    ema_decay: float = 0.0
    weight_decay: float = 0.0
    seed: int = 0
    augment: bool = True  # Y-Net's x8 rotations/flips
    val_samples: int = 20  # best-of-K on validation
    val_max_windows: int = 512  # validation subset size (deterministic), to keep epochs short
    max_train_windows: int | None = None  # cap for smoke runs
    threads: int | None = None  # torch intra-op threads (None: torch's default)
    device: str = "cpu"
    data_root: str | None = None
    model: dict = field(default_factory=dict)  # DiLongConfig overrides
    crop: dict = field(default_factory=dict)  # CropSpec overrides

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: Training dataset -> the catalog windows it reads. ``sdd`` is the literature's processed splits
#: (fixed 5 + 30 / 8 + 12 windows); the others are cut from scenes, so ``window`` may change the
#: horizon (e.g. the horizon benchmark's 60 s windows from the raw SDD annotations).
TRAIN_DATASETS: dict[str, str] = {
    "sdd": "sdd-processed",
    "sdd-raw": "sdd",
    "ind": "ind",
    "synthetic": "synthetic",
}

#: Learning-rate schedules (`DiLongTrainConfig.lr_schedule`).
LR_SCHEDULES = ("constant", "cosine")

#: The `cpu` preset's sizes before its long-term crops looked ahead (kept as the `cpu-v1` preset:
#: what `sdd_long_cpu` and `sdd_long_cpu_v2` were trained with).
_CPU_V1: dict[str, dict[str, Any]] = {
    "train": {"epochs": 40, "batch_size": 16, "lr": 5e-4},
    "crop": {"long": {"grid": 32, "meters_per_cell": 2.0}, "short": {"grid": 32, "meters_per_cell": 0.5}},
    "model": {
        "unet_encoder": (16, 16, 32, 32, 32),
        "unet_decoder": (32, 32, 32, 16, 16),
        "unet_centre": 64,
        "d_model": 32,
        "n_layers": 1,
        "n_heads": 2,
        "ff_mult": 2,
        "patch_size": 8,
        "ttst_draws": 1000,
        "kmeans_iters": 5,
        # three future positions a token: a third of the decode steps (see the README's trade-off)
        "chunk": 3,
    },
    "setting_model": {},
}

#: Presets: model/crop/optimiser sizes, the crop and ``setting_model`` (model options of one
#: setting only) per setting. ``cpu`` was chosen by the measured trade-off in the README: long-term
#: crops centred 16 m ahead of the agent (one centred on it leaves 28 % of SDD's 30 s goals outside)
#: and the goal and waypoint coordinates in the decoder's tokens (so it follows them); the short
#: term keeps `cpu-v1`'s (its 4.8 s futures stay well inside +-8 m).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
        **_CPU_V1,
        "crop": {**_CPU_V1["crop"], "long": {**_CPU_V1["crop"]["long"], "lookahead_m": 16.0}},
        "setting_model": {"long": {"goal_coords": True}},
    },
    "cpu-v1": _CPU_V1,
    "paper": {
        "train": {"epochs": 500, "batch_size": 8, "lr": 1e-4},
        "crop": {
            "long": {"grid": 256, "meters_per_cell": 0.3},
            "short": {"grid": 256, "meters_per_cell": 0.1},
        },
        "model": {},
        "setting_model": {},
    },
}


def resolve_config(config: DiLongTrainConfig, overrides: dict[str, Any] | None = None) -> DiLongTrainConfig:
    """Fill preset values the caller did not set explicitly (``overrides`` = the explicit ones)."""
    if config.preset not in PRESETS:
        raise ValueError(f"unknown preset {config.preset!r}; expected one of {sorted(PRESETS)}")
    if config.setting not in ("long", "short"):
        raise ValueError(f"unknown setting {config.setting!r}; expected 'long' or 'short'")
    if config.dataset not in TRAIN_DATASETS:
        raise ValueError(
            f"unknown training dataset {config.dataset!r}; expected one of {sorted(TRAIN_DATASETS)}"
        )
    if config.window and config.dataset == "sdd" and not set(config.window) <= {"pred_len", "stride"}:
        raise ValueError(
            "the processed SDD files fix the windows: with dataset sdd only a shorter pred_len (their "
            "future cut) and a shorter training stride (tracks re-cut) may be set; other window "
            f"overrides need sdd-raw, ind or synthetic (got window={config.window})"
        )
    window = window_config(config)  # unknown window fields fail here, before any data is read
    fixed = WindowConfig.preset(config.setting)
    if config.dataset == "sdd" and window.pred_len > fixed.pred_len:
        raise ValueError(
            f"the processed SDD {config.setting}-term windows have {fixed.pred_len} future steps: window "
            f"pred_len may cut them to 1..{fixed.pred_len}, got {window.pred_len}"
        )
    if config.dataset == "sdd" and window.stride > fixed.stride:
        raise ValueError(
            f"the processed SDD {config.setting}-term windows are {fixed.stride} steps apart on a track: "
            f"window stride may re-cut them every 1..{fixed.stride} steps, got {window.stride}"
        )
    preset = PRESETS[config.preset]
    explicit = overrides or {}
    values = config.to_dict()
    for key, value in preset["train"].items():
        if key not in explicit:
            values[key] = value
    values["crop"] = {**preset["crop"][config.setting], **config.crop}
    values["model"] = {**preset["model"], **preset["setting_model"].get(config.setting, {}), **config.model}
    if values["model"].get("use_goal") is False and "goal_coords" not in config.model:
        values["model"]["goal_coords"] = False  # the preset's goal coordinates need a goal module
    resolved = DiLongTrainConfig(**values)
    check_config(resolved)
    return resolved


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_config(config: DiLongTrainConfig) -> None:
    """A ValueError naming the first option out of its range (as field and command-line flag)."""
    at_least_one = {
        "epochs": "--epochs",
        "batch_size": "--batch-size",
        "val_samples": None,
        "val_max_windows": "--val-max-windows",
    }
    optional_at_least_one = {"max_train_windows": "--max-train-windows", "threads": "--threads"}

    def name(field_name: str, flag: str | None) -> str:
        return f"{field_name} ({flag})" if flag else field_name

    for key, flag in at_least_one.items():
        value = getattr(config, key)
        if not _is_int(value) or value < 1:
            raise ValueError(f"{name(key, flag)} must be a whole number of at least 1, got {value!r}")
    for key, flag in optional_at_least_one.items():
        value = getattr(config, key)
        if value is not None and (not _is_int(value) or value < 1):
            raise ValueError(
                f"{name(key, flag)} must be a whole number of at least 1 (or unset for all), got {value!r}"
            )
    if not _is_int(config.seed) or config.seed < 0:
        raise ValueError(f"seed (--seed) must be a whole number of at least 0, got {config.seed!r}")
    if not isinstance(config.lr, (int, float)) or not math.isfinite(config.lr) or config.lr <= 0:
        raise ValueError(f"lr (--lr) must be a finite number above 0, got {config.lr!r}")
    if config.lr_schedule not in LR_SCHEDULES:
        raise ValueError(
            f"lr_schedule (--lr-schedule) must be one of {list(LR_SCHEDULES)}, got {config.lr_schedule!r}"
        )
    if not (isinstance(config.ema_decay, int | float) and 0 <= config.ema_decay < 1):
        raise ValueError(f"ema_decay must be a number in [0, 1), got {config.ema_decay!r}")
    ratio = config.lr_final_ratio
    if not isinstance(ratio, (int, float)) or not math.isfinite(ratio) or not 0 <= ratio <= 1:
        raise ValueError(f"lr_final_ratio must be a number in [0, 1], got {ratio!r}")
    wd = config.weight_decay
    if not isinstance(wd, (int, float)) or not math.isfinite(wd) or wd < 0:
        raise ValueError(f"weight_decay must be a finite number of at least 0, got {wd!r}")
    _check_device(config.device)


def _check_device(device: str) -> None:
    kind, _, index = str(device).partition(":")
    if kind == "cpu" and not index:
        return
    if kind != "cuda" or (index and not index.isdigit()):
        raise ValueError(f"device (--device) must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device (--device) {device!r} needs a CUDA GPU and torch sees none; use --device cpu"
        )
    if index and int(index) >= torch.cuda.device_count():
        raise ValueError(
            f"device (--device) {device!r}: torch sees {torch.cuda.device_count()} CUDA devices "
            f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})"
        )


def model_config(config: DiLongTrainConfig, obs_len: int, pred_len: int) -> DiLongConfig:
    spec = crop_spec(config)
    base: dict[str, Any] = {"obs_len": obs_len, "pred_len": pred_len, "grid": spec.grid}
    if config.setting == "short":  # Y-Net's short-term sampling
        base |= {"temperature": 1.0, "ttst_threshold": 0.01}
    known = {f.name for f in dataclasses.fields(DiLongConfig)}
    unknown = sorted(set(config.model) - known)
    if unknown:
        raise ValueError(f"unknown model options {unknown}; DiLongConfig has {sorted(known)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in {**base, **config.model}.items()}
    return DiLongConfig(**values)


def stored_train_config(train_config: dict[str, Any]) -> DiLongTrainConfig:
    """The `DiLongTrainConfig` of a stored train config dict (keys it does not know left out)."""
    fields = {f.name for f in dataclasses.fields(DiLongTrainConfig)}
    return DiLongTrainConfig(**{k: v for k, v in train_config.items() if k in fields})


def effective_settings(train_config: dict[str, Any]) -> dict[str, Any]:
    """What a stored train config trains, whatever its preset is named or its overrides spelled:
    the full model (`DiLongConfig`, lengths aside) and crop in place of the preset and override
    dicts. Two configs that differ only in how they say the same thing compare equal."""
    config = stored_train_config(train_config)
    # from the dataclass, so a config stored before a field was added reads as that field's default
    out = {k: v for k, v in config.to_dict().items() if k not in ("preset", "model", "crop")}
    out["model"] = dataclasses.asdict(model_config(config, obs_len=1, pred_len=2))
    out["crop"] = dataclasses.asdict(crop_spec(config))
    return _plain(out)


def window_config(config: DiLongTrainConfig) -> WindowConfig:
    """The setting's window preset with the config's ``window`` overrides."""
    known = {f.name for f in dataclasses.fields(WindowConfig)}
    unknown = sorted(set(config.window) - known)
    if unknown:
        raise ValueError(f"unknown window options {unknown}; WindowConfig has {sorted(known)}")
    return WindowConfig.preset(config.setting, **config.window)


def crop_spec(config: DiLongTrainConfig) -> CropSpec:
    known = {f.name for f in dataclasses.fields(CropSpec)}
    unknown = sorted(set(config.crop) - known)
    if unknown:
        raise ValueError(f"unknown crop options {unknown}; CropSpec has {sorted(known)}")
    return CropSpec(**config.crop)


# --------------------------------------------------------------------------- distributed
def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _init_distributed(device: str) -> tuple[int, int]:
    rank, world = _dist_info()
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        torch.distributed.init_process_group(backend=backend)
    return rank, world


# --------------------------------------------------------------------------- checkpoints
_FILE_TAG = b"dilong-sha256:"
_FILE_TRAILER = len(_FILE_TAG) + 64  # the zip comment: the tag and a hex sha256


def _optimizer_digest(state: dict[str, Any]) -> str:
    """The digest of an optimiser state dict: its tensors by name, and its param groups."""
    arrays = {f"state/{pid}/{key}": value for pid, per in state.get("state", {}).items()
              for key, value in per.items()}  # fmt: skip
    return json_digest({"state": digest_arrays(arrays), "param_groups": state.get("param_groups", [])})


def _checksums(payload: dict[str, Any]) -> dict[str, str]:
    sums = {"model": digest_arrays(payload["model"]), "optimizer": _optimizer_digest(payload["optimizer"])}
    if "ema" in payload:  # a run's averaged weights (ema_decay), in last.pt only
        sums["ema"] = digest_arrays(payload["ema"])
    return sums


def _sign_zip(data: bytes) -> bytes:
    """``torch.save``'s zip with the sha256 of all its bytes as the zip comment (still a valid zip)."""
    if data[-22:-18] != b"PK\x05\x06" or data[-2:] != b"\x00\x00":
        raise RuntimeError("torch.save wrote a zip without a bare end record; cannot add the file checksum")
    head = data[:-2] + struct.pack("<H", _FILE_TRAILER)
    return head + _FILE_TAG + hashlib.sha256(head).hexdigest().encode("ascii")


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """torch.save with content checksums to a temp file, then rename (never a half-written checkpoint)."""
    payload = {**payload, "checksums": _checksums(payload)}
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = _sign_zip(buf.getvalue())
    with atomic_path(path, suffix=".pt") as tmp:
        tmp.write_bytes(data)


_REWRITE_HINT = (
    'convert it once with `python -c "from predictors.dilong.training import rewrite_checkpoint; '
    "rewrite_checkpoint('{path}')\"` (only for a file you trust), or train it again"
)


def _read_payload(path: Path, map_location: str, trusted: bool = False) -> tuple[dict[str, Any], bool]:
    """The payload and whether the file's own checksum matched (a `ChecksumError` if it does not)."""
    data = path.read_bytes()
    body, tail = data[:-_FILE_TRAILER], data[-_FILE_TRAILER:]
    signed = tail.startswith(_FILE_TAG)
    if signed:
        expected = tail[len(_FILE_TAG) :].decode("ascii", errors="replace")
        found = hashlib.sha256(body).hexdigest()
        if expected != found:
            raise ChecksumError(
                f"{path} is damaged: its bytes do not match the checksum it was saved with (stored "
                f"{expected[:12]}..., file {found[:12]}...); copy it again or train it again"
            )
    try:
        # an unsigned file is foreign, old or damaged: unpickle only plain types from it
        payload = torch.load(
            io.BytesIO(data), map_location=map_location, weights_only=not (signed or trusted)
        )
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a Di-Long checkpoint of this project (expected format {CHECKPOINT_FORMAT!r})"
        )
    return payload, signed


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> dict[str, Any]:
    """A checkpoint written by `train_dilong`, checked byte for byte; a clear ValueError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    payload, signed = _read_payload(path, map_location)
    version = payload.get("version")
    if version != CHECKPOINT_VERSION:
        if isinstance(version, int) and version < CHECKPOINT_VERSION:
            raise ValueError(
                f"{path} is a version-{version} checkpoint without content checksums and this code reads "
                f"version {CHECKPOINT_VERSION}: " + _REWRITE_HINT.format(path=path)
            )
        raise ValueError(
            f"{path}: checkpoint version {version}, this code reads {CHECKPOINT_VERSION}; update the code"
        )
    if not signed:
        raise ChecksumError(
            f"{path} is damaged: the checksum at its end is missing or garbled (was it cut or edited?); "
            "copy it again or train it again"
        )
    stored = payload.get("checksums")
    if not isinstance(stored, dict) or stored != _checksums(payload):
        raise ChecksumError(
            f"{path} is damaged: its weights or optimiser state do not match their checksums; copy it "
            "again or train it again"
        )
    check_stored_config(payload, f"checkpoint {path}")
    return payload


def rewrite_checkpoint(path: str | Path) -> Path:
    """Convert a version-1 checkpoint to the current format in place, weights and metadata unchanged.

    Version 1 had no checksums, so nothing can prove the old file intact: convert only files you
    trust. Its metrics history is taken from the ``metrics.csv`` beside it (rows up to its epoch;
    the checkpoint's own row wins), or is its own row alone. A current-version file is only checked.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    payload, _ = _read_payload(path, "cpu", trusted=True)
    if payload.get("version") == CHECKPOINT_VERSION:
        load_checkpoint(path)
        return path
    if payload.get("version") != 1:
        raise ValueError(f"{path}: checkpoint version {payload.get('version')}, expected 1 to convert")
    weights = digest_arrays(payload["model"])
    payload.pop("checksums", None)
    payload["version"] = CHECKPOINT_VERSION
    payload.setdefault("history", _history_from_csv(path.parent / "metrics.csv", payload))
    save_checkpoint(path, payload)
    if digest_arrays(load_checkpoint(path)["model"]) != weights:  # pragma: no cover - a save bug
        raise RuntimeError(f"{path}: the rewritten weights differ from the original's")
    return path


def _history_from_csv(csv_path: Path, payload: dict[str, Any]) -> list[dict[str, Any]]:
    """An old run's metrics rows up to the checkpoint's epoch, from its CSV; its own row from the payload."""
    last = int(payload["epoch"]) + 1
    by_epoch: dict[int, dict[str, Any]] = {}
    if csv_path.is_file():
        with open(csv_path, newline="") as fh:
            for raw in csv.DictReader(fh):
                try:
                    row = {
                        k: int(v) if k == "epoch" else float(v) for k, v in raw.items() if v not in ("", None)
                    }
                except ValueError:
                    continue
                if 1 <= row.get("epoch", 0) <= last:
                    by_epoch[int(row["epoch"])] = row
    by_epoch[last] = dict(payload["metrics"])
    return [by_epoch[e] for e in sorted(by_epoch)]


def build_model(payload: dict[str, Any], path: str | Path | None = None) -> tuple[DiLongNet, CropSpec, dict]:
    """The network, crop spec and train config stored in a checkpoint (``path``: named in errors).

    Every stored config is checked first (`check_stored_config`): a wrong-typed, missing or extra
    value is one ValueError sentence naming the checkpoint and the key, never a traceback.
    """
    where = f"checkpoint {path}" if path is not None else "checkpoint"
    mcfg, spec, train_config = check_stored_config(payload, where)
    try:
        net = DiLongNet(mcfg)
    except Exception as exc:  # sizes the config allows but torch cannot build (e.g. out of memory)
        raise ValueError(
            f"{where}: cannot build the network its model_config describes ({_one_line(exc)})"
        ) from None
    try:
        net.load_state_dict(payload["model"])
    except (RuntimeError, TypeError, ValueError, AttributeError, KeyError) as exc:
        first = _one_line(exc).split(":")[0]
        raise ValueError(
            f"{where}: its weights do not match its model_config ({first}): another version, or an "
            "edited config?"
        ) from None
    return net, spec, train_config


def _one_line(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shown(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


#: DiLongConfig fields that must be above 0 (the other numbers: at least 0), and their upper limits.
_MODEL_POSITIVE = frozenset(
    {"obs_len", "pred_len", "grid", "unet_centre", "d_model", "n_layers", "n_heads", "kv_heads", "ff_mult",
     "chunk", "patch_size", "ttst_draws", "sigma", "temperature", "waypoint_sigma_factor", "waypoint_ratio"}
)  # fmt: skip
_MODEL_OPTIONAL_INT = frozenset({"anchor", "heatmap_radius"})
_MODEL_INT_TUPLES = frozenset({"unet_encoder", "unet_decoder"})
_MAX_INT = 10**6  # no size or count of a Di-Long config comes near this


def _check_section(payload: dict[str, Any], section: str, cls: type, where: str) -> dict[str, Any]:
    cfg = payload.get(section)
    if section not in payload:
        raise ValueError(f"{where} has no {section!r} (written by another version?)")
    if not isinstance(cfg, dict):
        raise ValueError(f"{where}: {section} must be a dict of {cls.__name__} fields, got {_shown(cfg)}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted((k for k in cfg if k not in known), key=repr)
    if unknown:
        raise ValueError(
            f"{where}: {section} has unknown field(s) {_shown(unknown, 120)} (written by another version?)"
        )
    missing = [k for k in known if k not in cfg and k not in ADDED_FIELDS.get(section, {})]
    if missing:
        raise ValueError(f"{where}: {section} lacks field(s) {missing} (written by another version?)")
    return _with_added(section, cfg)


def _with_added(section: str, cfg: dict[str, Any]) -> dict[str, Any]:
    """A stored section with the `ADDED_FIELDS` it predates filled in (their old behaviour)."""
    return {**ADDED_FIELDS.get(section, {}), **cfg}


def _check_number(
    where: str, key: str, value: Any, kind: str, positive: bool, optional: bool = False
) -> None:
    if optional and value is None:
        return
    if kind == "int":
        ok = _is_int(value) and (value >= 1 if positive else value >= 0) and value <= _MAX_INT
        want = f"a whole number {'from 1' if positive else 'from 0'} to {_MAX_INT}"
    else:
        ok = (
            isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_))
            and _finite(value)
            and (value > 0 if positive else value >= 0)
        )
        want = f"a finite number {'above 0' if positive else 'of at least 0'}"
    if not ok:
        raise ValueError(
            f"{where}: {key} must be {want}{' or None' if optional else ''}, got {_shown(value)}"
        )


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def check_stored_config(
    payload: dict[str, Any], where: str = "checkpoint"
) -> tuple[DiLongConfig, CropSpec, dict]:
    """The model config, crop spec and train config of a checkpoint's payload, checked.

    A wrong-typed, out-of-range, missing or extra value is a one-sentence ValueError that names
    ``where`` (the checkpoint) and the key; what a valid checkpoint stores comes back unchanged.
    """
    cfg = _check_section(payload, "model_config", DiLongConfig, where)
    defaults = {f.name: f.default for f in dataclasses.fields(DiLongConfig)}
    for key, value in cfg.items():
        name = f"model_config {key!r}"
        if key in _MODEL_INT_TUPLES:
            if (
                not isinstance(value, (tuple, list))
                or not 1 <= len(value) <= 16
                or not all(_is_int(v) and 1 <= v <= _MAX_INT for v in value)
            ):
                raise ValueError(
                    f"{where}: {name} must be 1 to 16 whole numbers of at least 1, got {_shown(value)}"
                )
        elif key in _MODEL_OPTIONAL_INT:
            _check_number(where, name, value, "int", False, optional=True)
        elif key == "distillation":
            if not isinstance(value, str) or value not in _DISTILLATIONS:
                raise ValueError(
                    f"{where}: {name} must be one of {list(_DISTILLATIONS)}, got {_shown(value)}"
                )
        elif isinstance(defaults[key], bool):
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{where}: {name} must be True or False, got {_shown(value)}")
        elif isinstance(defaults[key], int):
            _check_number(where, name, value, "int", key in _MODEL_POSITIVE)
        elif isinstance(defaults[key], float):
            _check_number(where, name, value, "float", key in _MODEL_POSITIVE)
    if not cfg["dropout"] < 1:
        raise ValueError(f"{where}: model_config 'dropout' must be below 1, got {_shown(cfg['dropout'])}")
    if cfg["sigma"] > cfg["grid"]:
        raise ValueError(
            f"{where}: model_config 'sigma' ({cfg['sigma']!r} cells) exceeds its 'grid' ({cfg['grid']} cells)"
        )
    try:
        mcfg = DiLongConfig(**cfg)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: model_config is not a valid DiLongConfig: {_one_line(exc)}") from None

    crop = _check_section(payload, "crop", CropSpec, where)
    _check_number(where, "crop 'grid'", crop["grid"], "int", True)
    _check_number(where, "crop 'meters_per_cell'", crop["meters_per_cell"], "float", True)
    _check_number(where, "crop 'n_classes'", crop["n_classes"], "int", True)
    _check_number(where, "crop 'subcell'", crop["subcell"], "int", True)
    _check_number(where, "crop 'lookahead_m'", crop["lookahead_m"], "float", False)
    try:
        spec = CropSpec(**crop)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: crop is not a valid CropSpec: {_one_line(exc)}") from None
    if spec.grid != mcfg.grid:
        raise ValueError(f"{where}: crop 'grid' ({spec.grid}) differs from model_config 'grid' ({mcfg.grid})")

    train_config = payload.get("train_config")
    if not isinstance(train_config, dict) or not all(isinstance(k, str) for k in train_config):
        raise ValueError(f"{where}: train_config must be a dict of options, got {_shown(train_config)}")
    _check_number(where, "'fps'", payload.get("fps"), "float", True)
    return mcfg, spec, train_config


# --------------------------------------------------------------------------- evaluation
@torch.no_grad()
def predict_windows(
    net: DiLongNet,
    dataset: WindowDataset,
    indices: np.ndarray,
    samples: int,
    seed: int,
    batch_size: int = 64,
) -> np.ndarray:
    """(n, S, K_f, 2) metre forecasts of the student for the given window indices."""
    net.eval()
    gen = torch.Generator().manual_seed(seed)
    out = []
    for start in range(0, len(indices), batch_size):
        idx = indices[start : start + batch_size]
        batch = dataset.batch(idx, np.zeros(len(idx), np.int64))
        cells = net.predict(batch, samples, gen).cpu().numpy().astype(np.float64)
        out.append(
            to_meters(
                cells,
                batch["centre"].numpy(),
                dataset.spec,
                np.zeros(len(idx), np.int64),
                batch["rotation"].numpy(),
            )
        )
    return np.concatenate(out) if out else np.zeros((0, samples, dataset.windows.pred_len, 2))


def validate(net: DiLongNet, dataset: WindowDataset, indices: np.ndarray, samples: int, seed: int) -> dict:
    pred = predict_windows(net, dataset, indices, samples, seed)
    gt = dataset.windows.fut[indices]
    ade, fde = displacement_errors(pred, gt)
    px = 1.0 / dataset.windows.meters_per_pixel[indices]
    return {
        "val_ade_m": float(np.mean(ade)),
        "val_fde_m": float(np.mean(fde)),
        "val_ade_px": float(np.mean(ade * px)),
        "val_fde_px": float(np.mean(fde * px)),
    }


# --------------------------------------------------------------------------- training
def load_split(config: DiLongTrainConfig, split: str, root: DataRoot) -> Windows:
    """The run's windows of ``split`` (train, or val carved from it by video)."""
    window = None if config.dataset == "sdd" and not config.window else window_config(config)
    return catalog.load_windows(TRAIN_DATASETS[config.dataset], config.setting, split, root, config=window)


def scene_maps(config: DiLongTrainConfig, root: DataRoot) -> SceneMaps:
    """The semantic maps the run's windows are cropped from."""
    if config.dataset in ("sdd", "sdd-raw"):
        # a raw video without a mask trains unlabeled, as serving treats it; the processed splits need all
        return SceneMaps.from_data_root(root, strict=config.dataset == "sdd")
    return SceneMaps.from_catalog(root)


def learning_rate(config: DiLongTrainConfig, step: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of ``total_steps`` (`LR_SCHEDULES`).

    A function of the step alone, so a resumed run sets the same rates as an uninterrupted one.
    """
    if config.lr_schedule == "constant" or total_steps <= 1:
        return config.lr
    final = config.lr * config.lr_final_ratio
    return final + 0.5 * (config.lr - final) * (1.0 + math.cos(math.pi * step / (total_steps - 1)))


def ema_decay(decay: float, step: int) -> float:
    """The averaging's decay after optimiser step ``step`` (0-based): ``decay``, warmed up.

    ``min(decay, (1 + step) / (10 + step))`` as TensorFlow's ExponentialMovingAverage with
    ``num_updates``: a plain average of 0.999 would still hold half of the random initial weights
    after 700 steps, and an average of weights that far apart is no model at all.
    """
    return min(decay, (1.0 + step) / (10.0 + step))


def _epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 1]).permutation(n)


def train_dilong(
    config: DiLongTrainConfig, resume: bool = False, progress: bool = True, overwrite: bool = False
) -> Path:
    """Run (or resume) training; returns the output folder. See the module docstring.

    A folder that holds files is refused unless ``resume`` (continue the run there, with its
    settings) or ``overwrite`` (remove that run's files first).
    """
    check_config(config)
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite replaces it: pass only one")
    out = Path(config.out)
    last = out / "last.pt"
    # every rank decides from the folder as it is before any rank writes (rank 0 writes only
    # after the process group has formed, which waits for all of them)
    previous = _previous_run(out, config, resume, overwrite)
    rank, world = _init_distributed(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    if rank == 0 and (overwrite or (resume and previous is None)):
        # --overwrite: the earlier run goes; --resume without last.pt: no epoch was committed
        _remove_run_files(out, keep=("config.json",) if resume else ())
    out.mkdir(parents=True, exist_ok=True)
    root = DataRoot.resolve(config.data_root)  # once: the splits and the maps read the same root
    train_w = load_split(config, "train", root)
    val_w = load_split(config, "val", root)
    if config.max_train_windows is not None:
        train_w = train_w.select(np.arange(min(len(train_w), config.max_train_windows)))
    if len(train_w) == 0 or len(val_w) == 0:
        raise ValueError(
            f"{config.dataset} {config.setting}-term has {len(train_w)} training and {len(val_w)} validation "
            "windows; training needs at least one of each"
        )
    spec = crop_spec(config)
    mcfg = model_config(config, train_w.obs_len, train_w.pred_len)
    maps = scene_maps(config, root)
    train_ds = WindowDataset(train_w, maps, spec, augment=config.augment, seed=config.seed)
    val_ds = WindowDataset(val_w, maps, spec, augment=False, seed=config.seed)
    val_idx = np.random.default_rng([config.seed, 2]).permutation(len(val_w))[: config.val_max_windows]
    val_idx.sort()
    meta = {
        "train_config": config.to_dict(),
        "model_config": dataclasses.asdict(mcfg),
        "crop": dataclasses.asdict(spec),
        "train_windows": len(train_w),
        "val_windows": len(val_w),
        "val_scenes": sorted(val_w.counts_by_scene()),
        "fps": train_w.fps,
    }

    torch.manual_seed(config.seed)
    net = DiLongNet(mcfg).to(config.device)
    optim = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch, best_fde = 0, math.inf
    history: list[dict[str, Any]] = []
    # the averaged weights (a copy of the net, never trained itself) when ema_decay is set
    ema = copy.deepcopy(net).requires_grad_(False) if config.ema_decay else None
    if previous is not None:
        for key in ("model_config", "crop", "train_windows", "val_windows", "val_scenes", "fps"):
            before = _with_added(key, previous[key]) if key in ADDED_FIELDS else previous[key]
            if _plain(before) != _plain(meta[key]):
                raise ValueError(
                    f"--resume: {last} was trained with another {key} ({_plain(before)}, now "
                    f"{_plain(meta[key])}): the code or the data changed; train into another --out"
                )
        net.load_state_dict(previous["model"])
        optim.load_state_dict(previous["optimizer"])
        if ema is not None:
            ema.load_state_dict(previous["ema"])
        start_epoch, best_fde = previous["epoch"] + 1, previous["best_val_fde_m"]
        history = [dict(row) for row in previous["history"]]
    model: torch.nn.Module = _Loss(net)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model)

    metrics_path = out / "metrics.csv"
    if rank == 0:
        atomic_write_json(out / "config.json", meta)
        if history:
            _write_csv(metrics_path, history)  # the checkpoint is the truth: a stale CSV is rebuilt
    writer_tb = _tensorboard(out) if rank == 0 else None
    show = progress and rank == 0
    epochs_bar = tqdm(
        total=config.epochs, initial=start_epoch, desc="training", unit="epoch", disable=not show
    )
    for epoch in range(start_epoch, config.epochs):
        epoch_t0 = time.perf_counter()
        torch.manual_seed(config.seed * 100_003 + epoch)
        train_ds.set_epoch(epoch)
        order = _epoch_order(len(train_w), config.seed, epoch)
        batches = [order[i : i + config.batch_size] for i in range(0, len(order), config.batch_size)]
        # the same on every rank and every epoch (fixed windows and batch size), so under DDP all
        # replicas step with the same rate
        steps_per_epoch = -(-len(batches) // world)
        batches = batches[rank::world]
        model.train()
        sums: dict[str, float] = {}
        t0 = time.perf_counter()
        bar = tqdm(
            batches, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not show, unit="batch", leave=False
        )
        for i, idx in enumerate(bar):
            for group in optim.param_groups:
                group["lr"] = learning_rate(
                    config, epoch * steps_per_epoch + i, config.epochs * steps_per_epoch
                )
            batch = train_ds.batch(idx)
            batch = {k: v.to(config.device) if torch.is_tensor(v) else v for k, v in batch.items()}
            total, terms = model(batch)
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            if ema is not None:
                decay = ema_decay(config.ema_decay, epoch * steps_per_epoch + i)
                with torch.no_grad():  # ema <- decay ema + (1 - decay) weights
                    torch._foreach_lerp_(list(ema.parameters()), list(net.parameters()), 1.0 - decay)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + (float(v.detach()) if torch.is_tensor(v) else float(v))
            loss_value = float(total.detach())
            sums["loss"] = sums.get("loss", 0.0) + loss_value
            bar.set_postfix(loss=f"{loss_value:.4g}")
        seconds = time.perf_counter() - t0
        if rank != 0:
            continue
        row = {"epoch": epoch + 1, "seconds": round(seconds, 3),
               "windows_per_s": round(sum(len(b) for b in batches) / max(seconds, 1e-9), 2)}  # fmt: skip
        row.update({k: v / max(len(batches), 1) for k, v in sums.items()})
        served = net if ema is None else ema  # what validation scores is what best.pt holds
        row.update(validate(served, val_ds, val_idx, config.val_samples, config.seed))
        improved = row["val_fde_m"] < best_fde
        best_fde = min(best_fde, row["val_fde_m"])
        row["best_val_fde_m"] = best_fde
        history.append(row)
        payload = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "epoch": epoch,
            "model": net.state_dict(),
            "optimizer": optim.state_dict(),
            **({"ema": ema.state_dict()} if ema is not None else {}),
            "best_val_fde_m": best_fde,
            "metrics": row,
            "history": history,
            **meta,
        }
        # the commit: best.pt first (a kill after it redoes this epoch and writes it again), then
        # last.pt, then the CSV from last.pt's rows
        if improved:  # best.pt serves the weights validation scored (the average, with ema_decay)
            best = {k: v for k, v in payload.items() if k != "ema"}
            save_checkpoint(out / "best.pt", {**best, "model": served.state_dict(), "optimizer": {}})
        save_checkpoint(last, payload)
        _write_csv(metrics_path, history)
        if writer_tb is not None:
            for k, v in row.items():
                if k != "epoch":
                    writer_tb.add_scalar(k, v, epoch + 1)
        log.info("epoch %d: %s", epoch + 1, json.dumps(row))
        epochs_bar.set_postfix(
            {
                "epoch_time": f"{time.perf_counter() - epoch_t0:.1f}s",
                "val_fde_m": f"{row['val_fde_m']:.3f}",
                "best_fde_m": f"{best_fde:.3f}",
            }
        )
        epochs_bar.update(1)
    epochs_bar.close()
    if world > 1:
        torch.distributed.barrier()
    return out


def _difference(key: str, saved: Any, asked: Any) -> str:
    """``key saved (asked new)``; for the model and crop sections only the fields that differ."""
    if isinstance(saved, dict) and isinstance(asked, dict):
        keys = sorted(k for k in set(saved) | set(asked) if saved.get(k) != asked.get(k))
        return ", ".join(f"{key} {k} {saved.get(k)!r} (asked {asked.get(k)!r})" for k in keys)
    return f"{key} {saved!r} (asked {asked!r})"


def _plain(value: Any) -> Any:
    """``value`` as JSON has it (tuples as lists), for comparing a saved config with a new one."""
    return json.loads(json.dumps(value))


def _previous_run(
    out: Path, config: DiLongTrainConfig, resume: bool, overwrite: bool
) -> dict[str, Any] | None:
    """The run in ``out`` to continue (its last checkpoint), after the checks on what ``out`` holds.

    None for a new run, or for ``resume`` of a run killed before its first epoch was committed.
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if not resume:
        if entries and not overwrite:
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            raise ValueError(
                f"{out} is not empty (it holds {shown}): pass --resume to continue the run there, "
                "--overwrite to replace it, or another --out"
            )
        return None
    last = out / "last.pt"
    if last.is_file():
        payload: dict[str, Any] | None = load_checkpoint(last)
        saved = payload["train_config"]
    elif (out / "config.json").is_file():
        payload = None  # killed during its first epoch: nothing committed, it starts again
        _refuse_restart_over_best(out)
        try:
            saved = json.loads((out / "config.json").read_text(encoding="utf-8"))["train_config"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--resume: {out / 'config.json'} is not a run's config ({exc})") from None
    else:
        raise FileNotFoundError(f"--resume: no checkpoint at {last} and no run started in {out}")
    now, saved = effective_settings(config.to_dict()), effective_settings(saved)
    differ = [k for k in sorted(set(saved) | set(now))
              if k not in RESUMABLE_DIFFERENCES and saved.get(k) != now.get(k)]  # fmt: skip
    if differ:
        details = ", ".join(_difference(k, saved.get(k), now.get(k)) for k in differ)
        raise ValueError(
            f"--resume: the run in {out} was trained with {details}; resume it with its own settings "
            f"(only {', '.join(RESUMABLE_DIFFERENCES)} may change) or train into another --out"
        )
    if now.get("lr_schedule") != "constant" and saved.get("epochs") != now.get("epochs"):
        raise ValueError(
            f"--resume: the run in {out} decays its learning rate over {saved.get('epochs')} epochs "
            f"({now.get('lr_schedule')} schedule), so it cannot be resumed with --epochs "
            f"{now.get('epochs')}: pass --epochs {saved.get('epochs')}, or train a longer run into "
            "another --out"
        )
    if payload is not None and payload["epoch"] + 1 > config.epochs:
        raise ValueError(
            f"--resume: {last} has trained {payload['epoch'] + 1} epochs, more than --epochs "
            f"{config.epochs}; pass --epochs {payload['epoch'] + 1} or more"
        )
    if payload is not None and not isinstance(payload.get("history"), list):
        raise ValueError(f"--resume: {last} has no metrics history; " + _REWRITE_HINT.format(path=last))
    return payload


def _refuse_restart_over_best(out: Path) -> None:
    """Refuse to restart a run whose ``last.pt`` is gone but whose ``best.pt`` is past epoch 1.

    A kill in the first epoch may leave that epoch's ``best.pt`` (it is written before ``last.pt``);
    a later ``best.pt`` without ``last.pt`` means the resumable state was removed, and restarting
    from epoch 1 would overwrite the trained weights.
    """
    best = out / "best.pt"
    if not best.is_file():
        return
    try:
        epoch = int(load_checkpoint(best)["epoch"])
    except (OSError, ValueError, KeyError, TypeError):
        epoch = None  # unreadable: not a first-epoch file written by this run either
    if epoch == 0:
        return
    trained = "an unreadable best.pt" if epoch is None else f"best.pt from epoch {epoch + 1}"
    raise ValueError(
        f"--resume: {out} holds {trained} but no last.pt, so the run cannot go on from where it "
        "stopped and restarting from epoch 1 would overwrite that best.pt: move it away or pass "
        "--overwrite to train again from epoch 1, or train into another --out"
    )


def _remove_run_files(out: Path, keep: tuple[str, ...] = ()) -> None:
    """Remove what a run writes into ``out`` (`RUN_FILES` and leftover temp files), nothing else."""
    if not out.is_dir():
        return
    for name in RUN_FILES:
        path = out / name
        if name in keep:
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    for name in RUN_FILES:
        for tmp in out.glob(f".{name}.*.tmp*"):
            tmp.unlink(missing_ok=True)


class _Loss(torch.nn.Module):
    """The training loss as a module's forward, so DDP can wrap it."""

    def __init__(self, net: DiLongNet):
        super().__init__()
        self.net = net

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        return self.net.loss(batch)


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write the metrics CSV from the checkpoint's rows (atomic: the old file stays whole on a crash)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))
