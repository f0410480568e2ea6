"""Di-Long training reliability: checkpoint checksums, run folders, one commit per epoch, resume
settings, option ranges and the epoch progress bar, on tiny real runs."""

from __future__ import annotations

import csv
import io
import json
import re
import struct
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from test_dilong_training import TINY_CROP, TINY_MODEL

from benchmarks.cli.main import main
from predictors.dilong import training
from predictors.dilong.training import (
    CHECKPOINT_VERSION,
    DiLongTrainConfig,
    load_checkpoint,
    resolve_config,
    rewrite_checkpoint,
    train_dilong,
)

CLI_TINY = ["--max-train-windows", "16", "--val-max-windows", "8", "--batch-size", "8", "--seed", "3",
            "--model-overrides", json.dumps(TINY_MODEL), "--crop-overrides", json.dumps(TINY_CROP),
            "--quiet"]  # fmt: skip


def _config(out: Path, data_root: Path, epochs: int, **explicit) -> DiLongTrainConfig:
    explicit = {"epochs": epochs, "batch_size": 8, **explicit}
    cfg = DiLongTrainConfig(out=str(out), data_root=str(data_root), max_train_windows=16, val_max_windows=8,
                            val_samples=5, model=TINY_MODEL, crop=TINY_CROP, seed=3, **explicit)  # fmt: skip
    return resolve_config(cfg, explicit)


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = load_checkpoint(a)["model"], load_checkpoint(b)["model"]
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)


def _assert_same_metrics(a: Path, b: Path) -> None:
    """The same epochs with the same losses and validation scores (timings aside)."""
    ra, rb = _csv_rows(a), _csv_rows(b)
    assert [r["epoch"] for r in ra] == [r["epoch"] for r in rb]
    timing = {"seconds", "windows_per_s"}
    assert [{k: v for k, v in r.items() if k not in timing} for r in ra] == [
        {k: v for k, v in r.items() if k not in timing} for r in rb
    ]


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One window cache for the module's runs (the first run builds it)."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("cache")
        mp.setenv("DILONG_CACHE_DIR", str(path))
        yield path


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory, data_root: Path, shared_cache: Path) -> Path:
    """An uninterrupted 3-epoch run: what every interrupted-and-resumed run must equal."""
    return train_dilong(_config(tmp_path_factory.mktemp("straight") / "run", data_root, 3), progress=False)


# --------------------------------------------------------------------------- 1. checksums
def _flip(src: Path, dst: Path, offset: int, n: int = 1) -> Path:
    data = bytearray(src.read_bytes())
    assert 0 <= offset and offset + n <= len(data)
    for i in range(offset, offset + n):
        data[i] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def _interesting_offsets(data: bytes) -> dict[str, int]:
    """Offsets in each part of a torch zip: headers, pickle, tensor bytes, padding, directory, end."""
    infos = zipfile.ZipFile(io.BytesIO(data)).infolist()

    def local(info: zipfile.ZipInfo) -> tuple[int, int]:  # (where its extra field starts, its length)
        name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26 : info.header_offset + 30])
        return info.header_offset + 30 + name_len, extra_len

    def content(info: zipfile.ZipInfo) -> int:
        start, extra_len = local(info)
        return start + extra_len

    pkl = next(i for i in infos if i.filename.endswith("data.pkl"))
    tensor = next(i for i in infos if "/data/" in i.filename and i.file_size > 16)
    padded = next(i for i in infos if local(i)[1] > 8)  # torch aligns records with padding in the extra field
    eocd = data.rfind(b"PK\x05\x06")
    return {
        "first byte": 0,
        "local header name": 30 + 2,
        "pickle": content(pkl) + pkl.file_size // 2,
        "tensor bytes": content(tensor) + 7,
        "alignment padding": content(padded) - 3,
        "central directory": data.rfind(b"PK\x01\x02") + 20,
        "end record": eocd + 10,
        "zip comment length": eocd + 21,
        "checksum tag": len(data) - 70,
        "last byte": len(data) - 1,
    }


