"""SB3 agents: the crowd features extractor, manifest replay, PPO/SAC training, reloading and the adapter."""

from __future__ import annotations

import dataclasses
import json
import logging

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from agents.bounded_policy import BoundedMeanPolicy
from agents.envs import (
    ENV_NAME,
    ManifestEpisodes,
    build_vec_env,
    check_training_scenes,
    default_eval_scenes,
    default_test_scenes,
    generate_eval_episodes,
    make_env_config,
)
from agents.features import CrowdFeaturesExtractor, infer_crowd_shapes
from agents.policies import resolve_policy
from agents.sb3_policy import SB3Policy, load_policy
from agents.train import _eval_setup, build_model, train
from agents.train_config import TrainConfig
from dilong_env.config import DEFAULT_CONFIG, merge_config
from dilong_env.episodes import read_manifest
from dilong_env.observations import make_observation_type
from predictors.data import catalog
from predictors.data.root import DataRoot

# no forecast cache on disk, short episodes: keeps every env here fast and side-effect free
FAST_ENV = {"forecast": {"cache": False}, "episode": {"max_time": 12.0}}
TINY = {"features_dim": 16, "robot_dim": 8, "agent_dim": 8, "forecast_dim": 8, "net_arch": [16]}


def _space(n: int, s: int, h: int, kind: str = "forecast") -> gym.spaces.Dict:
    cfg = merge_config(
        DEFAULT_CONFIG["observation"], {"type": kind, "n_agents": n, "samples": s, "horizon_steps": h}
    )
    return make_observation_type(cfg).space


def _batch(space: gym.spaces.Dict, n_real: list[int], seed: int = 0) -> dict[str, th.Tensor]:
    """Random observations with the first n_real[b] agents real and the rest zero padding."""
    shapes = infer_crowd_shapes(space)
    n = shapes["n_agents"]
    g = th.Generator().manual_seed(seed)
    b = len(n_real)
    mask = (th.arange(n)[None, :] < th.tensor(n_real)[:, None]).float()
    obs = {"robot": th.randn(b, 7, generator=g), "agents_mask": mask}
    obs["agents"] = (th.randn(b, n, 10, generator=g) * mask[..., None]).reshape(b, -1)
    if "forecast" in space.spaces:
        s, h = shapes["samples"], shapes["horizon"]
        obs["forecast"] = (th.randn(b, n, s, h, 2, generator=g) * 5 * mask[..., None, None, None]).reshape(
            b, -1
        )
        w = th.rand(b, n, s, generator=g)
        obs["forecast_weights"] = (w / w.sum(-1, keepdim=True) * mask[..., None]).reshape(b, -1)
    if shapes["rays"]:
        obs["obstacles"] = th.rand(b, shapes["rays"], generator=g) * float(space["obstacles"].high[0])
    return obs


def _per_agent(obs: dict[str, th.Tensor], n: int, fn) -> dict[str, th.Tensor]:
    """Apply ``fn`` to the (B, N, ...) view of every per-agent key."""
    out = dict(obs)
    for key in ("agents", "agents_mask", "forecast", "forecast_weights"):
        if key in obs:
            b = obs[key].shape[0]
            out[key] = fn(obs[key].reshape(b, n, -1).clone()).reshape(b, -1)
    return out


@pytest.mark.parametrize(
    ("n", "s", "h", "kind"), [(8, 5, 30, "forecast"), (3, 2, 7, "forecast"), (5, 1, 1, "kinematics")]
)
def test_extractor_shape_and_permutation_invariance(n: int, s: int, h: int, kind: str) -> None:
    th.manual_seed(0)
    space = _space(n, s, h, kind)
    ext = CrowdFeaturesExtractor(space, features_dim=24, n_agents=n)
    assert ext.has_forecast == (kind == "forecast")
    if kind == "forecast":
        assert (ext.samples, ext.horizon) == (s, h)
    obs = _batch(space, [n, max(1, n - 1)])
    out = ext(obs)
    assert out.shape == (2, 24)
    perm = th.randperm(n, generator=th.Generator().manual_seed(1))
    permuted = _per_agent(obs, n, lambda x: x[:, perm])
    assert th.allclose(ext(permuted), out, atol=1e-5)


