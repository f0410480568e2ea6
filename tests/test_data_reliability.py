"""Damaged input never gives a silent wrong result or a raw traceback: one `DataError` naming the file.

Each test builds its damaged files in ``tmp_path``, mostly by copying one small real file and damaging
the copy; the CLI turns these errors into ``dilong: error: ...`` and exit status 2.
"""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from ind_fixture import write_ind_fixture

from predictors.data import catalog, eth_ucy, ind, sdd, sdd_processed
from predictors.data.cache import ArrayCache
from predictors.data.errors import DataError, DataFormatError, DataNotFoundError
from predictors.data.windows import WindowConfig

VIDEO = "hyang/video9"  # the smallest real annotations.txt (231 kB)
LONG_CSV = "sdd_processed/ynet_pickles_pixels/test_longterm.csv"
SHORT_DIR = "sdd_processed/ynet_trajnet_split_socialvae_metres"


def _sdd_root(data_root: Path, tmp_path: Path) -> Path:
    """A data root holding one real SDD video (annotations, reference frame) and the scales YAML."""
    root = tmp_path / "root"
    (root / "sdd" / VIDEO).mkdir(parents=True)
    shutil.copy(data_root / "sdd" / "estimated_scales.yaml", root / "sdd")
    for name in ("annotations.txt", "reference.jpg"):
        shutil.copy(data_root / "sdd" / VIDEO / name, root / "sdd" / VIDEO / name)
    return root


def _set_field(path: Path, line: int, column: int, value: str, sep: str = " ") -> None:
    """Set field ``column`` (0-based) of file line ``line`` (1-based) of a copied file."""
    lines = path.read_bytes().split(b"\n")
    fields = lines[line - 1].split(sep.encode())
    fields[column] = value.encode("latin-1")
    lines[line - 1] = sep.encode().join(fields)
    path.write_bytes(b"\n".join(lines))


def _summary(root: Path, capsys: pytest.CaptureFixture[str], dataset: str = "sdd") -> tuple[int, str]:
    from benchmarks.cli.main import main

    status = main(["data", "summary", "--dataset", dataset, "--data-root", str(root), "--quiet"])
    return status, capsys.readouterr().err


# --------------------------------------------------------------------------- 1. SDD annotations
@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        (5, "-7", "frame -7 is negative"),
        (0, "-1", "track_id -1 is negative"),
        (1, "inf", "xmin 'inf' is not an integer"),  # was accepted: positions of -1.8e17 m
        (1, "1e30", "xmin '1e30' is not an integer"),
        (5, "99999999999999999999", "frame 99999999999999999999 is out of range"),
    ],
)
def test_sdd_bad_number_names_file_and_line(
    data_root: Path, tmp_path: Path, column: int, value: str, message: str
) -> None:
    root = _sdd_root(data_root, tmp_path)
    _set_field(root / "sdd" / VIDEO / "annotations.txt", 4, column, value)
    with pytest.raises(DataFormatError) as err:
        sdd.load_scene(root, VIDEO)
    assert err.value.line == 4 and err.value.path.name == "annotations.txt"
    assert message in str(err.value)


@pytest.mark.filterwarnings("error")  # the empty file used to give numpy's "input contained no data"
@pytest.mark.parametrize("text", ["", "\n \n"])
def test_sdd_empty_annotations_refused(data_root: Path, tmp_path: Path, text: str) -> None:
    root = _sdd_root(data_root, tmp_path)
    (root / "sdd" / VIDEO / "annotations.txt").write_text(text)
    with pytest.raises(DataFormatError, match=r"annotations\.txt, line 1: empty file: no annotation rows"):
        sdd.load_scene(root, VIDEO)


