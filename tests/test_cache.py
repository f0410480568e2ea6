"""The window cache: reuse, corruption and staleness detection, atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from predictors.atomic import atomic_path, atomic_write_json
from predictors.data import catalog
from predictors.data.cache import ArrayCache, CorruptCacheError, cache_key


def _arrays() -> dict[str, np.ndarray]:
    return {"a": np.arange(12.0).reshape(3, 4), "b": np.array(["x", "yz"])}


def test_round_trip_and_reuse(tmp_path: Path) -> None:
    cache = ArrayCache(tmp_path)
    calls = []

    def build():
        calls.append(1)
        return _arrays(), {"n": 3}

    first, _, hit = cache.get_or_build("k", "abc", build)
    second, meta2, hit2 = cache.get_or_build("k", "abc", build)
    assert (hit, hit2) == (False, True) and len(calls) == 1 and meta2 == {"n": 3}
    for name in first:
        np.testing.assert_array_equal(first[name], second[name])


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_corrupt_entry_is_detected_and_rebuilt(tmp_path: Path, damage: str) -> None:
    cache = ArrayCache(tmp_path)
    path = cache.save("k", "abc", _arrays())
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        # flip a byte inside the stored array "a" (npz members are stored uncompressed)
        offset = bytes(data).index(np.arange(12.0).reshape(3, 4).tobytes()[8:24])
        data[offset] ^= 0xFF
    else:
        data = bytearray(b"not a zip file at all")
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptCacheError):
        cache.load("k", "abc")
    arrays, _, hit = cache.get_or_build("k", "abc", lambda: (_arrays(), {}))
    assert not hit
    np.testing.assert_array_equal(arrays["a"], _arrays()["a"])
    assert cache.load("k", "abc") is not None  # rebuilt entry is sound


def test_key_changes_with_contents_and_config(tmp_path: Path) -> None:
    f = tmp_path / "input.txt"
    f.write_text("one")
    k1 = cache_key("w", [f], {"stride": 5})
    assert cache_key("w", [f], {"stride": 5}) == k1
    assert cache_key("w", [f], {"stride": 35}) != k1
    f.write_text("two")
    assert cache_key("w", [f], {"stride": 5}) != k1


def test_atomic_write_leaves_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    atomic_write_json(target, {"ok": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"half": ')
        raise RuntimeError("crash while writing")
    assert target.read_text().strip() == '{\n  "ok": 1\n}'
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temp file left behind


def test_scene_windows_cached_on_real_data(data_root: Path, cache_dir: Path) -> None:
    from predictors.data.windows import WindowConfig

    cfg = WindowConfig.preset("short")
    cold = catalog.load_scene_windows("sdd:hyang/video8", cfg, data_root)
    assert len(list(cache_dir.glob("scene-windows-*.npz"))) == 1
    warm = catalog.load_scene_windows("sdd:hyang/video8", cfg, data_root)
    np.testing.assert_array_equal(cold.obs, warm.obs)
    np.testing.assert_array_equal(cold.neighbour_mask, warm.neighbour_mask)
    assert warm.scene_ids == ["sdd:hyang/video8"]