@pytest.mark.parametrize(("conflict", "relative"), [(False, False), (True, False), (False, True)])
def test_extractor_ignores_padding_and_handles_no_agents(conflict: bool, relative: bool) -> None:
    th.manual_seed(0)
    n = 6
    space = _space(n, 4, 9)
    ext = CrowdFeaturesExtractor(
        space, features_dim=16, forecast_conflict=conflict, forecast_relative=relative
    )
    obs = _batch(space, [3, 0])
    out = ext(obs)
    assert th.isfinite(out).all()

    def scribble(x: th.Tensor) -> th.Tensor:
        x[:, 3:] = th.randn_like(x[:, 3:]) * 100  # masked rows only; the mask itself is rewritten to 0
        return x

    noisy = _per_agent(obs, n, scribble)
    noisy["agents_mask"] = obs["agents_mask"]
    assert th.equal(ext(noisy), out)
    inf = _per_agent(obs, n, lambda x: x.index_fill_(1, th.arange(3, n), float("inf")))
    inf["agents_mask"] = obs["agents_mask"]
    assert th.equal(ext(inf), out)
    # gradients stay finite through padded non-finite rows
    ext(inf).sum().backward()
    assert all(th.isfinite(p.grad).all() for p in ext.parameters() if p.grad is not None)


@pytest.mark.parametrize(("zero_init", "relative"), [(False, False), (True, False), (False, True)])
def test_fused_trajectory_features_equal_the_encoder_on_offsets_and_displacements(
    zero_init: bool, relative: bool
) -> None:
    # the fused first layer must compute what forecast_net computes on [fc, fc - offset] per step,
    # the input models trained before the fusion were fitted on (relative: the first pair taken
    # from where the robot will be at step k x forecast_dt, clipped to +-5 m and over 5 m)
    th.manual_seed(3)
    ext = CrowdFeaturesExtractor(
        _space(5, 3, 7), features_dim=8, forecast_zero_init=zero_init, forecast_relative=relative,
        forecast_dt=0.5,
    )  # fmt: skip
    if zero_init:  # give the zero layer weights, or both sides are trivially zero
        th.nn.init.normal_(ext.forecast_net[-1].weight)
    fc = th.randn(4, 5, 3, 7, 2) * 20  # metres
    offsets = th.randn(4, 5, 2)  # over distance_scale, as the encoder sees them
    velocity = th.randn(4, 2)
    scaled = fc / ext.distance_scale
    first = scaled
    if relative:
        robot_then = velocity[:, None, None, None, :] * (0.5 * th.arange(1, 8.0))[:, None]
        first = (fc - robot_then).clamp(-5.0, 5.0) / 5.0
    concatenated = th.cat([first, scaled - offsets[:, :, None, None, :]], dim=-1).reshape(4, 5, 3, 28)
    fused = ext._trajectory_features(fc, offsets, velocity)
    assert th.allclose(fused, ext.forecast_net(concatenated), atol=1e-5)


def test_zero_initialised_forecast_encoder_starts_blind_to_the_forecast_and_then_learns_it() -> None:
    th.manual_seed(0)
    n = 4
    space = _space(n, 3, 6)
    ext = CrowdFeaturesExtractor(space, features_dim=8, forecast_zero_init=True)
    obs = _batch(space, [4, 2])
    moved = dict(obs, forecast=obs["forecast"] + 3.0)
    assert th.equal(ext(obs), ext(moved))  # an untrained policy ignores the forecast
    # ... but its last layer gets a gradient (a ReLU after a zero layer would block it), and after
    # one step the features depend on the forecast
    loss = (ext(obs) - th.randn(2, 8, generator=th.Generator().manual_seed(2))).pow(2).sum()
    loss.backward()
    last = ext.forecast_net[-1]
    assert isinstance(last, th.nn.Linear) and last.weight.grad.abs().sum() > 0
    with th.no_grad():
        for p in ext.parameters():
            if p.grad is not None:
                p -= 0.1 * p.grad
    assert not th.allclose(ext(obs), ext(moved))
    # the default encoder is the one models trained before the switch have (ReLU last)
    assert isinstance(CrowdFeaturesExtractor(space, features_dim=8).forecast_net[-1], th.nn.ReLU)


