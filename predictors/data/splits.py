"""Train / validation / test assignment by video (never by window), deterministic and documented.

Defaults follow the literature: SDD's TrajNet split as Y-Net and Goal-SAR use it (test videos
below, train = the rest) and inD's recordings 00-06 as test. Both papers validate on the test
set; here validation is carved from the training videos instead: ``val_fraction`` of them,
chosen by ``np.random.default_rng(seed)`` from the sorted list, so the choice depends only on
the set of training videos present and the seed.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

#: SDD TrajNet test videos (Y-Net / Goal-SAR). Scene ids without the "sdd:" prefix.
SDD_TEST_VIDEOS: tuple[str, ...] = (
    "coupa/video0", "coupa/video1", "gates/video2", "hyang/video0", "hyang/video1", "hyang/video3",
    "hyang/video8", "little/video0", "little/video1", "little/video2", "little/video3", "nexus/video5",
    "nexus/video6", "quad/video0", "quad/video1", "quad/video2", "quad/video3",
)  # fmt: skip
#: inD test recordings (location 1), as Y-Net and Goal-SAR use them.
IND_TEST_RECORDINGS: tuple[str, ...] = tuple(f"{i:02d}" for i in range(7))
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class SplitSpec:
    """Which videos are test, and how validation is carved from the rest."""

    test: tuple[str, ...] = SDD_TEST_VIDEOS  # scene ids (without dataset prefix) held out for test
    val_fraction: float = 0.15  # share of the training videos moved to validation (at least one)
    seed: int = 0  # seed of the validation choice
    val: tuple[str, ...] | None = None  # explicit validation videos; overrides val_fraction

    def __post_init__(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    def assign(self, scene_ids: Iterable[str]) -> dict[str, str]:
        """Map each scene id (with or without a ``dataset:`` prefix) to train, val or test."""
        ids = sorted(set(scene_ids))
        bare = {s: s.split(":", 1)[-1] for s in ids}
        test = {s for s in ids if bare[s] in set(self.test)}
        rest = [s for s in ids if s not in test]
        if self.val is not None:
            val = {s for s in rest if bare[s] in set(self.val)}
        elif self.val_fraction > 0 and len(rest) >= 2:
            n_val = max(1, round(self.val_fraction * len(rest)))
            rng = np.random.default_rng(self.seed)
            val = {rest[i] for i in rng.choice(len(rest), size=n_val, replace=False)}
        else:
            val = set()
        return {s: "test" if s in test else "val" if s in val else "train" for s in ids}

    def select(self, scene_ids: Iterable[str], split: str) -> list[str]:
        if split not in SPLIT_NAMES:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLIT_NAMES}")
        return [s for s, v in self.assign(scene_ids).items() if v == split]

    def to_dict(self) -> dict:
        return {"test": list(self.test), "val_fraction": self.val_fraction, "seed": self.seed,
                "val": None if self.val is None else list(self.val)}  # fmt: skip
