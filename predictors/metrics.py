"""Forecast metrics as the literature computes them: best-of-K ADE/FDE, KDE-NLL, miss rate.

Shapes: ``samples`` (A, S, K, 2), ``gt`` (A, K, 2), ``mask`` (A,) bool (True = evaluate the
agent). Per-agent outputs keep all A rows and hold NaN for masked-out agents, so they stay
aligned with the batch; aggregates average over the valid agents only. Inputs of valid agents
must be finite (a ValueError says otherwise); masked-out rows may hold anything.

Units: metrics are in the unit of their inputs. KDE-NLL is not unit-free: scaling coordinates by
``c`` shifts it by ``2 * log(c)`` in 2-D, so always state the unit (SDD pixels, inD metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Miss-rate thresholds of the Di-Long paper, keyed by (dataset, horizon): (value, unit).
MISS_THRESHOLDS: dict[tuple[str, str], tuple[float, str]] = {
    ("sdd", "long"): (80.0, "px"),
    ("sdd", "short"): (14.0, "px"),
    ("ind", "long"): (20.0, "m"),
    ("ind", "short"): (5.0, "m"),
    # The embedded plaza (metres): SDD's pixel thresholds at SDD's typical 0.037 m per pixel.
    ("synthetic", "long"): (3.0, "m"),
    ("synthetic", "short"): (0.5, "m"),
}

#: Trajectron++'s lower bound on the per-step log-density.
KDE_LOG_PDF_CLIP = -20.0

# A step's kernel covariance is called singular when 1 - rho^2 of the samples falls below this:
# (near-)collinear samples, where scipy's Cholesky either fails or returns a meaningless density.
_SINGULAR_RTOL = 1e-10


def _check(
    samples: np.ndarray, gt: np.ndarray, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    samples = np.asarray(samples, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if samples.ndim != 4 or samples.shape[-1] != 2:
        raise ValueError(f"samples must be (A, S, K, 2), got shape {samples.shape}")
    a, _, k, _ = samples.shape
    if gt.shape != (a, k, 2):
        raise ValueError(
            f"gt must be (A, K, 2) = ({a}, {k}, 2) to match samples {samples.shape}, got {gt.shape}"
        )
    if mask is None:
        valid = np.ones(a, dtype=bool)
    else:
        valid = np.asarray(mask)
        if valid.shape != (a,) or valid.dtype != np.bool_:
            raise ValueError(f"mask must be (A,) = ({a},) bool, got shape {valid.shape} dtype {valid.dtype}")
    if not (np.isfinite(samples[valid]).all() and np.isfinite(gt[valid]).all()):
        raise ValueError("samples or gt contain NaN/inf for agents the mask marks valid")
    return samples, gt, valid


def _mean_or_nan(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def displacement_errors(
    samples: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, top_k: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Best-of-K (ade_min, fde_min), each (A,), minimised independently over the samples; NaN where masked.

    K is the number of samples used: all S by default, the first ``top_k`` when given.
    """
    samples, gt, valid = _check(samples, gt, mask)
    s = samples.shape[1]
    if top_k is not None:
        if int(top_k) != top_k or not 1 <= top_k <= s:
            raise ValueError(f"top_k must be an integer in 1..{s}, got {top_k}")
        samples = samples[:, : int(top_k)]
    ade = np.full(samples.shape[0], np.nan)
    fde = np.full(samples.shape[0], np.nan)
    if samples.shape[2] == 0 or samples.shape[1] == 0:
        return ade, fde
    dist = np.linalg.norm(samples[valid] - gt[valid, None], axis=-1)  # (A_valid, S, K)
    ade[valid] = dist.mean(axis=2).min(axis=1)
    fde[valid] = dist[:, :, -1].min(axis=1)
    return ade, fde


@dataclass(frozen=True)
class KdeNllResult:
    """KDE-NLL over a batch, with the bookkeeping that makes skipped steps visible."""

    value: float  # mean over agents of the per-agent NLL; NaN when every step was degenerate
    n_degenerate_steps: int  # (agent, step) pairs skipped: identical or collinear samples
    n_steps: int  # (agent, step) pairs of valid agents
    per_agent: np.ndarray  # (A,) per-agent NLL; NaN where masked or all steps degenerate

    @property
    def n_agents(self) -> int:
        """Agents with at least one non-degenerate step (the ones ``value`` averages)."""
        return int(np.isfinite(self.per_agent).sum())


