"""The predictor interface that the env, the evaluator and the benchmarks depend on.

Nothing here knows about any model's internals. Units are metres and seconds, in the world frame
of :mod:`predictors.data.scene` (x right, y down). A predictor runs at its own ``fps``: its
history has ``obs_len`` (K_p) rows and its forecast ``pred_len`` (K_f) rows, one per
``1 / fps`` seconds, the last history row being the current position and the first forecast row
the position ``1 / fps`` seconds later.

Every predictor is batched (all agents of a scene at once, vectorised) and draws all of its
randomness from the ``numpy.random.Generator`` passed to ``predict``, so that an env calling it
stays reproducible under ``reset(seed=...)``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

#: Tolerance on ``Forecast.weights`` rows summing to one.
_WEIGHT_SUM_ATOL = 1e-6


@dataclass(frozen=True)
class ForecastSetting:
    """A forecasting protocol: predictor rate and window lengths."""

    name: str
    fps: float
    obs_len: int  # K_p, observed steps including the current position
    pred_len: int  # K_f, forecast steps after the current position

    @property
    def dt(self) -> float:
        """Seconds between two consecutive steps."""
        return 1.0 / self.fps

    @property
    def horizon_s(self) -> float:
        """Seconds from the current position to the last forecast step."""
        return self.pred_len / self.fps


#: Di-Long / Y-Net long-term protocol: 5 s observed, 30 s forecast, at 1 fps.
LONG_TERM = ForecastSetting("long", 1.0, 5, 30)
#: The short-term protocol: 3.2 s observed (8 steps), 4.8 s forecast (12 steps), at 2.5 fps.
SHORT_TERM = ForecastSetting("short", 2.5, 8, 12)
#: The settings by name, as configs and the command line spell them.
SETTINGS: dict[str, ForecastSetting] = {"long": LONG_TERM, "short": SHORT_TERM}


@dataclass
class SceneContext:
    """The static scene around the agents: semantic map and its placement in the world frame."""

    scene_id: str
    semantic_map: np.ndarray | None  # (C, H, W) float32 one-hot, or None when the scene has none
    meters_per_pixel: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2))  # world metres of map pixel (0, 0)
    #: (H, W) uint8 class labels (the compact form of ``semantic_map``); models may use either.
    semantic_labels: np.ndarray | None = None

    def labels(self) -> np.ndarray | None:
        """(H, W) labels, from ``semantic_labels`` or the argmax of ``semantic_map``."""
        if self.semantic_labels is not None:
            return self.semantic_labels
        if self.semantic_map is not None:
            return np.argmax(self.semantic_map, axis=0).astype(np.uint8)
        return None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.meters_per_pixel) and self.meters_per_pixel > 0):
            raise ValueError(
                f"{self.scene_id}: meters_per_pixel must be positive, got {self.meters_per_pixel}"
            )
        if self.semantic_labels is not None and np.ndim(self.semantic_labels) != 2:
            raise ValueError(
                f"{self.scene_id}: semantic_labels must be (H, W), got shape {np.shape(self.semantic_labels)}"
            )
        if self.semantic_map is not None and np.ndim(self.semantic_map) != 3:
            raise ValueError(
                f"{self.scene_id}: semantic_map must be (C, H, W), got shape {np.shape(self.semantic_map)}"
            )
        self.origin = np.asarray(self.origin, dtype=np.float64)
        if self.origin.shape != (2,):
            raise ValueError(f"{self.scene_id}: origin must be (2,) metres, got shape {self.origin.shape}")


@dataclass(frozen=True)
class PredictionRequest:
    """What a predictor sees of A agents at one instant (metres, the predictor's fps, oldest first).

    ``future`` is the recorded future; only oracle predictors may read it.
    """

    history: np.ndarray  # (A, K_p, 2)
    neighbours: np.ndarray | None = None  # (A, M, K_p, 2)
    neighbour_mask: np.ndarray | None = None  # (A, M, K_p) bool, True where the neighbour row is valid
    context: SceneContext | None = None
    future: np.ndarray | None = None  # (A, K_f, 2), oracle only

    @property
    def num_agents(self) -> int:
        """A, the number of agents in the batch."""
        return int(np.shape(self.history)[0])

    def validate(self, obs_len: int, pred_len: int) -> None:
        """Raise ValueError if the request does not fit a predictor with these window lengths."""
        h = np.asarray(self.history)
        if h.ndim != 3 or h.shape[-1] != 2:
            raise ValueError(f"history must be (A, K_p, 2) metres, got shape {h.shape} (ndim {h.ndim})")
        a, k_p = h.shape[0], h.shape[1]
        if k_p != obs_len:
            raise ValueError(f"history has K_p={k_p} steps but the predictor observes obs_len={obs_len}")
        if k_p < 2:
            raise ValueError(f"history needs at least 2 steps to define a velocity, got K_p={k_p}")
        if not np.issubdtype(h.dtype, np.number):
            raise ValueError(f"history must be numeric, got dtype {h.dtype}")
        if not np.isfinite(h).all():
            bad = np.flatnonzero(~np.isfinite(h).all(axis=(1, 2)))
            raise ValueError(
                f"history contains NaN/inf for {bad.size} agent(s) (first indices {bad[:5].tolist()}); "
                "drop or fill partly observed agents before predicting"
            )

        if self.neighbour_mask is not None and self.neighbours is None:
            raise ValueError("neighbour_mask given without neighbours")
        if self.neighbours is not None:
            n = np.asarray(self.neighbours)
            if n.ndim != 4 or n.shape[0] != a or n.shape[2] != k_p or n.shape[3] != 2:
                raise ValueError(f"neighbours must be (A={a}, M, K_p={k_p}, 2), got shape {n.shape}")
            if self.neighbour_mask is not None:
                m = np.asarray(self.neighbour_mask)
                if m.shape != n.shape[:3]:
                    raise ValueError(
                        f"neighbour_mask must be (A, M, K_p) = {n.shape[:3]} to match neighbours, "
                        f"got {m.shape}"
                    )
                if m.dtype != np.bool_:
                    raise ValueError(f"neighbour_mask must be bool, got dtype {m.dtype}")
                if not np.isfinite(n[m]).all():
                    raise ValueError("neighbours contain NaN/inf at rows the neighbour_mask marks valid")
            elif not np.isfinite(n).all():
                raise ValueError("neighbours contain NaN/inf and no neighbour_mask says which rows are valid")

        if self.future is not None:
            f = np.asarray(self.future)
            if f.shape != (a, pred_len, 2):
                raise ValueError(f"future must be (A={a}, K_f={pred_len}, 2), got shape {f.shape}")


@dataclass
class Forecast:
    """S sampled futures per agent, in metres, with optional per-sample weights."""

    samples: np.ndarray  # (A, S, K_f, 2) float64
    weights: np.ndarray | None = None  # (A, S), each row sums to 1

    def __post_init__(self) -> None:
        self.samples = np.asarray(self.samples, dtype=np.float64)
        if self.samples.ndim != 4 or self.samples.shape[-1] != 2:
            raise ValueError(f"Forecast.samples must be (A, S, K_f, 2), got shape {self.samples.shape}")
        if self.weights is not None:
            self.weights = np.asarray(self.weights, dtype=np.float64)
            if self.weights.shape != self.samples.shape[:2]:
                raise ValueError(
                    f"Forecast.weights must be (A, S) = {self.samples.shape[:2]}, got {self.weights.shape}"
                )
            if self.weights.size and not np.allclose(self.weights.sum(axis=1), 1.0, atol=_WEIGHT_SUM_ATOL):
                raise ValueError("Forecast.weights rows must each sum to 1")

    @property
    def num_agents(self) -> int:
        """A."""
        return int(self.samples.shape[0])

    @property
    def num_samples(self) -> int:
        """S."""
        return int(self.samples.shape[1])

    @property
    def pred_len(self) -> int:
        """K_f."""
        return int(self.samples.shape[2])


@runtime_checkable
class Predictor(Protocol):
    """A batched trajectory forecaster (metres, seconds); randomness only from ``generator``.

    Besides its window (``name``, ``fps``, ``obs_len``, ``pred_len``) and ``predict``, a predictor
    declares what its callers must give it and how its forecasts may be cached
    (``needs_context``, ``reads_future``, ``cache_identity``). `BasePredictor` provides all of
    these with the common defaults; a predictor that does not inherit it passes
    ``isinstance(p, Predictor)`` when it defines every member itself.
    """

    @property
    def name(self) -> str:
        """Registry name."""
        ...

    @property
    def fps(self) -> float:
        """Steps per second of history and forecast."""
        ...

    @property
    def obs_len(self) -> int:
        """K_p, observed steps including the current position."""
        ...

    @property
    def pred_len(self) -> int:
        """K_f, forecast steps."""
        ...

    @property
    def needs_context(self) -> bool:
        """Whether ``predict`` reads ``PredictionRequest.context`` (the scene's semantic map).

        Callers build a `SceneContext` only for such predictors, and batch windows of one scene.
        """
        ...

    @property
    def reads_future(self) -> bool:
        """Whether ``predict`` needs ``PredictionRequest.future`` (the recorded future).

        True only for oracles; callers pass the recorded future to such predictors and to no other.
        """
        ...

    @property
    def cache_identity(self) -> str | None:
        """A string that changes whenever the forecasts' parameters do (e.g. a checkpoint's hash).

        None: the registry name and constructor arguments identify the forecasts. Forecast caches
        key on it.
        """
        ...

    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Return ``num_samples`` futures (A, S, K_f, 2) for every agent of ``request``."""
        ...


class BasePredictor(ABC):
    """The window settings and capability defaults of a `Predictor`; subclasses write ``predict``.

    A subclass sets the class attribute ``_name`` (its registry name, also the prefix of the
    constructor's error messages) and overrides ``needs_context``, ``reads_future`` or
    ``cache_identity`` (class or instance attributes) where the defaults do not hold.
    """

    _name: ClassVar[str] = "predictor"
    needs_context: bool = False
    reads_future: bool = False
    cache_identity: str | None = None

    def __init__(self, fps: float, obs_len: int, pred_len: int):
        """Validate and store the window: ``fps`` > 0, ``obs_len`` >= 2 (a velocity needs two)."""
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"{self._name}: fps must be positive, got {fps}")
        if int(obs_len) != obs_len or obs_len < 2:
            raise ValueError(
                f"{self._name}: obs_len must be an integer >= 2 (a velocity needs two), got {obs_len}"
            )
        if int(pred_len) != pred_len or pred_len < 1:
            raise ValueError(f"{self._name}: pred_len must be an integer >= 1, got {pred_len}")
        self._fps = float(fps)
        self._obs_len = int(obs_len)
        self._pred_len = int(pred_len)

    @property
    def name(self) -> str:
        """Registry name."""
        return self._name

    @property
    def fps(self) -> float:
        """Steps per second of history and forecast."""
        return self._fps

    @property
    def obs_len(self) -> int:
        """K_p, observed steps including the current position."""
        return self._obs_len

    @property
    def pred_len(self) -> int:
        """K_f, forecast steps."""
        return self._pred_len

    @abstractmethod
    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Return ``num_samples`` futures (A, S, K_f, 2) for every agent of ``request``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(fps={self._fps:g}, obs_len={self._obs_len}, pred_len={self._pred_len})"
