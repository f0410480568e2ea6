"""Trajectory predictors for DiLong-Crowd: data readers, the Predictor protocol, models, metrics."""

from importlib.metadata import PackageNotFoundError, version

try:  # pyproject.toml is the one place the number is written
    __version__ = version("dilong-crowd")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