def _kde_log_density(x: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scott-bandwidth Gaussian KDE log-density of ``gt`` (N, K, 2) under ``x`` (N, K, S, 2).

    Matches ``scipy.stats.gaussian_kde(x[n, k].T).logpdf(gt[n, k])`` on non-degenerate steps;
    returns (log_density (N, K), degenerate (N, K) bool).
    """
    n, k, s, _ = x.shape
    if s < 2:
        return np.full((n, k), np.nan), np.ones((n, k), dtype=bool)
    c = x - x.mean(axis=2, keepdims=True)
    sxx = np.einsum("nks,nks->nk", c[..., 0], c[..., 0]) / (s - 1)
    syy = np.einsum("nks,nks->nk", c[..., 1], c[..., 1]) / (s - 1)
    sxy = np.einsum("nks,nks->nk", c[..., 0], c[..., 1]) / (s - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        one_minus_rho2 = 1.0 - sxy**2 / (sxx * syy)
    degenerate = ~((sxx > 0) & (syy > 0) & (one_minus_rho2 > _SINGULAR_RTOL))
    degenerate |= np.all(x == x[:, :, :1], axis=(2, 3))
    # scipy: unbiased covariance times Scott's factor squared, factor = n_eff ** (-1 / (d + 4))
    f2 = float(s) ** (-2.0 / 6.0)
    a = np.where(degenerate, 1.0, sxx * f2)
    d = np.where(degenerate, 1.0, syy * f2)
    b = np.where(degenerate, 0.0, sxy * f2)
    det = a * d - b * b
    diff = gt[:, :, None, :] - x  # (N, K, S, 2)
    dx, dy = diff[..., 0], diff[..., 1]
    maha = (d[..., None] * dx * dx - 2.0 * b[..., None] * dx * dy + a[..., None] * dy * dy) / det[..., None]
    e = -0.5 * maha
    m = e.max(axis=2)
    lse = m + np.log(np.exp(e - m[..., None]).sum(axis=2))
    log_density = lse - math.log(s) - math.log(2.0 * math.pi) - 0.5 * np.log(det)
    degenerate |= ~np.isfinite(log_density)
    return log_density, degenerate


def kde_nll(
    samples: np.ndarray, gt: np.ndarray, clip: float = KDE_LOG_PDF_CLIP, mask: np.ndarray | None = None
) -> KdeNllResult:
    """Trajectron++ KDE-NLL: per agent and step a Scott-bandwidth Gaussian KDE on the S samples.

    The ground truth's log-density is clipped below at ``clip``, averaged over the agent's
    non-degenerate steps, then over agents, and negated. Degenerate steps (identical or
    collinear samples: singular covariance) are skipped and counted, as Goal-SAR does; an agent
    with only degenerate steps is left out of the mean, and the value is NaN when no agent is left.
    """
    samples, gt, valid = _check(samples, gt, mask)
    a, _, k, _ = samples.shape
    per_agent = np.full(a, np.nan)
    n_valid = int(valid.sum())
    if n_valid == 0 or k == 0:
        return KdeNllResult(math.nan, 0, n_valid * k, per_agent)
    x = samples[valid].transpose(0, 2, 1, 3)  # (A_valid, K, S, 2)
    logp, degenerate = _kde_log_density(x, gt[valid])
    ok = ~degenerate
    logp = np.where(ok, np.maximum(logp, clip), 0.0)
    n_ok = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        agent_nll = np.where(n_ok > 0, -logp.sum(axis=1) / n_ok, np.nan)
    per_agent[valid] = agent_nll
    return KdeNllResult(_mean_or_nan(agent_nll), int(degenerate.sum()), n_valid * k, per_agent)


def miss_rate(fde_min: np.ndarray, threshold: float) -> float:
    """Share of agents whose best-of-K FDE exceeds ``threshold``; NaN entries (masked agents) are ignored."""
    fde = np.asarray(fde_min, dtype=np.float64)
    fde = fde[~np.isnan(fde)]
    if fde.size == 0:
        return math.nan
    return float(np.mean(fde > threshold))


def evaluate_forecast(
    samples: np.ndarray,
    gt: np.ndarray,
    unit_scale: np.ndarray | float = 1.0,
    miss_threshold: float | tuple[float, str] | None = None,
    mask: np.ndarray | None = None,
    clip: float = KDE_LOG_PDF_CLIP,
) -> dict[str, float | int | str]:
    """ADE, FDE, KDE-NLL and miss rate of metre forecasts, reported in metres x ``unit_scale``.

    ``unit_scale`` is a float or (A,) per-agent factor (for SDD pixels: 1 / meters_per_pixel of
    each agent's scene). Every metric, KDE-NLL included, is computed on the scaled coordinates.
    ``miss_threshold`` is in the scaled unit, either a number or a ``MISS_THRESHOLDS`` entry
    (value, unit); without it ``miss_rate`` is NaN.
    """
    samples = np.asarray(samples, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if samples.ndim != 4:
        raise ValueError(f"samples must be (A, S, K, 2), got shape {samples.shape}")
    a = samples.shape[0]
    scale = np.asarray(unit_scale, dtype=np.float64)
    if scale.ndim == 0:
        scale = np.full(a, float(scale))
    elif scale.shape != (a,):
        raise ValueError(f"unit_scale must be a float or (A,) = ({a},), got shape {scale.shape}")
    if not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError("unit_scale must be finite and positive")
    unit: str | None = None
    if isinstance(miss_threshold, tuple):
        threshold, unit = float(miss_threshold[0]), str(miss_threshold[1])
    else:
        threshold = None if miss_threshold is None else float(miss_threshold)

    scaled = samples * scale[:, None, None, None]
    scaled_gt = gt * scale[:, None, None]
    ade, fde = displacement_errors(scaled, scaled_gt, mask=mask)
    kde = kde_nll(scaled, scaled_gt, clip=clip, mask=mask)
    out: dict[str, float | int | str] = {
        "ade": _mean_or_nan(ade),
        "fde": _mean_or_nan(fde),
        "kde_nll": kde.value,
        "kde_nll_degenerate_steps": kde.n_degenerate_steps,
        "kde_nll_steps": kde.n_steps,
        "miss_rate": miss_rate(fde, threshold) if threshold is not None else math.nan,
        "miss_threshold": threshold if threshold is not None else math.nan,
        "n_agents": int(np.isfinite(ade).sum()),
        "num_samples": int(samples.shape[1]),
    }
    if unit is not None:
        out["unit"] = unit
    return out
