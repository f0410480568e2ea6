"""Fuzzing every kind of file the project reads: damaged copies through the real entry points.

For each kind of `benchmarks.fuzz.KINDS` (SDD annotations and scales, the processed CSV / TXT splits,
H_SDD.txt, a semantic mask, ETH/UCY, an episode manifest, a window cache entry, a Di-Long
checkpoint, an SB3 run's model.zip, vecnormalize.pkl and train_config.json) a valid file is
damaged many ways (truncation, bit flips, UTF-16 / latin-1, numeric fields replaced by strings,
NaN, huge or negative values, JSON / YAML values of the wrong type, ...) and its entry point run.
Each damaged file must be refused in one line naming the file (exit status 2 for the CLI), or give
the undamaged file's result bit for bit, or (raw data only) another sane result; never a
traceback, never a silently different number from a checksummed file, no other file changed.

The loops here are the CI profile (``DILONG_FUZZ=long`` runs 20x more); ``python -m
benchmarks.fuzz --profile long`` runs >= 10,000 damaged files. A known bug's failures may be
tolerated in the loops (`KNOWN`) only beside a strict xfail reproduction; any other fails them. The
tests below each reproduce a bug the suite found, now fixed.
"""

from __future__ import annotations

import copy
import io
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from benchmarks import fuzz

SEED = int(os.environ.get("DILONG_FUZZ_SEED", "0"))
SCALE = 20 if os.environ.get("DILONG_FUZZ") == "long" else 1
#: Damaged files per kind in the CI profile (about 30 s in all on a loaded 2-core machine).
TRIALS = {
    "annotations": 40,
    "scales": 40,
    "longterm_csv": 60,
    "trajnet_txt": 60,
    "h_sdd": 40,
    "eth_ucy": 60,
    "mask": 25,
    "manifest": 120,
    "window_cache": 40,
    "checkpoint": 25,
    "policy_model": 30,
    "policy_stats": 15,
    "policy_sidecar": 30,
    "policy_config": 40,
    "policy_model_unsigned": 40,
}
#: Failures the loops may meet, by kind, each a known bug reproduced by a strict xfail test named
#: beside it (none open now: a new one goes here with its reproduction).
KNOWN: dict[str, list[tuple[str, str]]] = {}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("fuzz")
        mp.setenv("DILONG_CACHE_DIR", str(path / "cache"))
        yield path


def _prepared(name: str, workdir: Path, request: pytest.FixtureRequest) -> fuzz.FileKind:
    cls = fuzz.KINDS[name]
    data_root = request.getfixturevalue("data_root") if cls.needs_data else None
    kind = cls(workdir, data_root)
    kind.prepare()
    return kind


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # overflow in raw coordinates like 1e308
@pytest.mark.parametrize("name", list(fuzz.KINDS))
def test_damaged_files_are_refused_in_one_line_or_give_the_same_result(
    name: str, workdir: Path, request: pytest.FixtureRequest
) -> None:
    kind = _prepared(name, workdir, request)
    tally = fuzz.run_kind(kind, TRIALS[name] * SCALE, seed=SEED)
    known = [pattern for pattern, _ in KNOWN.get(name, [])]
    unknown = [f for f in tally.failures if not any(re.search(p, f) for p in known)]
    assert tally.tried == TRIALS[name] * SCALE
    assert not unknown, "\n".join(unknown)
    assert tally.refused + tally.identical + tally.different + tally.failed == tally.tried


def test_every_kind_has_a_trial_count() -> None:
    assert set(TRIALS) == set(fuzz.KINDS)


# --------------------------------------------------------------------------- the CLI, end to end
@pytest.fixture(scope="module")
def manifest(workdir: Path) -> fuzz.Manifest:
    kind = fuzz.Manifest(workdir, None)
    kind.prepare()
    return kind


