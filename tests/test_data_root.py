"""The data root is resolved once where it enters and passed down as a `DataRoot`."""

from __future__ import annotations

from pathlib import Path

import pytest

from predictors.data import catalog, sdd
from predictors.data.errors import DataNotFoundError
from predictors.data.root import DataRoot, resolve_data_root


def test_argument_then_environment_then_none(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DILONG_DATA_ROOT", str(tmp_path))
    from_env = DataRoot.resolve(None)
    assert from_env.path == tmp_path and "DILONG_DATA_ROOT" in from_env.source
    other = tmp_path / "other"
    other.mkdir()
    assert DataRoot.resolve(str(other)).path == other  # an argument wins over the variable
    assert DataRoot.resolve(from_env) is from_env  # a resolved root is never resolved again
    monkeypatch.delenv("DILONG_DATA_ROOT")
    none = DataRoot.resolve(None)
    assert none.path is None and none.config_value is None and none.folders == ()
    with pytest.raises(DataNotFoundError, match="no data root given"):
        none.require()
    with pytest.raises(DataNotFoundError, match="is not a directory"):
        DataRoot.resolve(tmp_path / "missing").require()
    assert resolve_data_root(None, required=False) is None


def test_knows_which_datasets_it_holds(tmp_path: Path) -> None:
    (tmp_path / "sdd").mkdir()
    (tmp_path / "notes").mkdir()
    root = DataRoot.resolve(tmp_path)
    assert root.folders == ("sdd",) and root.has("sdd") and not root.has("ind")
    assert root.config_value == str(tmp_path) and DataRoot.resolve(str(tmp_path)) == root
    with pytest.raises(DataNotFoundError, match="sdd_processed is missing"):
        root.folder("sdd_processed")


def test_scene_listing_is_made_once_per_root(data_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    original = sdd.list_videos
    monkeypatch.setattr(sdd, "list_videos", lambda root: calls.append(root) or original(root))
    root = DataRoot.resolve(data_root)
    assert root.has("sdd") and root.has("sdd_processed")
    first = catalog.list_scenes("sdd", root)
    assert catalog.expand_scenes(["sdd:gates/*", "sdd:hyang/*"], root) == [
        s for s in first if s.startswith(("sdd:gates/", "sdd:hyang/"))
    ]
    assert len(calls) == 1
    catalog.list_scenes("sdd", str(data_root))  # a plain path is a new edge: listed again
    assert len(calls) == 2


def test_the_env_resolves_its_data_root_once(data_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dilong_env.env import DiLongCrowdEnv

    raw = []
    original = DataRoot.resolve.__func__

    def counting(cls, value=None):
        if not isinstance(value, DataRoot):
            raw.append(value)
        return original(cls, value)

    monkeypatch.setattr(DataRoot, "resolve", classmethod(counting))
    env = DiLongCrowdEnv(config={"scene": "sdd:gates/*", "data_root": str(data_root), "predictor": "cv"})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert raw == [str(data_root)] and env.data_root.path == data_root
