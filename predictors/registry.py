"""Predictors by name: ``make_predictor("cv-sampled", fps=2.5, obs_len=8, pred_len=12)``.

The baselines are registered here. The Di-Long model registers itself as ``"dilong"`` from
``predictors.dilong.serving``, which is imported lazily on first request so that importing the
registry never pulls in torch or a checkpoint.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from predictors.baselines import ConstantVelocity, ConstantVelocitySampled, LinearFit, Oracle
from predictors.protocol import ForecastSetting, Predictor

#: The module that registers "dilong" when imported.
DILONG_SERVING_MODULE = "predictors.dilong.serving"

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
    """Names registered so far, sorted ("dilong" appears once its serving module is imported)."""
    return sorted(_FACTORIES)


def _load_dilong() -> None:
    try:
        importlib.import_module(DILONG_SERVING_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name in {"predictors.dilong", DILONG_SERVING_MODULE}:
            raise ValueError(
                f"predictor 'dilong' is not available yet: {DILONG_SERVING_MODULE} does not exist. "
                f"Available now: {', '.join(available_predictors())}"
            ) from exc
        raise
    if "dilong" not in _FACTORIES:
        raise ValueError(
            f"predictor 'dilong' is not available: importing {DILONG_SERVING_MODULE} did not register it "
            "(it should call predictors.registry.register_predictor('dilong', factory))"
        )


def make_predictor(name: str, setting: ForecastSetting | None = None, **kwargs: Any) -> Predictor:
    """Build a predictor by name; ``setting`` fills fps, obs_len and pred_len from a preset."""
    if name == "dilong" and name not in _FACTORIES:
        _load_dilong()
    if name not in _FACTORIES:
        # 'dilong' is requestable before its lazy import has registered it
        names = sorted({*available_predictors(), "dilong"})
        raise ValueError(f"unknown predictor {name!r}; available: {', '.join(names)}")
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