def test_gated_forecast_encoder_is_blind_and_untrained_until_opened_then_continuous() -> None:
    th.manual_seed(0)
    n = 4
    space = _space(n, 3, 6)
    ext = CrowdFeaturesExtractor(space, features_dim=8, forecast_gated=True, forecast_conflict=True)
    obs = _batch(space, [4, 2])
    moved = dict(obs, forecast=obs["forecast"] + 3.0)
    assert not ext.forecast_open
    closed = ext(obs)
    assert th.equal(closed, ext(moved))  # the forecast (and its conflict features) cannot reach it
    closed.sum().backward()
    assert all(p.grad is None for p in ext.forecast_net.parameters())  # nor is its encoder trained
    ext.zero_grad(set_to_none=True)
    ext.open_forecast_gate()
    assert ext.forecast_open and ext.state_dict()["forecast_gate"] == 1.0  # saved with the model
    # opening changes nothing at once (the encoder's last layer starts at zero; the conflict
    # features are what a trained-blind policy never saw, so they are off for this comparison)
    plain = CrowdFeaturesExtractor(space, features_dim=8, forecast_gated=True)
    reference = plain(obs)
    plain.open_forecast_gate()
    assert th.allclose(plain(obs), reference)
    loss = (plain(obs) - th.randn(2, 8, generator=th.Generator().manual_seed(2))).pow(2).sum()
    loss.backward()
    assert plain.forecast_net[-1].weight.grad.abs().sum() > 0  # ... and from now on it learns


def test_forecast_from_steps_lets_the_forecast_in_at_that_step_and_is_checked(tmp_path) -> None:
    with pytest.raises(ValueError, match="forecast is 'none'"):
        TrainConfig(forecast="none", forecast_from_steps=100)
    with pytest.raises(ValueError, match="must be below total_steps"):
        TrainConfig(forecast_from_steps=1000, total_steps=1000)
    config = TrainConfig(
        n_envs=1, n_steps=32, batch_size=16, n_epochs=1, total_steps=96, forecast_from_steps=64,
        eval_freq=0, checkpoint_freq=32, env_config=FAST_ENV, out=str(tmp_path / "run"), **TINY,
    )  # fmt: skip
    run = train(config, progress=False)
    progress = (run / "logs" / "progress.csv").read_text().splitlines()
    column = progress[0].split(",").index("train/forecast_gate_open")
    opened = [float(line.split(",")[column]) for line in progress[1:]]
    assert opened == [0.0, 0.0, 1.0]  # rollouts ending at 32 and 64 blind; the one from 64 on not
    model = load_policy(run / "model.zip", device="cpu")
    assert model.policy.features_extractor.forecast_open
    early = load_policy(run / "checkpoints" / "model_32_steps.zip", device="cpu")
    assert not early.policy.features_extractor.forecast_open


def test_forecast_conflict_features_say_where_a_forecast_crosses_the_robots_way() -> None:
    # the robot drives +x at 1.5 m/s; a standing pedestrian 6 m ahead, 2 m to the side is forecast
    # (sample 0, weight 0.75) to walk across the robot's way, reaching (6, 0) at t = 4 s, where the
    # robot will be; sample 1 (weight 0.25) has it stay put, passing 2 m to the side
    space = _space(1, 2, 8)
    ext = CrowdFeaturesExtractor(space, features_dim=8, forecast_conflict=True, forecast_dt=1.0)
    t = th.arange(1, 9, dtype=th.float32)
    crossing = th.stack([th.full_like(t, 6.0), 2.0 - 0.5 * t], dim=-1)
    staying = th.tensor([6.0, 2.0]).expand(8, 2)
    forecast = th.stack([crossing, staying])[None, None]  # (B, N, S, H, 2), metres from the robot
    robot = th.tensor([[1.0, 0.0, 1.0, 1.5, 0.0, 1.0, 0.0]])
    got = ext._conflict(robot, forecast, th.tensor([[[0.75, 0.25]]]))[0, 0]
    # sample 1 is nearest when the robot is abeam at t = 4 s: 2 m off, miss vector (0, 2)
    want = [0.75 * 0 + 0.25 * 2.0, 4 / 8, 0.0, 0.25 * 2.0, 0.0, 0.75]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-6)
    # the robot standing still: the crossing passes it at 6 m, beyond the near range of 5 m
    still = robot.clone()
    still[0, 3] = 0.0
    assert ext._conflict(still, forecast, th.tensor([[[0.75, 0.25]]]))[0, 0, 4] == 5.0
    with pytest.raises(ValueError, match="forecast_dt > 0"):
        CrowdFeaturesExtractor(space, forecast_conflict=True, forecast_dt=0.0)


