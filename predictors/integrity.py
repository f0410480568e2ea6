"""Content checksums for what the project writes and later trusts (checkpoints, manifests, results).

A damaged file must fail loudly on load, never give a silently wrong number. Three forms, by
what the file is:

- **JSON documents** carry their own checksum: `sign_json` adds ``"sha256"``, the digest of the
  document's canonical form without that key; `verify_json` recomputes it and strips it.
- **Arrays** (model weights): `digest_arrays` is the digest of names, dtypes, shapes and bytes,
  stored beside them in the same file and compared by the loader.
- **Any other file**: a sidecar ``<file>.sha256`` in ``sha256sum`` format (`write_sidecar`,
  `verify_sidecar`), so ``sha256sum -c`` checks it too.

Errors are `ChecksumError` (a ``ValueError``): one sentence naming the file and what to do.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_text

#: The key a signed JSON document keeps its digest under.
JSON_KEY = "sha256"
SIDECAR_SUFFIX = ".sha256"


class ChecksumError(ValueError):
    """A file's content does not match its checksum (or has none where one is required)."""


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode("utf-8")


def json_digest(obj: Mapping[str, Any]) -> str:
    """The sha256 of a JSON document's canonical form, its own ``"sha256"`` key left out."""
    return hashlib.sha256(_canonical({k: v for k, v in obj.items() if k != JSON_KEY})).hexdigest()


def sign_json(obj: Mapping[str, Any]) -> dict[str, Any]:
    """``obj`` with ``"sha256"`` set to its digest (any previous value replaced)."""
    out = {k: v for k, v in obj.items() if k != JSON_KEY}
    out[JSON_KEY] = json_digest(out)
    return out


def verify_json(obj: Any, where: str | os.PathLike[str], required: bool = True) -> dict[str, Any]:
    """``obj`` without its checksum, after checking it; a `ChecksumError` naming ``where`` if it fails.

    ``required=False`` accepts a document without a checksum (one a person wrote by hand); one
    that has a checksum is always checked.
    """
    if not isinstance(obj, dict):
        raise ChecksumError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if JSON_KEY not in obj:
        if required:
            raise ChecksumError(
                f"{where} has no {JSON_KEY!r} checksum: it was not written by this project, or by an older "
                "version; write it again with the command that made it"
            )
        return dict(obj)
    expected = obj[JSON_KEY]
    found = json_digest(obj)
    if expected != found:
        raise ChecksumError(
            f"{where} is damaged or was edited: its content does not match its {JSON_KEY!r} checksum "
            f"(stored {str(expected)[:12]}..., content {found[:12]}...); write it again with the command "
            "that made it"
        )
    return {k: v for k, v in obj.items() if k != JSON_KEY}


def digest_arrays(arrays: Mapping[str, Any] | Iterable[tuple[str, Any]]) -> str:
    """The sha256 of named arrays (torch tensors or numpy arrays): names, dtypes, shapes and bytes."""
    items = arrays.items() if isinstance(arrays, Mapping) else arrays
    h = hashlib.sha256()
    for name, value in sorted(items, key=lambda kv: kv[0]):
        if hasattr(value, "detach"):  # a torch tensor, without importing torch here
            value = value.detach().cpu().contiguous().numpy()
        arr = np.ascontiguousarray(value)
        h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 22) -> str:
    """The sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def sidecar(path: str | os.PathLike[str]) -> Path:
    """Where a file's checksum is kept: ``<file>.sha256``."""
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def write_sidecar(path: str | os.PathLike[str]) -> Path:
    """Write ``<file>.sha256`` for a file that is complete (atomically, ``sha256sum`` format)."""
    path = Path(path)
    return atomic_write_text(sidecar(path), f"{file_sha256(path)}  {path.name}\n")


def verify_sidecar(path: str | os.PathLike[str], required: bool = True) -> None:
    """Check a file against its ``<file>.sha256``; a `ChecksumError` naming the file if it fails."""
    path = Path(path)
    side = sidecar(path)
    if not side.is_file():
        if required:
            raise ChecksumError(
                f"{path} has no checksum file {side.name} beside it: it was not written by this project, "
                "or the checksum was lost; write it again with the command that made it"
            )
        return
    try:
        expected = side.read_text(encoding="utf-8").split()[0]
    except (UnicodeDecodeError, IndexError, OSError) as exc:
        raise ChecksumError(f"{side} is not a readable checksum file ({exc})") from None
    found = file_sha256(path)
    if expected != found:
        raise ChecksumError(
            f"{path} is damaged: its content does not match {side.name} (stored {expected[:12]}..., "
            f"file {found[:12]}...); write it again with the command that made it"
        )
