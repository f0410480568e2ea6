"""Predictors by name: ``make_predictor("cv-sampled", fps=2.5, obs_len=8, pred_len=12)``.

The baselines and ``"dilong"`` are registered here. Di-Long's factory imports
``predictors.dilong.serving`` only when it is called, so that importing the registry never pulls in
torch or a checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from predictors.baselines import ConstantVelocity, ConstantVelocitySampled, LinearFit, Oracle
from predictors.protocol import ForecastSetting, Predictor

_FACTORIES: dict[str, Callable[..., Predictor]] = {}


def register_predictor(name: str, factory: Callable[..., Predictor], overwrite: bool = False) -> None:
    """Make ``factory(**kwargs)`` available as ``make_predictor(name, **kwargs)``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"predictor name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise TypeError(f"factory for {name!r} must be callable, got {type(factory).__name__}")
    if name in _FACTORIES and not overwrite and _FACTORIES[name] is not factory:
        raise ValueError(f"predictor {name!r} is already registered; pass overwrite=True to replace it")
    _FACTORIES[name] = factory


def available_predictors() -> list[str]:
    """Registered names, sorted."""
    return sorted(_FACTORIES)


def make_predictor(name: str, setting: ForecastSetting | None = None, **kwargs: Any) -> Predictor:
    """Build a predictor by name; ``setting`` fills fps, obs_len and pred_len from a preset."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown predictor {name!r}; available: {', '.join(available_predictors())}")
    if setting is not None:
        clash = sorted({"fps", "obs_len", "pred_len"} & set(kwargs))
        if clash:
            raise ValueError(f"pass either setting or {clash}, not both")
        kwargs = {"fps": setting.fps, "obs_len": setting.obs_len, "pred_len": setting.pred_len, **kwargs}
    return _FACTORIES[name](**kwargs)


register_predictor("cv", ConstantVelocity)
register_predictor("cv-sampled", ConstantVelocitySampled)
register_predictor("linear", LinearFit)
register_predictor("oracle", Oracle)


def _make_dilong(**kwargs: Any) -> Predictor:
    """Di-Long's student (`predictors.dilong.serving.DiLongPredictor`); imports torch when called."""
    from predictors.dilong.serving import DiLongPredictor

    return DiLongPredictor(**kwargs)


register_predictor("dilong", _make_dilong)
