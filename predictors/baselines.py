"""Baseline predictors as the field uses them: constant velocity, CVM-S, linear fit, oracle.

All are batched and vectorised over agents and samples, and default to the long-term protocol
(:data:`~predictors.protocol.LONG_TERM`: 1 fps, 5 observed, 30 forecast steps). History and
forecast share the predictor's fps, so a velocity is simply one step's displacement.

Short or partly valid histories are the caller's job: a request must carry ``obs_len`` finite
rows per agent, and ``obs_len >= 2`` is required (``PredictionRequest.validate`` and every
constructor here refuse a shorter window), because one position defines no velocity. A caller
with an agent seen once must drop it or pad its history (e.g. repeat the position, which makes
it a standing agent) before predicting.

CVM-S (Schöller et al., RA-L 2020, "What the constant velocity model can teach us about
pedestrian motion prediction"): the last observed velocity rotated by an angle drawn from
N(0, sigma_heading) per sample. The paper's released code (cschoeller/
constant_velocity_pedestrian_motion, ``evaluate.py``) uses ``sample_angle_std = 25`` degrees and
no speed noise; those are our defaults. Our extension multiplies the speed by a log-normal factor
exp(sigma_log_speed * z), z ~ N(0, 1), which is off (0) unless fitted.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from predictors.protocol import LONG_TERM, BasePredictor, Forecast, PredictionRequest

#: Schöller et al.'s heading noise (degrees), from their released ``evaluate.py``.
CVM_S_SIGMA_HEADING_DEG = 25.0
#: The paper samples heading only; speed noise is our addition and off by default.
CVM_S_SIGMA_LOG_SPEED = 0.0


class _Baseline(BasePredictor):
    """Shared window settings and request checks of the baselines."""

    _name = "baseline"

    def __init__(
        self, fps: float = LONG_TERM.fps, obs_len: int = LONG_TERM.obs_len, pred_len: int = LONG_TERM.pred_len
    ):
        super().__init__(fps, obs_len, pred_len)
        # (2 K_f,) step counts 1, 1, 2, 2, ..., K_f, K_f after the current position
        self._steps2 = np.repeat(np.arange(1, self._pred_len + 1, dtype=np.float64), 2)

    def _history(self, request: PredictionRequest, num_samples: int) -> np.ndarray:
        if int(num_samples) != num_samples or num_samples < 1:
            raise ValueError(f"{self._name}: num_samples must be an integer >= 1, got {num_samples}")
        request.validate(self._obs_len, self._pred_len)
        return np.asarray(request.history, dtype=np.float64)

    def _extrapolate(self, last: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """(A, 2) start and (A, S, 2) per-step velocity -> (A, S, K_f, 2) straight-line futures."""
        # interleaved (x, y, x, y, ...) layout: a plain 4-D broadcast with a length-2 inner axis
        # is ~7x slower, and this is the hot path of an env forecasting every agent every step
        out = np.tile(velocity, (1, 1, self._pred_len))
        out *= self._steps2
        out += np.tile(last, (1, self._pred_len))[:, None, :]
        return out.reshape(velocity.shape[0], velocity.shape[1], self._pred_len, 2)


class ConstantVelocity(_Baseline):
    """Constant velocity from the last observed displacement; deterministic, S identical samples."""

    _name = "cv"

    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Extrapolate the last displacement K_f steps ahead."""
        h = self._history(request, num_samples)
        v = h[:, -1] - h[:, -2]
        one = self._extrapolate(h[:, -1], v[:, None, :])
        return Forecast(np.repeat(one, num_samples, axis=1))


