"""Forecast evaluation on the literature's splits: best-of-K ADE/FDE, KDE-NLL, miss rate over seeds.

SDD uses the processed splits (Y-Net long-term windows, TrajNet short-term windows) and reports in
pixels of the original frame (the literature's unit) and in metres; inD uses recordings 00-06 as
test and reports in metres.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from predictors.baselines import ConstantVelocitySampled
from predictors.data import catalog
from predictors.data.errors import DataNotFoundError
from predictors.data.root import DataRoot, DataRootLike
from predictors.data.windows import Windows
from predictors.metrics import MISS_THRESHOLDS, evaluate_forecast
from predictors.protocol import SETTINGS, ForecastSetting, PredictionRequest, Predictor
from predictors.registry import available_predictors, make_predictor

log = logging.getLogger(__name__)

#: Evaluation dataset -> the windows it reads (synthetic = the embedded plaza, no data needed).
EVAL_DATASETS = {"sdd": "sdd-processed", "ind": "ind", "synthetic": "synthetic"}
METRICS = ("ade", "fde", "kde_nll", "miss_rate", "ade_m", "fde_m")


@dataclass
class EvalConfig:
    """What to evaluate; defaults follow the literature (best of 20, 3 seeds, the test split)."""

    predictor: str = "cv"
    dataset: str = "sdd"  # "sdd" (processed SDD splits) or "ind"
    setting: str = "long"  # "long" (1 fps, 5 + 30) or "short" (2.5 fps, 8 + 12)
    split: str = "test"  # "test", "val" (carved from train by video) or "train"
    samples: int = 20  # K of best-of-K
    seeds: int = 3  # independent sampling runs; mean and std over them
    checkpoint: str | None = None  # model weights, or fitted baseline parameters (JSON)
    data_root: DataRootLike = None  # default: $DILONG_DATA_ROOT
    batch_size: int = 1024  # windows per predictor call
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.dataset not in EVAL_DATASETS:
            raise ValueError(f"unknown dataset {self.dataset!r}; expected one of {sorted(EVAL_DATASETS)}")
        if self.setting not in SETTINGS:
            raise ValueError(f"unknown setting {self.setting!r}; expected one of {sorted(SETTINGS)}")
        if self.split not in ("train", "val", "test"):
            raise ValueError(f"unknown split {self.split!r}; expected train, val or test")
        if self.samples < 1 or self.seeds < 1 or self.batch_size < 1:
            raise ValueError("samples, seeds and batch_size must be at least 1")

    @property
    def forecast_setting(self) -> ForecastSetting:
        return SETTINGS[self.setting]


def load_eval_windows(config: EvalConfig, split: str | None = None) -> Windows:
    return catalog.load_windows(
        EVAL_DATASETS[config.dataset], config.setting, split or config.split, config.data_root
    )


def build_predictor(config: EvalConfig) -> tuple[Predictor, dict]:
    """The predictor to evaluate and a note of how it was set up (fitted on which split, ...)."""
    name = config.predictor
    if name not in available_predictors():
        raise ValueError(f"unknown predictor {name!r}; available: {', '.join(available_predictors())}")
    setting = config.forecast_setting
    if name == "cv-sampled":
        if config.checkpoint:
            path = Path(config.checkpoint)
            if not path.is_file():
                raise FileNotFoundError(f"checkpoint {path} does not exist")
            try:
                predictor = ConstantVelocitySampled.from_dict(json.loads(path.read_text()))
            except (json.JSONDecodeError, ValueError, TypeError) as exc:
                raise ValueError(f"{path} is not a cv-sampled parameter file: {exc}") from None
            _check_setting(predictor, setting, path)
            return predictor, {"fitted_on": str(path)}
        try:
            train = load_eval_windows(config, "train")
        except DataNotFoundError as exc:
            log.warning("cv-sampled uses its published defaults: no training split to fit on (%s)", exc)
            return make_predictor(name, setting=setting), {"fitted_on": None}
        predictor = ConstantVelocitySampled.fit(train.obs, train.fut, fps=setting.fps)
        return predictor, {"fitted_on": f"{config.dataset} {config.setting} train ({len(train)} windows)"}
    if config.checkpoint and name != "dilong":
        raise ValueError(f"predictor {name!r} takes no checkpoint (got --checkpoint {config.checkpoint})")
    kwargs = {"checkpoint": config.checkpoint} if name == "dilong" and config.checkpoint else {}
    predictor = make_predictor(name, setting=setting, **kwargs)
    _check_setting(predictor, setting, config.checkpoint)
    return predictor, {}


def fits_setting(predictor: Predictor, setting: ForecastSetting) -> bool:
    """Whether a predictor works at the setting's fps with its observed + predicted steps."""
    got = (predictor.fps, predictor.obs_len, predictor.pred_len)
    return bool(np.allclose(got, (setting.fps, setting.obs_len, setting.pred_len)))


def _check_setting(predictor: Predictor, setting: ForecastSetting, source: object) -> None:
    if not fits_setting(predictor, setting):
        got = (predictor.fps, predictor.obs_len, predictor.pred_len)
        want = (setting.fps, setting.obs_len, setting.pred_len)
        raise ValueError(
            f"predictor {predictor.name} ({source}) works at fps {got[0]:g} with {got[1]}+{got[2]} steps, "
            f"but the {setting.name}-term setting needs fps {want[0]:g} with {want[1]}+{want[2]}"
        )