def test_extractor_sees_the_range_scan() -> None:
    # the scan is the only key that shows walls and static obstacles: a wall ahead must change the
    # features, and an env without rays must still build an extractor (without the obstacle MLP)
    th.manual_seed(0)
    space = _space(4, 2, 3)
    ext = CrowdFeaturesExtractor(space, features_dim=16)
    obs = _batch(space, [2])
    near = dict(obs, obstacles=th.full_like(obs["obstacles"], 0.1))
    far = dict(obs, obstacles=th.full_like(obs["obstacles"], float(space["obstacles"].high[0])))
    assert not th.allclose(ext(near), ext(far))
    cfg = merge_config(DEFAULT_CONFIG["observation"], {"type": "kinematics", "n_rays": 0})
    blind = make_observation_type(cfg).space
    assert "obstacles" not in blind.spaces and infer_crowd_shapes(blind)["rays"] is None
    ext = CrowdFeaturesExtractor(blind, features_dim=16)
    assert not hasattr(ext, "obstacle_net") and ext(_batch(blind, [1])).shape == (1, 16)


def test_infer_shapes_rejects_inconsistent_spaces() -> None:
    space = _space(4, 3, 5)
    rays = DEFAULT_CONFIG["observation"]["n_rays"]
    assert infer_crowd_shapes(space) == {
        "n_agents": 4, "agent_dim": 10, "samples": 3, "horizon": 5, "rays": rays
    }  # fmt: skip
    with pytest.raises(ValueError, match="n_agents=5"):
        infer_crowd_shapes(space, n_agents=5)
    partial = gym.spaces.Dict({k: v for k, v in space.spaces.items() if k != "forecast_weights"})
    with pytest.raises(ValueError, match="only one of"):
        infer_crowd_shapes(partial)


def test_manifest_episodes_cycle_in_order() -> None:
    # walkers cross the whole plaza: a 12 s limit leaves one reachable track, so allow longer ones
    config = TrainConfig(forecast="none", env_config={**FAST_ENV, "episode": {"max_time": 60.0}})
    env_config = make_env_config(config, ["synthetic:plaza-5"])
    episodes = generate_eval_episodes(env_config, 3, seed=0)
    assert len({(e.start_time, e.replaced_agent) for e in episodes}) == 3
    env = ManifestEpisodes(gym.make(ENV_NAME, config=env_config), [e.to_dict() for e in episodes])
    seen = []
    for _ in range(4):
        env.reset(seed=0)
        seen.append(env.unwrapped.episode)
    assert seen == [episodes[0], episodes[1], episodes[2], episodes[0]]
    env.reset(options={"episode": episodes[2]})  # an explicit episode wins and does not advance
    assert env.unwrapped.episode == episodes[2] and env.cursor == 1
    env.rewind()
    env.reset()
    assert env.unwrapped.episode == episodes[0]


def test_train_config_validation_and_split() -> None:
    assert catalog.scene_split("synthetic") == (["synthetic:plaza"], ["synthetic:plaza-5"])
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="dqn")
    with pytest.raises(ValueError, match="env_config may not set"):
        TrainConfig(env_config={"predictor": "cv"})
    with pytest.raises(ValueError, match="contradicts"):
        TrainConfig(forecast="none", env_config={"observation": {"type": "forecast"}})
    cfg = make_env_config(TrainConfig(forecast="none"), ["synthetic:plaza"])
    assert cfg["predictor"] == "none" and cfg["observation"]["type"] == "kinematics"
    data = json.loads(json.dumps(TrainConfig(algo="sac").to_dict()))
    assert TrainConfig.from_dict(data) == TrainConfig(algo="sac")


