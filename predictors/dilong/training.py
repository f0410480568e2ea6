"""Training the Di-Long teacher/student pair: presets, the epoch loop, checkpoints, resume, DDP.

``dilong predict train --config cpu|paper --dataset sdd --setting long|short`` calls `train`.
Each epoch: shuffled batches (x8 dihedral augmentation), Adam, a progress bar with the loss
terms; then validation (best-of-20 ADE/FDE of the student on the validation videos, carved from
the training split by video); one CSV row; the checkpoint written atomically with its config
beside it; the best checkpoint by validation FDE kept. Every random draw of an epoch comes from
generators seeded by (seed, epoch), so ``--resume`` continues exactly where an interrupted run
would have been. Under ``torchrun --nproc_per_node N`` the same loop runs with DDP (gloo on CPU,
nccl on GPU), each rank on its share of the batches; rank 0 validates and writes.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
import os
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
from predictors.dilong.model import DiLongConfig, DiLongNet
from predictors.metrics import displacement_errors

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "dilong-crowd/dilong-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class DiLongTrainConfig:
    """One training run. ``preset`` fills model, crop and optimiser sizes (see `PRESETS`)."""

    preset: str = "cpu"  # "cpu" (minutes on 2 cores) or "paper" (the paper's sizes, for a GPU)
    dataset: str = "sdd"  # see TRAIN_DATASETS: the processed SDD splits, raw SDD, inD or the plaza
    setting: str = "long"  # "long" (1 fps, 5 + 30) or "short" (2.5 fps, 8 + 12)
    window: dict = field(default_factory=dict)  # WindowConfig overrides (not for the fixed "sdd" files)
    out: str = "runs/dilong"  # output folder: checkpoints, metrics.csv, config.json
    epochs: int = 30
    batch_size: int = 16
    lr: float = 3e-4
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

#: Presets: model/crop/optimiser sizes. ``cpu`` was chosen by the measured trade-off in the README.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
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
    },
    "paper": {
        "train": {"epochs": 500, "batch_size": 8, "lr": 1e-4},
        "crop": {
            "long": {"grid": 256, "meters_per_cell": 0.3},
            "short": {"grid": 256, "meters_per_cell": 0.1},
        },
        "model": {},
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
    if config.window and config.dataset == "sdd":
        raise ValueError(
            "window overrides need dataset sdd-raw, ind or synthetic: the processed SDD files fix the "
            f"windows (got window={config.window})"
        )
    window_config(config)  # unknown window fields fail here, before any data is read
    preset = PRESETS[config.preset]
    explicit = overrides or {}
    values = config.to_dict()
    for key, value in preset["train"].items():
        if key not in explicit:
            values[key] = value
    values["crop"] = {**preset["crop"][config.setting], **config.crop}
    values["model"] = {**preset["model"], **config.model}
    return DiLongTrainConfig(**values)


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
def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """torch.save to a temp file, then rename (never a half-written checkpoint)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_path(path, suffix=".pt") as tmp:
        tmp.write_bytes(buf.getvalue())


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> dict[str, Any]:
    """A checkpoint written by `train`, with a clear error for anything else."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a Di-Long checkpoint of this project (expected format {CHECKPOINT_FORMAT!r})"
        )
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path}: checkpoint version {payload.get('version')}, this code reads {CHECKPOINT_VERSION}"
        )
    return payload


def build_model(payload: dict[str, Any]) -> tuple[DiLongNet, CropSpec, dict]:
    """The network, crop spec and train config stored in a checkpoint."""
    cfg = payload["model_config"]
    known = {f.name for f in dataclasses.fields(DiLongConfig)}
    if set(cfg) - known:
        raise ValueError(
            f"checkpoint model config has unknown fields {sorted(set(cfg) - known)}: another version?"
        )
    net = DiLongNet(DiLongConfig(**cfg))
    try:
        net.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise ValueError(f"checkpoint weights do not match its config: {exc}") from None
    return net, CropSpec(**payload["crop"]), payload["train_config"]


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
        centres = dataset.windows.obs[idx, -1][:, None, None, :]
        out.append(to_meters(cells, centres, dataset.spec, np.zeros(len(idx), np.int64)[:, None, None]))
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
def _load_split(config: DiLongTrainConfig, split: str, root: DataRoot) -> Windows:
    window = None if config.dataset == "sdd" else window_config(config)
    return catalog.load_windows(TRAIN_DATASETS[config.dataset], config.setting, split, root, config=window)


def _scene_maps(config: DiLongTrainConfig, root: DataRoot) -> SceneMaps:
    if config.dataset in ("sdd", "sdd-raw"):
        # a raw video without a mask trains unlabeled, as serving treats it; the processed splits need all
        return SceneMaps.from_data_root(root, strict=config.dataset == "sdd")
    return SceneMaps.from_catalog(root)


def _epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 1]).permutation(n)


def train_dilong(config: DiLongTrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """Run (or resume) training; returns the output folder. See the module docstring."""
    rank, world = _init_distributed(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    root = DataRoot.resolve(config.data_root)  # once: the splits and the maps read the same root
    train_w = _load_split(config, "train", root)
    val_w = _load_split(config, "val", root)
    if config.max_train_windows is not None:
        train_w = train_w.select(np.arange(min(len(train_w), config.max_train_windows)))
    spec = crop_spec(config)
    mcfg = model_config(config, train_w.obs_len, train_w.pred_len)
    maps = _scene_maps(config, root)
    train_ds = WindowDataset(train_w, maps, spec, augment=config.augment, seed=config.seed)
    val_ds = WindowDataset(val_w, maps, spec, augment=False, seed=config.seed)
    val_idx = np.random.default_rng([config.seed, 2]).permutation(len(val_w))[: config.val_max_windows]
    val_idx.sort()

    torch.manual_seed(config.seed)
    net = DiLongNet(mcfg).to(config.device)
    optim = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch, best_fde = 0, math.inf
    last = out / "last.pt"
    if resume:
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        payload = load_checkpoint(last, config.device)
        if payload["model_config"] != dataclasses.asdict(mcfg):
            raise ValueError(f"--resume: {last} was trained with another model config; use a new --out")
        net.load_state_dict(payload["model"])
        optim.load_state_dict(payload["optimizer"])
        start_epoch, best_fde = payload["epoch"] + 1, payload["best_val_fde_m"]
    model: torch.nn.Module = _Loss(net)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model)

    meta = {
        "train_config": config.to_dict(),
        "model_config": dataclasses.asdict(mcfg),
        "crop": dataclasses.asdict(spec),
        "train_windows": len(train_w),
        "val_windows": len(val_w),
        "val_scenes": sorted(val_w.counts_by_scene()),
        "fps": train_w.fps,
    }
    if rank == 0:
        atomic_write_json(out / "config.json", meta)
    metrics_path = out / "metrics.csv"
    writer_tb = _tensorboard(out) if rank == 0 else None
    for epoch in range(start_epoch, config.epochs):
        torch.manual_seed(config.seed * 100_003 + epoch)
        train_ds.set_epoch(epoch)
        order = _epoch_order(len(train_w), config.seed, epoch)
        batches = [order[i : i + config.batch_size] for i in range(0, len(order), config.batch_size)]
        batches = batches[rank::world]
        model.train()
        sums: dict[str, float] = {}
        t0 = time.perf_counter()
        bar = tqdm(
            batches,
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not progress or rank != 0,
            unit="batch",
        )
        for idx in bar:
            batch = train_ds.batch(idx)
            batch = {k: v.to(config.device) if torch.is_tensor(v) else v for k, v in batch.items()}
            total, terms = model(batch)
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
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
        row.update(validate(net, val_ds, val_idx, config.val_samples, config.seed))
        improved = row["val_fde_m"] < best_fde
        best_fde = min(best_fde, row["val_fde_m"])
        row["best_val_fde_m"] = best_fde
        _append_csv(metrics_path, row)
        if writer_tb is not None:
            for k, v in row.items():
                if k != "epoch":
                    writer_tb.add_scalar(k, v, epoch + 1)
        payload = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "epoch": epoch,
            "model": net.state_dict(),
            "optimizer": optim.state_dict(),
            "best_val_fde_m": best_fde,
            "metrics": row,
            **meta,
        }
        save_checkpoint(last, payload)
        if improved:
            save_checkpoint(out / "best.pt", {**payload, "optimizer": {}})
        log.info("epoch %d: %s", epoch + 1, json.dumps(row))
    if world > 1:
        torch.distributed.barrier()
    return out


class _Loss(torch.nn.Module):
    """The training loss as a module's forward, so DDP can wrap it."""

    def __init__(self, net: DiLongNet):
        super().__init__()
        self.net = net

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        return self.net.loss(batch)


def _append_csv(path: Path, row: dict[str, Any]) -> None:
    """Rewrite the metrics CSV with one more row (atomic: the old file stays whole on a crash)."""
    rows = []
    if path.is_file():
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    rows.append({k: v for k, v in row.items()})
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