def test_cli_negative_frame_exits_2_naming_file_and_line(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _sdd_root(data_root, tmp_path)
    _set_field(root / "sdd" / VIDEO / "annotations.txt", 4, 5, "-7")
    status, err = _summary(root, capsys)
    assert status == 2
    assert err.startswith("dilong: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert f"{VIDEO}/annotations.txt, line 4: frame -7 is negative" in err


def test_cli_empty_annotations_exits_2(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _sdd_root(data_root, tmp_path)
    (root / "sdd" / VIDEO / "annotations.txt").write_text("")
    status, err = _summary(root, capsys)
    assert status == 2 and "annotations.txt, line 1: empty file" in err


# --------------------------------------------------------------------------- 3. scales YAML, encodings
@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("hyang:\n", "hyang: 5\nhyang_x:\n", "scene 'hyang' maps to 5, not to its videos"),
        (
            "   video9:\n      scale: 0.0",
            "   video9: 3\n   videoX:\n      scale: 0.0",
            "hyang/video9 has no 'scale'",
        ),
        ("scale: 0.0", "scale: -0.0", "is not a positive finite number"),
        ("scale: 0.0", "scale: .inf #", "scale inf is not a positive finite number"),
        ("scale: 0.0", "scale: yes #", "scale True is not a number"),
        ("scale: 0.0", "scale: [1] #", "scale [1] is not a number"),
        ("   video0:\n", "   clip0:\n", "key 'clip0' is not a video name"),
    ],
)
def test_scales_yaml_structure_names_file_key_and_line(
    data_root: Path, tmp_path: Path, old: str, new: str, message: str
) -> None:
    root = _sdd_root(data_root, tmp_path)
    path = root / "sdd" / "estimated_scales.yaml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(DataFormatError) as err:
        sdd.load_scales(root)
    assert err.value.path == path and message in str(err.value)
    assert err.value.line is not None and "line" in str(err.value)


def test_cli_scales_scene_not_a_mapping_exits_2(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _sdd_root(data_root, tmp_path)
    path = root / "sdd" / "estimated_scales.yaml"
    path.write_text(path.read_text().replace("hyang:\n", "hyang: 5\nhyang_x:\n", 1))
    status, err = _summary(root, capsys)
    assert status == 2 and "estimated_scales.yaml, line " in err and "scene 'hyang' maps to 5" in err


def _insert_bad_byte(path: Path, after_line: int) -> int:
    """Put a 0xFF byte at the start of line ``after_line + 1``; returns that line number."""
    lines = path.read_bytes().split(b"\n")
    lines[after_line] = b"\xff" + lines[after_line]
    path.write_bytes(b"\n".join(lines))
    return after_line + 1


@pytest.mark.parametrize("which", ["yaml", "h_sdd", "longterm_csv", "eth_ucy"])
def test_non_utf8_bytes_name_file_and_line(data_root: Path, tmp_path: Path, which: str) -> None:
    root = tmp_path / "root"
    if which == "yaml":
        root = _sdd_root(data_root, tmp_path)
        path, call = root / "sdd" / "estimated_scales.yaml", lambda: sdd.load_scales(root)
    elif which == "h_sdd":
        path = tmp_path / "H_SDD.txt"
        shutil.copy(data_root / SHORT_DIR / "H_SDD.txt", path)
        call = lambda: sdd.load_h_ratios(path)  # noqa: E731
    elif which == "longterm_csv":
        (root / LONG_CSV).parent.mkdir(parents=True)
        shutil.copy(data_root / LONG_CSV, root / LONG_CSV)
        path = root / LONG_CSV
        ratios = sdd.load_h_ratios(data_root / SHORT_DIR / "H_SDD.txt")
        call = lambda: sdd_processed.read_longterm_csv(path, ratios, WindowConfig.preset("long"))  # noqa: E731
    else:
        path = root / "all_data" / "biwi_hotel.txt"
        path.parent.mkdir(parents=True)
        shutil.copy(data_root / "eth_ucy" / eth_ucy.SGAN_FOLDER / "all_data" / "biwi_hotel.txt", path)
        call = lambda: eth_ucy.load_scene(root, "biwi_hotel")  # noqa: E731
    line = _insert_bad_byte(path, 5)
    with pytest.raises(DataFormatError) as err:
        call()
    assert err.value.path == path and err.value.line == line
    assert "byte b'\\xff'" in str(err.value) and "is not UTF-8" in str(err.value)


@pytest.mark.parametrize("name", ["tracks.csv", "tracksMeta.csv", "recordingMeta.csv"])
def test_ind_non_utf8_bytes_name_file_and_line(tmp_path: Path, name: str) -> None:
    fixture = write_ind_fixture(tmp_path / "ind", recordings=("00",))
    line = _insert_bad_byte(fixture.folder / f"00_{name}", 1)
    with pytest.raises(DataFormatError) as err:
        ind.load_recording(fixture.folder, "00")
    assert err.value.path.name == f"00_{name}" and err.value.line == line and "not UTF-8" in str(err.value)


# --------------------------------------------------------------------------- 4. folders, missing files
def test_annotations_folder_is_called_a_folder(
    data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _sdd_root(data_root, tmp_path)
    ann = root / "sdd" / VIDEO / "annotations.txt"
    ann.unlink()
    ann.mkdir()
    with pytest.raises(DataFormatError, match=r"annotations\.txt: is a folder, not a file"):
        sdd.load_scene(root, VIDEO)
    status, err = _summary(root, capsys)
    assert status == 2 and "annotations.txt: is a folder, not a file" in err


def test_processed_root_without_h_sdd_names_the_file_and_its_use(data_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / LONG_CSV).parent.mkdir(parents=True)
    (root / "sdd").mkdir()
    shutil.copy(data_root / LONG_CSV, root / LONG_CSV)
    with pytest.raises(DataNotFoundError) as err:  # was the bare "[Errno 2] No such file or directory"
        catalog.load_windows("sdd-processed", "long", "test", root, cache=ArrayCache(tmp_path / "cache"))
    assert "no H_SDD.txt under" in str(err.value) and "metres-per-pixel ratio" in str(err.value)
    assert "Errno" not in str(err.value)


# --------------------------------------------------------------------------- 5. the other readers
@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        (1, "341.5", "frame 341.5 is not an integer"),  # was truncated to frame 341 silently
        (1, "1e30", "frame 1e+30 is not an integer"),  # was a raw OverflowError
        (0, "nan", "trackId nan is not an integer"),
    ],
)
def test_longterm_csv_bad_ids_and_frames(
    data_root: Path, tmp_path: Path, column: int, value: str, message: str
) -> None:
    path = tmp_path / "test_longterm.csv"
    shutil.copy(data_root / LONG_CSV, path)
    _set_field(path, 3, column, value, sep=",")
    ratios = sdd.load_h_ratios(data_root / SHORT_DIR / "H_SDD.txt")
    with pytest.raises(DataFormatError) as err:
        sdd_processed.read_longterm_csv(path, ratios, WindowConfig.preset("long"))
    assert err.value.line == 3 and message in str(err.value)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize(
    ("line", "value", "message"),
    [
        (3, "24.5", "line 3: frame 24.5 is not an integer"),  # was truncated to frame 24 silently
        (3, "1e30", "line 3: frame 1e+30 is not an integer"),  # was a cast warning and a wrong frame
        (None, "", "line 1: empty file: no rows"),  # was numpy's "input contained no data" warning
    ],
)
def test_trajnet_txt_bad_frames_and_empty_file(
    data_root: Path, tmp_path: Path, line: int | None, value: str, message: str
) -> None:
    folder = tmp_path / "test"
    folder.mkdir()
    path = folder / "coupa_1.txt"
    shutil.copy(data_root / SHORT_DIR / "test" / "coupa_1.txt", path)
    if line is None:
        path.write_text(value)
    else:
        _set_field(path, line, 0, value)
    ratios = sdd.load_h_ratios(data_root / SHORT_DIR / "H_SDD.txt")
    with pytest.raises(DataFormatError, match=re.escape(message)):
        sdd_processed.read_trajnet_folder(folder, ratios, WindowConfig.preset("short"))


def test_processed_csv_that_is_a_folder_is_reported(data_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / LONG_CSV).mkdir(parents=True)  # was silently skipped: the long split vanished from the summary
    shutil.copytree(data_root / SHORT_DIR, root / SHORT_DIR)
    with pytest.raises(DataFormatError, match=r"test_longterm\.csv: is a folder, not a file"):
        sdd_processed.read_split(root, "long", "test")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "line 1: empty file: no rows"),  # was a raw "zip() argument 2 is longer" ValueError
        ("0\t1\t1.0\t2.0\n-10\t1\t1.5\t2.0\n", "line 2: frame -10 is negative"),
        ("0\t1\t1.0\t2.0\n1e30\t1\t1.5\t2.0\n", "line 2: frame 1e+30 / ped_id 1 is out of range"),
    ],
)
def test_eth_ucy_empty_negative_and_huge_frames(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "all_data").mkdir()
    (tmp_path / "all_data" / "biwi_eth.txt").write_text(text)
    with pytest.raises(DataFormatError, match=re.escape(message)):
        eth_ucy.load_scene(tmp_path, "biwi_eth")