class LinearFit(_Baseline):
    """Least-squares line (position vs time) through the observed window, extrapolated; deterministic."""

    _name = "linear"

    def __init__(
        self, fps: float = LONG_TERM.fps, obs_len: int = LONG_TERM.obs_len, pred_len: int = LONG_TERM.pred_len
    ):
        super().__init__(fps, obs_len, pred_len)
        t = np.arange(self._obs_len, dtype=np.float64)
        self._tc = t - t.mean()  # centred observation times (step units)
        self._t_mean = t.mean()
        self._stt = float(self._tc @ self._tc)

    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Fit x(t), y(t) by ordinary least squares on the K_p observed steps and extrapolate."""
        h = self._history(request, num_samples)
        mean = h.mean(axis=1)  # (A, 2), the fitted line's value at the mean observation time
        slope = np.einsum("k,akd->ad", self._tc, h) / self._stt  # (A, 2) metres per step
        # value of the fitted line at the current (last observed) time
        now = mean + slope * (self._obs_len - 1 - self._t_mean)
        one = self._extrapolate(now, slope[:, None, :])
        return Forecast(np.repeat(one, num_samples, axis=1))


class ConstantVelocitySampled(_Baseline):
    """CVM-S: the last velocity with Gaussian heading noise and (optionally) log-normal speed noise.

    Each sample is a straight line from the current position at velocity
    ``exp(sigma_log_speed * z_s) * R(theta) @ v_last``, theta ~ N(0, sigma_heading). All samples
    are random (none is the plain CV forecast), as in the paper.
    """

    _name = "cv-sampled"

    def __init__(
        self,
        fps: float = LONG_TERM.fps,
        obs_len: int = LONG_TERM.obs_len,
        pred_len: int = LONG_TERM.pred_len,
        sigma_heading_deg: float = CVM_S_SIGMA_HEADING_DEG,
        sigma_log_speed: float = CVM_S_SIGMA_LOG_SPEED,
        fit_info: dict[str, Any] | None = None,
    ):
        super().__init__(fps, obs_len, pred_len)
        for label, value in (("sigma_heading_deg", sigma_heading_deg), ("sigma_log_speed", sigma_log_speed)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"cv-sampled: {label} must be finite and >= 0, got {value}")
        self.sigma_heading_deg = float(sigma_heading_deg)
        self.sigma_log_speed = float(sigma_log_speed)
        self.fit_info: dict[str, Any] = dict(fit_info or {})

    @property
    def sigma_heading_rad(self) -> float:
        """Heading noise in radians."""
        return math.radians(self.sigma_heading_deg)

    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Draw S rotated and rescaled copies of the last velocity and extrapolate each."""
        h = self._history(request, num_samples)
        v = h[:, -1] - h[:, -2]  # (A, 2)
        # both normals are always drawn so the stream does not depend on which scales are zero
        z = generator.standard_normal((h.shape[0], num_samples, 2))
        theta = z[..., 0] * self.sigma_heading_rad
        scale = np.exp(z[..., 1] * self.sigma_log_speed)
        c, s = np.cos(theta) * scale, np.sin(theta) * scale
        vx, vy = v[:, None, 0], v[:, None, 1]
        vel = np.stack((c * vx - s * vy, s * vx + c * vy), axis=-1)  # (A, S, 2)
        return Forecast(self._extrapolate(h[:, -1], vel))

    @classmethod
    def fit(
        cls,
        history: np.ndarray,
        future: np.ndarray,
        fps: float = LONG_TERM.fps,
        min_speed: float = 0.2,
    ) -> ConstantVelocitySampled:
        """Maximum-likelihood noise scales from TRAINING windows (N, K_p, 2) and (N, K_f, 2), metres.

        Per window: ``v_last`` = last observed displacement, ``v_future`` = mean future velocity
        (``(future[-1] - history[-1]) / K_f``, the velocity of the straight line CVM-S would have
        had to draw to hit the recorded endpoint). The heading change ``dtheta`` (wrapped to
        (-pi, pi]) and ``r = log(|v_future| / |v_last|)`` are modelled as zero-mean Gaussians, so
        the MLEs are their root mean squares. Windows with any non-finite value, or with either
        speed below ``min_speed`` (m/s; the heading of a standing agent is undefined), are left
        out, which means the speed scale describes walking agents only. Raises ValueError when
        fewer than 2 windows remain.
        """
        h = np.asarray(history, dtype=np.float64)
        f = np.asarray(future, dtype=np.float64)
        if h.ndim != 3 or h.shape[-1] != 2 or h.shape[1] < 2:
            raise ValueError(f"history must be (N, K_p >= 2, 2), got shape {h.shape}")
        if f.ndim != 3 or f.shape[-1] != 2 or f.shape[0] != h.shape[0]:
            raise ValueError(f"future must be (N={h.shape[0]}, K_f, 2), got shape {f.shape}")
        obs_len, pred_len = h.shape[1], f.shape[1]
        finite = np.isfinite(h).all(axis=(1, 2)) & np.isfinite(f).all(axis=(1, 2))
        v_last = h[:, -1] - h[:, -2]
        v_fut = (f[:, -1] - h[:, -1]) / pred_len
        s_last = np.hypot(v_last[:, 0], v_last[:, 1])
        s_fut = np.hypot(v_fut[:, 0], v_fut[:, 1])
        step_min = min_speed / fps  # metres per step
        use = finite & (s_last >= step_min) & (s_fut >= step_min)
        n_use = int(use.sum())
        if n_use < 2:
            raise ValueError(
                f"cv-sampled fit: only {n_use} of {h.shape[0]} windows are finite with both speeds >= "
                f"{min_speed} m/s; need at least 2"
            )
        vl, vf = v_last[use], v_fut[use]
        cross = vl[:, 0] * vf[:, 1] - vl[:, 1] * vf[:, 0]
        dot = (vl * vf).sum(axis=1)
        dtheta = np.arctan2(cross, dot)
        log_ratio = np.log(s_fut[use] / s_last[use])
        sigma_heading = float(np.sqrt(np.mean(dtheta**2)))
        sigma_log_speed = float(np.sqrt(np.mean(log_ratio**2)))
        info = {
            "method": "mle-zero-mean-gaussian(heading change, log speed ratio; last vs mean future velocity)",
            "n_windows": int(h.shape[0]),
            "n_used": n_use,
            "min_speed_mps": float(min_speed),
            "mean_heading_change_deg": float(np.degrees(dtheta.mean())),
            "mean_log_speed_ratio": float(log_ratio.mean()),
        }
        return cls(fps, obs_len, pred_len, math.degrees(sigma_heading), sigma_log_speed, fit_info=info)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings and noise scales."""
        return {
            "name": self._name,
            "fps": self._fps,
            "obs_len": self._obs_len,
            "pred_len": self._pred_len,
            "sigma_heading_deg": self.sigma_heading_deg,
            "sigma_log_speed": self.sigma_log_speed,
            "fit_info": dict(self.fit_info),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ConstantVelocitySampled:
        """Inverse of :meth:`to_dict`."""
        if data.get("name", cls._name) != cls._name:
            raise ValueError(f"not a cv-sampled record: name={data.get('name')!r}")
        known = {"name", "fps", "obs_len", "pred_len", "sigma_heading_deg", "sigma_log_speed", "fit_info"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"cv-sampled record has unknown keys {unknown}; known: {sorted(known)}")
        return cls(
            fps=data.get("fps", LONG_TERM.fps),
            obs_len=data.get("obs_len", LONG_TERM.obs_len),
            pred_len=data.get("pred_len", LONG_TERM.pred_len),
            sigma_heading_deg=data.get("sigma_heading_deg", CVM_S_SIGMA_HEADING_DEG),
            sigma_log_speed=data.get("sigma_log_speed", CVM_S_SIGMA_LOG_SPEED),
            fit_info=data.get("fit_info"),
        )

    def __repr__(self) -> str:
        return (
            f"ConstantVelocitySampled(fps={self._fps:g}, obs_len={self._obs_len}, pred_len={self._pred_len}, "
            f"sigma_heading_deg={self.sigma_heading_deg:.3g}, sigma_log_speed={self.sigma_log_speed:.3g})"
        )


class Oracle(_Baseline):
    """Returns the request's recorded future, S copies: the upper bound of any predictor."""

    _name = "oracle"
    reads_future = True

    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        """Copy ``request.future`` into S identical samples."""
        if request.future is None:
            raise ValueError(
                "oracle needs the recorded future; build the PredictionRequest with future=(A, K_f, 2) metres"
            )
        # history first, without the future, so that a bad future gets the oracle's own message
        self._history(dataclasses.replace(request, future=None), num_samples)
        f = np.asarray(request.future, dtype=np.float64)
        if f.shape != (request.num_agents, self._pred_len, 2):
            raise ValueError(
                "oracle needs the recorded future; expected shape "
                f"({request.num_agents}, {self._pred_len}, 2), got {f.shape}"
            )
        if not np.isfinite(f).all():
            raise ValueError(
                "oracle needs the recorded future; it contains NaN/inf (an agent left before the horizon?)"
            )
        return Forecast(np.repeat(f[:, None], num_samples, axis=1))
