"""Di-Long training loop, checkpoints, resume, DDP, and the served predictor, on tiny real runs."""

from __future__ import annotations

import dataclasses
import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from predictors.dilong.training import DiLongTrainConfig, load_checkpoint, resolve_config, train_dilong

TINY_MODEL = {
    "unet_encoder": [4, 4, 8, 8, 8],
    "unet_decoder": [8, 8, 8, 4, 4],
    "unet_centre": 8,
    "d_model": 16,
    "n_layers": 1,
    "n_heads": 2,
    "ttst_draws": 500,
}
TINY_CROP = {"grid": 32, "meters_per_cell": 2.0}


def _config(out: Path, data_root: Path, epochs: int) -> DiLongTrainConfig:
    explicit = {"epochs": epochs, "batch_size": 8}
    cfg = DiLongTrainConfig(out=str(out), data_root=str(data_root), max_train_windows=16, val_max_windows=8,
                      val_samples=5, model=TINY_MODEL, crop=TINY_CROP, seed=3, **explicit)  # fmt: skip
    return resolve_config(cfg, explicit)


def test_train_writes_metrics_checkpoints_and_config(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    out = train_dilong(_config(tmp_path / "run", data_root, epochs=2), progress=False)
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3 and "val_fde_m" in rows[0] and "goal_distill" in rows[0]
    assert (out / "config.json").is_file() and (out / "best.pt").is_file()
    payload = load_checkpoint(out / "last.pt")
    assert payload["epoch"] == 1 and payload["fps"] == 1.0
    assert not list(out.glob("*.tmp*"))  # atomic writes leave no temp files


def test_resume_matches_an_uninterrupted_run(tmp_path: Path, data_root: Path, cache_dir: Path) -> None:
    straight = train_dilong(_config(tmp_path / "a", data_root, epochs=2), progress=False)
    train_dilong(_config(tmp_path / "b", data_root, epochs=1), progress=False)
    resumed = train_dilong(_config(tmp_path / "b", data_root, epochs=2), resume=True, progress=False)
    a = load_checkpoint(straight / "last.pt")["model"]
    b = load_checkpoint(resumed / "last.pt")["model"]
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_resume_refuses_to_restart_over_a_trained_best_without_last(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    """A best.pt past epoch 1 with last.pt gone is refused, not overwritten by a restart; a
    first-epoch best.pt (a kill between the two writes of epoch 1) still restarts."""
    first = train_dilong(_config(tmp_path / "first", data_root, epochs=1), progress=False)
    (first / "last.pt").unlink()  # the kill after epoch 1's best.pt, before its last.pt
    train_dilong(_config(first, data_root, epochs=1), resume=True, progress=False)
    assert load_checkpoint(first / "last.pt")["epoch"] == 0

    out = train_dilong(_config(tmp_path / "run", data_root, epochs=2), progress=False)
    shutil.copyfile(out / "last.pt", out / "best.pt")  # a best.pt from epoch 2, then last.pt removed
    (out / "last.pt").unlink()
    kept = (out / "best.pt").read_bytes()
    with pytest.raises(ValueError, match=r"best\.pt from epoch 2 but no last\.pt.*--overwrite"):
        train_dilong(_config(out, data_root, epochs=3), resume=True, progress=False)
    assert (out / "best.pt").read_bytes() == kept


def test_cosine_schedule_decays_to_its_final_rate_and_resumes_exactly(
    tmp_path: Path, data_root: Path, cache_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import predictors.dilong.training as training

    def cosine(out: Path) -> DiLongTrainConfig:
        cfg = _config(out, data_root, epochs=2)
        cfg.lr_schedule, cfg.lr_final_ratio = "cosine", 0.1
        return cfg

    rates = [training.learning_rate(cosine(tmp_path / "x"), s, 10) for s in range(10)]
    assert rates[0] == pytest.approx(cosine(tmp_path / "x").lr) and rates[-1] == pytest.approx(0.1 * rates[0])
    assert all(a > b for a, b in itertools.pairwise(rates))  # strictly falling
    straight = train_dilong(cosine(tmp_path / "a"), progress=False)
    last = load_checkpoint(straight / "last.pt")
    assert last["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.1 * cosine(tmp_path / "a").lr)

    real, calls = training.validate, []

    def killed_in_epoch_two(*args, **kwargs):  # the kill: during epoch 2, before its commit
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(training, "validate", killed_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        train_dilong(cosine(tmp_path / "b"), progress=False)
    monkeypatch.setattr(training, "validate", real)
    assert load_checkpoint(tmp_path / "b" / "last.pt")["epoch"] == 0
    resumed = train_dilong(cosine(tmp_path / "b"), resume=True, progress=False)
    a, b = last["model"], load_checkpoint(resumed / "last.pt")["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    longer = cosine(tmp_path / "b")
    longer.epochs = 3  # the decay is laid over 2 epochs: a third would restart it, silently
    with pytest.raises(ValueError, match=r"decays its learning rate over 2 epochs .*pass --epochs 2"):
        train_dilong(longer, resume=True, progress=False)


def test_stored_configs_from_before_the_schedule_read_as_constant() -> None:
    from predictors.dilong.training import effective_settings

    now = resolve_config(DiLongTrainConfig(lr_schedule="constant"), {"lr_schedule": "constant"}).to_dict()
    before = {k: v for k, v in now.items() if k not in ("lr_schedule", "lr_final_ratio")}
    assert effective_settings(before) == effective_settings(now)
    assert effective_settings(before)["lr_schedule"] == "constant"


def test_resume_refuses_another_model(tmp_path: Path, data_root: Path, cache_dir: Path) -> None:
    train_dilong(_config(tmp_path / "c", data_root, epochs=1), progress=False)
    other = _config(tmp_path / "c", data_root, epochs=2)
    other.model = {**TINY_MODEL, "d_model": 32}
    with pytest.raises(
        ValueError, match=r"trained with model .*model d_model 16 \(asked 32\).*its own settings"
    ):
        train_dilong(other, resume=True, progress=False)


def test_effective_settings_compare_what_trains_not_how_it_is_spelled() -> None:
    from predictors.dilong.training import effective_settings

    def settings(**kw) -> dict:
        return effective_settings(resolve_config(DiLongTrainConfig(**kw), {}).to_dict())

    plain = settings()
    assert settings(model={"distillation": "full"}) == plain  # the preset's own value, spelled out
    assert settings(model={"sigma": 2.0}, crop={"grid": 32}) == plain
    assert settings(model={"sigma": 1.0})["model"]["sigma"] == 1.0 != plain["model"]["sigma"]
    assert "preset" not in plain and plain["crop"]["meters_per_cell"] == 2.0


def test_served_predictor_round_trip_and_errors(tmp_path: Path, data_root: Path, cache_dir: Path) -> None:
    from predictors.dilong.serving import DiLongPredictor
    from predictors.protocol import PredictionRequest
    from predictors.registry import make_predictor

    out = train_dilong(_config(tmp_path / "d", data_root, epochs=1), progress=False)
    pred = make_predictor("dilong", checkpoint=str(out / "best.pt"))
    again = DiLongPredictor(out / "best.pt")
    history = np.cumsum(np.full((6, 5, 2), 1.2), axis=1) + np.arange(6)[:, None, None] * 3.0
    req = PredictionRequest(history)
    a = pred.predict(req, 4, np.random.default_rng(1)).samples
    b = again.predict(req, 4, np.random.default_rng(1)).samples
    assert a.shape == (6, 4, 30, 2) and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, pred.predict(req, 4, np.random.default_rng(2)).samples)
    with pytest.raises(ValueError, match="trained for fps 1 with 5 \\+ 30 steps"):
        DiLongPredictor(out / "best.pt", fps=2.5)
    with pytest.raises(ValueError, match="history"):
        pred.predict(PredictionRequest(history[:, :3]), 4, np.random.default_rng(0))
    bogus = tmp_path / "bogus.pt"
    torch.save({"weights": 1}, bogus)
    with pytest.raises(ValueError, match="not a Di-Long checkpoint"):
        DiLongPredictor(bogus)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DiLongPredictor(tmp_path / "missing.pt")


def test_ddp_two_cpu_processes(tmp_path: Path, data_root: Path, cache_dir: Path) -> None:
    import json

    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517"]
    cmd += ["-m", "benchmarks.cli.main", "predict", "train", "--data-root", str(data_root)]
    cmd += ["--out", str(tmp_path / "ddp"), "--epochs", "1", "--batch-size", "4", "--quiet"]
    cmd += ["--max-train-windows", "16", "--val-max-windows", "4"]
    cmd += ["--model-overrides", json.dumps(TINY_MODEL), "--crop-overrides", json.dumps(TINY_CROP)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    payload = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert payload["epoch"] == 0


def test_trains_on_scene_windows_with_another_horizon(tmp_path: Path, cache_dir: Path) -> None:
    explicit = {"epochs": 1, "batch_size": 8}
    cfg = DiLongTrainConfig(out=str(tmp_path / "h"), dataset="synthetic",
                            window={"pred_len": 12, "stride": 6}, max_train_windows=16, val_max_windows=8,
                            val_samples=5, model=TINY_MODEL, crop=TINY_CROP, **explicit)  # fmt: skip
    out = train_dilong(resolve_config(cfg, explicit), progress=False)
    payload = load_checkpoint(out / "best.pt")
    assert payload["model_config"]["pred_len"] == 12 and payload["model_config"]["anchor"] == 6
    assert payload["train_config"]["window"] == {"pred_len": 12, "stride": 6}
    assert all(s.startswith("synthetic:") for s in payload["val_scenes"])


@pytest.mark.parametrize(
    ("dataset", "window", "match"),
    [
        (
            "sdd",
            {"pred_len": 60},
            "windows have 30 future steps: window pred_len may cut them to 1..30, got 60",
        ),
        ("sdd", {"obs_len": 8}, "only a shorter pred_len"),
        ("sdd", {"stride": 40}, "35 steps apart on a track: window stride may re-cut them every 1..35 steps"),
        ("synthetic", {"horizon": 60}, r"unknown window options \['horizon'\]"),
        ("eth", {}, "unknown training dataset 'eth'"),
    ],
)
def test_bad_dataset_or_window_options_are_named(dataset: str, window: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        resolve_config(DiLongTrainConfig(dataset=dataset, window=window))


def test_goal_coordinates_train_serve_and_older_checkpoints_load_without_them(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    """A goal_coords model trains and serves; a checkpoint written before the fields existed
    (its model_config lacks goal_coords, its crop lookahead_m) loads as the model it was
    (goal_coords False, crops on the agent), same forecasts."""
    from predictors.dilong.serving import DiLongPredictor
    from predictors.dilong.training import build_model, save_checkpoint
    from predictors.protocol import PredictionRequest

    history = np.cumsum(np.full((3, 5, 2), 1.2), axis=1)
    req = PredictionRequest(history)
    cfg = _config(tmp_path / "gc", data_root, epochs=1)
    cfg.model = {**cfg.model, "goal_coords": True}
    gc = train_dilong(cfg, progress=False)
    net, _, _ = build_model(load_checkpoint(gc / "best.pt"))
    assert net.config.goal_coords and net.student_temporal.goal_in is not None
    assert np.isfinite(
        DiLongPredictor(gc / "best.pt").predict(req, 4, np.random.default_rng(0)).samples
    ).all()

    before = _config(tmp_path / "plain", data_root, epochs=1)  # as the cpu preset was (cpu-v1)
    before.model = {**before.model, "goal_coords": False}
    before.crop = {**before.crop, "lookahead_m": 0.0}
    plain = train_dilong(before, progress=False)
    payload = load_checkpoint(plain / "best.pt")
    payload.pop("checksums")
    assert payload["model_config"].pop("goal_coords") is False
    assert payload["crop"].pop("lookahead_m") == 0.0
    save_checkpoint(tmp_path / "older.pt", payload)
    old = DiLongPredictor(tmp_path / "older.pt").predict(req, 4, np.random.default_rng(0)).samples
    new = DiLongPredictor(plain / "best.pt").predict(req, 4, np.random.default_rng(0)).samples
    np.testing.assert_array_equal(old, new)
    del payload["model_config"]["chunk"]  # a field that was always stored is still required
    save_checkpoint(tmp_path / "other.pt", payload)
    with pytest.raises(ValueError, match=r"other\.pt.*lacks field\(s\) \['chunk'\]"):
        DiLongPredictor(tmp_path / "other.pt")


def test_calibration_picks_the_best_validation_temperature_into_a_copy(
    tmp_path: Path, data_root: Path, cache_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from benchmarks.cli.main import main
    from predictors.dilong.calibration import calibrate_temperature

    run = train_dilong(_config(tmp_path / "cal", data_root, epochs=1), progress=False)
    source = (run / "best.pt").read_bytes()
    record = calibrate_temperature(run / "best.pt", tmp_path / "t.pt", (0.7, 1.8), seeds=1, samples=5,
                                   data_root=data_root, progress=False)  # fmt: skip
    scores = {float(t): v for t, v in record["val_fde_m"].items()}
    assert set(scores) == {0.7, 1.8} and record["temperature"] == min(scores, key=scores.__getitem__)
    assert record["split"] == "val" and record["windows"] > 0 and record["temperature_before"] == 1.8
    # the waypoint draw at that temperature: the lower validation ADE of the two
    ades = {name: v["val_ade_m"] for name, v in record["by_waypoint"].items()}
    assert set(ades) == {"draw", "expectation"} and record["waypoint_expectation_before"] is False
    assert record["waypoint_expectation"] == (min(ades, key=ades.__getitem__) == "expectation")
    calibrated = load_checkpoint(tmp_path / "t.pt")
    assert calibrated["model_config"]["temperature"] == record["temperature"]
    assert calibrated["model_config"]["waypoint_expectation"] == record["waypoint_expectation"]
    assert calibrated["calibration"] == record
    for k, v in load_checkpoint(run / "best.pt")["model"].items():
        torch.testing.assert_close(calibrated["model"][k], v, rtol=0, atol=0)  # weights untouched
    assert (run / "best.pt").read_bytes() == source
    # the command line: the table, and a refusal naming what is wrong (exit 2)
    argv = ["predict", "calibrate", "--checkpoint", str(run / "best.pt"), "--data-root", str(data_root),
            "--quiet", "--seeds", "1", "--temperatures", "1.0"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "u.pt")]) == 0
    assert "<- chosen" in capsys.readouterr().out
    assert main([*argv, "--out", str(run / "best.pt")]) == 2
    assert "is the checkpoint itself" in capsys.readouterr().err


def test_a_heading_aligned_model_trains_and_its_forecasts_turn_with_the_track(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    """Turned crops: a track and the same track turned about its last point (no map, so the
    crops are the same) get the same samples, turned; older checkpoints read as world-aligned."""
    from predictors.dilong.serving import DiLongPredictor
    from predictors.protocol import PredictionRequest

    cfg = _config(tmp_path / "ha", data_root, epochs=1)
    cfg.crop = {**cfg.crop, "heading_aligned": True}
    out = train_dilong(cfg, progress=False)
    assert load_checkpoint(out / "best.pt")["crop"]["heading_aligned"] is True
    pred = DiLongPredictor(out / "best.pt")
    rng = np.random.default_rng(0)
    history = np.cumsum(rng.normal(0.8, 0.5, (4, 5, 2)), axis=1) + rng.uniform(0, 20, (4, 1, 2))
    last = history[:, -1:]
    theta = 0.7
    turn = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    turned = (history - last) @ turn.T + last
    a = pred.predict(PredictionRequest(history), 6, np.random.default_rng(5)).samples
    b = pred.predict(PredictionRequest(turned), 6, np.random.default_rng(5)).samples
    # to float32 rounding of the turned inputs (cells are float32 in the model): within 1 cm
    np.testing.assert_allclose(b, (a - last[:, None]) @ turn.T + last[:, None], atol=0.01)
    assert not np.allclose(a, b, atol=0.5)


def test_sdd_training_windows_may_be_re_cut(data_root: Path, cache_dir: Path) -> None:
    from predictors.data.root import DataRoot
    from predictors.dilong.training import load_split

    cfg = resolve_config(DiLongTrainConfig(window={"stride": 5}, data_root=str(data_root)))
    root = DataRoot.resolve(data_root)
    assert len(load_split(cfg, "train", root)) == 2756 and len(load_split(cfg, "val", root)) == 116


def test_best_serves_the_weight_average_and_an_averaging_run_resumes_exactly(
    tmp_path: Path, data_root: Path, cache_dir: Path
) -> None:
    from predictors.dilong.training import build_model

    def ema_config(out: Path, epochs: int, decay: float = 0.9) -> DiLongTrainConfig:
        cfg = _config(out, data_root, epochs)
        cfg.ema_decay = decay
        return cfg

    straight = train_dilong(ema_config(tmp_path / "a", 2), progress=False)
    last = load_checkpoint(straight / "last.pt")
    assert last["ema"].keys() == last["model"].keys()
    moved = [k for k in last["model"] if not torch.equal(last["model"][k], last["ema"][k])]
    assert moved  # the average trails the trained weights
    # killed after epoch 1 (whose best.pt, the first epoch's, is the average then), then resumed:
    # the same weights and the same average as straight through
    one = train_dilong(ema_config(tmp_path / "b", 1), progress=False)
    best, after_one = load_checkpoint(one / "best.pt"), load_checkpoint(one / "last.pt")
    assert "ema" not in best and best["epoch"] == after_one["epoch"] == 0
    for k in after_one["ema"]:
        torch.testing.assert_close(best["model"][k], after_one["ema"][k], rtol=0, atol=0)
    build_model(best)  # best.pt loads as a plain model
    resumed = train_dilong(ema_config(tmp_path / "b", 2), resume=True, progress=False)
    resumed = load_checkpoint(resumed / "last.pt")
    for part in ("model", "ema"):
        for k in last[part]:
            torch.testing.assert_close(resumed[part][k], last[part][k], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"ema_decay 0\.9 \(asked 0\.5\)"):
        train_dilong(ema_config(tmp_path / "b", 3, decay=0.5), resume=True, progress=False)
    with pytest.raises(ValueError, match=r"ema_decay must be a number in \[0, 1\), got 1\.0"):
        resolve_config(DiLongTrainConfig(ema_decay=1.0))


def test_the_weight_average_warms_up_from_the_first_steps() -> None:
    from predictors.dilong.training import ema_decay

    assert ema_decay(0.999, 0) == pytest.approx(0.1) and ema_decay(0.999, 90) == pytest.approx(0.91)
    assert ema_decay(0.999, 10**6) == 0.999
    steps = [ema_decay(0.999, t) for t in range(20_000)]
    assert steps == sorted(steps)
    # the share of the initial weights left after 700 steps: negligible, not 0.999 ** 700 ~ 0.5
    assert float(np.prod(steps[:700])) < 1e-3 < 0.999**700


def test_the_cpu_preset_looks_ahead_in_the_long_term_only_and_cpu_v1_keeps_the_old_sizes() -> None:
    from predictors.dilong.training import DiLongTrainConfig, crop_spec, model_config, resolve_config

    def sizes(preset: str, setting: str, **overrides: object) -> tuple:
        cfg = resolve_config(DiLongTrainConfig(preset=preset, setting=setting, **overrides))  # type: ignore[arg-type]
        return crop_spec(cfg), model_config(cfg, 5, 30)

    (crop, model), (old_crop, old_model) = sizes("cpu", "long"), sizes("cpu-v1", "long")
    assert (crop.lookahead_m, model.goal_coords) == (16.0, True)
    assert (old_crop.lookahead_m, old_model.goal_coords) == (0.0, False)
    # everything else as cpu-v1: the same cells, U-Net and decoder, so the same cost
    assert (crop.grid, crop.meters_per_cell) == (old_crop.grid, old_crop.meters_per_cell) == (32, 2.0)
    assert dataclasses.replace(model, goal_coords=False) == old_model
    assert sizes("cpu", "short") == sizes("cpu-v1", "short")  # 4.8 s futures stay inside +-8 m
    # an explicit override still wins over the preset's setting-specific options
    _, plain = sizes("cpu", "long", model={"goal_coords": False})
    assert plain.goal_coords is False
    # a goal-free model (the ablation's first rows) takes no goal coordinates from the preset
    _, goal_free = sizes(
        "cpu", "long", model={"use_goal": False, "use_waypoint": False, "distillation": "none"}
    )
    assert (goal_free.use_goal, goal_free.goal_coords) == (False, False)