def _batches(windows: Windows, batch_size: int, by_scene: bool) -> list[np.ndarray]:
    if not by_scene:
        return [np.arange(s, min(s + batch_size, len(windows))) for s in range(0, len(windows), batch_size)]
    out = []
    for k in np.unique(windows.scene_index):
        rows = np.flatnonzero(windows.scene_index == k)
        out += [rows[s : s + batch_size] for s in range(0, len(rows), batch_size)]
    return out


def forecast_windows(
    predictor: Predictor,
    windows: Windows,
    samples: int,
    seed: int,
    batch_size: int = 1024,
    progress=None,
    data_root: DataRootLike = None,
) -> np.ndarray:
    """(N, S, K_f, 2) metre samples for every window, in batches, from one seeded generator.

    Predictors that declare ``needs_context`` get each batch from one scene with its semantic map.
    """
    rng = np.random.default_rng(seed)
    k_p = windows.obs_len
    needs_context = bool(predictor.needs_context)
    out = np.empty((len(windows), samples, windows.pred_len, 2))
    for rows in _batches(windows, batch_size, needs_context):
        context = None
        if needs_context:
            from predictors.context import scene_context

            context = scene_context(windows.scene_of(rows[0]), data_root, windows.meters_per_pixel[rows[0]])
        request = PredictionRequest(
            history=windows.obs[rows],
            neighbours=windows.neighbours[rows, :, :k_p].astype(np.float64),
            neighbour_mask=windows.neighbour_mask[rows, :, :k_p],
            context=context,
            future=windows.fut[rows] if predictor.reads_future else None,
        )
        out[rows] = predictor.predict(request, samples, rng).samples
        if progress is not None:
            progress.update(1)
    return out


def evaluate(
    config: EvalConfig,
    progress: bool = True,
    *,
    windows: Windows | None = None,
    predictor: Predictor | None = None,
) -> dict:
    """Run the evaluation and return the result record (the ``--json`` contents).

    ``windows`` (the config's test windows) and ``predictor`` (built for its setting), when the
    caller already holds them, are used instead of loading them again; a predictor given here
    is still checked against the setting.
    """
    # resolved once here: the windows, the fitted predictor and every scene context share it
    config = dataclasses.replace(config, data_root=DataRoot.resolve(config.data_root))
    if windows is None:
        windows = load_eval_windows(config)
    if predictor is None:
        predictor, setup = build_predictor(config)
    else:
        _check_setting(predictor, config.forecast_setting, config.checkpoint or predictor.name)
        setup = {}
    key = (config.dataset, config.setting)
    threshold, unit = MISS_THRESHOLDS[key]
    pixels = unit == "px"
    scale = 1.0 / windows.meters_per_pixel if pixels else np.ones(len(windows))
    per_seed = []
    n_batches = len(_batches(windows, config.batch_size, bool(predictor.needs_context)))
    with tqdm(total=n_batches * config.seeds, desc=f"{predictor.name} {config.dataset} {config.setting}",
              disable=not progress, unit="batch") as bar:  # fmt: skip
        for seed in range(config.seeds):
            samples = forecast_windows(
                predictor, windows, config.samples, seed, config.batch_size, bar, config.data_root
            )
            scores = evaluate_forecast(
                samples, windows.fut, unit_scale=scale, miss_threshold=(threshold, unit)
            )
            metres = evaluate_forecast(samples, windows.fut) if pixels else scores
            scores["ade_m"], scores["fde_m"] = metres["ade"], metres["fde"]
            per_seed.append(scores)
    result: dict = {
        "predictor": predictor.name,
        "dataset": config.dataset,
        "setting": config.setting,
        "split": config.split,
        "unit": unit,
        "n_agents": int(per_seed[0]["n_agents"]),
        "samples": config.samples,
        "seeds": config.seeds,
        "miss_threshold": threshold,
        "kde_nll_degenerate_steps": int(per_seed[0]["kde_nll_degenerate_steps"]),
        "kde_nll_steps": int(per_seed[0]["kde_nll_steps"]),
        "scenes": windows.counts_by_scene(),
        "checkpoint": config.checkpoint,
        **setup,
    }
    return {**result, **mean_and_std(per_seed)}


def mean_and_std(runs: list[dict], ddof: int = 0) -> dict:
    """``metric`` and ``metric_std`` of every metric in :data:`METRICS` over runs (dicts of scores).

    Missing (None) and non-finite values are left out; a metric with none left is None, and its
    std is None with no more than ``ddof`` values. ``ddof`` 0: the spread of the sampling seeds
    themselves; 1: the sample std, for training seeds drawn to judge a difference between methods.
    """
    out: dict = {}
    for metric in METRICS:
        values = np.array([np.nan if r.get(metric) is None else r[metric] for r in runs], dtype=np.float64)
        finite = values[np.isfinite(values)]
        out[metric] = float(finite.mean()) if finite.size else None
        out[f"{metric}_std"] = float(finite.std(ddof=ddof)) if finite.size > ddof else None
    return out
