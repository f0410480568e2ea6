"""Behaviour of the protocol, the baseline predictors and the registry."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from predictors import registry
from predictors.baselines import (
    CVM_S_SIGMA_HEADING_DEG,
    ConstantVelocity,
    ConstantVelocitySampled,
    LinearFit,
    Oracle,
)
from predictors.metrics import displacement_errors
from predictors.protocol import (
    LONG_TERM,
    SHORT_TERM,
    BasePredictor,
    Forecast,
    PredictionRequest,
    Predictor,
    SceneContext,
)
from predictors.registry import available_predictors, make_predictor, register_predictor

BASELINES = ["cv", "cv-sampled", "linear", "oracle"]


def _lines(n: int, fps: float, obs_len: int, pred_len: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Straight constant-speed walks sampled at ``fps``: (history, future) in metres."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, 50, size=(n, 1, 2))
    vel = rng.normal(size=(n, 1, 2)) * 1.3  # m/s
    t = np.arange(obs_len + pred_len)[None, :, None] / fps
    path = start + vel * t
    return path[:, :obs_len], path[:, obs_len:]


def _gen(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# ------------------------------------------------------------------ protocol
def test_presets() -> None:
    assert (LONG_TERM.fps, LONG_TERM.obs_len, LONG_TERM.pred_len) == (1.0, 5, 30)
    assert (SHORT_TERM.fps, SHORT_TERM.obs_len, SHORT_TERM.pred_len) == (2.5, 8, 12)
    assert SHORT_TERM.horizon_s == pytest.approx(4.8)
    with pytest.raises(AttributeError):
        LONG_TERM.fps = 2.0  # type: ignore[misc]


@pytest.mark.parametrize("name", BASELINES)
def test_every_predictor_satisfies_the_protocol(name: str) -> None:
    p = make_predictor(name)
    assert isinstance(p, Predictor)
    assert p.name == name
    assert (p.fps, p.obs_len, p.pred_len) == (1.0, 5, 30)


def test_non_predictor_fails_the_protocol_check() -> None:
    assert not isinstance(object(), Predictor)


@pytest.mark.parametrize("name", BASELINES)
def test_baselines_declare_their_capabilities(name: str) -> None:
    p = make_predictor(name)
    assert isinstance(p, BasePredictor)
    assert p.needs_context is False
    assert p.cache_identity is None
    assert p.reads_future is (name == "oracle")


class _DuckTyped:
    """A third-party predictor that implements the protocol without inheriting `BasePredictor`."""

    name = "duck"
    fps = 1.0
    obs_len = 5
    pred_len = 30
    needs_context = False
    reads_future = False
    cache_identity = None

    def predict(self, request, num_samples, generator):  # pragma: no cover - never called
        raise NotImplementedError


def test_third_party_predictor_satisfies_the_protocol_without_the_base_class() -> None:
    assert isinstance(_DuckTyped(), Predictor)
    assert not isinstance(_DuckTyped(), BasePredictor)


def test_base_predictor_validates_and_stores_the_window() -> None:
    class Standing(BasePredictor):
        _name = "standing"

        def predict(self, request, num_samples, generator):
            h = np.asarray(request.history, dtype=np.float64)
            return Forecast(np.repeat(h[:, None, -1:], num_samples, axis=1).repeat(self.pred_len, axis=2))

    p = Standing(2.5, 8, 12)
    assert isinstance(p, Predictor)
    assert (p.name, p.fps, p.obs_len, p.pred_len) == ("standing", 2.5, 8, 12)
    assert (p.needs_context, p.reads_future, p.cache_identity) == (False, False, None)
    assert repr(p) == "Standing(fps=2.5, obs_len=8, pred_len=12)"
    with pytest.raises(ValueError, match="standing: fps must be positive"):
        Standing(0.0, 8, 12)
    with pytest.raises(ValueError, match="standing: obs_len must be an integer >= 2"):
        Standing(1.0, 1, 12)
    with pytest.raises(ValueError, match="standing: pred_len must be an integer >= 1"):
        Standing(1.0, 8, 0)
    with pytest.raises(TypeError):
        BasePredictor(1.0, 5, 30)  # type: ignore[abstract]


@pytest.mark.parametrize("name", BASELINES)
def test_output_shape_dtype_and_empty_batch(name: str) -> None:
    p = make_predictor(name, setting=SHORT_TERM)
    hist, fut = _lines(6, SHORT_TERM.fps, 8, 12)
    out = p.predict(PredictionRequest(hist, future=fut), 7, _gen())
    assert isinstance(out, Forecast)
    assert out.samples.shape == (6, 7, 12, 2) and out.samples.dtype == np.float64
    assert out.weights is None
    empty = p.predict(PredictionRequest(np.zeros((0, 8, 2)), future=np.zeros((0, 12, 2))), 3, _gen())
    assert empty.samples.shape == (0, 3, 12, 2)


def test_validation_nan_history() -> None:
    hist, _ = _lines(3, 1.0, 5, 30)
    hist[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf for 1 agent\(s\) \(first indices \[1\]\)"):
        ConstantVelocity().predict(PredictionRequest(hist), 1, _gen())


def test_validation_wrong_kp() -> None:
    hist, _ = _lines(3, 1.0, 8, 30)
    with pytest.raises(ValueError, match="K_p=8 steps but the predictor observes obs_len=5"):
        ConstantVelocity().predict(PredictionRequest(hist), 1, _gen())


def test_validation_wrong_ndim() -> None:
    with pytest.raises(ValueError, match=r"history must be \(A, K_p, 2\).*ndim 2"):
        PredictionRequest(np.zeros((5, 2))).validate(5, 30)
    with pytest.raises(ValueError, match=r"history must be \(A, K_p, 2\)"):
        PredictionRequest(np.zeros((2, 5, 3))).validate(5, 30)


def test_validation_short_history_refused() -> None:
    with pytest.raises(ValueError, match="at least 2 steps"):
        PredictionRequest(np.zeros((2, 1, 2))).validate(1, 30)
    with pytest.raises(ValueError, match="obs_len must be an integer >= 2"):
        ConstantVelocity(obs_len=1)


def test_validation_neighbours() -> None:
    hist = np.zeros((2, 5, 2))
    nb = np.zeros((2, 3, 5, 2))
    PredictionRequest(hist, nb, np.ones((2, 3, 5), bool)).validate(5, 30)
    with pytest.raises(ValueError, match="neighbours must be"):
        PredictionRequest(hist, np.zeros((2, 3, 4, 2))).validate(5, 30)
    with pytest.raises(ValueError, match="neighbour_mask must be"):
        PredictionRequest(hist, nb, np.ones((2, 4, 5), bool)).validate(5, 30)
    with pytest.raises(ValueError, match="without neighbours"):
        PredictionRequest(hist, None, np.ones((2, 3, 5), bool)).validate(5, 30)
    nb[0, 0, 0] = np.nan
    mask = np.ones((2, 3, 5), bool)
    with pytest.raises(ValueError, match="mask marks valid"):
        PredictionRequest(hist, nb, mask).validate(5, 30)
    mask[0, 0, 0] = False
    PredictionRequest(hist, nb, mask).validate(5, 30)


def test_validation_future_shape() -> None:
    with pytest.raises(ValueError, match="future must be"):
        PredictionRequest(np.zeros((2, 5, 2)), future=np.zeros((2, 29, 2))).validate(5, 30)


def test_forecast_weights_checked() -> None:
    Forecast(np.zeros((2, 3, 4, 2)), np.full((2, 3), 1 / 3))
    with pytest.raises(ValueError, match="sum to 1"):
        Forecast(np.zeros((2, 3, 4, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\(A, S\)"):
        Forecast(np.zeros((2, 3, 4, 2)), np.ones((2, 4)) / 4)


def test_scene_context_defaults() -> None:
    ctx = SceneContext("synthetic:plaza-0", None, 0.05)
    assert ctx.origin.shape == (2,) and not ctx.origin.any()
    with pytest.raises(ValueError, match="meters_per_pixel"):
        SceneContext("x", None, 0.0)
    with pytest.raises(ValueError, match=r"\(C, H, W\)"):
        SceneContext("x", np.zeros((4, 4), np.float32), 0.1)


# ------------------------------------------------------------------ constant velocity and linear fit
@pytest.mark.parametrize("fps", [1.0, 2.5, 25.0])
@pytest.mark.parametrize("cls", [ConstantVelocity, LinearFit])
def test_exact_on_constant_speed_lines(cls: type, fps: float) -> None:
    hist, fut = _lines(50, fps, 6, 17, seed=int(fps * 10))
    out = cls(fps=fps, obs_len=6, pred_len=17).predict(PredictionRequest(hist), 3, _gen())
    np.testing.assert_allclose(out.samples, np.repeat(fut[:, None], 3, axis=1), atol=1e-9)


def test_linear_beats_cv_under_observation_noise() -> None:
    hist, fut = _lines(4000, 1.0, 5, 30, seed=1)
    noisy = hist + np.random.default_rng(2).normal(scale=0.15, size=hist.shape)
    req = PredictionRequest(noisy)
    ade_cv, fde_cv = displacement_errors(ConstantVelocity().predict(req, 1, _gen()).samples, fut)
    ade_lin, fde_lin = displacement_errors(LinearFit().predict(req, 1, _gen()).samples, fut)
    assert ade_lin.mean() < 0.7 * ade_cv.mean()
    assert fde_lin.mean() < 0.7 * fde_cv.mean()


def test_cv_uses_last_displacement_only() -> None:
    hist = np.array([[[0.0, 0.0], [5.0, 5.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1.0]]])
    out = ConstantVelocity(obs_len=5, pred_len=2).predict(PredictionRequest(hist), 1, _gen())
    np.testing.assert_allclose(out.samples[0, 0], [[4.0, 2.0], [5.0, 3.0]])


# ------------------------------------------------------------------ CVM-S
def test_cv_sampled_determinism_by_seed() -> None:
    hist, _ = _lines(10, 1.0, 5, 30)
    req = PredictionRequest(hist)
    p = ConstantVelocitySampled(sigma_log_speed=0.2)
    before = np.random.get_state()[1].copy()  # noqa: NPY002 (checking the legacy global RNG is untouched)
    a = p.predict(req, 20, _gen(7)).samples
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    b = p.predict(req, 20, _gen(7)).samples
    c = p.predict(req, 20, _gen(8)).samples
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert len({tuple(a[0, s, -1]) for s in range(20)}) == 20  # samples differ from each other


def test_cv_sampled_heading_noise_default() -> None:
    hist = np.zeros((1, 5, 2))
    hist[0, :, 0] = np.arange(5.0)  # walking +x at 1 m/step
    out = ConstantVelocitySampled().predict(PredictionRequest(hist), 20000, _gen(0)).samples
    step = out[0, :, 0] - hist[0, -1]
    angles = np.degrees(np.arctan2(step[:, 1], step[:, 0]))
    assert np.std(angles) == pytest.approx(CVM_S_SIGMA_HEADING_DEG, rel=0.03)
    np.testing.assert_allclose(np.hypot(step[:, 0], step[:, 1]), 1.0)  # no speed noise by default
    # each sample is a straight line at constant speed
    np.testing.assert_allclose(out[0, :, -1] - hist[0, -1], 30.0 * step, atol=1e-9)


def test_cv_sampled_with_zero_noise_is_cv() -> None:
    hist, _ = _lines(5, 1.0, 5, 30)
    req = PredictionRequest(hist)
    a = ConstantVelocitySampled(sigma_heading_deg=0.0).predict(req, 4, _gen()).samples
    b = ConstantVelocity().predict(req, 4, _gen()).samples
    np.testing.assert_allclose(a, b)


@pytest.mark.parametrize(("fps", "sigma_deg", "sigma_speed"), [(1.0, 20.0, 0.3), (2.5, 8.0, 0.1)])
def test_cv_sampled_fit_recovers_known_noise(fps: float, sigma_deg: float, sigma_speed: float) -> None:
    rng = np.random.default_rng(11)
    n, obs_len, pred_len = 6000, 5, 30
    hist, _ = _lines(n, fps, obs_len, pred_len, seed=3)
    v = hist[:, -1] - hist[:, -2]
    # keep walkers only (the fit leaves standing agents out by design)
    walking = np.hypot(v[:, 0], v[:, 1]) * fps > 0.5
    hist, v = hist[walking], v[walking]
    theta = rng.normal(scale=math.radians(sigma_deg), size=len(v))
    scale = np.exp(rng.normal(scale=sigma_speed, size=len(v)))
    c, s = np.cos(theta) * scale, np.sin(theta) * scale
    v_new = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=-1)
    fut = hist[:, -1:, :] + v_new[:, None] * np.arange(1, pred_len + 1)[None, :, None]
    p = ConstantVelocitySampled.fit(hist, fut, fps=fps)
    assert p.sigma_heading_deg == pytest.approx(sigma_deg, rel=0.05)
    assert p.sigma_log_speed == pytest.approx(sigma_speed, rel=0.05)
    assert (p.fps, p.obs_len, p.pred_len) == (fps, obs_len, pred_len)
    assert p.fit_info["n_used"] == len(hist)


def test_cv_sampled_fit_skips_standing_and_nan_windows() -> None:
    hist, fut = _lines(50, 1.0, 5, 30)
    hist[0] = hist[0, -1]  # standing
    fut[1, 3] = np.nan
    p = ConstantVelocitySampled.fit(hist, fut)
    assert p.fit_info["n_windows"] == 50 and p.fit_info["n_used"] <= 48
    assert p.sigma_heading_deg == pytest.approx(0.0, abs=1e-6)  # straight lines: no noise
    with pytest.raises(ValueError, match="need at least 2"):
        ConstantVelocitySampled.fit(np.zeros((5, 5, 2)), np.zeros((5, 30, 2)))


def test_cv_sampled_json_round_trip() -> None:
    p = ConstantVelocitySampled(fps=2.5, obs_len=8, pred_len=12, sigma_heading_deg=12.5, sigma_log_speed=0.25)
    q = ConstantVelocitySampled.from_dict(json.loads(json.dumps(p.to_dict())))
    assert q.to_dict() == p.to_dict()
    hist, _ = _lines(4, 2.5, 8, 12)
    req = PredictionRequest(hist)
    np.testing.assert_array_equal(p.predict(req, 5, _gen(1)).samples, q.predict(req, 5, _gen(1)).samples)
    with pytest.raises(ValueError, match="unknown keys"):
        ConstantVelocitySampled.from_dict({**p.to_dict(), "sigma": 1.0})
    with pytest.raises(ValueError, match="not a cv-sampled record"):
        ConstantVelocitySampled.from_dict({**p.to_dict(), "name": "cv"})


# ------------------------------------------------------------------ oracle
def test_oracle_returns_future() -> None:
    hist, fut = _lines(3, 1.0, 5, 30)
    out = Oracle().predict(PredictionRequest(hist, future=fut), 4, _gen())
    np.testing.assert_array_equal(out.samples, np.repeat(fut[:, None], 4, axis=1))


def test_oracle_refuses_without_a_usable_future() -> None:
    hist, fut = _lines(3, 1.0, 5, 30)
    with pytest.raises(ValueError, match="oracle needs the recorded future"):
        Oracle().predict(PredictionRequest(hist), 1, _gen())
    with pytest.raises(ValueError, match="oracle needs the recorded future; expected shape"):
        Oracle().predict(PredictionRequest(hist, future=fut[:, :10]), 1, _gen())
    fut[2, 5, 1] = np.nan
    with pytest.raises(ValueError, match="oracle needs the recorded future; it contains NaN"):
        Oracle().predict(PredictionRequest(hist, future=fut), 1, _gen())


# ------------------------------------------------------------------ registry
def test_available_predictors() -> None:
    assert set(BASELINES) <= set(available_predictors())


def test_unknown_name_lists_available() -> None:
    expected = "unknown predictor 'nope'; available: cv, cv-sampled, dilong, linear, oracle$"
    with pytest.raises(ValueError, match=expected):
        make_predictor("nope")


def test_importing_the_registry_lists_dilong_without_importing_torch() -> None:
    code = (
        "import sys\n"
        "from predictors.registry import available_predictors\n"
        "assert 'dilong' in available_predictors(), available_predictors()\n"
        "heavy = sorted(m for m in ('torch', 'predictors.dilong.serving') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_dilong_factory_serves_shipped_checkpoints_by_setting_and_by_name(tmp_path) -> None:
    # the factory imports predictors.dilong.serving when called
    from predictors.dilong import serving

    p = make_predictor("dilong")
    assert isinstance(p, serving.DiLongPredictor) and isinstance(p, Predictor)
    assert p.name == "dilong" and Path(p.checkpoint) == serving.DEFAULT_CHECKPOINT
    assert (p.needs_context, p.reads_future) == (True, False)
    assert p.cache_identity is not None and p.cache_identity.startswith("sha256:")
    names = serving.shipped_checkpoints()
    assert serving.DEFAULT_CHECKPOINT.stem in names
    for name in names:  # each shipped file by its bare name
        assert (
            Path(make_predictor("dilong", checkpoint=name).checkpoint) == serving.SHIPPED_DIR / f"{name}.pt"
        )
    short = make_predictor("dilong", setting=SHORT_TERM)  # the shipped short-term one, by its fps
    assert Path(short.checkpoint) == serving.DEFAULT_BY_FPS[2.5]
    assert (short.fps, short.obs_len, short.pred_len) == (2.5, 8, 12)
    with pytest.raises(
        FileNotFoundError, match=r"check the path, or name a shipped checkpoint \(.*sdd_long_cpu"
    ):
        make_predictor("dilong", checkpoint=str(tmp_path / "nope.pt"))
    with pytest.raises(FileNotFoundError, match="check the path"):
        make_predictor("dilong", checkpoint="no_such_name")


def test_make_predictor_with_setting_and_kwargs() -> None:
    p = make_predictor("cv-sampled", setting=SHORT_TERM, sigma_heading_deg=10.0)
    assert (p.fps, p.obs_len, p.pred_len) == (2.5, 8, 12)
    assert p.sigma_heading_deg == 10.0
    with pytest.raises(ValueError, match="not both"):
        make_predictor("cv", setting=SHORT_TERM, fps=1.0)


def test_register_predictor() -> None:
    register_predictor("test-cv", ConstantVelocity)
    try:
        assert isinstance(make_predictor("test-cv"), ConstantVelocity)
        register_predictor("test-cv", ConstantVelocity)  # same factory again: fine
        with pytest.raises(ValueError, match="already registered"):
            register_predictor("test-cv", LinearFit)
        register_predictor("test-cv", LinearFit, overwrite=True)
        assert isinstance(make_predictor("test-cv"), LinearFit)
    finally:
        registry._FACTORIES.pop("test-cv", None)


def test_dilong_threads_option_keeps_forecasts_and_restores_torch() -> None:
    import torch

    from predictors.protocol import PredictionRequest

    t = np.arange(5, dtype=np.float64)[None, :, None]
    history = np.concatenate([np.stack([10 + 1.2 * t[..., 0], 20 + 0.3 * k + 0 * t[..., 0]], -1)
                              for k in range(3)])  # fmt: skip
    request = PredictionRequest(history)
    default = make_predictor("dilong").predict(request, 4, np.random.default_rng(7)).samples
    before = torch.get_num_threads()
    other = 2 if before == 1 else 1
    capped = make_predictor("dilong", threads=other).predict(request, 4, np.random.default_rng(7)).samples
    assert torch.get_num_threads() == before
    np.testing.assert_allclose(capped, default, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="threads must be None or at least 1"):
        make_predictor("dilong", threads=0)