def test_a_changed_byte_anywhere_is_an_error_naming_the_file(
    tmp_path: Path, data_root: Path, straight: Path
) -> None:
    from predictors.dilong.serving import DiLongPredictor

    for name in ("best.pt", "last.pt"):
        src = straight / name
        payload = load_checkpoint(src)
        assert payload["version"] == CHECKPOINT_VERSION and set(payload["checksums"]) == {
            "model",
            "optimizer",
        }
        data = src.read_bytes()
        offsets = _interesting_offsets(data)
        offsets |= {f"{k}/10 of the file": len(data) * k // 10 for k in range(1, 10)}
        for where, offset in offsets.items():
            bad = _flip(src, tmp_path / f"bad_{name}", offset)
            with pytest.raises(ValueError, match=re.escape(str(bad))):
                load_checkpoint(bad)
            assert where  # (names the case in a failing traceback)
    size = (straight / "best.pt").stat().st_size
    middle = _flip(straight / "best.pt", tmp_path / "middle.pt", size // 2, n=64)  # the case
    with pytest.raises(ValueError, match=re.escape(str(middle))):
        DiLongPredictor(middle)
    cut = tmp_path / "cut.pt"
    cut.write_bytes((straight / "best.pt").read_bytes()[:-100])
    with pytest.raises(ValueError, match=re.escape(str(cut))):
        load_checkpoint(cut)


def test_weights_that_do_not_match_their_checksum_are_refused(tmp_path: Path, straight: Path) -> None:
    payload = load_checkpoint(straight / "last.pt")
    key = next(iter(payload["model"]))
    payload["model"][key] = payload["model"][key] + 1.0  # stale checksums, re-signed file
    buf = io.BytesIO()
    torch.save(payload, buf)
    forged = tmp_path / "forged.pt"
    forged.write_bytes(training._sign_zip(buf.getvalue()))
    with pytest.raises(ValueError, match="do not match their checksums"):
        load_checkpoint(forged)


def test_old_version_says_how_to_convert_and_rewrite_keeps_the_weights(
    tmp_path: Path, straight: Path
) -> None:
    run = tmp_path / "old"
    run.mkdir()
    payload = load_checkpoint(straight / "last.pt")
    old = {k: v for k, v in payload.items() if k not in ("checksums", "history")} | {"version": 1}
    torch.save(old, run / "last.pt")  # version 1: plain torch.save, no checksums
    (run / "metrics.csv").write_text((straight / "metrics.csv").read_text())
    with pytest.raises(ValueError, match=r"version-1 checkpoint .* rewrite_checkpoint\("):
        load_checkpoint(run / "last.pt")
    rewrite_checkpoint(run / "last.pt")
    new = load_checkpoint(run / "last.pt")
    assert new["version"] == CHECKPOINT_VERSION
    _assert_same_weights(run / "last.pt", straight / "last.pt")
    assert new["history"] == payload["history"]  # rebuilt from the CSV beside it
    assert new["checksums"] == payload["checksums"]  # the same weights and optimiser state
    plain = {"checksums", "model", "optimizer"}
    assert {k: v for k, v in new.items() if k not in plain} == {
        k: v for k, v in payload.items() if k not in plain
    }
    rewrite_checkpoint(run / "last.pt")  # a current file is only checked


def test_the_shipped_checkpoint_carries_checksums() -> None:
    from predictors.dilong.serving import DEFAULT_CHECKPOINT

    payload = load_checkpoint(DEFAULT_CHECKPOINT)
    # its metrics are its epoch's, the last row of the history it was kept from
    assert payload["version"] == CHECKPOINT_VERSION and payload["history"][-1] == payload["metrics"]
    assert len(payload["history"]) == payload["epoch"] + 1


# --------------------------------------------------------------------------- 2. run folders
def test_a_second_run_into_a_run_folder_refuses_unless_overwrite(
    tmp_path: Path, data_root: Path, shared_cache: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    base = ["predict", "train", "--data-root", str(data_root), "--out", str(out), *CLI_TINY]
    assert main([*base, "--epochs", "2"]) == 0
    best = (out / "best.pt").read_bytes()
    capsys.readouterr()
    assert main([*base, "--epochs", "1"]) == 2
    err = capsys.readouterr().err
    assert f"{out} is not empty" in err and "--overwrite" in err and err.count("\n") == 1
    assert (out / "best.pt").read_bytes() == best and len(_csv_rows(out / "metrics.csv")) == 2
    # 4. resume refuses other settings, naming them (more epochs is fine)
    assert main([*base, "--epochs", "3", "--resume", "--lr", "0.1", "--batch-size", "64"]) == 2
    err = capsys.readouterr().err
    assert "lr 0.0005 (asked 0.1)" in err and "batch_size 8 (asked 64)" in err
    assert "epochs" not in err.split("; ")[0]
    with pytest.raises(ValueError, match="pass only one"):
        train_dilong(_config(out, data_root, 1), resume=True, overwrite=True, progress=False)
    assert main([*base, "--epochs", "1", "--overwrite"]) == 0
    assert [r["epoch"] for r in _csv_rows(out / "metrics.csv")] == ["1"]
    assert load_checkpoint(out / "last.pt")["epoch"] == 0 and load_checkpoint(out / "best.pt")["epoch"] == 0
    assert "best: " in capsys.readouterr().out


def test_resume_refuses_other_settings_and_fewer_epochs(
    tmp_path: Path, data_root: Path, straight: Path
) -> None:
    run = tmp_path / "copy"
    run.mkdir()
    for name in ("last.pt", "config.json", "metrics.csv"):
        (run / name).write_bytes((straight / name).read_bytes())
    with pytest.raises(ValueError, match=r"batch_size 8 \(asked 64\), lr 0\.0005 \(asked 0\.1\)"):
        train_dilong(_config(run, data_root, 4, lr=0.1, batch_size=64), resume=True, progress=False)
    with pytest.raises(ValueError, match="has trained 3 epochs, more than --epochs 2"):
        train_dilong(_config(run, data_root, 2), resume=True, progress=False)
    other = _config(run, data_root, 4)
    other.model = {**TINY_MODEL, "d_model": 32}
    with pytest.raises(ValueError, match="trained with model"):
        train_dilong(other, resume=True, progress=False)


# --------------------------------------------------------------------------- 3. one commit per epoch
def test_kill_between_checkpoint_and_csv_resumes_to_the_uninterrupted_run(
    tmp_path: Path, data_root: Path, straight: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "killed"
    real_write = training._write_csv
    calls = []

    def killed_at_epoch_2(path: Path, rows: list) -> None:
        calls.append(len(rows))
        if len(rows) == 2:
            raise KeyboardInterrupt("killed")
        real_write(path, rows)

    monkeypatch.setattr(training, "_write_csv", killed_at_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train_dilong(_config(run, data_root, 3), progress=False)
    monkeypatch.setattr(training, "_write_csv", real_write)
    assert load_checkpoint(run / "last.pt")["epoch"] == 1  # committed epoch 2 ...
    assert [r["epoch"] for r in _csv_rows(run / "metrics.csv")] == ["1"]  # ... the CSV did not follow
    train_dilong(_config(run, data_root, 3), resume=True, progress=False)
    _assert_same_weights(run / "last.pt", straight / "last.pt")
    _assert_same_weights(run / "best.pt", straight / "best.pt")
    _assert_same_metrics(run / "metrics.csv", straight / "metrics.csv")
    # a CSV damaged later (1,2,2 or cut) is rebuilt from the checkpoint by a resume with nothing left to do
    (run / "metrics.csv").write_text("epoch,seconds\n1,1.0\n2,1.0\n2,1.0\n")
    train_dilong(_config(run, data_root, 3), resume=True, progress=False)
    _assert_same_metrics(run / "metrics.csv", straight / "metrics.csv")


def test_kill_during_the_first_checkpoint_resumes_from_scratch(
    tmp_path: Path, data_root: Path, straight: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "killed_early"
    real_save = training.save_checkpoint

    def killed_saving_last(path: Path, payload: dict) -> None:
        if Path(path).name == "last.pt":
            raise KeyboardInterrupt("killed")
        real_save(path, payload)

    monkeypatch.setattr(training, "save_checkpoint", killed_saving_last)
    with pytest.raises(KeyboardInterrupt):
        train_dilong(_config(run, data_root, 3), progress=False)
    monkeypatch.setattr(training, "save_checkpoint", real_save)
    assert not (run / "last.pt").exists() and not (run / "metrics.csv").exists()
    assert not list(run.glob(".*tmp*"))
    with pytest.raises(ValueError, match="is not empty"):
        train_dilong(_config(run, data_root, 3), progress=False)
    train_dilong(_config(run, data_root, 3), resume=True, progress=False)
    _assert_same_weights(run / "last.pt", straight / "last.pt")
    _assert_same_metrics(run / "metrics.csv", straight / "metrics.csv")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_dilong(_config(tmp_path / "never", data_root, 1), resume=True, progress=False)


# --------------------------------------------------------------------------- 5. option ranges
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--epochs", "0"], "--epochs"),
        (["--max-train-windows", "0"], "--max-train-windows"),
        (["--val-max-windows", "0"], "--val-max-windows"),
        (["--batch-size", "0"], "--batch-size"),
        (["--batch-size", "-4"], "--batch-size"),
        (["--lr", "0"], "--lr"),
        (["--lr", "nan"], "--lr"),
        (["--threads", "0"], "--threads"),
        (["--seed", "-1"], "--seed"),
        (["--device", "cuda"], "--device"),
        (["--device", "gpu"], "--device"),
    ],
)
def test_out_of_range_options_exit_2_naming_them(
    tmp_path: Path,
    args: list[str],
    named: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    assert main(["predict", "train", "--data-root", str(tmp_path), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert named in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_train_dilong_checks_an_unresolved_config(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"epochs \(--epochs\) must be a whole number of at least 1, got 0"):
        train_dilong(DiLongTrainConfig(out=str(tmp_path / "r"), epochs=0), progress=False)
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- 6. progress
def test_progress_bar_shows_epoch_time_and_eta(
    tmp_path: Path, data_root: Path, shared_cache: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    train_dilong(_config(tmp_path / "p", data_root, 2), progress=True)
    err = capsys.readouterr().err
    assert "training: 100%" in err and "2/2" in err
    assert re.search(r"epoch_time=\d+\.\ds", err) and re.search(r"\d\d:\d\d<\d\d:\d\d", err)
    assert re.search(r"s/epoch|epoch/s", err)
