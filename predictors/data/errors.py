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
