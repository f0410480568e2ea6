"""On-disk cache of processed arrays, keyed by the input files' contents and the processing config.

Entries are ``.npz`` files written atomically. Each holds a JSON header with the format version,
the key and a SHA-256 of every array, checked on load: a truncated, corrupt or stale entry is
reported, deleted and rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from predictors.atomic import atomic_path
from predictors.data.errors import DataError, DataFormatError, DataNotFoundError

log = logging.getLogger(__name__)

CACHE_ENV = "DILONG_CACHE_DIR"
#: Bump when the processing code changes what it produces, so old entries are not reused.
CACHE_FORMAT = 1


def default_cache_dir() -> Path:
    """``$DILONG_CACHE_DIR``, else ``$XDG_CACHE_HOME/dilong``, else ``~/.cache/dilong``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dilong"


def file_digest(path: Path, chunk: int = 1 << 22) -> str:
    """SHA-256 of a file's bytes; a missing or unreadable input file is a clear `DataError`."""
    path = Path(path)
    if path.is_dir():
        raise DataFormatError(path, "is a folder, not a file", expected="an input data file")
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    except FileNotFoundError:
        raise DataNotFoundError(f"input file {path} is missing") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read this input file ({exc.strerror or exc})") from None
    return h.hexdigest()


def cache_key(kind: str, files: Iterable[Path], config: dict) -> str:
    """Hash of the kind, the config and each input file's name and contents."""
    h = hashlib.sha256()
    h.update(json.dumps({"kind": kind, "format": CACHE_FORMAT, "config": config}, sort_keys=True).encode())
    for path in sorted(Path(p) for p in files):
        h.update(path.name.encode())
        h.update(file_digest(path).encode())
    return h.hexdigest()[:32]


def _array_digest(arr: np.ndarray) -> str:
    h = hashlib.sha256(str((arr.dtype.str, arr.shape)).encode())
    h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


class CorruptCacheError(Exception):
    """A cache entry exists but cannot be trusted."""


class ArrayCache:
    """A folder of ``<kind>-<key>.npz`` entries."""

    def __init__(self, folder: Path | None = None):
        self.folder = Path(folder) if folder is not None else default_cache_dir()

    def path(self, kind: str, key: str) -> Path:
        return self.folder / f"{kind}-{key}.npz"

    def load(self, kind: str, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """The arrays and metadata of an entry, None if absent; `CorruptCacheError` if damaged.

        Any failure to read or check an entry (whatever the zip, npy or JSON reader raises on
        damaged bytes) is a `CorruptCacheError`: an entry is either returned intact or refused.
        """
        path = self.path(kind, key)
        if not path.is_file():
            return None
        try:
            return self._read_checked(path, key)
        except CorruptCacheError:
            raise
        except Exception as exc:  # damaged bytes reach many readers' error types
            raise CorruptCacheError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None

    @staticmethod
    def _read_checked(path: Path, key: str) -> tuple[dict[str, np.ndarray], dict]:
        # The zip's CRC-32 of every member catches any single-bit flip in the stored bytes
        # (npy headers included) before numpy parses them.
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        if bad is not None:
            raise CorruptCacheError(f"{path}: member {bad!r} fails its CRC check")
        with np.load(path, allow_pickle=False) as npz:
            header = json.loads(bytes(npz["__header__"]).decode())
            if not isinstance(header, dict) or not isinstance(header.get("digests"), dict):
                raise CorruptCacheError(f"{path}: header is not a mapping with 'digests'")
            stored = set(npz.files) - {"__header__"}
            if set(header["digests"]) != stored:
                lost = sorted(stored - set(header["digests"]))
                extra = sorted(set(header["digests"]) - stored)
                raise CorruptCacheError(
                    f"{path}: header lists arrays {sorted(header['digests'])}, not the stored ones "
                    f"(unlisted: {lost}, absent: {extra})"
                )
            arrays = {name: npz[name] for name in header["digests"]}
        if header.get("format") != CACHE_FORMAT or header.get("key") != key:
            raise CorruptCacheError(
                f"{path}: stale entry (format {header.get('format')}, key {header.get('key')})"
            )
        for name, digest in header["digests"].items():
            if _array_digest(arrays[name]) != digest:
                raise CorruptCacheError(f"{path}: array {name!r} does not match its checksum")
        meta = header.get("meta", {})
        if not isinstance(meta, dict):
            raise CorruptCacheError(f"{path}: metadata is not a mapping")
        return arrays, meta

    def save(self, kind: str, key: str, arrays: dict[str, np.ndarray], meta: dict | None = None) -> Path:
        path = self.path(kind, key)
        header = {
            "format": CACHE_FORMAT,
            "key": key,
            "kind": kind,
            "meta": meta or {},
            "digests": {name: _array_digest(np.asarray(a)) for name, a in arrays.items()},
        }
        payload = {name: np.asarray(a) for name, a in arrays.items()}
        payload["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, **payload)
        return path

    def get_or_build(
        self,
        kind: str,
        key: str,
        build: Callable[[], tuple[dict[str, np.ndarray], dict]],
    ) -> tuple[dict[str, np.ndarray], dict, bool]:
        """(arrays, meta, hit): the cached entry, or ``build()`` saved then returned."""
        try:
            found = self.load(kind, key)
        except CorruptCacheError as exc:
            log.warning("rebuilding cache entry: %s", exc)
            try:
                self.path(kind, key).unlink(missing_ok=True)
            except OSError as err:  # a read-only cache: rebuild in memory, the save below will fail too
                log.warning("could not delete the corrupt cache entry: %s", err)
            found = None
        if found is not None:
            return found[0], found[1], True
        arrays, meta = build()
        try:
            self.save(kind, key, arrays, meta)
        except OSError as exc:  # a read-only or full cache must not stop the user's job
            log.warning("could not write cache entry %s: %s", self.path(kind, key), exc)
        return arrays, meta, False
