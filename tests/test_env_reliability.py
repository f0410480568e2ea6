"""Reliability of the env's inputs: manifests, episodes, actions, predictor kwargs and ``dilong env``.

No silent wrong result and no raw traceback: each bad input is refused with one sentence naming
the file and the key or episode index, and the ``dilong`` command exits with status 2.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cli.main import main
from dilong_env.config import ConfigError
from dilong_env.env import DiLongCrowdEnv
from dilong_env.episodes import Episode, read_manifest, validate_manifest, write_manifest
from dilong_env.manifests import MANIFESTS, manifest_path
from predictors.integrity import ChecksumError

FAST = {"forecast": {"cache": False}, "predictor": "none", "observation": {"type": "kinematics"}}


@pytest.fixture(scope="module")
def env() -> DiLongCrowdEnv:
    env = DiLongCrowdEnv(config=FAST)
    env.reset(seed=0)
    return env


@pytest.fixture(scope="module")
def episode(env: DiLongCrowdEnv) -> Episode:
    """A valid replace episode of the embedded plaza."""
    return env.replace_episodes("synthetic:plaza")[0]


def _obstacle_point(env: DiLongCrowdEnv) -> tuple[float, float]:
    """A point inside the plaza, away from its edge, that is not free space (an obstacle)."""
    assets = env.episode_state.assets
    free, mpp = assets.free_space, assets.scene.meters_per_pixel
    rows, cols = np.nonzero(~free[50:-50, 50:-50])
    return float((cols[0] + 50 + 0.5) * mpp), float((rows[0] + 50 + 0.5) * mpp)


# ------------------------------------------------------------------ 1: episodes against the scene
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"start": (1e6, 1e6)}, r"start \(1e\+06, 1e\+06\) m is outside the scene"),
        ({"goal": (-3.0, 5.0)}, r"goal \(-3, 5\) m is outside the scene"),
        ({"start_time": 1e7}, r"start_time 1e\+07 s is outside the recording"),
        ({"start_time": -1000.0}, r"start_time -1000 s is outside the recording"),
        ({"time_limit": 1e9}, r"time_limit 1e\+09 s exceeds the config's episode.max_time \(120 s\)"),
        ({"replaced_agent": 999999}, r"replaced_agent 999999 is not an agent of the scene"),
    ],
)
def test_reset_refuses_an_episode_the_scene_cannot_run(
    env: DiLongCrowdEnv, episode: Episode, change: dict, message: str
) -> None:
    bad = dataclasses.replace(episode, **change)
    with pytest.raises(ValueError, match=r"reset option 'episode' \(synthetic:plaza\): " + message):
        env.reset(options={"episode": bad})
    with pytest.raises(ValueError, match=message):  # a dict goes through the same checks
        env.reset(options={"episode": bad.to_dict()})


def test_start_or_goal_in_an_obstacle_is_refused(env: DiLongCrowdEnv, episode: Episode) -> None:
    point = _obstacle_point(env)
    for key in ("start", "goal"):
        with pytest.raises(ValueError, match=rf"{key} .* is not in the scene's free space"):
            env.reset(options={"episode": dataclasses.replace(episode, **{key: point})})


def test_valid_episodes_still_run_and_the_shipped_manifest_validates(
    env: DiLongCrowdEnv, episode: Episode
) -> None:
    _, info = env.reset(seed=3, options={"episode": episode})
    assert env.episode == episode and info["scene"] == "synthetic:plaza"
    shipped = validate_manifest(manifest_path("plaza-5"), env)
    assert shipped == read_manifest(manifest_path("plaza-5"))


def test_validate_manifest_names_the_file_and_episode_index(
    env: DiLongCrowdEnv, episode: Episode, tmp_path: Path
) -> None:
    episodes = [episode, episode, dataclasses.replace(episode, start=(1e6, 1e6))]
    path = write_manifest(tmp_path / "m.json", episodes)
    with pytest.raises(
        ValueError, match=rf"{path}: episode 2 \(synthetic:plaza\): start .* outside the scene"
    ):
        validate_manifest(path, env)
    with pytest.raises(ValueError, match=r"manifest: episode 2 \(synthetic:plaza\)"):
        validate_manifest(read_manifest(path), env)
    with pytest.raises(ValueError, match=r"^eval set: episode 2 \(synthetic:plaza\)"):
        validate_manifest(read_manifest(path), env, where="eval set")


# ------------------------------------------------------------------ 2: malformed manifests
def _doc(entries: list) -> dict:
    return {"format": "dilong-crowd/episodes", "version": 1, "meta": {}, "episodes": entries}


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        (5, r"an episode must be a JSON object, got int 5"),
        (None, r"an episode must be a JSON object, got NoneType None"),
        ("x", r"an episode must be a JSON object"),
        ({"start": [1, 2, 3]}, r"'start' must be a list \[x, y\] of two numbers"),
        ({"start": "ab"}, r"'start' must be a list \[x, y\] of two numbers"),
        ({"time_limit": "30"}, r"'time_limit' must be a number, got str"),
        ({"start_time": True}, r"'start_time' must be a number, got bool"),
        ({"replaced_agent": 2.5}, r"'replaced_agent' must be an integer or null"),
        ({"scene": 7}, r"'scene' must be a non-empty scene id string"),
        ({"time_limit": float("nan")}, r"episode of 'synthetic:plaza': time_limit must be finite, got nan"),
    ],
)
def test_malformed_episode_entries_name_the_file_and_index(
    episode: Episode, tmp_path: Path, entry, message: str
) -> None:
    if isinstance(entry, dict):
        entry = episode.to_dict() | entry
    path = tmp_path / "m.json"
    path.write_text(json.dumps(_doc([episode.to_dict(), entry])))
    with pytest.raises(ValueError, match=rf"{path}: episode 1: {message}"):
        read_manifest(path)


def test_unreadable_manifests_name_the_file(tmp_path: Path) -> None:
    binary = tmp_path / "latin1.json"
    binary.write_bytes(b'{"format": "caf\xe9"}')
    with pytest.raises(ValueError, match=rf"{binary}: not UTF-8 text \(byte 15"):
        read_manifest(binary)
    with pytest.raises(ValueError, match=rf"episode manifest {tmp_path} is a folder, not a manifest file"):
        read_manifest(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_manifest(tmp_path / "nope.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": ')
    with pytest.raises(ValueError, match=rf"{broken}: not valid JSON \(.* line 1, column"):
        read_manifest(broken)


def test_write_manifest_refuses_a_folder_and_no_episodes(episode: Episode, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=rf"{tmp_path} is a folder: give the manifest's file path"):
        write_manifest(tmp_path, [episode])
    with pytest.raises(ValueError, match="no episodes to write"):
        write_manifest(tmp_path / "m.json", [])


# ------------------------------------------------------------------ 3: checksums
def test_manifests_are_signed_and_verified(episode: Episode, tmp_path: Path) -> None:
    path = write_manifest(tmp_path / "m.json", [episode])
    doc = json.loads(path.read_text())
    assert len(doc["sha256"]) == 64 and read_manifest(path) == [episode]
    doc["episodes"][0]["time_limit"] = 5.0  # an edit that would silently change the benchmark
    path.write_text(json.dumps(doc))
    with pytest.raises(ChecksumError, match=rf"{path} is damaged or was edited.*delete its 'sha256' key"):
        read_manifest(path)
    # policy: a hand-written manifest (no checksum) is accepted; its episodes are checked on use
    del doc["sha256"]
    path.write_text(json.dumps(doc))
    assert read_manifest(path) == [dataclasses.replace(episode, time_limit=5.0)]


def test_shipped_manifests_carry_a_valid_checksum() -> None:
    for name in MANIFESTS:
        doc = json.loads(manifest_path(name).read_text())
        assert "sha256" in doc, name
        assert len(read_manifest(manifest_path(name))) == len(doc["episodes"])


# ------------------------------------------------------------------ 4: actions
@pytest.mark.parametrize(
    "action",
    [
        np.array([0.5 + 2j, 0.0]),
        np.array(["0.5", "0.1"]),
        ["a", "b"],
        np.array([True, False]),
        [0.5, None],
        [[0.1], [0.1, 0.2]],
        None,
    ],
)
def test_actions_that_are_not_real_numbers_are_refused(env: DiLongCrowdEnv, episode: Episode, action) -> None:
    env.reset(seed=0, options={"episode": episode})
    with pytest.raises(ValueError, match=r"action must be a real numeric array"):
        env.step(action)
    assert env.episode_state.step_count == 0  # nothing moved
    env.step([0, 1])  # integers are real numbers
    assert env.episode_state.step_count == 1


# ------------------------------------------------------------------ 5: predictor kwargs
def test_predictor_kwargs_that_do_not_fit_are_one_sentence() -> None:
    with pytest.raises(
        ConfigError, match=r"config 'predictor_kwargs' \{'bogus': 1\} does not fit predictor 'cv'"
    ):
        DiLongCrowdEnv(config={**FAST, "predictor": "cv", "predictor_kwargs": {"bogus": 1}})
    with pytest.raises(ConfigError, match=r"it accepts: sigma_heading_deg, sigma_log_speed"):
        DiLongCrowdEnv(config={**FAST, "predictor": "cv-sampled", "predictor_kwargs": {"bogus": 1}})
    with pytest.raises(ConfigError, match=r"config 'predictor_kwargs' must be a mapping"):
        DiLongCrowdEnv(config={**FAST, "predictor": "cv", "predictor_kwargs": 5})
    with pytest.raises(ConfigError, match=r"cannot set \['fps'\]: they come from 'forecast.setting'"):
        DiLongCrowdEnv(config={**FAST, "predictor": "cv", "predictor_kwargs": {"fps": 2.0}})
    env = DiLongCrowdEnv(
        config={**FAST, "predictor": "cv-sampled", "predictor_kwargs": {"sigma_heading_deg": 10.0}}
    )
    assert env.predictor is not None


def test_agent_eval_with_bogus_predictor_kwargs_exits_2(capsys) -> None:
    argv = ["agent", "eval", "--policy", "goal", "--episodes", "plaza-5", "--quiet"]
    argv += ["--env-config", '{"predictor_kwargs": {"bogus": 1}}']
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "predictor_kwargs" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ 6: dilong env arguments
@pytest.fixture()
def manifest(episode: Episode, tmp_path: Path) -> Path:
    return write_manifest(tmp_path / "two.json", [episode, episode])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--index", "5"], r"--index 5 is out of range: .*two.json holds 2 episode\(s\) \(indices 0 to 1\)"),
        (["--index", "-1"], r"--index -1 is out of range"),
        (["--max-steps", "-5"], r"--max-steps must be at least 1, got -5"),
        (["--max-steps", "0"], r"--max-steps must be at least 1, got 0"),
    ],
)
def test_env_video_out_of_range_arguments_exit_2(
    manifest: Path, tmp_path: Path, capsys, extra: list[str], message: str
) -> None:
    video = tmp_path / "v.mp4"
    argv = ["env", "video", "--episodes", str(manifest), "--out", str(video), "--predictor", "none", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    import re

    assert re.search(message, err), err
    assert not video.exists()


def test_env_video_bad_manifest_and_folder_out_exit_2(
    manifest: Path, episode: Episode, tmp_path: Path, capsys
) -> None:
    (tmp_path / "folder.mp4").mkdir()
    assert main(["env", "video", "--out", str(tmp_path / "folder.mp4")]) == 2
    assert "--out" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_doc([5])))
    assert main(["env", "video", "--episodes", str(bad), "--out", str(tmp_path / "v.mp4")]) == 2
    assert f"{bad}: episode 0: an episode must be a JSON object" in capsys.readouterr().err
    outside = write_manifest(tmp_path / "outside.json", [dataclasses.replace(episode, start=(1e6, 1e6))])
    argv = ["env", "video", "--episodes", str(outside), "--out", str(tmp_path / "v.mp4")]
    assert main([*argv, "--predictor", "none"]) == 2
    err = capsys.readouterr().err
    assert f"{outside}: episode 0 (synthetic:plaza): start (1e+06, 1e+06) m is outside" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--n", "0"], "--n must be at least 1, got 0"),
        (["--n", "-3"], "--n must be at least 1, got -3"),
        (["--seed", "-1"], "--seed must be at least 0, got -1"),
    ],
)
def test_env_episodes_out_of_range_arguments_exit_2(
    tmp_path: Path, capsys, extra: list[str], message: str
) -> None:
    out = tmp_path / "m.json"
    assert main(["env", "episodes", "--out", str(out), *extra]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_env_episodes_out_folder_exits_2(tmp_path: Path, capsys) -> None:
    assert main(["env", "episodes", "--n", "2", "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path} is a folder: give a file path" in capsys.readouterr().err


def test_record_episode_refuses_max_steps_below_one(env: DiLongCrowdEnv, tmp_path: Path) -> None:
    from dilong_env.recording import record_episode

    video_env = DiLongCrowdEnv(config=FAST, render_mode="rgb_array")
    for bad in (0, -5, 2.5):
        with pytest.raises(ValueError, match="max_steps must be a whole number of steps, at least 1"):
            record_episode(video_env, tmp_path / "v.mp4", max_steps=bad, progress=False)


def test_a_manifest_scene_that_is_no_scene_id_names_the_file_and_episode(tmp_path) -> None:
    # found by the long fuzz profile: a re-signed manifest whose scene is 'é' was refused later, by
    # the catalogue, in a message that did not name the manifest
    from dilong_env.episodes import Episode, read_manifest, write_manifest

    good = Episode(scene="synthetic:plaza", start_time=0.0, start=(5.0, 5.0), goal=(9.0, 5.0), time_limit=8.0)
    path = write_manifest(tmp_path / "m.json", [good, dataclasses.replace(good, scene="é")])
    with pytest.raises(ValueError, match=r"m\.json: episode 1: scene 'é' is not a scene id"):
        read_manifest(path)
