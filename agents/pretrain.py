"""Behaviour cloning from a classical planner, to start an SB3 policy where the planner stands.

A policy trained from scratch on replayed crowds barely leaves its random start in the step
budgets a CPU allows (PPO at 50k SDD steps: 0-2 % of the test goals). CrowdNav starts its RL from
imitation of ORCA demonstrations for the same reason. Here a planner (`agents.planners`) drives
the training env for ``steps`` env steps; the policy's action mean is then fitted to the
planner's actions (mean-squared error, the policy's log std left as configured, so PPO still
explores), and for PPO the value head to the discounted returns of the demonstrations, so the
first PPO updates start from a critic that already ranks states instead of one that pushes the
cloned actor around.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from agents.planners import POLICIES, make_policy


@dataclass
class Demonstrations:
    """Planner rollouts: observations (key -> (T, ...)), actions (T, 2), discounted returns (T,)."""

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    returns: np.ndarray
    episodes: int
    successes: int

    def __len__(self) -> int:
        return len(self.actions)

    def __add__(self, other: Demonstrations) -> Demonstrations:
        """Both sets together (DAgger's aggregation)."""
        return Demonstrations(
            {k: np.concatenate([v, other.observations[k]]) for k, v in self.observations.items()},
            np.concatenate([self.actions, other.actions]),
            np.concatenate([self.returns, other.returns]),
            self.episodes + other.episodes,
            self.successes + other.successes,
        )


def collect_demonstrations(
    env: gym.Env,
    teacher: str,
    steps: int,
    gamma: float,
    seed: int,
    progress: bool = True,
    driver: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None,
) -> Demonstrations:
    """Planner ``teacher``'s actions on at least ``steps`` env steps (whole episodes) of ``env``.

    ``driver`` (obs -> action) moves the robot instead of the teacher when given (DAgger: the
    learner drives, the teacher labels the states the learner reaches); successes and returns
    are then the driver's.
    """
    if teacher not in POLICIES:
        raise ValueError(f"unknown demonstration planner {teacher!r}; expected one of {sorted(POLICIES)}")
    if steps < 1:
        raise ValueError(f"demonstration steps must be at least 1, got {steps}")
    policy = make_policy(teacher)
    obs_rows: list[dict[str, np.ndarray]] = []
    actions: list[np.ndarray] = []
    returns: list[np.ndarray] = []
    episodes = successes = 0
    bar = _bar(steps, f"demonstrations ({teacher}{', learner driving' if driver else ''})", progress)
    rng = np.random.default_rng(seed)
    try:
        while len(actions) < steps:
            obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
            policy.reset(env.unwrapped)
            rewards: list[float] = []
            while True:
                action = np.asarray(policy.act(obs, env.unwrapped), np.float32)
                obs_rows.append(obs)
                actions.append(action)
                if driver is not None:
                    action = np.asarray(driver(obs), np.float32)
                obs, reward, terminated, truncated, info = env.step(action)
                rewards.append(float(reward))
                bar.update()
                if terminated or truncated:
                    break
            returns.append(_discounted(np.asarray(rewards), gamma))
            episodes += 1
            successes += bool(info.get("success", False))
            bar.set_postfix_str(f"episodes {episodes}, success {successes / episodes:.2f}")
    finally:
        bar.close()
    keys = obs_rows[0].keys()
    observations = {k: np.stack([o[k] for o in obs_rows]).astype(np.float32) for k in keys}
    return Demonstrations(
        observations, np.stack(actions), np.concatenate(returns).astype(np.float32), episodes, successes
    )


def _discounted(rewards: np.ndarray, gamma: float) -> np.ndarray:
    out = np.empty_like(rewards)
    running = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        running = rewards[i] + gamma * running
        out[i] = running
    return out


def clone(
    model: BaseAlgorithm,
    demos: Demonstrations,
    epochs: int,
    batch_size: int,
    seed: int,
    progress: bool = True,
    learning_rate: float = 1e-3,
) -> dict[str, float]:
    """Fit ``model``'s actor (and PPO's critic) to ``demos``; returns the last epoch's mean losses."""
    if not isinstance(model, PPO | SAC):
        raise TypeError(f"behaviour cloning supports PPO and SAC models, got {type(model).__name__}")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch_size must be at least 1, got {epochs} and {batch_size}")
    policy = model.policy
    policy.set_training_mode(True)
    actor_params = _actor_parameters(model)
    optimizer = th.optim.Adam(actor_params, lr=learning_rate)
    n = len(demos)
    gen = np.random.default_rng(seed)
    actions = th.as_tensor(demos.actions, device=model.device)
    returns = th.as_tensor(demos.returns, device=model.device)
    losses: dict[str, float] = {}
    bar = _bar(epochs, "behaviour cloning", progress)
    try:
        for _ in range(epochs):
            order = gen.permutation(n)
            sums = {"action_mse": 0.0, "value_mse": 0.0}
            for start in range(0, n, batch_size):
                idx = order[start : start + batch_size]
                obs = {k: th.as_tensor(v[idx], device=model.device) for k, v in demos.observations.items()}
                mean, values = _mean_and_value(model, obs)
                action_loss = th.mean((mean - actions[idx]) ** 2)
                loss = action_loss
                value_loss = th.zeros(())
                if values is not None:
                    value_loss = th.mean((values - returns[idx]) ** 2)
                    loss = loss + value_loss
                optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(actor_params, 0.5)
                optimizer.step()
                sums["action_mse"] += float(action_loss.detach()) * len(idx)
                sums["value_mse"] += float(value_loss.detach()) * len(idx)
            losses = {k: v / n for k, v in sums.items()}
            bar.update()
            bar.set_postfix_str(f"action mse {losses['action_mse']:.4f}")
    finally:
        bar.close()
        policy.set_training_mode(False)
    return losses


def imitate(
    model: BaseAlgorithm,
    env: gym.Env,
    teacher: str,
    steps: int,
    rounds: int,
    epochs: int,
    batch_size: int,
    seed: int,
    progress: bool = True,
) -> tuple[Demonstrations, list[dict[str, float]]]:
    """Behaviour cloning, then ``rounds`` DAgger rounds (Ross et al. 2011) of ``steps`` env steps each.

    Plain cloning fits the teacher on the teacher's own states; a cloned policy then drifts into
    states the teacher never visited and fails there (on the plaza: social force reaches 0.90 of
    the held-apart goals, its clone 0.15). Each DAgger round lets the current policy drive, labels
    what it sees with the teacher's actions, and refits on everything gathered so far (on the
    plaza, measured, three rounds did not lift the clone either).
    Returns all demonstrations and, per round (0 = plain cloning), the driver's success rate and
    the fit's losses.
    """
    gamma = float(getattr(model, "gamma", 0.99))
    demos = collect_demonstrations(env, teacher, steps, gamma, seed, progress)
    log = [{"round": 0, "driver_success_rate": demos.successes / max(demos.episodes, 1)}]
    log[0] |= clone(model, demos, epochs, batch_size, seed, progress)

    def learner(obs: dict[str, np.ndarray]) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    for r in range(1, rounds + 1):
        new = collect_demonstrations(env, teacher, steps, gamma, seed + r, progress, driver=learner)
        demos = demos + new
        entry = {"round": r, "driver_success_rate": new.successes / max(new.episodes, 1)}
        log.append(entry | clone(model, demos, epochs, batch_size, seed + r, progress))
    return demos, log


def _actor_parameters(model: BaseAlgorithm) -> list[th.nn.Parameter]:
    """What cloning trains: PPO's whole actor-critic except the log std; SAC's actor."""
    if isinstance(model, PPO):
        return [p for name, p in model.policy.named_parameters() if name != "log_std"]
    return list(model.actor.parameters())


def _mean_and_value(model: BaseAlgorithm, obs: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor | None]:
    """The deterministic action (in the env's [-1, 1] units) and PPO's value estimate."""
    if isinstance(model, PPO):
        policy = model.policy
        features = policy.extract_features(obs)
        if policy.share_features_extractor:
            # the critic's error must not reshape the shared extractor: fitting returns through it
            # (errors ~100x the action error at first) left the clone far off the teacher
            pi_features, vf_features = features, features.detach()
        else:
            pi_features, vf_features = features
        latent_pi = policy.mlp_extractor.forward_actor(pi_features)
        latent_vf = policy.mlp_extractor.forward_critic(vf_features)
        return policy.action_net(latent_pi), policy.value_net(latent_vf).flatten()
    return model.actor(obs, deterministic=True), None


def _bar(total: int, desc: str, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False)
