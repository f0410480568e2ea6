"""When the env asks the predictor, what history it passes, and the cross-episode forecast cache.

Forecasts are recomputed on a grid of scene times ``t_k = k * interval`` (default 1 s), from each
agent's last K_p positions at the predictor's fps, and held until the next grid time; the
observation shows the latest one (at most ``interval`` old). Sample j of a forecast made at
``t_k`` is the predicted position at ``t_k + (j + 1) / fps``.

History fallback: where an agent was not yet recorded (it appeared less than
``(K_p - 1) / fps`` ago) its earliest available position is repeated backwards, so the
history says "standing there until first seen"; constant-velocity predictors then extrapolate
from the motion seen so far, or predict standing still for an agent seen only once.

In replay mode pedestrians do not react to the robot, so the forecasts at each grid time depend
only on the scene: they are computed once for the whole recording (all agents present, the
replaced pedestrian included; the env drops it) and stored on disk, keyed by the scene's files,
the predictor and its settings. Reactive mode computes them online from the simulated positions.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from predictors.data.cache import ArrayCache, cache_key
from predictors.protocol import PredictionRequest, Predictor, SceneContext

log = logging.getLogger(__name__)

#: Bump when the forecast computation changes, so cached forecasts are recomputed.
FORECAST_CACHE_VERSION = 1


def fill_invalid(pos: np.ndarray, valid: np.ndarray, backward: bool = True) -> np.ndarray:
    """Fill invalid steps of (n, K, 2) from the nearest valid step.

    ``backward``: prefer the first valid step at or after (histories: "standing there until first
    seen"); else prefer the last valid step at or before (futures: "standing where last seen").
    Rows with no valid step are returned unchanged.
    """
    n, k = valid.shape
    if n == 0 or valid.all():
        return pos.copy()
    steps = np.arange(k)
    prev = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(valid, steps, k)[:, ::-1], axis=1)[:, ::-1]
    src = np.where(nxt < k, nxt, prev) if backward else np.where(prev >= 0, prev, nxt)
    src = np.where((src < 0) | (src >= k), steps, src)
    return pos[np.arange(n)[:, None], src]


@dataclass
class ForecastSet:
    """Forecasts made at ``time`` for agents ``idx`` (replay indices): samples (n, S, K_f, 2) metres."""

    time: float
    idx: np.ndarray
    samples: np.ndarray
    weights: np.ndarray | None

    @classmethod
    def empty(cls, time: float, samples: int, pred_len: int) -> ForecastSet:
        return cls(time, np.zeros(0, np.int64), np.zeros((0, samples, pred_len, 2), np.float32), None)


def select_forecasts(
    fs: ForecastSet,
    rows: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    samples: int,
    horizon: int,
    fps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(n, samples, horizon, 2) absolute forecasts and (n, samples) weights of n agents.

    ``rows`` are the agents' rows in ``fs`` (-1 for agents that appeared after it was made: those
    get constant velocity from ``pos``/``vel`` now, the documented fallback, with uniform weights).
    """
    have = rows >= 0
    if have.all():
        out = fs.samples[rows, :samples, :horizon]
        weights = (
            fs.weights[rows, :samples]
            if fs.weights is not None
            else np.full((len(rows), samples), 1.0 / samples, np.float32)
        )
        return out, weights
    out = np.empty((len(rows), samples, horizon, 2), np.float32)
    weights = np.full((len(rows), samples), 1.0 / samples, np.float32)
    if have.any():
        out[have] = fs.samples[rows[have], :samples, :horizon]
        if fs.weights is not None:
            weights[have] = fs.weights[rows[have], :samples]
    steps = np.arange(1, horizon + 1) / fps
    cv = pos[~have, None, :] + vel[~have, None, :] * steps[None, :, None]
    out[~have] = cv[:, None]
    return out, weights


class PositionLog:
    """Where every agent of a scene was at each env step of an episode (online histories, tails)."""

    def __init__(self, n_steps: int, n_agents: int):
        self.positions = np.zeros((n_steps, n_agents, 2))
        self.valid = np.zeros((n_steps, n_agents), bool)

    def record(self, step: int, idx: np.ndarray, pos: np.ndarray) -> None:
        self.positions[step, idx] = pos
        self.valid[step, idx] = True

    def tail(self, agent: int, first: int, last: int) -> np.ndarray:
        """(k, 2) logged positions of one agent at steps first..last (inclusive), where it was seen."""
        return self.positions[first : last + 1, agent][self.valid[first : last + 1, agent]]


def online_history(
    replay,
    log: PositionLog,
    idx: np.ndarray,
    t: float,
    t0: float,
    dt: float,
    step: int,
    fps: float,
    obs_len: int,
) -> np.ndarray:
    """(n, obs_len, 2) histories at ``t`` from this episode's simulated positions, the recording before it.

    ``log`` holds steps 0..``step`` of an episode that started at scene time ``t0`` with env
    steps of ``dt`` seconds; history times before the episode (or not logged) come from the replay.
    """
    times = t - (obs_len - 1 - np.arange(obs_len)) / fps
    pos, valid = replay.positions_at(idx, times)
    steps = np.round((times - t0) / dt).astype(int)
    inside = (steps >= 0) & (steps <= step)
    if inside.any():
        s = steps[inside]
        logged = log.positions[s][:, idx].transpose(1, 0, 2)
        ok = log.valid[s][:, idx].T
        pos[:, inside] = np.where(ok[..., None], logged, pos[:, inside])
        valid[:, inside] = ok | valid[:, inside]
    return fill_invalid(pos, valid, backward=True)


class ForecastProvider:
    """Forecasts for the agents of one scene, on the interval grid, cached or online."""

    def __init__(
        self,
        predictor: Predictor,
        replay,
        samples: int,
        interval: float,
        seed: int = 0,
        cache: ArrayCache | None = None,
        cache_identity: dict | None = None,
        progress: bool = False,
        context: SceneContext | None = None,
    ):
        self.predictor = predictor
        self.replay = replay
        self.samples = samples
        self.interval = interval
        self.seed = seed
        self._fps = float(predictor.fps)
        self.context = context
        self._grid: dict[int, ForecastSet] | None = None
        if cache is not None:
            self._grid = self._load_or_compute_grid(cache, cache_identity or {}, progress)

    # ----------------------------------------------------------------- requests
    def grid_index(self, t: float) -> int:
        return int(np.floor(t / self.interval + 1e-9))

    def _request(self, idx: np.ndarray, history: np.ndarray, t: float) -> PredictionRequest:
        future = None
        if self.predictor.reads_future:
            times = t + np.arange(1, self.predictor.pred_len + 1) / self._fps
            pos, valid = self.replay.positions_at(idx, times)
            # beyond the end of a track the oracle holds the last recorded position
            future = fill_invalid(
                np.concatenate([history[:, -1:], pos], axis=1),
                np.concatenate([np.ones((len(idx), 1), bool), valid], axis=1),
                backward=False,
            )[:, 1:]
        return PredictionRequest(history=history, context=self.context, future=future)

    def replay_history(self, idx: np.ndarray, t: float) -> np.ndarray:
        """(n, K_p, 2) recorded history at the predictor's fps, invalid steps filled (see module doc)."""
        pos, valid = self.replay.history(idx, t, self._fps, self.predictor.obs_len)
        return fill_invalid(pos, valid, backward=True)

    def predict(
        self, idx: np.ndarray, history: np.ndarray, t: float, rng: np.random.Generator
    ) -> ForecastSet:
        """Forecast the given agents from the given (filled) histories."""
        if len(idx) == 0:
            return ForecastSet.empty(t, self.samples, self.predictor.pred_len)
        out = self.predictor.predict(self._request(idx, history, t), self.samples, rng)
        return ForecastSet(t, idx, out.samples.astype(np.float32), out.weights)

    def at(
        self,
        t: float,
        idx: np.ndarray | None = None,
        history: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> ForecastSet:
        """The forecast in force at time ``t``: cached grid entry, or computed now from ``history``."""
        k = self.grid_index(t)
        if self._grid is not None and k in self._grid:
            return self._grid[k]
        tk = k * self.interval
        if idx is None or history is None:
            idx, _, _ = self.replay.state(tk)
            history = self.replay_history(idx, tk)
        rng = rng if rng is not None else np.random.default_rng([self.seed, k])
        return self.predict(idx, history, tk, rng)

    # ----------------------------------------------------------------- cache
    def _load_or_compute_grid(
        self, cache: ArrayCache, identity: dict, progress: bool
    ) -> dict[int, ForecastSet]:
        files = [Path(f) for f in identity.get("files", []) if Path(f).is_file()]
        config = {
            "version": FORECAST_CACHE_VERSION,
            "predictor": self.predictor.name,
            "predictor_id": identity.get("predictor_id", repr(self.predictor)),
            "scene": identity.get("scene"),
            "samples": self.samples,
            "interval": self.interval,
            "seed": self.seed,
            "fps": self._fps,
            "obs_len": self.predictor.obs_len,
            "pred_len": self.predictor.pred_len,
        }
        key = cache_key("forecasts", files, config)

        def build() -> tuple[dict[str, np.ndarray], dict]:
            k0 = int(np.ceil(self.replay.t_start / self.interval - 1e-9))
            k1 = self.grid_index(self.replay.t_end)
            ks, owners, blocks, weights = [], [], [], []
            for k in tqdm(
                range(k0, k1 + 1),
                desc=f"forecasts {identity.get('scene', '')}",
                disable=not progress,
                unit="step",
                leave=False,
            ):
                tk = k * self.interval
                idx, _, _ = self.replay.state(tk)
                fs = self.predict(
                    idx, self.replay_history(idx, tk), tk, np.random.default_rng([self.seed, k])
                )
                ks.append(np.full(len(idx), k, np.int64))
                owners.append(idx.astype(np.int64))
                blocks.append(fs.samples)
                w = (
                    fs.weights
                    if fs.weights is not None
                    else np.full((len(idx), self.samples), 1.0 / self.samples)
                )
                weights.append(w.astype(np.float32))
            arrays = {
                "k": np.concatenate(ks) if ks else np.zeros(0, np.int64),
                "idx": np.concatenate(owners) if owners else np.zeros(0, np.int64),
                "samples": np.concatenate(blocks)
                if blocks
                else np.zeros((0, self.samples, self.predictor.pred_len, 2), np.float32),
                "weights": np.concatenate(weights) if weights else np.zeros((0, self.samples), np.float32),
            }
            return arrays, {"config": config, "range": [k0, k1]}

        arrays, _, hit = cache.get_or_build("forecasts", key, build)
        log.info("forecast cache %s for %s", "hit" if hit else "built", identity.get("scene"))
        grid: dict[int, ForecastSet] = {}
        k = arrays["k"]
        if k.size:
            order = np.argsort(k, kind="stable")
            bounds = np.flatnonzero(np.diff(k[order])) + 1
            for part in np.split(order, bounds):
                kk = int(k[part[0]])
                grid[kk] = ForecastSet(
                    kk * self.interval, arrays["idx"][part], arrays["samples"][part], arrays["weights"][part]
                )
        return grid


def predictor_identity(name: str, kwargs: dict, weights: str | None = None) -> str:
    """A stable id of a predictor's settings for cache keys (checkpoint files by content hash).

    ``weights`` is the built predictor's own ``cache_identity`` when it has one (Di-Long: its
    checkpoint's hash, including the shipped default that no kwarg names), so forecasts cached
    with other weights are never served.
    """
    parts = {"name": name}
    if weights is not None:
        parts["weights"] = weights
    for key, value in sorted(kwargs.items()):
        if key == "checkpoint" and value and Path(value).is_file():
            parts[key] = hashlib.sha256(Path(value).read_bytes()).hexdigest()[:16]
        else:
            parts[key] = repr(value)
    return json.dumps(parts, sort_keys=True)
