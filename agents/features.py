"""`CrowdFeaturesExtractor`: a permutation-invariant SB3 features extractor for DiLong-Crowd observations.

The env's observation is a flat Dict (see `dilong_env.observations`); the extractor recovers the
logical shapes from the space alone (N from ``agents_mask``, the per-agent width from ``agents``,
S from ``forecast_weights``, H from ``forecast``), so one class serves every (N, S, H) and the
``kinematics`` observation (no forecast keys). Architecture, for a batch of B observations::

    robot (B, 7) ------------------------------------> robot MLP ------------> r (B, robot_dim)
    agents (B, N, 10) ---------------------------\\
    forecast (B, N, S, H, 2) -> trajectory MLP    +-> agent MLP (shared) ----> e (B, N, agent_dim)
       (per sample, H*2 -> forecast_dim), then   /
       summed over S with forecast_weights -----/
    obstacles (B, R) / ray_range ---------------------> obstacle MLP ---------> o (B, obstacle_dim)
    (forecast_zero_init=True: the trajectory MLP's last layer is linear and starts at zero, so an
     untrained policy ignores the forecast: see `_mlp`)
    (forecast_gated=True: the forecast summary (and conflict features) pass through a gate that
     starts closed, so the policy first learns as the forecast-free one and the forecast encoder
     is neither run nor trained; `open_forecast_gate` opens it, and the encoder's zero-initialised
     last layer makes the switch continuous)
    (forecast_relative=True: each step's offset is taken from where the robot will be then if it
     keeps its velocity, clipped to +-`NEAR_RANGE_M`: a far future 30 m away no longer outweighs
     the near one in the pooled features; see `_trajectory_features`)
    (forecast_conflict=True: each agent's row also carries `CONFLICT_DIM` numbers of where its
     forecast samples pass the robot if the robot keeps its velocity: see `_conflict`)
    (joint=True: each agent's row also carries the robot state, relative velocity, distance and
     the time and distance of closest approach at constant velocities, the two distances also in
     metres capped at 5 m so the range where collisions are decided spans inputs of order 1, and
     the signed offset and miss vector in metres: which side a pedestrian passes on)
    e -> masked mean over agents (B, agent_dim), masked max over agents (B, agent_dim)
    [r, mean, max, n_agents / N, o] -> Linear + ReLU -> features (B, features_dim)

Mean and max pooling make the output invariant to the order of the agents; padded agents
(``agents_mask`` 0) are replaced (``masked_fill``, ``torch.where``) rather than multiplied by zero, so even
non-finite values in padded rows cannot leak in. With no agent at all both pools are zero (no
NaN) and the count feature tells the policy the scene is empty. Positions (goal offset, goal
distance, agent offsets, forecast offsets) are divided by ``distance_scale`` metres to keep the
inputs near unit scale; velocities, classes and heading are used as they are. Forecasts enter as
offsets from the robot (as observed) and as displacements from the agent's current position, so
the trajectory MLP sees the motion pattern independently of where the agent stands. The range
scan (``obstacles``, absent when the env has ``n_rays: 0``) is divided by its cap, the space's
upper bound, so 1 means "nothing within reach"; it is what keeps a policy off walls and static
obstacles, which no other key shows.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

ROBOT_DIM = 7  # goal offset (2), goal distance, velocity (2), cos/sin heading
#: Per-agent joint features (``joint=True``): relative velocity (2), distance, closest-approach
#: time and distance, the distance and the closest approach again in metres capped at
#: `NEAR_RANGE_M`, the agent's offset and its miss vector (where it passes the robot at closest
#: approach) in metres clipped to +-`NEAR_RANGE_M` (2 + 2), and the robot's state (ROBOT_DIM).
JOINT_DIM = 11 + ROBOT_DIM
#: Metres up to which the near-range copies of distance and closest approach resolve: inputs of
#: order 1 across the 0-5 m where collisions are decided (divided by ``distance_scale`` the same
#: range spans 0-0.5, too fine a difference for the encoder to learn avoidance from quickly).
NEAR_RANGE_M = 5.0
#: Per-agent forecast-conflict features (``forecast_conflict=True``): over the samples, the weighted
#: mean of the closest approach in metres, its time over the conflict horizon and the miss vector
#: there (2); the nearest sample's closest approach; and the weighted share of samples that pass
#: within `CONFLICT_RADIUS_M`.
CONFLICT_DIM = 6
CONFLICT_RADIUS_M = 1.0
REQUIRED_KEYS = ("robot", "agents", "agents_mask")
FORECAST_KEYS = ("forecast", "forecast_weights")
OBSTACLE_KEY = "obstacles"


def _mlp(sizes: list[int], zero_out: bool = False) -> nn.Sequential:
    """Linear + ReLU layers; ``zero_out``: the last layer linear and initialised to output zeros."""
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    if zero_out:
        # no ReLU after a zero layer: its gradient at 0 is 0, so the layer would never grow
        layers.pop()
        nn.init.zeros_(layers[-1].weight)
        nn.init.zeros_(layers[-1].bias)
    return nn.Sequential(*layers)


def infer_crowd_shapes(
    observation_space: gym.spaces.Dict, n_agents: int | None = None
) -> dict[str, int | None]:
    """N, the per-agent width, S and H (None without forecasts), R rays (None without a scan)."""
    spaces = observation_space.spaces
    missing = [k for k in REQUIRED_KEYS if k not in spaces]
    if missing:
        raise ValueError(f"observation space lacks {missing}; expected a DiLong-Crowd Dict observation")
    size = {k: int(spaces[k].shape[-1]) if len(spaces[k].shape) == 1 else None for k in spaces}
    bad = [k for k in (*REQUIRED_KEYS, *FORECAST_KEYS, OBSTACLE_KEY) if k in spaces and size[k] is None]
    if bad:
        raise ValueError(f"observation keys {bad} must be flat 1-D Boxes (the env's format)")
    n = size["agents_mask"]
    if n_agents is not None and n_agents != n:
        raise ValueError(f"n_agents={n_agents} but the observation's agents_mask has {n} entries")
    if n < 1 or size["agents"] % n:
        raise ValueError(f"agents has {size['agents']} values, not a multiple of N={n}")
    if size["robot"] != ROBOT_DIM:
        raise ValueError(f"robot has {size['robot']} values, expected {ROBOT_DIM}")
    has_forecast = [k in spaces for k in FORECAST_KEYS]
    if any(has_forecast) and not all(has_forecast):
        raise ValueError(f"observation has only one of {FORECAST_KEYS}; expected both or neither")
    s = h = None
    if all(has_forecast):
        if size["forecast_weights"] % n:
            raise ValueError(f"forecast_weights has {size['forecast_weights']} values, not N*S for N={n}")
        s = size["forecast_weights"] // n
        if size["forecast"] % (n * s * 2):
            raise ValueError(f"forecast has {size['forecast']} values, not N*S*H*2 for N={n}, S={s}")
        h = size["forecast"] // (n * s * 2)
    rays = size.get(OBSTACLE_KEY)
    return {"n_agents": n, "agent_dim": size["agents"] // n, "samples": s, "horizon": h, "rays": rays}


class CrowdFeaturesExtractor(BaseFeaturesExtractor):
    """Robot MLP + shared per-agent encoder (state, weighted forecast summary) + masked mean/max pool
    + range-scan MLP."""

    def __init__(
        self,
        observation_space: gym.spaces.Dict,
        features_dim: int = 128,
        n_agents: int | None = None,
        robot_dim: int = 64,
        agent_dim: int = 64,
        forecast_dim: int = 32,
        obstacle_dim: int = 32,
        distance_scale: float = 10.0,
        joint: bool = False,
        horizon_s: float = 5.0,
        forecast_conflict: bool = False,
        forecast_dt: float = 1.0,
        conflict_horizon_s: float = 8.0,
        forecast_zero_init: bool = False,
        forecast_relative: bool = False,
        forecast_gated: bool = False,
    ):
        super().__init__(observation_space, features_dim)
        shapes = infer_crowd_shapes(observation_space, n_agents)
        self.n_agents = int(shapes["n_agents"])
        self.agent_width = int(shapes["agent_dim"])
        self.samples = shapes["samples"]
        self.horizon = shapes["horizon"]
        self.has_forecast = self.samples is not None
        self.distance_scale = float(distance_scale)
        self.joint = bool(joint)
        self.horizon_s = float(horizon_s)
        self.forecast_conflict = bool(forecast_conflict) and self.has_forecast
        if self.forecast_conflict and not (forecast_dt > 0 and conflict_horizon_s >= forecast_dt):
            raise ValueError(
                f"forecast_conflict needs forecast_dt > 0 and conflict_horizon_s >= forecast_dt, got "
                f"{forecast_dt} and {conflict_horizon_s}"
            )
        self.forecast_relative = bool(forecast_relative) and self.has_forecast
        self.forecast_gated = bool(forecast_gated) and self.has_forecast
        if self.forecast_relative and not forecast_dt > 0:
            raise ValueError(f"forecast_relative needs forecast_dt > 0, got {forecast_dt}")
        self.forecast_dt = float(forecast_dt)
        self.conflict_horizon_s = float(conflict_horizon_s)
        self.robot_net = _mlp([ROBOT_DIM, robot_dim, robot_dim])
        agent_in = self.agent_width + (JOINT_DIM if self.joint else 0)
        if self.has_forecast:
            # each sample as (offset from robot, displacement from the agent's current position)
            # forecast_zero_init: the summary starts at zero, so the policy starts as the forecast-free
            # one and the forecast enters only as its gradient grows it (measured on the plaza: ahead
            # of the default encoder at 100k steps, behind no forecast from 300k on; README Agents)
            sizes = [self.horizon * 4, forecast_dim, forecast_dim]
            self.forecast_dim = int(forecast_dim)
            self.forecast_net = _mlp(sizes, zero_out=forecast_zero_init or self.forecast_gated)
            if self.forecast_gated:
                # persistent: a saved model keeps whether its policy sees the forecast yet
                self.register_buffer("forecast_gate", th.zeros(()))
            agent_in += forecast_dim + (CONFLICT_DIM if self.forecast_conflict else 0)
        self.agent_net = _mlp([agent_in, agent_dim, agent_dim])
        self.rays = shapes["rays"]
        head_in = robot_dim + 2 * agent_dim + 1
        if self.rays:
            high = observation_space.spaces[OBSTACLE_KEY].high
            if not (np.isfinite(high).all() and (high > 0).all()):
                raise ValueError(f"{OBSTACLE_KEY} space needs a finite positive upper bound, got {high}")
            self.register_buffer("ray_range", th.as_tensor(high, dtype=th.float32), persistent=False)
            self.obstacle_net = _mlp([self.rays, obstacle_dim, obstacle_dim])
            head_in += obstacle_dim
        self.head = _mlp([head_in, features_dim])

    @property
    def forecast_open(self) -> bool:
        """Whether the forecast reaches the features (always, unless ``forecast_gated`` and closed)."""
        return self.has_forecast and (not self.forecast_gated or bool(self.forecast_gate > 0))

    def open_forecast_gate(self) -> None:
        """Let the forecast in from now on (a no-op unless ``forecast_gated``)."""
        if self.has_forecast and self.forecast_gated:
            self.forecast_gate.fill_(1.0)

    def _joint(self, robot: th.Tensor, agents: th.Tensor, offsets: th.Tensor) -> th.Tensor:
        """(B, N, JOINT_DIM): the robot's state beside each agent and their closest approach.

        Relative velocity, distance, and the time (over ``horizon_s``) and distance of the
        closest approach if both kept their velocities: what says an agent is on a collision
        course, which the agent encoder could not work out without the robot's own velocity.
        The signed miss vector says on which side it passes: distances alone are symmetric, and a
        policy watching a head-on pedestrian through offsets divided by ``distance_scale`` sees
        the side only as a difference of a few hundredths, so it never learned to step aside
        (measured: PPO's collisions were head-on pedestrians met at full speed).
        """
        n = offsets.shape[1]
        rel_vel = agents[..., 2:4] - robot[:, None, 3:5]  # m/s
        pos = offsets * self.distance_scale  # m, agent relative to robot
        speed2 = (rel_vel * rel_vel).sum(-1).clamp(min=1e-6)
        t_star = (-(pos * rel_vel).sum(-1) / speed2).clamp(0.0, self.horizon_s)
        miss = pos + rel_vel * t_star[..., None]  # m, the agent relative to the robot then
        closest = miss.norm(dim=-1)
        context = robot[:, None, :].expand(-1, n, -1)
        distance = pos.norm(dim=-1, keepdim=True)
        return th.cat(
            [
                rel_vel,
                distance / self.distance_scale,
                (t_star / self.horizon_s)[..., None],
                closest[..., None] / self.distance_scale,
                distance.clamp(max=NEAR_RANGE_M),
                closest[..., None].clamp(max=NEAR_RANGE_M),
                pos.clamp(-NEAR_RANGE_M, NEAR_RANGE_M),
                miss.clamp(-NEAR_RANGE_M, NEAR_RANGE_M),
                context,
            ],
            dim=-1,
        )

    def _conflict(self, robot: th.Tensor, forecast: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """(B, N, CONFLICT_DIM): where each agent's forecast samples pass a robot holding its velocity.

        ``forecast`` (B, N, S, H, 2) in metres from the robot, step k at k x ``forecast_dt`` s;
        only the steps within ``conflict_horizon_s`` count. The closest approach along a curved
        forecast is what a constant-velocity closest approach (the joint features) cannot tell:
        a pedestrian turning into the robot's way, or out of it. Compressed to a few numbers of
        order 1 per agent, it need not be learned from the raw S x H x 2 samples.
        """
        steps = min(forecast.shape[3], int(self.conflict_horizon_s / self.forecast_dt + 1e-9))
        times = self._step_times(steps, forecast)
        ahead = robot[:, None, None, None, 3:5] * times[None, None, None, :, None]  # the robot then
        rel = forecast[:, :, :, :steps] - ahead  # (B, N, S, K, 2)
        dist = rel.norm(dim=-1)
        closest, k = dist.min(dim=-1)  # (B, N, S)
        miss = rel.gather(3, k[..., None, None].expand(-1, -1, -1, 1, 2)).squeeze(3)
        t_closest = times[k] / self.conflict_horizon_s
        near = closest.clamp(max=NEAR_RANGE_M)
        hit = (closest < CONFLICT_RADIUS_M).to(rel)
        side = miss.clamp(-NEAR_RANGE_M, NEAR_RANGE_M).unbind(-1)
        per_sample = th.stack([near, t_closest, *side, hit], dim=-1)  # (B, N, S, 5)
        w = weights / weights.sum(dim=-1, keepdim=True).clamp(min=1e-6)
        mean = (per_sample * w[..., None]).sum(dim=2)  # (B, N, 5) over the samples, by their weights
        # order: mean closest, mean time, mean miss (2), nearest sample's closest, share within radius
        return th.cat([mean[..., :4], near.min(dim=-1).values[..., None], mean[..., 4:]], dim=-1)

    def _trajectory_features(self, fc: th.Tensor, offsets: th.Tensor, robot_velocity: th.Tensor) -> th.Tensor:
        """``forecast_net`` of each sample as (offset from robot, displacement from the agent) per step.

        ``fc`` (B, N, S, H, 2) in metres, ``offsets`` (B, N, 2) over ``distance_scale``; the network
        sees both over ``distance_scale``. The first layer is applied without building that
        (B, N, S, H, 4) input: it is linear, so W [fc_k, fc_k - o] summed over steps k is
        (W_fc + W_disp) fc - (sum_k W_disp,k) o, and the scale folds into the small weight. The
        same parameters and outputs (to rounding) as the concatenated form, at half the first
        layer's work and none of the copies: in PPO's update this layer and its backward dominated.
        With ``forecast_relative`` the offsets are taken from where the robot will be instead, at
        ``robot_velocity`` (B, 2) m/s in the observation frame (unused otherwise).
        """
        batch, n, s, h, _ = fc.shape
        first = self.forecast_net[0]
        w = first.weight.view(-1, h, 4)  # (F, H, [fc x, fc y, disp x, disp y])
        w_offset = w[..., 2:].sum(dim=1)  # (F, 2)
        flat = fc.reshape(batch, n, s, h * 2)
        if self.forecast_relative:
            # the first two inputs of each step are where the agent will be relative to the robot
            # then (at its present velocity), clipped to +-NEAR_RANGE_M and over it
            robot_then = robot_velocity[:, None, None, None, :] * self._step_times(h, fc)[:, None]
            near = (fc - robot_then).clamp(-NEAR_RANGE_M, NEAR_RANGE_M).reshape(batch, n, s, h * 2)
            x = near @ (w[..., :2].reshape(-1, h * 2) / NEAR_RANGE_M).T
            x = x + flat @ (w[..., 2:].reshape(-1, h * 2) / self.distance_scale).T + first.bias
        else:
            w_fc = (w[..., :2] + w[..., 2:]).reshape(-1, h * 2) / self.distance_scale
            x = flat @ w_fc.T + first.bias
        x = x - (offsets @ w_offset.T)[:, :, None, :]
        return self.forecast_net[1:](x)

    def _step_times(self, steps: int, like: th.Tensor) -> th.Tensor:
        """(steps,) seconds of forecast steps 1..steps (step k at k x ``forecast_dt``)."""
        return th.arange(1, steps + 1, dtype=like.dtype, device=like.device) * self.forecast_dt

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        """Features (B, features_dim) of a batch of flat observations."""
        n, scale = self.n_agents, self.distance_scale
        robot = observations["robot"].float()
        batch = robot.shape[0]
        robot = th.cat([robot[:, :3] / scale, robot[:, 3:]], dim=1)
        mask = observations["agents_mask"].reshape(batch, n) > 0.5
        # padded rows are zeroed before any layer, so whatever they hold (even inf/NaN) never reaches
        # the output or the parameter gradients
        agents = observations["agents"].float().reshape(batch, n, self.agent_width)
        agents = th.where(mask[..., None], agents, th.zeros_like(agents))
        offsets = agents[..., :2] / scale
        parts = [offsets, agents[..., 2:]]
        if self.has_forecast and not self.forecast_open:
            # gate closed: the policy is the forecast-free one; the encoder is skipped, so it gets
            # no gradient and Adam no state until the gate opens
            parts.append(offsets.new_zeros(batch, n, self.forecast_dim))
            if self.forecast_conflict:
                parts.append(offsets.new_zeros(batch, n, CONFLICT_DIM))
        elif self.has_forecast:
            s, h = self.samples, self.horizon
            fc = observations["forecast"].float().reshape(batch, n, s, h, 2)
            fc = fc.masked_fill(~mask[:, :, None, None, None], 0.0)  # metres; one pass over the largest key
            weights = observations["forecast_weights"].float().reshape(batch, n, s)
            weights = weights.masked_fill(~mask[..., None], 0.0)
            traj = self._trajectory_features(fc, offsets, robot[:, 3:5])
            summary = (traj * weights[..., None]).sum(dim=2)
            parts.append(summary)
            if self.forecast_conflict:
                parts.append(self._conflict(robot, fc, weights))
        if self.joint:
            parts.append(self._joint(robot, agents, offsets))
        per_agent = th.cat(parts, dim=-1)
        emb = self.agent_net(per_agent)
        keep = mask[..., None]
        count = mask.sum(dim=1, keepdim=True).float()
        mean = th.where(keep, emb, th.zeros_like(emb)).sum(dim=1) / count.clamp(min=1.0)
        masked = th.where(keep, emb, th.full_like(emb, -1e9))
        peak = th.where(count > 0, masked.max(dim=1).values, th.zeros_like(mean))
        pooled = [self.robot_net(robot), mean, peak, count / n]
        if self.rays:
            pooled.append(self.obstacle_net(observations[OBSTACLE_KEY].float() / self.ray_range))
        return self.head(th.cat(pooled, dim=1))
