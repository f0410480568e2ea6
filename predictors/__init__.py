"""Trajectory predictors for DiLong-Crowd: data readers, the Predictor protocol, models, metrics."""

__version__ = "0.1.0"
