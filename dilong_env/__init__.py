"""DiLong-Crowd: a Gymnasium crowd-navigation benchmark on real pedestrians with long-horizon forecasts."""

__version__ = "0.1.0"
