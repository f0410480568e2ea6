"""Behaviour of the forecast metrics: hand-computed values, scipy parity, degenerate steps, units."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import gaussian_kde

from predictors.metrics import (
    MISS_THRESHOLDS,
    displacement_errors,
    evaluate_forecast,
    kde_nll,
    miss_rate,
)


def _scipy_kde_nll(samples: np.ndarray, gt: np.ndarray, clip: float = -20.0) -> float:
    """The Trajectron++ loop (per agent, per step, scipy KDE), averaged over steps then agents."""
    per_agent = []
    for a in range(samples.shape[0]):
        lls = [
            max(gaussian_kde(samples[a, :, k].T).logpdf(gt[a, k])[0], clip) for k in range(samples.shape[2])
        ]
        per_agent.append(-np.mean(lls))
    return float(np.mean(per_agent))


# ------------------------------------------------------------------ ADE / FDE
def test_single_sample_constant_offset() -> None:
    gt = np.zeros((1, 4, 2))
    samples = np.full((1, 1, 4, 2), [3.0, 4.0])
    ade, fde = displacement_errors(samples, gt)
    assert ade == pytest.approx([5.0]) and fde == pytest.approx([5.0])


def test_single_sample_growing_error() -> None:
    gt = np.zeros((1, 3, 2))
    samples = np.array([[[[1.0, 0.0], [0.0, 2.0], [3.0, 0.0]]]])
    ade, fde = displacement_errors(samples, gt)
    assert ade[0] == pytest.approx(2.0) and fde[0] == pytest.approx(3.0)


def test_ade_and_fde_minimised_independently() -> None:
    gt = np.zeros((1, 2, 2))
    # sample 0: errors (1, 10) -> ADE 5.5, FDE 10; sample 1: errors (6, 6) -> ADE 6, FDE 6
    samples = np.array([[[[1.0, 0.0], [10.0, 0.0]], [[0.0, 6.0], [0.0, 6.0]]]])
    ade, fde = displacement_errors(samples, gt)
    assert ade[0] == pytest.approx(5.5)  # from sample 0
    assert fde[0] == pytest.approx(6.0)  # from sample 1


def test_ties_between_samples() -> None:
    gt = np.zeros((1, 2, 2))
    one = np.array([[2.0, 0.0], [0.0, 2.0]])
    samples = np.stack([one, one, one + 5.0])[None]
    ade, fde = displacement_errors(samples, gt)
    assert ade[0] == pytest.approx(2.0) and fde[0] == pytest.approx(2.0)


def test_top_k_uses_first_samples_only() -> None:
    gt = np.zeros((1, 1, 2))
    samples = np.array([[[[4.0, 0.0]], [[1.0, 0.0]]]])
    assert displacement_errors(samples, gt, top_k=1)[0][0] == pytest.approx(4.0)
    assert displacement_errors(samples, gt, top_k=2)[0][0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="top_k"):
        displacement_errors(samples, gt, top_k=3)


def test_masked_agents_are_nan_and_excluded() -> None:
    gt = np.zeros((3, 2, 2))
    samples = np.zeros((3, 2, 2, 2))
    samples[0] += [1.0, 0.0]
    samples[1] = np.nan  # masked out: may hold anything
    samples[2] += [0.0, 3.0]
    mask = np.array([True, False, True])
    ade, fde = displacement_errors(samples, gt, mask=mask)
    assert np.isnan(ade[1]) and np.isnan(fde[1])
    assert ade[[0, 2]] == pytest.approx([1.0, 3.0])
    out = evaluate_forecast(samples, gt, mask=mask, miss_threshold=2.0)
    assert out["n_agents"] == 2
    assert out["ade"] == pytest.approx(2.0)
    assert out["miss_rate"] == pytest.approx(0.5)


def test_nan_in_valid_agent_is_an_error() -> None:
    samples = np.zeros((1, 2, 2, 2))
    samples[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        displacement_errors(samples, np.zeros((1, 2, 2)))


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match=r"\(A, S, K, 2\)"):
        displacement_errors(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="gt must be"):
        displacement_errors(np.zeros((2, 5, 3, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="mask"):
        displacement_errors(np.zeros((2, 5, 3, 2)), np.zeros((2, 3, 2)), mask=np.ones(2))


# ------------------------------------------------------------------ miss rate
def test_miss_rate_strictly_exceeds_and_ignores_nan() -> None:
    fde = np.array([1.0, 2.0, 3.0, np.nan])
    assert miss_rate(fde, 2.0) == pytest.approx(1 / 3)
    assert math.isnan(miss_rate(np.array([np.nan]), 1.0))


def test_miss_thresholds_of_the_paper() -> None:
    assert MISS_THRESHOLDS[("sdd", "long")] == (80.0, "px")
    assert MISS_THRESHOLDS[("sdd", "short")] == (14.0, "px")
    assert MISS_THRESHOLDS[("ind", "long")] == (20.0, "m")
    assert MISS_THRESHOLDS[("ind", "short")] == (5.0, "m")


# ------------------------------------------------------------------ KDE-NLL
def test_kde_nll_matches_scipy_loop() -> None:
    rng = np.random.default_rng(0)
    samples = rng.normal(size=(7, 20, 6, 2)) * rng.uniform(0.2, 3.0, size=(7, 1, 6, 2))
    samples += rng.normal(size=(7, 1, 6, 2)) * 5.0
    gt = samples.mean(axis=1) + rng.normal(size=(7, 6, 2))
    gt[0, 0] += 1000.0  # one clipped step
    result = kde_nll(samples, gt)
    assert result.n_degenerate_steps == 0 and result.n_steps == 42
    assert result.value == pytest.approx(_scipy_kde_nll(samples, gt), abs=1e-8)
    assert result.n_agents == 7


def test_kde_nll_per_step_log_density_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    samples = rng.normal(size=(3, 12, 4, 2)) @ np.array([[1.0, 0.8], [0.0, 0.5]])
    gt = rng.normal(size=(3, 4, 2))
    for a in range(3):
        one = kde_nll(samples[a : a + 1], gt[a : a + 1], clip=-np.inf).value
        assert one == pytest.approx(_scipy_kde_nll(samples[a : a + 1], gt[a : a + 1], clip=-np.inf), abs=1e-8)


def test_kde_nll_clip_bounds_the_value() -> None:
    rng = np.random.default_rng(2)
    samples = rng.normal(size=(2, 20, 3, 2)) * 0.01
    gt = np.full((2, 3, 2), 100.0)
    assert kde_nll(samples, gt).value == pytest.approx(20.0)
    assert kde_nll(samples, gt, clip=-5.0).value == pytest.approx(5.0)


def test_degenerate_steps_are_skipped_and_counted() -> None:
    rng = np.random.default_rng(3)
    samples = rng.normal(size=(2, 20, 4, 2))
    samples[0, :, 0] = [1.0, 2.0]  # identical samples
    t = rng.normal(size=20)
    samples[1, :, 2] = np.stack([t, 2.0 * t + 1.0], axis=-1)  # collinear samples: singular covariance
    gt = rng.normal(size=(2, 4, 2))
    result = kde_nll(samples, gt)
    assert result.n_degenerate_steps == 2 and result.n_steps == 8
    a0 = -np.mean([gaussian_kde(samples[0, :, k].T).logpdf(gt[0, k])[0] for k in (1, 2, 3)])
    a1 = -np.mean([gaussian_kde(samples[1, :, k].T).logpdf(gt[1, k])[0] for k in (0, 1, 3)])
    assert result.per_agent == pytest.approx([a0, a1], abs=1e-8)
    assert result.value == pytest.approx((a0 + a1) / 2, abs=1e-8)


def test_all_degenerate_is_nan_and_visible() -> None:
    samples = np.repeat(np.arange(12.0).reshape(2, 1, 3, 2), 20, axis=1)  # deterministic forecast
    result = kde_nll(samples, np.zeros((2, 3, 2)))
    assert math.isnan(result.value)
    assert result.n_degenerate_steps == result.n_steps == 6
    assert result.n_agents == 0
    assert math.isnan(evaluate_forecast(samples, np.zeros((2, 3, 2)))["kde_nll"])


def test_fully_degenerate_agent_is_left_out_of_the_mean() -> None:
    rng = np.random.default_rng(4)
    samples = rng.normal(size=(2, 20, 3, 2))
    samples[1] = samples[1, :1]  # agent 1: all samples identical at every step
    gt = rng.normal(size=(2, 3, 2))
    result = kde_nll(samples, gt)
    assert np.isnan(result.per_agent[1])
    assert result.value == pytest.approx(result.per_agent[0])
    assert result.n_degenerate_steps == 3


def test_kde_nll_masked_agents() -> None:
    rng = np.random.default_rng(5)
    samples = rng.normal(size=(3, 20, 3, 2))
    gt = rng.normal(size=(3, 3, 2))
    samples[1] = np.nan
    result = kde_nll(samples, gt, mask=np.array([True, False, True]))
    assert result.n_steps == 6 and np.isnan(result.per_agent[1])
    assert result.value == pytest.approx(_scipy_kde_nll(samples[[0, 2]], gt[[0, 2]]), abs=1e-8)


@pytest.mark.parametrize("scale", [0.05, 3.0, 25.0])
def test_unit_scaling_shifts_kde_nll_by_two_log_scale(scale: float) -> None:
    rng = np.random.default_rng(6)
    samples = rng.normal(size=(5, 20, 4, 2))
    gt = rng.normal(size=(5, 4, 2)) * 0.5  # near the samples: no clipping at any scale used
    base = evaluate_forecast(samples, gt)
    scaled = evaluate_forecast(samples, gt, unit_scale=scale)
    assert scaled["kde_nll"] == pytest.approx(base["kde_nll"] + 2.0 * math.log(scale), abs=1e-9)
    assert scaled["ade"] == pytest.approx(base["ade"] * scale)
    assert scaled["fde"] == pytest.approx(base["fde"] * scale)


def test_per_agent_unit_scale() -> None:
    samples = np.zeros((2, 1, 2, 2))
    samples[:, :, :, 0] = 1.0  # 1 m off at every step
    gt = np.zeros((2, 2, 2))
    out = evaluate_forecast(
        samples, gt, unit_scale=np.array([10.0, 20.0]), miss_threshold=MISS_THRESHOLDS["sdd", "short"]
    )
    assert out["ade"] == pytest.approx(15.0) and out["fde"] == pytest.approx(15.0)
    assert out["miss_rate"] == pytest.approx(0.5) and out["unit"] == "px" and out["miss_threshold"] == 14.0
    with pytest.raises(ValueError, match="unit_scale"):
        evaluate_forecast(samples, gt, unit_scale=np.ones(3))
    with pytest.raises(ValueError, match="positive"):
        evaluate_forecast(samples, gt, unit_scale=0.0)


def test_without_threshold_miss_rate_is_nan() -> None:
    out = evaluate_forecast(np.zeros((1, 2, 3, 2)), np.zeros((1, 3, 2)))
    assert math.isnan(out["miss_rate"]) and out["n_agents"] == 1 and out["num_samples"] == 2
