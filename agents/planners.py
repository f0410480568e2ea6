"""Classical planners for `DiLongCrowdEnv`, behind one small `Policy` interface.

A policy sees only the observation and the env's configuration constants (speeds, radii, dt,
the predictor's fps), never the env's private state, so a better predictor can help a planner
only through the forecasts in the observation. Every planner computes a desired velocity in the
observation's frame and turns it into an action: for holonomic actions the velocity over
``max_speed``; for unicycle actions (v, omega) through `unicycle_action`.

Frames: with ``observation.frame = "world"`` the heading is in the observation and both action
types work. With ``"robot"`` the world heading is not observable, so only unicycle actions
(which are relative to the heading) are supported; `Policy.reset` refuses the holonomic case.

With path guidance (`dilong_env.guidance`) the observed goal is a waypoint on the path; every
planner then aims along the waypoint's direction as far as the path's remaining length.

- `GoalPolicy` ("goal"): straight to the goal at the preferred speed.
- `SocialForcePolicy` ("social-force"): the robot as one more walker of the social-force model.
- `ForecastMPCPolicy` ("forecast-mpc"): sampling MPC over constant-velocity commands, scored
  against the forecast samples in the observation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dilong_env.observations import observation_shapes
from dilong_env.world import WorldConfig
from predictors.data.scene import AGENT_CLASSES
from predictors.social_force import (
    SocialForceConfig,
    agent_repulsion,
    clamp_speed,
    desired_force,
    obstacle_repulsion,
)

_EPS = 1e-9


@runtime_checkable
class Policy(Protocol):
    """A navigation policy: ``reset`` after each ``env.reset``, then ``act`` on each observation."""

    name: str

    def reset(self, env: Any) -> None:
        """Prepare for a new episode (read config constants and the observation layout)."""
        ...

    def act(self, obs: dict, env: Any) -> np.ndarray:
        """The action for this observation."""
        ...


# --------------------------------------------------------------------------- shared helpers
def wrap_angle(angle: float) -> float:
    """``angle`` (rad) wrapped to [-pi, pi)."""
    return float((angle + math.pi) % (2.0 * math.pi) - math.pi)


def unicycle_action(
    desired_velocity: np.ndarray,
    heading: float,
    max_speed: float,
    max_angular_speed: float,
    dt: float,
    allow_reverse: bool = False,
) -> np.ndarray:
    """Normalised unicycle action (v, omega) that best follows a desired velocity (m/s) in one step.

    The env turns first (heading += omega dt) and then drives along the new heading, so omega
    closes as much of the heading error as the turn rate allows, and the forward speed is the
    desired speed projected on the heading after that turn. With ``allow_reverse`` a target behind
    the robot is followed backwards.
    """
    v = np.asarray(desired_velocity, dtype=np.float64)
    speed = float(math.hypot(v[0], v[1]))
    if speed < 1e-6:
        return np.zeros(2, np.float32)
    err = wrap_angle(math.atan2(v[1], v[0]) - heading)
    sign = 1.0
    if allow_reverse and abs(err) > 0.5 * math.pi:
        err, sign = wrap_angle(err - math.pi), -1.0
    turn = float(np.clip(err, -max_angular_speed * dt, max_angular_speed * dt))
    forward = sign * min(speed, max_speed) * max(0.0, math.cos(err - turn))
    return np.array([forward / max_speed, turn / (max_angular_speed * dt)], np.float32).clip(-1.0, 1.0)


def holonomic_action(desired_velocity: np.ndarray, max_speed: float) -> np.ndarray:
    """Normalised holonomic action for a desired world velocity (m/s), its norm capped at 1."""
    a = np.asarray(desired_velocity, dtype=np.float64) / max_speed
    n = float(math.hypot(a[0], a[1]))
    if n > 1.0:
        a = a / n
    return a.astype(np.float32).clip(-1.0, 1.0)


@dataclass
class _View:
    """An observation unflattened into named arrays (observation frame, metres, m/s)."""

    goal: np.ndarray  # (2,) goal offset
    velocity: np.ndarray  # (2,) robot velocity
    heading: float  # rad, in the observation frame (0 in the robot frame)
    positions: np.ndarray  # (n, 2) offsets of the real (unmasked) agents
    velocities: np.ndarray  # (n, 2)
    radii: np.ndarray  # (n,) m, from the class one-hot
    forecast: np.ndarray | None  # (n, S, H, 2) offsets from the robot, or None
    weights: np.ndarray | None  # (n, S)
    ranges: np.ndarray | None = None  # (R,) range scan to static obstacles, m from the robot's surface


class _BasePolicy:
    """Reads the config constants once per episode and maps desired velocities to actions."""

    name = "base"

    def __init__(self) -> None:
        self._shapes: dict[str, tuple[int, ...]] = {}

    def reset(self, env: Any) -> None:
        """Read the config constants and the observation layout of ``env``."""
        cfg = env.config
        self._shapes = observation_shapes(cfg["observation"])
        self._action_cfg = cfg["action"]
        self.max_speed = float(cfg["action"]["max_speed"])
        self.preferred_speed = min(float(cfg["robot"]["preferred_speed"]), self.max_speed)
        self.robot_radius = float(cfg["robot"]["radius"])
        self._ray_range = float(cfg["observation"]["ray_range"])
        self.dt = float(env.dt)
        self.fps = float(env.predictor.fps) if getattr(env, "predictor", None) is not None else None
        radii = WorldConfig().agent_radii
        self._class_radii = np.array([radii.get(c, 0.3) for c in AGENT_CLASSES], np.float64)

    def _view(self, obs: dict) -> _View:
        if not self._shapes:
            raise RuntimeError(f"{self.name}: call reset(env) after env.reset() before act()")
        robot = np.asarray(obs["robot"], np.float64)
        agents = np.asarray(obs["agents"], np.float64).reshape(self._shapes["agents"])
        real = np.asarray(obs["agents_mask"]).reshape(-1) > 0.5
        agents = agents[real]
        forecast = weights = None
        if "forecast" in obs:
            forecast = np.asarray(obs["forecast"], np.float64).reshape(self._shapes["forecast"])[real]
            weights = np.asarray(obs["forecast_weights"], np.float64).reshape(
                self._shapes["forecast_weights"]
            )[real]
        classes = np.argmax(agents[:, 4:], axis=1) if len(agents) else np.zeros(0, np.int64)
        goal = robot[0:2]
        near = math.hypot(goal[0], goal[1])
        if robot[2] > near + 1e-3 and near > _EPS:
            # path guidance: the offset is a waypoint and robot[2] the path left, so the planner
            # aims as far as the goal along the waypoint's direction (no slowing down at it, no
            # rollout that stops counting where the waypoint is reached)
            goal = goal * (robot[2] / near)
        return _View(
            goal=goal,
            velocity=robot[3:5],
            heading=math.atan2(robot[6], robot[5]),
            positions=agents[:, 0:2],
            velocities=agents[:, 2:4],
            radii=self._class_radii[classes],
            forecast=forecast,
            weights=weights,
            ranges=np.asarray(obs["obstacles"], np.float64) if "obstacles" in obs else None,
        )

    def _scan_points(self, ranges: np.ndarray | None, nearest_only: bool = False) -> np.ndarray:
        """(P, 2) obstacle surface points the range scan hit, in the observation frame (m).

        ``nearest_only`` keeps the rays that are local minima of the range (circularly, misses
        counted as infinitely far): one point per obstacle face, its point nearest the robot, as
        Helbing's wall force takes it. Otherwise every ray that hit gives a point.
        """
        if ranges is None or len(ranges) == 0:
            return np.zeros((0, 2))
        n = len(ranges)
        r = np.where(ranges < self._ray_range - 1e-6, ranges, np.inf)
        keep = np.isfinite(r)
        if nearest_only:
            # strict on one side, so a flat run of equal ranges keeps only its first ray
            keep &= ((r < np.roll(r, 1)) & (r <= np.roll(r, -1))) | (n == 1)
        ang = np.flatnonzero(keep) * (2 * np.pi / n)
        return (r[keep] + self.robot_radius)[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)

    def _goal_velocity(self, goal: np.ndarray, slow_radius: float = 1.0) -> np.ndarray:
        """Preferred speed toward the goal, scaled down linearly inside ``slow_radius`` metres."""
        d = float(math.hypot(goal[0], goal[1]))
        if d < _EPS:
            return np.zeros(2)
        return goal / d * self.preferred_speed * min(1.0, d / slow_radius)

    def _action(self, velocity: np.ndarray, view: _View) -> np.ndarray:
        """The action realising a desired velocity given in the observation frame."""
        a = self._action_cfg
        if a["type"] == "holonomic":
            return holonomic_action(velocity, self.max_speed)
        return unicycle_action(
            velocity, view.heading, self.max_speed, a["max_angular_speed"], self.dt, a["allow_reverse"]
        )


# --------------------------------------------------------------------------- goal
class GoalPolicy(_BasePolicy):
    """Straight to the goal at the preferred speed, slowing down inside 1 m of it; ignores everyone."""

    name = "goal"

    def __init__(self, slow_radius: float = 1.0):
        super().__init__()
        self.slow_radius = slow_radius

    def act(self, obs: dict, env: Any) -> np.ndarray:
        """Drive toward the goal."""
        view = self._view(obs)
        return self._action(self._goal_velocity(view.goal, self.slow_radius), view)


# --------------------------------------------------------------------------- social force
#: The robot's social-force parameters: the walkers' defaults, but with twice the wall force's
#: decay length (0.4 m), which the env needs, since any wall contact ends the episode (measured:
#: 18 of plaza-5's 20 episodes reached against 16 at 0.2 m, and 30 of sdd-test-random's 60 against 28).
ROBOT_SOCIAL_FORCE = SocialForceConfig(wall_range=0.4)


class SocialForcePolicy(_BasePolicy):
    """The robot as a social-force walker among the observed agents (who do not react to it here).

    The robot sits at the origin of the observation frame with its observed velocity; the observed
    agents push it with the anticipatory, anisotropic repulsion of `predictors.social_force`, and
    walls and static obstacles with its wall force, from the range scan's nearest point of each
    obstacle face (`_scan_points`). The output is the model's velocity after one Euler step of
    ``env.dt``, capped at max_speed.
    """

    name = "social-force"

    def __init__(self, config: SocialForceConfig | None = None, slow_radius: float = 1.0):
        super().__init__()
        self.sf_config = config
        self.slow_radius = slow_radius

    def reset(self, env: Any) -> None:
        """Read config constants; the model's body radius and speed default to the robot's."""
        super().reset(env)
        base = self.sf_config or ROBOT_SOCIAL_FORCE
        self._cfg = dataclasses.replace(base, radius=self.robot_radius, desired_speed=self.preferred_speed)

    def desired_velocity(self, view: _View) -> np.ndarray:
        """(2,) m/s in the observation frame."""
        cfg = self._cfg
        pos = np.vstack([np.zeros((1, 2)), view.positions])
        vel = np.vstack([view.velocity[None], view.velocities])
        radii = np.concatenate([[self.robot_radius], view.radii])
        goal_speed = float(np.hypot(*self._goal_velocity(view.goal, self.slow_radius)))
        force = desired_force(pos[:1], vel[:1], view.goal[None], goal_speed, cfg)[0]
        if len(view.positions):
            mask = np.zeros((len(pos), len(pos)), bool)
            mask[0, 1:] = True  # only the others act on the robot; their mutual forces are irrelevant
            force = force + agent_repulsion(pos, vel, radii, cfg, mask)[0]
        walls = self._scan_points(view.ranges, nearest_only=True)
        if len(walls):
            force = force + obstacle_repulsion(pos[:1], walls[:, None].repeat(2, axis=1), cfg)[0]
        return clamp_speed((view.velocity + self.dt * force)[None], self.max_speed)[0]

    def act(self, obs: dict, env: Any) -> np.ndarray:
        """Follow the social-force velocity."""
        view = self._view(obs)
        return self._action(self.desired_velocity(view), view)


# --------------------------------------------------------------------------- forecast MPC
@dataclass(frozen=True)
class ForecastMPCConfig:
    """Parameters of `ForecastMPCPolicy` (metres, seconds, m/s; weights are unitless).

    Score of a candidate command c (higher is better)::

        progress(c) - w_collision * max_m [exp(-t_m / discount_s) * P_collide(c, t_m)]
                    - w_effort * |c - v_robot| / max_speed

    ``progress`` is the goal-distance reduction achieved within ``progress_horizon_s`` (the best
    point of the rollout, so slowing into the goal is not penalised), over preferred speed times
    that horizon (1 = straight at the preferred speed). ``P_collide`` is the probability that the
    robot at its rolled-out position at t_m overlaps any agent: per agent the weighted share of its
    forecast samples within robot radius + agent radius + ``margin``, combined over agents as
    independent events.
    """

    n_headings: int = 16  # headings evenly spaced, starting at the goal direction
    speed_fractions: tuple[float, ...] = (0.35, 0.7, 1.0)  # of the preferred speed
    horizon_s: float | None = 6.0  # rollout length; None = the whole observed forecast
    step_s: float | None = 0.4  # rollout resolution (forecasts are interpolated); None = forecast steps
    progress_horizon_s: float = 2.0
    w_collision: float = 10.0
    discount_s: float = 3.0  # collision risk at t is weighted by exp(-t / discount_s)
    margin: float = 0.25  # extra clearance added to the radii
    w_effort: float = 0.05
    #: Age (s) of the observed forecast; None = estimated from the observation (see the policy).
    forecast_age: float | None = None
    slow_radius: float = 1.0  # the goal candidate slows down linearly inside this distance
    model_acceleration: bool = True  # roll the robot out with the env's acceleration limit
    #: Up to this time the risk is also taken from the observed velocities (constant velocity): the
    #: larger of the two per agent and step. 0 = forecasts only.
    kinematic_horizon_s: float = 1.0
    #: Penalty for a rollout that runs into a static obstacle seen by the range scan (discounted
    #: like the collision risk); the scan's ray nearest each rollout point's bearing decides.
    w_obstacle: float = 10.0
    obstacle_margin: float = 0.1  # m kept from static obstacles


class ForecastMPCPolicy(_BasePolicy):
    """Sampling MPC: constant-velocity commands rolled out against the observed forecast samples.

    Candidates are ``n_headings`` x ``speed_fractions`` velocities (headings measured from the goal
    direction, so straight-to-goal is always among them), standing still, and the goal velocity
    slowed near the goal. Each is rolled out from the robot's velocity under the acceleration
    limit and scored as `ForecastMPCConfig` documents; the best one is the command. Everything
    is vectorised over candidates x agents x samples x steps. The rollout is holonomic; with
    unicycle actions the command is followed through `unicycle_action`, turning first. Risk
    after a rollout reaches the goal radius is ignored: the episode would have ended there.

    By default the rollout covers 6 s at 0.4 s steps rather than the whole forecast at its own
    steps (``horizon_s=None, step_s=None``): at 1 fps a walker crossing at 2.5 m/s relative speed
    moves more than a collision diameter between two forecast steps, and a constant command
    held for 30 s says little about a plan that is redone every 0.2 s.

    Forecast timing (an approximation): the observation holds the latest forecast, made at the last
    forecast grid time (up to ``forecast.interval`` = 1 s ago by default), whose step j is the
    position at that time + (j + 1) / fps, but the observation does not say how old it is. Unless
    ``forecast_age`` is given, the age ``a`` is estimated from the observation: for agents moving
    at a steady velocity v, the first forecast step minus the current offset is about
    v (1 / fps - a), so ``a = 1/fps - sum(v . (f_0 - p)) / sum |v|^2`` over the observed agents
    (clipped to [0, max(1/fps, forecast.interval)]; 0.5/fps when nobody moves). Step j is then
    placed at t = (j + 1)/fps - a from now, and the agent's current position at t = 0; positions in
    between are linearly interpolated and past the last step held. An agent without a usable
    forecast (no forecast keys in the observation, or all-zero weights) is extrapolated at its
    observed constant velocity. The error of this timing is what ``kinematic_horizon_s`` hedges:
    for the first second the observed velocities, which are current, also count.
    """

    name = "forecast-mpc"

    def __init__(self, config: ForecastMPCConfig | None = None, **overrides: Any):
        super().__init__()
        self.cfg = dataclasses.replace(config or ForecastMPCConfig(), **overrides)
        #: Diagnostics of the last act(): chosen candidate, its score and collision risk, forecast age.
        self.last: dict[str, float] = {}

    def reset(self, env: Any) -> None:
        """Read config constants and build the unit candidate directions."""
        super().reset(env)
        self.max_accel = float(env.config["action"]["max_acceleration"])
        self.forecast_interval = float(env.config["forecast"]["interval"])
        self.goal_radius = float(env.config["episode"]["goal_radius"])
        cfg = self.cfg
        angles = 2.0 * np.pi * np.arange(cfg.n_headings) / cfg.n_headings
        self._unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # relative to the goal direction
        self._speeds = np.asarray(cfg.speed_fractions, np.float64) * self.preferred_speed

    # ----------------------------------------------------------------- pieces
    def candidates(self, goal: np.ndarray) -> np.ndarray:
        """(K, 2) candidate velocities (m/s): headings x speeds, stop, goal velocity (slowed near it)."""
        d = float(math.hypot(goal[0], goal[1]))
        base = math.atan2(goal[1], goal[0]) if d > _EPS else 0.0
        c, s = math.cos(base), math.sin(base)
        dirs = self._unit @ np.array([[c, s], [-s, c]])
        grid = (self._speeds[:, None, None] * dirs[None]).reshape(-1, 2)
        return np.vstack([grid, np.zeros((1, 2)), self._goal_velocity(goal, self.cfg.slow_radius)[None]])

    def rollout(self, cands: np.ndarray, v0: np.ndarray, times: np.ndarray) -> np.ndarray:
        """(K, M, 2) robot offsets at ``times`` (M,) s, reaching each command at max acceleration."""
        t = times[None, :, None]
        if not self.cfg.model_acceleration:
            return cands[:, None, :] * t
        dv = cands - v0
        ramp = np.hypot(dv[:, 0], dv[:, 1]) / self.max_accel  # (K,) s to reach the command
        ramp_ = np.maximum(ramp, _EPS)[:, None, None]
        # v(t) = v0 + dv min(t, T) / T; its integral, piecewise:
        during = dv[:, None, :] * (t * t / (2.0 * ramp_))
        after = dv[:, None, :] * (t - ramp_ / 2.0)
        return v0 * t + np.where(t < ramp_, during, after)

    def estimate_forecast_age(self, view: _View, fps: float) -> float:
        """Seconds since the observed forecast was made, from its first step (see the class doc)."""
        if self.cfg.forecast_age is not None:
            return float(self.cfg.forecast_age)
        step = 1.0 / fps
        w = view.weights
        ok = w.sum(axis=1) > _EPS
        if not ok.any():
            return 0.5 * step
        f0 = np.einsum("ns,nsd->nd", w[ok], view.forecast[ok, :, 0]) / w[ok].sum(axis=1)[:, None]
        v = view.velocities[ok]
        vv = float((v * v).sum())
        if vv < 0.05:  # nobody moves (sum |v|^2 under 0.05 m²/s²): the age cannot be read, nor matters much
            return 0.5 * step
        lead = float((v * (f0 - view.positions[ok])).sum()) / vv
        return float(np.clip(step - lead, 0.0, max(step, self.forecast_interval)))

    def agent_futures(self, view: _View, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(n, S, M, 2) agent offsets at ``times``, (n, S) weights, and the forecast age used."""
        n = len(view.positions)
        cv = view.positions[:, None, None, :] + view.velocities[:, None, None, :] * times[None, None, :, None]
        if view.forecast is None or self.fps is None or n == 0:
            return cv, np.ones((n, 1)), 0.0
        fc, w = view.forecast, view.weights
        s, h = fc.shape[1], fc.shape[2]
        age = self.estimate_forecast_age(view, self.fps)
        knots = np.concatenate([[0.0], np.maximum(np.arange(1, h + 1) / self.fps - age, 0.0)])
        knots = np.maximum.accumulate(knots + np.arange(h + 1) * 1e-9)  # strictly increasing
        hi = np.clip(np.searchsorted(knots, times, side="right"), 1, h)
        lo = hi - 1
        frac = np.clip((times - knots[lo]) / (knots[hi] - knots[lo]), 0.0, 1.0)
        # the same knots for every agent: interpolation is one (M, H + 1) matrix over [now, steps]
        interp = np.zeros((len(times), h + 1))
        rows = np.arange(len(times))
        interp[rows, lo] = 1.0 - frac
        interp[rows, hi] += frac
        out = np.matmul(interp[:, 1:], fc) + interp[:, 0, None] * view.positions[:, None, None, :]
        usable = w.sum(axis=1) > _EPS
        if not usable.all():
            out[~usable] = cv[~usable]
            w = w.copy()
            w[~usable] = 1.0 / s
        return out, w / w.sum(axis=1, keepdims=True), age

    def _times(self) -> np.ndarray:
        cfg = self.cfg
        h = self._shapes.get("forecast", (0, 0, 0))[2] if "forecast" in self._shapes else 0
        fps = self.fps or 1.0
        horizon = cfg.horizon_s if cfg.horizon_s is not None else (h / fps if h else 6.0)
        step = cfg.step_s if cfg.step_s is not None else 1.0 / fps
        return np.arange(1, round(horizon / step) + 1) * step

    def scores(self, view: _View) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(candidates (K, 2), scores (K,), discounted collision risk (K,), forecast age)."""
        cfg = self.cfg
        times = self._times()
        cands = self.candidates(view.goal)
        robot = self.rollout(cands, view.velocity, times)  # (K, M, 2)
        d0 = float(np.hypot(*view.goal))
        in_progress = times <= cfg.progress_horizon_s + 1e-9
        in_progress[0] = True
        to_goal = np.hypot(*(view.goal - robot[:, in_progress]).transpose(2, 0, 1))  # (K, Mp)
        progress = (d0 - to_goal.min(axis=1)) / (self.preferred_speed * cfg.progress_horizon_s)
        # the episode ends where a rollout reaches the goal: what lies beyond (a wall behind a goal
        # at a doorway, someone passing behind it) must not count against getting there
        at_goal = np.hypot(*(view.goal - robot).transpose(2, 0, 1)) < self.goal_radius  # (K, M)
        alive = np.ones_like(at_goal)  # the step that reaches the goal still counts: contacts there do
        alive[:, 1:] = ~np.logical_or.accumulate(at_goal, axis=1)[:, :-1]
        risk = np.zeros(len(cands))
        age = 0.0
        if len(view.positions):
            futures, w, age = self.agent_futures(view, times)  # (n, S, M, 2), (n, S)
            reach = ((self.robot_radius + view.radii + cfg.margin) ** 2).astype(np.float32)  # (n,)
            p_agent = _hit_probability(robot, futures, w, reach)  # (K, n, M)
            near = times <= cfg.kinematic_horizon_s + 1e-9
            if view.forecast is not None and near.any():
                # the forecast may be a second old; over the next moments the observed velocity is fresher
                cv = view.positions[:, None, :] + view.velocities[:, None, :] * times[None, near, None]
                p_cv = _hit_probability(robot[:, near], cv[:, None], np.ones((len(cv), 1)), reach)
                p_agent[:, :, near] = np.maximum(p_agent[:, :, near], p_cv)
            p_any = 1.0 - np.prod(1.0 - np.minimum(p_agent, 1.0), axis=1)  # (K, M)
            risk = (p_any * alive * np.exp(-times / cfg.discount_s)[None]).max(axis=1)
        effort = np.hypot(*(cands - view.velocity).T) / self.max_speed
        blocked = self._obstacle_risk(robot, times, view.ranges, alive)
        score = progress - cfg.w_collision * risk - cfg.w_obstacle * blocked - cfg.w_effort * effort
        return cands, score, risk, age

    def _obstacle_risk(
        self, robot: np.ndarray, times: np.ndarray, ranges: np.ndarray | None, alive: np.ndarray | None = None
    ) -> np.ndarray:
        """(K,) discounted indicator that a rollout (K, M, 2) touches a scanned obstacle point.

        Each ray that hit something gives one obstacle surface point; the robot's rolled-out
        centre must keep its radius plus ``obstacle_margin`` from all of them. Rollout points
        where ``alive`` (K, M) is False (the goal was reached before) do not count.
        """
        pts = self._scan_points(ranges)
        if len(pts) == 0:
            return np.zeros(len(robot))
        d2 = ((robot[:, :, None, :] - pts[None, None]) ** 2).sum(axis=-1).min(axis=2)  # (K, M)
        hit = d2 < (self.robot_radius + self.cfg.obstacle_margin) ** 2
        hit[:, 0] = False  # where the robot is now: touching already is the env's business
        if alive is not None:
            hit &= alive
        return (hit * np.exp(-times / self.cfg.discount_s)[None]).max(axis=1)

    def act(self, obs: dict, env: Any) -> np.ndarray:
        """Execute the best-scoring candidate velocity."""
        view = self._view(obs)
        cands, score, risk, age = self.scores(view)
        k = int(np.argmax(score))
        self.last = {"candidate": k, "score": float(score[k]), "risk": float(risk[k]), "forecast_age": age}
        return self._action(cands[k], view)


def _hit_probability(
    robot: np.ndarray, futures: np.ndarray, weights: np.ndarray, reach2: np.ndarray
) -> np.ndarray:
    """(K, n, M) weighted share of samples within reach: robot (K, M, 2), futures (n, S, M, 2).

    ``reach2`` (n,) is the squared contact distance. Computed per component in float32 with a
    matmul over samples: this (K, n, S, M) block is the planner's hot path.
    """
    rx = np.ascontiguousarray(robot[..., 0], np.float32)[:, None, None, :]
    ry = np.ascontiguousarray(robot[..., 1], np.float32)[:, None, None, :]
    dx = rx - np.ascontiguousarray(futures[..., 0], np.float32)[None]
    dy = ry - np.ascontiguousarray(futures[..., 1], np.float32)[None]
    np.multiply(dx, dx, out=dx)
    np.multiply(dy, dy, out=dy)
    dx += dy
    hit = (dx < reach2[None, :, None, None]).astype(np.float32)  # (K, n, S, M)
    w = np.asarray(weights, np.float32)[:, :, None]  # (n, S, 1)
    return np.matmul(hit.transpose(0, 1, 3, 2), w)[..., 0].astype(np.float64)


# --------------------------------------------------------------------------- registry
POLICIES: dict[str, Callable[..., Policy]] = {
    GoalPolicy.name: GoalPolicy,
    SocialForcePolicy.name: SocialForcePolicy,
    ForecastMPCPolicy.name: ForecastMPCPolicy,
}


def make_policy(name: str, **kwargs: Any) -> Policy:
    """A planner by name (see `POLICIES`), built with ``kwargs``."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; expected one of {sorted(POLICIES)}")
    return POLICIES[name](**kwargs)
