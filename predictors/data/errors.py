"""Errors raised by the dataset readers, each naming the file (and line) and what was expected."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class DataError(Exception):
    """Base class for every problem with input data."""


class DataFormatError(DataError, ValueError):
    """A file does not have the expected format; names the file, the line and the format."""

    def __init__(self, path: str | Path, message: str, line: int | None = None, expected: str | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}" + (f", line {line}" if line is not None else "")
        text = f"{where}: {message}"
        if expected:
            text += f" (expected {expected})"
        super().__init__(text)


class DataNotFoundError(DataError, FileNotFoundError):
    """A data root, scene, file or split is missing; lists what is available."""

    def __init__(self, message: str, available: Iterable[str] | None = None):
        text = message
        if available is not None:
            names = sorted(available)
            shown = ", ".join(names[:40]) + (f", ... ({len(names)} in all)" if len(names) > 40 else "")
            text += f". Available: {shown if names else 'none'}"
        super().__init__(text)


def read_text(path: str | Path, encoding: str = "utf-8", what: str = "UTF-8 text") -> str:
    """A text file's contents; undecodable bytes raise a `DataFormatError` naming the file and line."""
    path = Path(path)
    if path.is_dir():
        raise DataFormatError(path, "is a folder, not a file", expected=what)
    return decode_text(path, path.read_bytes(), encoding, what)


def decode_text(path: str | Path, data: bytes, encoding: str = "utf-8", what: str = "UTF-8 text") -> str:
    """``data`` (the bytes of ``path``) decoded; a decode error names the file, line and byte."""
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        byte = data[exc.start : exc.start + 1]
        name = "UTF-8" if encoding.lower().replace("_", "-") in ("utf-8", "utf8", "utf-8-sig") else encoding
        raise DataFormatError(
            path,
            f"byte {byte!r} at offset {exc.start} is not {name} ({exc.reason})",
            line=line,
            expected=what,
        ) from None
