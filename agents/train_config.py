"""`TrainConfig`: everything a training run of `agents.train` depends on, and its checks.

A config names the algorithm (`ALGOS`), the forecast the policy observes (`FORECASTS`), the
training and evaluation scenes, the network sizes, optional imitation (`agents.pretrain`) or
residual RL (`agents.residual`) and the SB3 hyperparameters; it is saved as ``train_config.json``
in the run folder and read back with `TrainConfig.from_dict`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from agents.planners import POLICIES

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC}
#: TrainConfig.forecast -> (env predictor, observation type).
FORECASTS: dict[str, tuple[str, str]] = {
    "none": ("none", "kinematics"),
    "cv": ("cv", "forecast"),
    "cv-sampled": ("cv-sampled", "forecast"),
    "oracle": ("oracle", "forecast"),
    "dilong": ("dilong", "forecast"),
}
#: Observation keys VecNormalize may standardise (masks and weights are read as they are).
NORMALIZABLE_KEYS = ("robot", "agents", "forecast", "obstacles")
#: Learning-rate schedules a run may use (TrainConfig.learning_rate_schedule).
LR_SCHEDULES = ("constant", "linear")
#: Env config keys TrainConfig sets itself (so env_config may not override them).
OWNED_KEYS = ("scene", "data_root", "predictor")
#: Env settings a training run uses unless its ``env_config`` sets them (merged under it, key by
#: key). Chosen by measurement (issue 16, README Agents): the goal-aligned frame makes "drive at
#: the goal" one constant action, which PPO learned within 50k steps where in the world frame it
#: had not by 500k; path guidance steers around the static obstacles that otherwise made a third
#: of the collisions.
TRAIN_ENV_DEFAULTS: dict[str, Any] = {"observation": {"frame": "goal"}, "guidance": {"type": "path"}}


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``train_config.json`` in the run folder."""

    algo: str = "ppo"  # "ppo" or "sac"
    forecast: str = "cv"  # "none" (kinematics observation), "cv", "cv-sampled", "oracle", "dilong"
    scenes: list[str] = field(default_factory=lambda: ["synthetic:plaza"])  # scene ids or globs
    eval_scenes: list[str] | None = None  # None = the default held-apart scenes (catalog.scene_split)
    eval_episodes: str | None = None  # manifest path; None = generated from eval_scenes
    train_episodes: str | None = None  # manifest the training envs replay in order; None = sampled
    n_eval_episodes: int = 10  # episodes of a generated eval manifest
    eval_seed: int = 0  # seed of a generated eval manifest (fixed across training seeds)
    eval_freq: int = 20_000  # env steps (all envs together) between evaluations; 0 = none
    checkpoint_freq: int = 50_000  # env steps between checkpoints; 0 = none
    allow_eval_overlap: bool = False  # permit evaluation scenes that are also training scenes
    n_envs: int = 16  # training envs stepped together (one batch of policy inference a step)
    workers: int = 1  # processes the envs are spread over (1: all in this one; agents.vec_env)
    start_method: str = "forkserver"  # worker start method: "forkserver" or "spawn"
    total_steps: int = 1_000_000  # env steps (PPO rounds up to a whole rollout)
    seed: int = 0
    out: str | None = None  # run folder; None = runs/<algo>-<forecast>-seed<seed>
    features_dim: int = 128  # CrowdFeaturesExtractor output width
    robot_dim: int = 64  # robot-state MLP width
    agent_dim: int = 64  # per-agent encoder width
    forecast_dim: int = 32  # forecast-trajectory MLP width
    obstacle_dim: int = 32  # range-scan MLP width
    # each agent encoded beside the robot's state, with relative velocity and closest approach
    # (agents.features: the encoder cannot tell a collision course without the robot's velocity)
    joint_features: bool = True
    # each agent's forecast samples also compressed to where they pass a robot that keeps its
    # velocity (agents.features CONFLICT_DIM: closest approach, its time and side, the share within 1 m)
    forecast_conflict: bool = False
    # the forecast encoder's last layer linear and zero at the start, so the policy begins as the
    # forecast-free one (agents.features `_mlp`); off: the encoder of the runs before this switch.
    # Neither this nor forecast_relative closed the gap to no forecast on the plaza (README Agents)
    forecast_zero_init: bool = False
    # each forecast step seen relative to where the robot will be then at its present velocity,
    # clipped to +-5 m (agents.features NEAR_RANGE_M), instead of to where it is now
    forecast_relative: bool = False
    # env steps the policy learns blind to the forecast before it is let in (0: from the start):
    # the forecast encoder is gated off until then and starts at zero (as with forecast_zero_init),
    # so the policy first learns as the forecast-free one and the switch is continuous
    forecast_from_steps: int = 0
    net_arch: list[int] = field(default_factory=lambda: [128, 128])  # policy / value (or Q) MLPs
    # PPO: one features extractor for the policy and the value function (SB3's default), or one
    # each, so the value loss (collisions are hard to predict) does not reshape the policy's features
    share_features_extractor: bool = True
    # initial log std of the Gaussian policy (in [-1, 1] action units): std 0.37, so early
    # episodes are not decided by the noise (log std 0 collided in 0.7 of them at random)
    log_std_init: float = -1.0
    # PPO: the Gaussian's mean squashed to +-this (`agents.bounded_policy`), so it cannot drift past
    # the action bound, where every sample is the same action and the policy stops exploring
    # below top speed; None: SB3's unbounded mean (the runs before this switch)
    action_mean_bound: float | None = None
    # imitation before RL (agents.pretrain): the planner the policy first imitates (None = none),
    # env steps per round (extra to total_steps), DAgger rounds after plain cloning, fit epochs
    bc_teacher: str | None = None
    bc_steps: int = 10_000
    bc_rounds: int = 0
    bc_epochs: int = 60
    # residual RL (agents.residual): the planner whose action the policy corrects (None = the policy
    # acts alone) and the residual's scale in [-1, 1] action units
    residual: str | None = None
    residual_scale: float = 1.0
    learning_rate: float = 3e-4
    # "constant", or "linear": decayed linearly to 0 at total_steps (rl-zoo3's ``lin_`` schedules),
    # so the last updates make small steps and the policy a run ends with is less a matter of where
    # a noisy update happened to leave it
    learning_rate_schedule: str = "constant"
    gamma: float = 0.99
    gae_lambda: float = 0.95  # PPO: GAE lambda
    ent_coef: float = 0.0  # PPO: entropy bonus
    clip_range: float = 0.2  # PPO: policy ratio clip
    # VecNormalize, saved with the model (vecnormalize.pkl) and applied when it is evaluated:
    # returns scaled by their running std, and running mean/std of the named observation keys
    normalize_reward: bool = True
    normalize_obs_keys: list[str] = field(default_factory=list)
    # goal curriculum (agents.curriculum): training goals first this many seconds of the replaced
    # pedestrian's track ahead, growing to whole tracks over curriculum_steps (None: whole tracks)
    curriculum_start_seconds: float | None = 8.0
    curriculum_steps: int = 600_000
    n_steps: int = 128  # PPO: rollout length per env (x n_envs = 2048 steps a rollout)
    batch_size: int = 256  # PPO minibatch / SAC batch
    # PPO: epochs per rollout; 10 (SB3's default) gave approx_kl up to 0.04 and clip fractions of
    # 0.3, and the update took half of learn()'s time
    n_epochs: int = 5
    buffer_size: int = 50_000  # SAC replay size (a forecast observation is ~10 kB, stored twice)
    learning_starts: int = 1_000  # SAC: random steps before learning
    env_config: dict[str, Any] = field(default_factory=dict)  # overrides of DEFAULT_CONFIG
    data_root: str | None = None  # None = $DILONG_DATA_ROOT (the embedded scene needs none)
    device: str = "auto"
    torch_threads: int | None = 1  # torch CPU threads during train(); None = leave torch's setting
    verbose: int = 0  # SB3 verbosity (1 = stdout logging)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {self.algo!r}")
        if self.forecast not in FORECASTS:
            raise ValueError(f"forecast must be one of {sorted(FORECASTS)}, got {self.forecast!r}")
        if isinstance(self.scenes, str):
            self.scenes = [self.scenes]
        if isinstance(self.eval_scenes, str):
            self.eval_scenes = [self.eval_scenes]
        if not self.scenes:
            raise ValueError("scenes must name at least one scene id or glob")
        if self.learning_rate_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"learning_rate_schedule must be one of {list(LR_SCHEDULES)}, "
                f"got {self.learning_rate_schedule!r}"
            )
        if self.start_method not in ("forkserver", "spawn"):
            raise ValueError(f"start_method must be 'forkserver' or 'spawn', got {self.start_method!r}")
        if self.bc_teacher is not None and self.bc_teacher not in POLICIES:
            raise ValueError(f"bc_teacher must be None or one of {sorted(POLICIES)}, got {self.bc_teacher!r}")
        if self.residual is not None and self.residual not in POLICIES:
            raise ValueError(f"residual must be None or one of {sorted(POLICIES)}, got {self.residual!r}")
        if not self.residual_scale > 0:
            raise ValueError(f"residual_scale must be positive, got {self.residual_scale!r}")
        if self.residual is not None and self.bc_teacher is not None:
            raise ValueError(
                "bc_teacher and residual cannot be combined: imitation fits the policy's action, a "
                "residual policy's action is a correction to its planner"
            )
        if self.action_mean_bound is not None:
            bound = self.action_mean_bound
            if isinstance(bound, bool) or not (isinstance(bound, int | float) and bound > 0):
                raise ValueError(f"action_mean_bound must be None or positive, got {bound!r}")
            if self.algo != "ppo":
                raise ValueError(
                    f"action_mean_bound is for PPO's Gaussian policy; {self.algo} squashes its own actions"
                )
        counts = ("n_envs", "workers", "total_steps", "n_eval_episodes", "n_steps", "batch_size", "n_epochs")
        if self.bc_rounds < 0:
            raise ValueError(f"bc_rounds must be at least 0, got {self.bc_rounds}")
        for name in (*counts, "bc_steps", "bc_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.forecast_from_steps < 0:
            raise ValueError(f"forecast_from_steps must be at least 0, got {self.forecast_from_steps}")
        if self.forecast_from_steps and self.forecast == "none":
            raise ValueError("forecast_from_steps needs a forecast to let in; forecast is 'none'")
        if self.forecast_from_steps >= self.total_steps:
            raise ValueError(
                f"forecast_from_steps ({self.forecast_from_steps:,}) must be below total_steps "
                f"({self.total_steps:,}), or the policy never sees the forecast"
            )
        bad_keys = sorted(set(self.normalize_obs_keys) - set(NORMALIZABLE_KEYS))
        if bad_keys:
            raise ValueError(
                f"normalize_obs_keys may name {list(NORMALIZABLE_KEYS)}, not {bad_keys} (masks and "
                "forecast weights must stay as they are)"
            )
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be None or at least 1, got {self.torch_threads}")
        clash = sorted(set(OWNED_KEYS) & set(self.env_config))
        if clash:
            raise ValueError(
                f"env_config may not set {clash}: use TrainConfig.scenes, .data_root and .forecast instead"
            )
        obs_type = self.env_config.get("observation", {}).get("type")
        if obs_type is not None and obs_type != FORECASTS[self.forecast][1]:
            raise ValueError(
                f"env_config observation.type {obs_type!r} contradicts forecast {self.forecast!r} "
                f"(which implies {FORECASTS[self.forecast][1]!r})"
            )

    @property
    def run_dir(self) -> Path:
        """The run folder (``out`` or the default name)."""
        return Path(self.out) if self.out else Path("runs") / f"{self.algo}-{self.forecast}-seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON-ready data (what ``train_config.json`` holds under "config")."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from (partial) saved data; unknown keys and wrongly typed values fail by name."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ValueError(f"unknown TrainConfig keys {unknown}; known: {sorted(fields)}")
        for name, value in data.items():
            default = fields[name].default
            if value is None or default is dataclasses.MISSING or default is None:
                continue
            # a JSON override of the wrong type must fail here, by name, not deep inside SB3
            number = isinstance(value, int | float) and not isinstance(value, bool)
            expected = type(default)
            ok = {
                bool: isinstance(value, bool),
                int: number and isinstance(value, int),
                float: number,
                str: isinstance(value, str),
            }.get(expected, True)
            if not ok:
                raise ValueError(f"TrainConfig.{name} must be of type {expected.__name__}, got {value!r}")
        return cls(**data)
