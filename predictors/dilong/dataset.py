"""Di-Long training items: windows in the cell frame of an agent-centred semantic crop.

Each item is one window: its whole trajectory (observed then future) and its neighbours in the
cell coordinates of `predictors.dilong.crops`, centred at the last observed position (step
``K_p - 1``, which lands on (G/2, G/2)), and the one-hot crop there. Future points that leave the
crop keep their coordinates (below 0 or above G); the model clamps its heatmaps. Masked neighbour
steps are set to 0, not converted.

Augmentation draws one dihedral transform per item from a generator seeded by ``(seed, epoch)``,
drawn once for all N windows, so item ``i``'s transform depends on ``(seed, epoch, i)`` only, not
on the order items are read in: an epoch is reproducible. Call `WindowDataset.set_epoch` before
each epoch.

Use `WindowDataset.batch` in the training loop rather than a `DataLoader` with workers: on 2 CPU
cores the worker processes would take the cores from the model's own torch threads, each would
rebuild the per-scene map cache, and per-item `__getitem__` plus `collate` is slower than one
vectorised `batch` call (a 256-item batch takes a few milliseconds).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from predictors.data.windows import Windows
from predictors.dilong.crops import (
    Augmentation,
    CropSpec,
    SceneMaps,
    crop_batch,
    crop_centres,
    heading_rotations,
    to_cells,
)


class WindowDataset(Dataset):
    """Windows as dicts of tensors: ``traj``, ``semantic``, ``neighbours``, masks, ``index``, ``aug``.

    Per item: ``traj`` (K_p + K_f, 2) float32 cells, ``semantic`` (C, G, G) float32 one-hot,
    ``neighbours`` (M, K_p + K_f, 2) float32 cells, ``neighbour_mask`` (M, K_p + K_f) bool,
    ``centre`` (2,) float64 world metres of the crop centre and ``rotation`` (2, 2) float64 its axes
    (the identity unless the spec is heading-aligned; both for `to_meters`), ``index`` and ``aug``
    int64 scalars.
    """

    def __init__(
        self,
        windows: Windows,
        maps: SceneMaps,
        spec: CropSpec | None = None,
        augment: bool = False,
        seed: int = 0,
    ):
        self.windows = windows
        self.maps = maps
        self.spec = spec or CropSpec()
        self.augment = bool(augment)
        self.seed = int(seed)
        self._traj = windows.trajectories
        self._scene_of = [windows.scene_ids[int(s)] for s in windows.scene_index]
        self._epoch = 0
        self._augs = self._draw(0)

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def epoch(self) -> int:
        """The epoch whose augmentations are served."""
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Serve the augmentations of ``epoch`` (reproducible per (seed, epoch, index))."""
        self._epoch = int(epoch)
        self._augs = self._draw(self._epoch)

    def _draw(self, epoch: int) -> np.ndarray:
        if not self.augment:
            return np.zeros(len(self), np.int64)
        rng = np.random.default_rng((self.seed, epoch))
        return Augmentation.draw(rng, len(self), mirror_only=self.spec.heading_aligned)

    def augmentations(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """The transforms this epoch gives ``indices`` (all 0 when not augmenting)."""
        return self._augs[np.asarray(indices, np.int64)]

    def batch(
        self, indices: Sequence[int] | np.ndarray, aug: np.ndarray | Sequence[int] | None = None
    ) -> dict[str, torch.Tensor]:
        """Stacked items of ``indices``; ``aug`` overrides this epoch's transforms (B,) when given."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"window index out of range 0..{len(self) - 1}")
        idx = idx % max(len(self), 1)
        augs = self.augmentations(idx) if aug is None else Augmentation.validate(np.asarray(aug)).reshape(-1)
        if augs.shape != idx.shape:
            raise ValueError(f"{augs.shape[0]} augmentations for {idx.shape[0]} indices")
        w, spec = self.windows, self.spec
        centres = crop_centres(w.obs[idx], spec)
        rotation = heading_rotations(w.obs[idx], spec)
        traj = to_cells(self._traj[idx], centres, spec, augs, rotation)
        mask = w.neighbour_mask[idx]
        nb = to_cells(w.neighbours[idx], centres, spec, augs, rotation)
        nb[~mask] = 0.0
        semantic = crop_batch(self.maps, [self._scene_of[i] for i in idx], centres, spec, augs, rotation)
        if rotation is None:
            rotation = np.tile(np.eye(2), (len(idx), 1, 1))  # writable: torch.from_numpy warns otherwise
        return {
            "traj": torch.from_numpy(traj.astype(np.float32)),
            "semantic": torch.from_numpy(semantic),
            "neighbours": torch.from_numpy(nb.astype(np.float32)),
            "neighbour_mask": torch.from_numpy(np.ascontiguousarray(mask, dtype=bool)),
            "centre": torch.from_numpy(np.ascontiguousarray(centres, dtype=np.float64)),
            "rotation": torch.from_numpy(np.ascontiguousarray(rotation, dtype=np.float64)),
            "index": torch.from_numpy(idx.copy()),
            "aug": torch.from_numpy(augs.astype(np.int64, copy=True)),
        }

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        """One window (the batch path with B = 1, unstacked)."""
        return {k: v[0] for k, v in self.batch([int(index)]).items()}


def collate(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack a list of `WindowDataset` items into one batch (the DataLoader ``collate_fn``)."""
    if not items:
        raise ValueError("cannot collate an empty list of items")
    return {k: torch.stack([item[k] for item in items]) for k in items[0]}