def test_training_scenes_without_an_episode_are_refused_at_the_start(data_root) -> None:
    # SDD hyang/video14, a TrajNet training video, has no pedestrian track the robot may replace:
    # a run over all training videos would otherwise fail at whichever reset first drew it
    scenes = ["sdd:hyang/video14", "sdd:nexus/video3"]
    config = make_env_config(TrainConfig(forecast="none", data_root=str(data_root)), scenes)
    with pytest.raises(ValueError, match=r"training scenes \['sdd:hyang/video14'\] have no pedestrian track"):
        check_training_scenes(config)
    check_training_scenes(make_env_config(TrainConfig(forecast="none", data_root=str(data_root)), scenes[1:]))
    random = merge_config(config, {"episode": {"protocol": "random"}})
    check_training_scenes(random)  # random start/goal pairs need no track


def test_in_training_evaluation_is_on_validation_where_the_split_has_it(data_root, caplog) -> None:
    # the embedded plaza: the validation seed, apart from the training and the test seed
    plaza = ["synthetic:plaza"]
    assert default_eval_scenes(plaza) == ["synthetic:plaza-4"]
    assert not set(default_eval_scenes(plaza)) & set(default_test_scenes(plaza) + plaza)
    # SDD's default split has no validation video: its test videos, and training says so
    sdd = catalog.scene_split("sdd", data_root)[0]
    assert default_eval_scenes(sdd, data_root) == default_test_scenes(sdd, data_root)
    config = TrainConfig(forecast="none", scenes=sdd, data_root=str(data_root), n_eval_episodes=1)
    with caplog.at_level(logging.WARNING, logger="agents.train"):
        _eval_setup(config, sdd, DataRoot.resolve(data_root))
    assert "test scenes while training" in caplog.text and "best/" in caplog.text


def test_eval_scenes_must_be_held_apart(tmp_path) -> None:
    config = TrainConfig(eval_scenes=["synthetic:plaza"], env_config=FAST_ENV, out=str(tmp_path))
    with pytest.raises(ValueError, match="also training scenes"):
        train(config, progress=False)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo") / "run"
    config = TrainConfig(
        algo="ppo",
        forecast="cv",
        n_envs=1,
        n_eval_episodes=2,
        eval_freq=256,
        checkpoint_freq=256,
        total_steps=256,
        n_steps=128,
        batch_size=64,
        n_epochs=2,
        env_config=FAST_ENV,
        out=str(out),
        **TINY,
    )
    return train(config, progress=False)


def test_ppo_training_writes_a_run(ppo_run) -> None:
    files = {p.relative_to(ppo_run).as_posix() for p in ppo_run.rglob("*") if p.is_file()}
    expected = {
        "model.zip",
        "train_config.json",
        "eval_episodes.json",
        "train_stats.json",
        "logs/progress.csv",
    }
    assert expected <= files
    assert "eval/evaluations.npz" in files and "best/best_model.zip" in files
    assert "checkpoints/model_256_steps.zip" in files
    stats = json.loads((ppo_run / "train_stats.json").read_text())
    assert stats["total_timesteps"] == 256 and stats["env_steps_per_second"] > 0
    run = json.loads((ppo_run / "train_config.json").read_text())
    assert run["eval_scenes"] == ["synthetic:plaza-4"] and run["train_scenes"] == ["synthetic:plaza"]
    episodes = read_manifest(ppo_run / "eval_episodes.json")
    assert len(episodes) == 2 and all(e.scene == "synthetic:plaza-4" for e in episodes)
    evaluations = np.load(ppo_run / "eval" / "evaluations.npz")
    assert evaluations["results"].shape == (1, 2)


def test_sb3_policy_runs_through_the_evaluator(ppo_run) -> None:
    from agents.evaluation import run_episodes

    policy = SB3Policy.from_path(ppo_run)
    assert policy.name == "ppo-cv"
    run = json.loads((ppo_run / "train_config.json").read_text())
    env = gym.make(ENV_NAME, config=run["eval_env_config"])
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    action = policy.act(obs, env)
    assert action.shape == (2,) and env.action_space.contains(action)
    records = run_episodes(env, policy, read_manifest(ppo_run / "eval_episodes.json")[:1], progress=False)
    assert records[0]["policy"] == "ppo-cv" and records[0]["steps"] > 0