@pytest.mark.filterwarnings("error")  # frame 1e30 used to give a cast warning and frame -2**63
@pytest.mark.parametrize(
    ("column", "value", "message"),
    [("frame", "1e30", "frame 1e+30 is not an integer"), ("frame", "-5", "frame -5 is negative"),
     ("trackId", "inf", "trackId inf is not an integer")],
)  # fmt: skip
def test_ind_huge_negative_and_infinite_numbers(
    tmp_path: Path, column: str, value: str, message: str
) -> None:
    fixture = write_ind_fixture(tmp_path / "ind", recordings=("00",))
    path = fixture.folder / "00_tracks.csv"
    lines = path.read_text().splitlines()
    col = lines[0].split(",").index(column)
    fields = lines[3].split(",")
    fields[col] = value
    lines[3] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError) as err:
        ind.load_recording(fixture.folder, "00")
    assert err.value.line == 4 and message in str(err.value)


# --------------------------------------------------------------------------- 2. cache bit flips
class _Rebuilt(Exception):
    pass


def _sweep(cache: ArrayCache, kind: str, key: str, positions: list[int]) -> dict[str, int]:
    """Flip each bit at ``positions`` of an entry and load it through `get_or_build` each time."""
    path = cache.path(kind, key)
    original = path.read_bytes()
    good, good_meta = cache.load(kind, key)

    def build():
        raise _Rebuilt  # the entry was refused: it must already be deleted

    counts = {"tried": 0, "identical": 0, "rebuilt": 0}
    for pos in positions:
        for bit in range(8):
            damaged = bytearray(original)
            damaged[pos] ^= 1 << bit
            path.write_bytes(bytes(damaged))
            counts["tried"] += 1
            try:
                arrays, meta, hit = cache.get_or_build(kind, key, build)
            except _Rebuilt:
                assert not path.exists(), f"corrupt entry kept after flipping bit {bit} of byte {pos}"
                counts["rebuilt"] += 1
                continue
            assert hit and meta == good_meta and arrays.keys() == good.keys()
            for name, arr in good.items():
                assert arrays[name].dtype == arr.dtype and np.array_equal(arrays[name], arr), (pos, bit)
            counts["identical"] += 1
    return counts