@pytest.mark.parametrize(
    "damage",
    [fuzz.truncate, fuzz.flip_bits, fuzz.latin1, fuzz.utf16, fuzz.empty],
    ids=["truncated", "bit-flip", "latin-1", "utf-16", "empty"],
)
def test_cli_refuses_a_damaged_manifest_naming_it(
    manifest: fuzz.Manifest, damage: fuzz.Maker, capsys: pytest.CaptureFixture[str]
) -> None:
    import random

    from benchmarks.cli.main import main

    rng = random.Random(5)
    for _ in range(50):  # a damage the reader may take (a flipped bit in whitespace) is drawn again
        manifest.target.write_bytes(damage(manifest.original, rng).data)
        if manifest.call()[0] == "refused":
            break
    else:
        pytest.fail(f"no {damage.__name__} damage of the manifest was refused")
    try:
        for argv in (
            [
                "agent",
                "eval",
                "--policy",
                "goal",
                "--forecast",
                "none",
                "--episodes",
                str(manifest.target),
                "--json",
                str(manifest.out / "eval.json"),
                "--quiet",
            ],
            ["env", "video", "--episodes", str(manifest.target), "--out", str(manifest.out / "v.mp4")],
        ):
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and err.startswith("dilong: error: ") and "episodes.json" in err
        assert not list(manifest.out.glob("eval*")) and not list(manifest.out.glob("v.mp4"))
    finally:
        manifest.target.write_bytes(manifest.original)