def test_resolve_policy_names_a_planner_or_a_trained_run(ppo_run, tmp_path) -> None:
    assert resolve_policy("goal").name == "goal"
    trained = resolve_policy(str(ppo_run))
    assert isinstance(trained, SB3Policy) and trained.name == "ppo-cv"
    assert resolve_policy(str(ppo_run / "best" / "best_model.zip"), name="best").name == "best"
    with pytest.raises(ValueError, match=r"unknown policy 'astar'.*run folder or a model \.zip"):
        resolve_policy("astar")
    with pytest.raises(FileNotFoundError, match=r"'missing\.zip' does not exist"):
        resolve_policy("missing.zip")
    with pytest.raises(FileNotFoundError, match=r"holds no model\.zip"):
        resolve_policy(str(tmp_path))


def test_policy_refuses_an_env_setting_it_was_not_trained_in(ppo_run) -> None:
    """Same observation shapes, other meaning (frame, guidance, action limits): refused, naming the key."""
    policy = SB3Policy.from_path(ppo_run)
    run = json.loads((ppo_run / "train_config.json").read_text())
    for override, key in [
        ({"observation": {"frame": "world"}}, "observation.frame"),
        ({"guidance": {"type": "direct"}}, "guidance.type"),
        ({"action": {"max_speed": 1.0}}, "action.max_speed"),
        ({"policy_hz": 10.0}, "policy_hz"),
    ]:
        env = gym.make(ENV_NAME, config=merge_config(run["eval_env_config"], override))
        env.reset(seed=0)
        with pytest.raises(ValueError, match=rf"trained in another env setting \({key}: trained"):
            policy.reset(env)
    # a setting outside the model's inputs (here the scene and the reward) is free to differ
    env = gym.make(ENV_NAME, config=merge_config(run["eval_env_config"], {"reward": {"collision": -1.0}}))
    env.reset(seed=0)
    policy.reset(env)


def test_shipped_policies_resolve_by_name(ppo_run, tmp_path, monkeypatch) -> None:
    """A run folder under agents/trained/ is a policy by its folder name, with its own forecast."""
    import shutil

    from agents import policies

    trained = tmp_path / "trained"
    shutil.copytree(ppo_run, trained / "ppo-cv-tiny")
    (trained / "not-a-run").mkdir()
    monkeypatch.setattr(policies, "TRAINED_DIR", trained)
    assert list(policies.shipped_policies()) == ["ppo-cv-tiny"]
    policy = resolve_policy("ppo-cv-tiny")
    assert isinstance(policy, SB3Policy) and policy.name == "ppo-cv-tiny"
    assert policies.trained_policy_path("ppo-cv-tiny") == trained / "ppo-cv-tiny"
    assert policies.trained_policy_path("goal") is None
    with pytest.raises(ValueError, match=r"a shipped trained policy \(ppo-cv-tiny\)"):
        resolve_policy("astar")


def test_expand_scenes_keeps_order_and_drops_duplicates() -> None:
    assert catalog.expand_scenes(["synthetic:plaza-5", "synthetic:plaza*"]) == [
        "synthetic:plaza-5",
        *[s for s in catalog.list_scenes("synthetic") if s != "synthetic:plaza-5"],
    ]
    assert catalog.expand_scenes("synthetic:plaza") == ["synthetic:plaza"]


@pytest.mark.parametrize(("algo", "bound"), [("ppo", None), ("sac", None), ("ppo", 1.1)])
def test_saved_model_reloads_with_identical_actions(algo: str, bound: float | None, tmp_path) -> None:
    config = TrainConfig(
        algo=algo,
        n_steps=32,
        batch_size=16,
        n_epochs=1,
        learning_starts=16,
        env_config=FAST_ENV,
        action_mean_bound=bound,
        **TINY,
    )
    env_config = make_env_config(config, ["synthetic:plaza"])
    venv = build_vec_env(env_config, 1)
    model = build_model(config, venv)
    model.set_logger(configure(str(tmp_path / "logs"), ["csv"]))  # SB3's default logs into /tmp/SB3-*
    model.learn(48)
    obs = [venv.reset()]
    for _ in range(5):
        obs.append(venv.step(np.array([venv.action_space.sample()]))[0])
    venv.close()
    batch = {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}
    before, _ = model.predict(batch, deterministic=True)
    model.save(tmp_path / "model.zip")
    loaded = load_policy(tmp_path / "model.zip", device="cpu")
    assert type(loaded) is type(model) and type(loaded.policy) is type(model.policy)
    assert getattr(loaded.policy, "action_mean_bound", None) == bound
    after, _ = loaded.predict(batch, deterministic=True)
    np.testing.assert_array_equal(before, after)


