"""Where the datasets live: an explicit argument, else the ``DILONG_DATA_ROOT`` environment variable.

A data root is resolved once, where it enters (the command line, an env config, a training
config), into a `DataRoot`, and that object is passed down: every function below accepts it (or,
for callers at an edge, a path or None, which it resolves itself) without looking at the
environment again, and the scene listings it has made are kept on it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

from predictors.data.errors import DataNotFoundError

DATA_ROOT_ENV = "DILONG_DATA_ROOT"

#: Sub-folders a data root may hold, and what each is.
KNOWN_FOLDERS = {
    "sdd": "SDD raw annotations (<scene>/<videoN>/annotations.txt, reference.jpg, estimated_scales.yaml)",
    "sdd_processed": "the literature's SDD splits (Y-Net long-term CSVs, TrajNet txt in metres)",
    "sdd_semantic": "Y-Net 6-class semantic masks ({train,test}_masks/<scene>_<N>_mask.png)",
    "ind": "inD recordings in the official format (XX_tracks.csv, XX_tracksMeta.csv, ...)",
    "eth_ucy": "ETH/UCY trajectories",
}


@dataclass(frozen=True)
class DataRoot:
    """A resolved data root: its folder (None when none was given) and where the setting came from."""

    path: Path | None
    source: str = field(default="none", compare=False)  # "argument --data-root", the variable, or "none"
    _memo: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def resolve(cls, data_root: DataRootLike = None) -> DataRoot:
        """The argument (a path), else ``$DILONG_DATA_ROOT``; a DataRoot is returned as it is.

        Nothing is checked here (the embedded dataset needs no root): `require` raises, naming
        where the setting came from, when a dataset under a missing or wrong root is asked for.
        """
        if isinstance(data_root, DataRoot):
            return data_root
        source = "argument --data-root"
        if data_root is None or str(data_root) == "":
            data_root = os.environ.get(DATA_ROOT_ENV) or None
            source = f"environment variable {DATA_ROOT_ENV}"
        if data_root is None:
            return cls(None)
        return cls(Path(data_root).expanduser(), source)

    def require(self) -> Path:
        """The folder, or the error that says how to give one (none given, or not a folder)."""
        if self.path is None:
            raise DataNotFoundError(
                f"no data root given: pass --data-root DIR or set {DATA_ROOT_ENV}=DIR "
                f"(a folder holding any of: {', '.join(KNOWN_FOLDERS)})"
            )
        if not self.path.is_dir():
            raise DataNotFoundError(f"data root {self.path} (from the {self.source}) is not a directory")
        return self.path

    @property
    def folders(self) -> tuple[str, ...]:
        """Which of `KNOWN_FOLDERS` the root holds (none without a root)."""
        if self.path is None or not self.path.is_dir():
            return ()
        return tuple(name for name in KNOWN_FOLDERS if (self.path / name).is_dir())

    def has(self, name: str) -> bool:
        """Whether the root holds the folder ``name`` (e.g. ``"sdd"``)."""
        return name in self.folders

    def folder(self, name: str) -> Path:
        """``root/name`` or an error that says what it should hold and what the root does hold."""
        return require_folder(self.require(), name)

    def remember(self, key: Any, build: Callable[[], Any]) -> Any:
        """``build()`` once per key for this root (scene listings: the folders do not change in a run)."""
        if key not in self._memo:
            self._memo[key] = build()
        return self._memo[key]

    @property
    def config_value(self) -> str | None:
        """The folder as a config or a command line spells it (None: no data root)."""
        return None if self.path is None else str(self.path)

    def __str__(self) -> str:
        return "" if self.path is None else str(self.path)


#: What functions below the edges accept: a resolved root, or a path / None to resolve.
DataRootLike: TypeAlias = DataRoot | str | os.PathLike[str] | None


def resolve_data_root(data_root: DataRootLike = None, required: bool = True) -> Path | None:
    """The data root's folder (see `DataRoot.resolve`); None or a clear error when there is none."""
    root = DataRoot.resolve(data_root)
    return root.require() if required else root.path


def require_folder(root: Path, name: str) -> Path:
    """``root/name`` or an error that says what the folder should hold and what the root does hold."""
    path = root / name
    if not path.is_dir():
        present = [p.name for p in root.iterdir() if p.is_dir()] if root.is_dir() else []
        raise DataNotFoundError(
            f"{path} is missing: it should hold {KNOWN_FOLDERS.get(name, name)}; folders in {root}", present
        )
    return path