def _positions(size: int) -> list[int]:
    return [*range(min(200, size)), *range(200, size, 97)]


def test_every_bit_flip_of_a_real_cache_entry_is_identical_or_rebuilt(
    data_root: Path, tmp_path: Path
) -> None:
    cache = ArrayCache(tmp_path / "cache")
    cold = catalog.load_scene_windows(f"sdd:{VIDEO}", WindowConfig.preset("short"), data_root, cache)
    (entry,) = cache.folder.glob("*.npz")
    kind, key = entry.stem.rsplit("-", 1)
    logging.disable(logging.WARNING)
    try:
        counts = _sweep(cache, kind, key, _positions(entry.stat().st_size))
    finally:
        logging.disable(logging.NOTSET)
    assert counts["tried"] == counts["identical"] + counts["rebuilt"] > 2000
    assert counts["rebuilt"] > 0 and counts["identical"] > 0  # flips in zip timestamps etc. are harmless
    # and the catalog, reading a damaged entry, gives the same windows (rebuilt from the data)
    cache.save(kind, key, cold.to_arrays(), {"scene": f"sdd:{VIDEO}"})
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0x10
    entry.write_bytes(bytes(data))
    warm = catalog.load_scene_windows(f"sdd:{VIDEO}", WindowConfig.preset("short"), data_root, cache)
    np.testing.assert_array_equal(cold.obs, warm.obs)
    np.testing.assert_array_equal(cold.fut, warm.fut)


def test_bit_flips_of_a_small_entry_never_crash(tmp_path: Path) -> None:
    cache = ArrayCache(tmp_path)
    arrays = {"a": np.arange(12.0).reshape(3, 4), "b": np.array(["x", "yz"]), "c": np.zeros((2, 0), np.int8)}
    path = cache.save("k", "abc", arrays, {"n": 3})
    logging.disable(logging.WARNING)
    try:
        counts = _sweep(cache, "k", "abc", _positions(path.stat().st_size))
    finally:
        logging.disable(logging.NOTSET)
    assert counts["tried"] == counts["identical"] + counts["rebuilt"]


def test_unreadable_input_file_is_a_data_error(tmp_path: Path) -> None:
    from predictors.data.cache import cache_key

    with pytest.raises(DataNotFoundError, match=r"input file .*missing\.txt is missing"):
        cache_key("k", [tmp_path / "missing.txt"], {})
    with pytest.raises(DataError, match="is a folder, not a file"):
        cache_key("k", [tmp_path], {})