def test_bounded_mean_policy_keeps_its_mean_within_the_bound_and_is_checked() -> None:
    config = TrainConfig(
        forecast="none", env_config=FAST_ENV, action_mean_bound=1.1, n_steps=32, batch_size=16, **TINY
    )
    venv = _plaza_venv(config)
    policy = build_model(config, venv).policy
    assert isinstance(policy, BoundedMeanPolicy)
    samples = [venv.observation_space.sample() for _ in range(64)]
    obs = {k: th.as_tensor(np.stack([o[k] for o in samples])) for k in samples[0]}
    venv.close()
    with th.no_grad():
        untrained = policy.get_distribution(obs).distribution.mean
        # an untrained head is near 0, where bound * tanh is linear: SB3's head scaled by the bound
        linear = policy.action_net[0](policy.mlp_extractor.forward_actor(policy.extract_features(obs)))
        assert th.allclose(untrained, 1.1 * linear, atol=1e-4)
        policy.action_net[0].weight.mul_(1e4)  # a head that wants far past the bounds
        mean = policy.get_distribution(obs).distribution.mean
    assert mean.abs().max() <= 1.1 and mean.abs().max() > 1.0
    unbounded = build_model(dataclasses.replace(config, action_mean_bound=None), _plaza_venv(config))
    assert not isinstance(unbounded.policy, BoundedMeanPolicy)  # the default: SB3's own policy
    for bad in (0.0, -1.0, True):
        with pytest.raises(ValueError, match="action_mean_bound must be None or positive"):
            TrainConfig(action_mean_bound=bad)
    with pytest.raises(ValueError, match="sac squashes its own"):
        TrainConfig(algo="sac", action_mean_bound=1.1)


def _plaza_venv(config: TrainConfig) -> DummyVecEnv:
    return DummyVecEnv([lambda: gym.make(ENV_NAME, config=make_env_config(config, ["synthetic:plaza"]))])


def test_kinematics_policy_accepts_forecast_observations() -> None:
    config = TrainConfig(forecast="none", env_config=FAST_ENV, **TINY)
    kin_env = _plaza_venv(config)
    policy = SB3Policy(build_model(config, kin_env), name="ppo-none")
    kin_env.close()
    fc_env = gym.make(ENV_NAME, config=make_env_config(TrainConfig(env_config=FAST_ENV), ["synthetic:plaza"]))
    obs, _ = fc_env.reset(seed=0)
    policy.reset(fc_env)
    assert policy.act(obs, fc_env).shape == (2,)
    small = gym.make(ENV_NAME, config={**FAST_ENV, "observation": {"type": "kinematics", "n_agents": 3}})
    with pytest.raises(ValueError, match="expects observation shapes"):
        policy.reset(small)


def test_subprocess_vec_env_with_forkserver() -> None:
    config = TrainConfig(forecast="none", env_config=FAST_ENV)
    env_config = make_env_config(config, ["synthetic:plaza"])
    venv = build_vec_env(env_config, 2, start_method="forkserver", workers=2)
    try:
        venv.seed(0)
        obs = venv.reset()
        assert obs["agents"].shape == (2, 80) and "forecast" not in obs
        finished = []
        for _ in range(70):  # episodes last at most 12 s = 60 steps
            obs, _, dones, infos = venv.step(np.zeros((2, 2), np.float32))
            finished += [info for info, done in zip(infos, dones, strict=True) if done]
        assert finished and all("episode" in i and "is_success" in i for i in finished)
        assert all(i["is_success"] == i["success"] for i in finished)
    finally:
        venv.close()