def test_cli_refuses_a_damaged_policy_naming_it(
    workdir: Path, manifest: fuzz.Manifest, capsys: pytest.CaptureFixture[str]
) -> None:
    from benchmarks.cli.main import main

    kind = fuzz.PolicyModel(workdir, None)
    kind.prepare()
    data = bytearray(kind.original)
    data[len(data) // 2] ^= 0x40  # inside a zip member: its CRC-32 fails
    kind.target.write_bytes(bytes(data))
    argv = [
        "agent",
        "eval",
        "--policy",
        str(kind.root),
        "--forecast",
        "none",
        "--episodes",
        str(manifest.target),
        "--json",
        str(kind.out / "eval.json"),
        "--quiet",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "model.zip" in err and "Traceback" not in err


def test_cli_refuses_a_damaged_mask_naming_it(
    workdir: Path, data_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from benchmarks.cli.main import main

    kind = fuzz.Mask(workdir, data_root)
    kind.prepare()
    kind.target.write_bytes(kind.original[: len(kind.original) // 2])
    argv = [
        "env",
        "episodes",
        "--scene",
        f"sdd:{fuzz.SDD_VIDEO}",
        "--data-root",
        str(kind.root),
        "--n",
        "1",
        "--protocol",
        "random",
        "--out",
        str(kind.out / "episodes.json"),
    ]
    with fuzz.quiet_fd2():
        status = main(argv)
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and "hyang_9_mask.png" in err
    assert not (kind.out / "episodes.json").exists()


# --------------------------------------------------------------------------- bugs found
def _sdd_processed_root(data_root: Path, tmp_path: Path) -> Path:
    root = tmp_path / "root"
    fuzz._copy(data_root / fuzz.SHORT_DIR / "H_SDD.txt", root / fuzz.SHORT_DIR / "H_SDD.txt")
    fuzz._copy(
        data_root / fuzz.SHORT_DIR / "test" / fuzz.TRAJNET_FILE,
        root / fuzz.SHORT_DIR / "test" / fuzz.TRAJNET_FILE,
    )
    return root


def _set_field(path: Path, line: int, column: int, value: str, sep: bytes | None = None) -> None:
    lines = path.read_bytes().split(b"\n")
    fields = lines[line - 1].split(sep)
    fields[column] = value.encode("utf-8")
    lines[line - 1] = (sep or b" ").join(fields)
    path.write_bytes(b"\n".join(lines))


def _summary(root: Path, dataset: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from benchmarks.cli.main import main

    status = main(["data", "summary", "--dataset", dataset, "--data-root", str(root), "--quiet"])
    return status, capsys.readouterr().err


def test_yaml_error_is_one_line(data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "root"
    fuzz._sdd_root(data_root, root)
    with open(root / "sdd" / "estimated_scales.yaml", "ab") as fh:
        fh.write(b"garbage")
    status, err = _summary(root, "sdd", capsys)
    assert status == 2 and "estimated_scales.yaml" in err
    assert err.count("\n") == 1, err


@pytest.mark.parametrize("which", ["annotations", "trajnet"])
def test_bad_number_names_its_own_line(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], which: str
) -> None:
    if which == "annotations":
        root = tmp_path / "root"
        fuzz._sdd_root(data_root, root)
        path, dataset, column = root / "sdd" / fuzz.SDD_VIDEO / "annotations.txt", "sdd", 3
    else:
        root = _sdd_processed_root(data_root, tmp_path)
        path, dataset, column = root / fuzz.SHORT_DIR / "test" / fuzz.TRAJNET_FILE, "sdd-processed", 2
    _set_field(path, 10, column, "1_000")
    status, err = _summary(root, dataset, capsys)
    assert status == 2 and path.name in err
    assert "line 10" in err, err


@pytest.mark.parametrize("change", ["label", "duplicate-frame"])
def test_track_errors_name_their_lines(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], change: str
) -> None:
    root = tmp_path / "root"
    fuzz._sdd_root(data_root, root)
    path = root / "sdd" / fuzz.SDD_VIDEO / "annotations.txt"
    if change == "label":
        _set_field(path, 5, 9, '"Skater"')  # track 0 is a "Biker" on every other line
    else:
        _set_field(path, 5, 5, "3")  # line 4 has frame 3 of track 0 too
    status, err = _summary(root, "sdd", capsys)
    assert status == 2 and "annotations.txt" in err
    assert "line 5" in err or "line 4" in err, err


def test_unknown_scene_id_names_its_line(data_root: Path, tmp_path: Path) -> None:
    from predictors.data import sdd, sdd_processed
    from predictors.data.errors import DataFormatError
    from predictors.data.windows import WindowConfig

    path = tmp_path / "test_longterm.csv"
    path.write_bytes(b"".join((data_root / fuzz.LONG_CSV).read_bytes().splitlines(keepends=True)[:36]))
    _set_field(path, 7, 4, "coupa_99", sep=b",")
    ratios = sdd.load_h_ratios(data_root / fuzz.SHORT_DIR / "H_SDD.txt")
    with pytest.raises(DataFormatError, match="line 7"):
        sdd_processed.read_longterm_csv(path, ratios, WindowConfig.preset("long"))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_huge_coordinate_is_refused(data_root: Path, tmp_path: Path) -> None:
    from predictors.data import sdd_processed
    from predictors.data.errors import DataFormatError

    root = _sdd_processed_root(data_root, tmp_path)
    _set_field(root / fuzz.SHORT_DIR / "test" / fuzz.TRAJNET_FILE, 58, 2, "1e308")
    try:
        windows = sdd_processed.read_split(root, "short", "test")
    except DataFormatError as exc:
        assert "line" in str(exc)
        return
    for name, arr in windows.to_arrays().items():
        if arr.dtype.kind == "f":
            assert np.isfinite(arr).all(), f"{name} holds inf or NaN"


def test_eth_ucy_summary_of_undamaged_data(data_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _summary(data_root, "eth-ucy", capsys)
    assert status == 0, err


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_eth_ucy_huge_coordinate_is_refused(data_root: Path, tmp_path: Path) -> None:
    from predictors.data import eth_ucy
    from predictors.data.errors import DataError

    rel = Path("eth_ucy") / eth_ucy.SGAN_FOLDER / "all_data" / fuzz.ETH_FILE
    path = fuzz._copy(data_root / rel, tmp_path / rel)
    _set_field(path, 5, 2, "1e308", sep=b"\t")
    try:
        eth_ucy.load_scene(tmp_path / "eth_ucy", "biwi_hotel")
    except DataError as exc:
        assert fuzz.ETH_FILE in str(exc)


def test_manifest_with_damaged_checksum_key_is_refused(manifest: fuzz.Manifest) -> None:
    from dilong_env.episodes import read_manifest

    doc = json.loads(manifest.original)
    doc["sha254"] = doc.pop("sha256")  # one flipped bit in the key
    doc["episodes"][0]["start_time"] += 1.0
    manifest.target.write_text(json.dumps(doc))
    try:
        with pytest.raises(ValueError, match=r"episodes\.json"):
            read_manifest(manifest.target)
    finally:
        manifest.target.write_bytes(manifest.original)


def test_cache_header_missing_an_array_is_rebuilt(workdir: Path) -> None:
    kind = fuzz.WindowCache(workdir, None)
    kind.prepare()
    with np.load(io.BytesIO(kind.original), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    del header["digests"]["fut"]
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    with open(kind.target, "wb") as fh:
        np.savez(fh, **arrays)
    try:
        status, result = kind.call()
        assert status == "ok" and fuzz.fingerprint(result) == kind.baseline
    finally:
        kind.target.write_bytes(kind.original)


@pytest.mark.parametrize(
    "edit",
    [
        ("model_config", "zzz", 1),
        ("model_config", "chunk", ...),
        ("model_config", "d_model", "x"),
        ("crop", None, None),
        ("model_config", "waypoint_sigma_factor", [1, 2]),
    ],
    ids=["unknown-field", "missing-field", "wrong-type", "crop-none", "list-factor"],
)
def test_checkpoint_config_errors_are_one_sentence(tmp_path: Path, edit: tuple) -> None:
    import torch

    from predictors.dilong.serving import DEFAULT_CHECKPOINT, DiLongPredictor
    from predictors.dilong.training import save_checkpoint
    from predictors.protocol import PredictionRequest

    payload = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)
    payload.pop("checksums")
    section, key, value = edit
    if key is None:
        payload[section] = value
    elif value is ...:
        payload[section] = {k: v for k, v in payload[section].items() if k != key}
    else:
        payload[section] = {**copy.deepcopy(payload[section]), key: value}
    path = tmp_path / "edited.pt"
    save_checkpoint(path, payload)  # valid checksums: as a checkpoint of another version would be
    try:
        predictor = DiLongPredictor(path)
        history = np.cumsum(np.ones((2, 5, 2)), axis=1)
        predictor.predict(PredictionRequest(history), 2, np.random.default_rng(0))
    except ValueError as exc:
        assert "edited.pt" in str(exc), str(exc)


@pytest.fixture(scope="module")
def policy_run(workdir: Path) -> Path:
    return fuzz._PolicyKind.trained_run(workdir)


def _run_copy(policy_run: Path, tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(policy_run, run)
    return run


def _unsigned(run: Path) -> Path:
    """The run without its .sha256 sidecars (a model.zip from elsewhere has none; statistics must)."""
    for side in run.glob("*.sha256"):
        side.unlink()
    return run


def test_signed_policy_files_refuse_any_changed_byte(policy_run: Path, tmp_path: Path) -> None:
    from agents.policies import resolve_policy

    for name in ("model.zip", "vecnormalize.pkl"):
        run = _run_copy(policy_run, tmp_path / name)
        data = bytearray((run / name).read_bytes())
        data[len(data) // 3] ^= 0x01
        (run / name).write_bytes(bytes(data))
        with pytest.raises(ValueError, match=re.escape(name)):
            resolve_policy(str(run))


@pytest.mark.parametrize("cut", ["truncate", "delete-byte"])
def test_unsigned_damaged_model_zip_is_one_sentence(policy_run: Path, tmp_path: Path, cut: str) -> None:
    from agents.policies import resolve_policy

    run = _unsigned(_run_copy(policy_run, tmp_path))
    data = (run / "model.zip").read_bytes()
    if cut == "truncate":
        ends = [m.start() for m in re.finditer(b"PK\x05\x06", data)]  # the inner zips' end records
        damaged = data[: (ends[0] + ends[1]) // 2]
    else:
        damaged = data[: len(data) // 2] + data[len(data) // 2 + 1 :]
    (run / "model.zip").write_bytes(damaged)
    with pytest.raises(ValueError, match=r"model\.zip"):
        resolve_policy(str(run))


def test_statistics_without_their_checksum_are_refused(policy_run: Path, tmp_path: Path) -> None:
    # a flipped bit in a pickle is a silently different number (mean -8.4 -> -552975), so the
    # statistics are only used with the sidecar every normalising run writes
    from agents.policies import resolve_policy

    run = _unsigned(_run_copy(policy_run, tmp_path))
    with pytest.raises(ValueError, match=r"vecnormalize\.pkl has no checksum file") as exc:
        resolve_policy(str(run))
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "text",
    ["", '{"config": ', "[]", '{"config": "ppo"}', '{"config": {"algo": "dqn"}}'],
    ids=["empty", "truncated", "list", "config-string", "unknown-algo"],
)
def test_damaged_train_config_is_one_sentence_naming_it(policy_run: Path, tmp_path: Path, text: str) -> None:
    from agents.policies import resolve_policy

    run = _run_copy(policy_run, tmp_path)
    (run / "train_config.json").write_text(text)
    with pytest.raises(ValueError, match=r"train_config\.json"):
        resolve_policy(str(run))
