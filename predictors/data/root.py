"""Where the datasets live: an explicit argument, else the ``DILONG_DATA_ROOT`` environment variable."""

from __future__ import annotations

import os
from pathlib import Path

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


def resolve_data_root(data_root: str | os.PathLike[str] | None = None, required: bool = True) -> Path | None:
    """Return the data root from the argument or ``$DILONG_DATA_ROOT``; raise a clear error if missing."""
    source = "argument --data-root"
    if data_root is None or str(data_root) == "":
        data_root = os.environ.get(DATA_ROOT_ENV) or None
        source = f"environment variable {DATA_ROOT_ENV}"
    if data_root is None:
        if required:
            raise DataNotFoundError(
                f"no data root given: pass --data-root DIR or set {DATA_ROOT_ENV}=DIR "
                f"(a folder holding any of: {', '.join(KNOWN_FOLDERS)})"
            )
        return None
    root = Path(data_root).expanduser()
    if not root.is_dir():
        raise DataNotFoundError(f"data root {root} (from the {source}) is not a directory")
    return root


def require_folder(root: Path, name: str) -> Path:
    """``root/name`` or an error that says what the folder should hold and what the root does hold."""
    path = root / name
    if not path.is_dir():
        present = [p.name for p in root.iterdir() if p.is_dir()] if root.is_dir() else []
        raise DataNotFoundError(
            f"{path} is missing: it should hold {KNOWN_FOLDERS.get(name, name)}; folders in {root}", present
        )
    return path
