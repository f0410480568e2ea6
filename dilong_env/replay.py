"""Recorded agents as dense arrays for time queries, and the "reactive" crowd built on them.

Times are seconds of scene time, ``t = frame / scene.fps`` (t = 0 is native frame 0); positions
are metres in the scene's world frame (x right, y down). Between two native frames a position is
the linear interpolation of the two recorded ones and the velocity is their difference times the
fps (on a recorded frame: to the next frame, else from the previous one, else zero). An agent is
present at ``t`` only when it is recorded at both bracketing frames, so frame gaps hide it exactly
as the recording does. A time within ``1e-6`` frames of a native frame is that frame: the
recorded position is returned as is, and the agent needs to be recorded there only.

Memory: `ReplayTracks` holds (F, A, 2) float64 positions and an (F, A) bool mask, F frames
spanning the scene's frame range and A tracks: 17 bytes per frame and agent. The largest shared
SDD videos are gates/video2 (9,006 frames x 125 agents: 19 MB) and nexus/video10 (11,472 x 67:
13 MB). `ReactiveCrowd` adds a gap-bridged (F, P) complex copy for its P pedestrians
(gates/video2: 56 pedestrians, 8 MB).

Inside, points are complex numbers ``x + iy`` and look-ups use flat indices into arrays padded
with two absent frames at each end: numpy's per-call overhead, not the arithmetic, is what a
step costs at these sizes, and this keeps the number of calls down.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from predictors.data.scene import PEDESTRIAN, Scene
from predictors.social_force import (
    SocialForceConfig,
    agent_repulsion,
    clamp_speed,
    desired_force,
    obstacle_repulsion,
)

#: Times within this many native frames of a frame are snapped to it (float round-off of f / fps).
_SNAP = 1e-6
#: Absent frames padded before and after the recording, so neighbour look-ups never leave the array.
_PAD = 2
#: Progress along a recorded path picks the latest point within this distance (m) of the closest.
_PROGRESS_TIE_M = 0.01
#: Floor (s) of the time a deviating pedestrian gives itself to reach its goal point.
_MIN_ARRIVAL_S = 0.5
_NAN_Z = complex(np.nan, np.nan)


def _xy(z: np.ndarray) -> np.ndarray:
    """Complex points (...) -> float (..., 2), a view when ``z`` is contiguous."""
    z = np.ascontiguousarray(z, dtype=np.complex128)
    return z.view(np.float64).reshape(*z.shape, 2)


def _z(xy: np.ndarray) -> np.ndarray:
    """Float points (..., 2) -> complex (...)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    return xy.view(np.complex128).reshape(xy.shape[:-1])


class ReplayTracks:
    """A scene's recorded agents on the native frame grid: ``positions`` (F, A, 2) m, ``present`` (F, A).

    Row ``k`` is native frame ``frame0 + k``; ``positions`` is NaN where an agent is not recorded
    (both arrays are read-only). Query results (`state`, `positions_at`, `history`, `sample`) are
    0.0 where invalid. ``labels`` selects the agent classes kept (all by default).
    """

    def __init__(self, scene: Scene, labels: Sequence[str] | None = None):
        tracks = list(scene.tracks) if labels is None else scene.tracks_of(labels)
        tracks = [t for t in tracks if len(t)]
        self.scene_id: str = scene.scene_id
        self.fps: float = float(scene.fps)
        if tracks:
            frame0 = min(int(t.frames[0]) for t in tracks)
            frame1 = max(int(t.frames[-1]) for t in tracks)
        else:
            frame0, frame1 = 0, -1
        self.frame0: int = frame0
        n_frames, n_agents = frame1 - frame0 + 1, len(tracks)
        self._zpad = np.full((n_frames + 2 * _PAD, n_agents), _NAN_Z)
        self._ppad = np.zeros((n_frames + 2 * _PAD, n_agents), dtype=bool)
        for i, track in enumerate(tracks):
            rows = np.asarray(track.frames, dtype=np.int64) - frame0 + _PAD
            self._zpad[rows, i] = _z(track.positions)
            self._ppad[rows, i] = True
        self._zflat = self._zpad.reshape(-1)
        self._pflat = self._ppad.reshape(-1)
        self.positions: np.ndarray = _xy(self._zpad)[_PAD : _PAD + n_frames]
        self.present: np.ndarray = self._ppad[_PAD : _PAD + n_frames]
        self.positions.flags.writeable = False
        self.present.flags.writeable = False
        self.agent_ids: np.ndarray = np.array([t.agent_id for t in tracks], dtype=np.int64)
        self.labels: np.ndarray = np.array([t.label for t in tracks], dtype=str)
        first = np.array([t.frames[0] for t in tracks], dtype=np.float64)
        last = np.array([t.frames[-1] for t in tracks], dtype=np.float64)
        #: (A, 2) first and last recorded time of each agent, s (frame gaps in between included).
        self.spans: np.ndarray = np.stack([first, last], axis=1).reshape(-1, 2) / self.fps
        self.t_start: float = frame0 / self.fps
        self.t_end: float = frame1 / self.fps
        self._index = {int(a): i for i, a in reversed(list(enumerate(self.agent_ids)))}

    @property
    def num_agents(self) -> int:
        """Number of agents (tracks), A."""
        return int(self.agent_ids.shape[0])

    @property
    def num_frames(self) -> int:
        """Number of native frames, F."""
        return int(self.present.shape[0])

    def span(self, i: int) -> tuple[float, float]:
        """(first, last) recorded time of agent index ``i``, s."""
        return float(self.spans[i, 0]), float(self.spans[i, 1])

    def index_of(self, agent_id: int) -> int:
        """Agent index of a recorded ``agent_id`` (the first track with it); KeyError if absent."""
        try:
            return self._index[int(agent_id)]
        except KeyError:
            raise KeyError(f"{self.scene_id}: no agent with id {agent_id}") from None

    def sample_z(
        self, idx: np.ndarray, times: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`sample` with complex points ``x + iy``: (pos (...), vel (...), valid (...)), broadcast."""
        idx = np.asarray(idx, dtype=np.int64)
        u = np.asarray(times, dtype=np.float64) * self.fps - self.frame0
        # Clamped to one frame beyond each end, which the padding makes absent.
        u = np.minimum(np.maximum(u, -1.0), float(self.num_frames))
        k = np.floor(u + _SNAP)
        w = u - k
        exact = w < _SNAP
        w = np.where(exact, 0.0, w)
        a = self.num_agents
        at0 = (k.astype(np.int64) + _PAD) * a + idx
        p0 = self._pflat.take(at0)
        p1 = self._pflat.take(at0 + a)
        pp = self._pflat.take(at0 - a)
        z0 = self._zflat.take(at0)
        has_next = p0 & p1
        valid = p0 & (exact | p1)
        forward = np.where(has_next, self._zflat.take(at0 + a) - z0, 0.0)
        backward = np.where(p0 & pp, z0 - self._zflat.take(at0 - a), 0.0)
        pos = np.where(valid, z0 + w * forward, 0.0)
        vel = np.where(valid, np.where(has_next, forward, backward) * self.fps, 0.0)
        return pos, vel, valid

    def sample(self, idx: np.ndarray, times: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Recorded (pos (..., 2) m, vel (..., 2) m/s, valid (...)) of ``idx`` at ``times``, broadcast."""
        pos, vel, valid = self.sample_z(idx, times)
        return _xy(pos), _xy(vel), valid

    def state(self, t: float, exclude: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(agent indices (n,), positions (n, 2) m, velocities (n, 2) m/s) of the agents present at ``t``."""
        u = float(t) * self.fps - self.frame0
        k = math.floor(u + _SNAP)
        exact = u - k < _SNAP
        if not 0 <= k < self.num_frames:
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))
        r = k + _PAD
        here, nxt = self._ppad[r], self._ppad[r + 1]
        mask = here if exact else here & nxt
        if exclude is not None:
            mask = mask.copy()
            mask[exclude] = False
        idx = np.flatnonzero(mask)
        z0 = self._zpad[r].take(idx)
        if exact:
            has_next = nxt.take(idx)
            forward = np.where(has_next, self._zpad[r + 1].take(idx) - z0, 0.0)
            backward = np.where(self._ppad[r - 1].take(idx), z0 - self._zpad[r - 1].take(idx), 0.0)
            return idx, _xy(z0), _xy(np.where(has_next, forward, backward) * self.fps)
        forward = self._zpad[r + 1].take(idx) - z0
        return idx, _xy(z0 + (u - k) * forward), _xy(forward * self.fps)

    def positions_at(self, idx: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pos (n, K, 2) m, valid (n, K)) of agents ``idx`` (n,) at ``times`` (K,) s."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1, 1)
        times = np.asarray(times, dtype=np.float64).reshape(1, -1)
        pos, _, valid = self.sample_z(idx, times)
        return _xy(pos), valid

    def history(self, idx: np.ndarray, t: float, fps: float, length: int) -> tuple[np.ndarray, np.ndarray]:
        """(pos (n, length, 2), valid (n, length)) at ``t - (length - 1 - k) / fps``: oldest first."""
        return self.positions_at(idx, t - (length - 1 - np.arange(length)) / fps)


def kinematic_bodies(
    now: tuple[np.ndarray, np.ndarray, np.ndarray],
    then: tuple[np.ndarray, np.ndarray, np.ndarray],
    dt: float,
    lut: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(idx, pos, vel) of the kinematic bodies that carry replayed agents from ``now`` to ``then``.

    ``now`` and ``then`` are `ReplayTracks.state` at two times ``dt`` apart. Agents present at both
    move at the velocity that takes them from one position to the next within the step; agents
    that appear during the step stand at their first position from its start on. ``lut`` is a
    scratch (A,) int array, all -1, and is left so.
    """
    idx0, pos0, vel0 = now
    idx1, pos1, _ = then
    lut[idx1] = np.arange(len(idx1))
    nxt = lut[idx0]
    lut[idx1] = -1
    body_vel = vel0.copy()
    ok = nxt >= 0
    body_vel[ok] = (pos1[nxt[ok]] - pos0[ok]) / dt
    lut[idx0] = 0
    new = lut[idx1] < 0
    lut[idx0] = -1
    if not new.any():
        return idx0, pos0, body_vel
    return (
        np.concatenate([idx0, idx1[new]]),
        np.concatenate([pos0, pos1[new]]),
        np.concatenate([body_vel, np.zeros((int(new.sum()), 2))]),
    )


@dataclass(frozen=True)
class ReactiveConfig:
    """Reactive mode: when recorded pedestrians leave their recording to avoid the robot, and come back."""

    trigger_distance_m: float = 2.5  # a replayed pedestrian this close to the robot starts deviating
    release_distance_m: float = 4.0  # a deviating pedestrian may rejoin its recording beyond this
    rejoin_tolerance_m: float = 0.3  # ... once this close to its recorded position at its track time
    lookahead_s: float = 2.0  # a deviating pedestrian steers to its recorded position this far ahead
    robot_radius_m: float = 0.3  # the robot's body radius in the social-force interaction
    social_force: SocialForceConfig = field(default_factory=SocialForceConfig)  # its radius: all agents'
    reactive_labels: tuple[str, ...] = (PEDESTRIAN,)  # classes that react; the others replay exactly

    def __post_init__(self) -> None:
        if not 0 < self.trigger_distance_m <= self.release_distance_m:
            raise ValueError(
                f"need 0 < trigger_distance_m <= release_distance_m, got {self.trigger_distance_m} and "
                f"{self.release_distance_m}"
            )
        if self.rejoin_tolerance_m <= 0 or self.lookahead_s <= 0 or self.robot_radius_m < 0:
            raise ValueError(
                "rejoin_tolerance_m and lookahead_s must be positive and robot_radius_m non-negative, got "
                f"{self.rejoin_tolerance_m}, {self.lookahead_s}, {self.robot_radius_m}"
            )


_REPLAY, _DEVIATING, _GONE = 0, 1, 2


class ReactiveCrowd:
    """Recorded pedestrians that step off their recording to avoid the robot and rejoin it later.

    Each reactive pedestrian ``i`` has a track time ``tau_i``, the time of its recording it is
    living (initially the scene time). Replayed, it is at its recording at ``tau_i = t - lag_i``.
    Within ``trigger_distance_m`` of the robot it deviates: the social-force model steers it toward
    its recording at ``tau_i + lookahead_s``, at the speed that gets it there when the recording
    does (near its track's end at least the recorded pace; at most ``max_speed_factor`` times the
    larger of the recorded and the default walking speed), repelled by the robot (an extra agent
    of radius ``robot_radius_m``), every other present agent and the wall segments. ``tau_i`` then
    advances to the latest point of its recorded path in ``[tau_i, tau_i + lookahead_s]`` within
    1 cm of the closest one, never faster than the scene time, so a lag never shrinks. Beyond
    ``release_distance_m`` from the robot and within ``rejoin_tolerance_m`` of its recording at
    ``tau_i`` (where recorded) it rejoins replay, jumping onto the recording (at most the
    tolerance) with its lag kept. It disappears when ``tau_i`` passes its last recorded time
    (deviating: reaches it). A deviating pedestrian's path bridges the recording's frame gaps
    linearly. Other classes, and pedestrians the robot never comes near, replay exactly.
    Deterministic; the social-force model can hold a pedestrian back indefinitely where the robot
    blocks a passage or parks on a recorded stopping place (its lag grows meanwhile).
    """

    def __init__(self, replay: ReplayTracks, config: ReactiveConfig, segments: np.ndarray | None = None):
        self.replay = replay
        self.config = config
        seg = np.zeros((0, 2, 2)) if segments is None else np.asarray(segments, dtype=np.float64)
        self.segments: np.ndarray = seg.reshape(-1, 2, 2)
        lo, hi = self.segments.min(axis=1), self.segments.max(axis=1)
        reach = config.social_force.radius + 10 * config.social_force.wall_range
        self._seg_centre = _z((lo + hi) / 2)
        self._seg_half = _z((hi - lo) / 2 + reach)
        reactive = np.isin(replay.labels, np.asarray(config.reactive_labels, dtype=str))
        self._peds = np.flatnonzero(reactive)  # agent index of each reactive pedestrian j
        self._first = replay.spans[self._peds, 0]
        self._last = replay.spans[self._peds, 1]
        self._path = self._bridged_paths().reshape(-1)
        fps = replay.fps
        self._n_seg = math.ceil(config.lookahead_s * fps) + 1
        self._grid = np.arange(self._n_seg + 1, dtype=np.float64)
        p, n = self._peds.size, replay.num_agents
        self.t = 0.0
        self._mode = np.zeros(p, np.int8)
        self._tau = np.zeros(p)
        self._perturbed = np.zeros(p, dtype=bool)
        self._lag = np.zeros(n)  # per agent, s; zero for the classes that do not react
        self._replayed = np.zeros(n, dtype=bool)
        self._pos = np.zeros(n, np.complex128)
        self._vel = np.zeros(n, np.complex128)
        self._visible = np.zeros(n, dtype=bool)
        self._disp_sum = 0.0
        self._disp_max = 0.0
        self._disp_count = 0

    def _bridged_paths(self) -> np.ndarray:
        """(F + 2 pad, P) complex recorded positions with frame gaps bridged linearly, NaN outside spans."""
        rp = self.replay
        path = rp._zpad[:, self._peds].copy()
        present = rp._ppad[:, self._peds]
        for j in range(self._peds.size):
            have = np.flatnonzero(present[:, j])
            if have.size and have.size != have[-1] - have[0] + 1:
                rows = np.arange(have[0], have[-1] + 1)
                path[rows, j] = np.interp(rows, have, path[have, j].real) + 1j * np.interp(
                    rows, have, path[have, j].imag
                )
        return path

    def _path_at(self, j: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Complex bridged recorded positions of pedestrians ``j`` at track times ``tau``, clamped to span."""
        tau = np.minimum(np.maximum(tau, self._first[j]), self._last[j])
        u = tau * self.replay.fps - self.replay.frame0
        k = np.floor(u + _SNAP)
        w = u - k
        p = self._peds.size
        at0 = (k.astype(np.int64) + _PAD) * p + j
        z0 = self._path.take(at0)
        # At a span's last frame the next row is NaN, and w is within the snap of 0: take z0 as is.
        return np.where(w > _SNAP, z0 + w * (self._path.take(at0 + p) - z0), z0)

    # ----------------------------------------------------------------- episode
    def reset(self, t: float, exclude: int | None = None) -> None:
        """Start an episode at scene time ``t``, all agents on their recording but ``exclude`` (left out)."""
        self.t = float(t)
        self._mode[:] = _REPLAY
        self._tau[:] = self.t
        self._perturbed[:] = False
        self._lag[:] = 0.0
        self._replayed[:] = True
        self._visible[:] = False
        if exclude is not None:
            self._replayed[exclude] = False
            self._mode[self._peds == exclude] = _GONE
        self._disp_sum, self._disp_max, self._disp_count = 0.0, 0.0, 0
        self._sample_replayed()

    def _sample_replayed(self) -> None:
        """Replayed agents at their recording, pedestrians at their track times ``t - lag``."""
        idx = np.flatnonzero(self._replayed)
        pos, vel, valid = self.replay.sample_z(idx, self.t - self._lag.take(idx))
        self._pos[idx], self._vel[idx], self._visible[idx] = pos, vel, valid

    def step(self, t_new: float, dt: float, robot_position: np.ndarray, robot_velocity: np.ndarray) -> None:
        """Advance to scene time ``t_new`` in equal substeps of at most ``dt`` s, the robot held as given."""
        elapsed = float(t_new) - self.t
        if elapsed < -1e-9:
            raise ValueError(f"step to t={t_new} goes back from t={self.t}; reset() to restart")
        if elapsed <= 1e-12:
            return
        n_sub = max(1, math.ceil(elapsed / dt - 1e-9))
        h = elapsed / n_sub
        robot = complex(*np.asarray(robot_position, dtype=np.float64).reshape(2))
        robot_vel = complex(*np.asarray(robot_velocity, dtype=np.float64).reshape(2))
        for k in range(n_sub):
            self._advance(float(t_new) if k == n_sub - 1 else self.t + h, h, robot, robot_vel)

    def _advance(self, t_next: float, h: float, robot: complex, robot_vel: complex) -> None:
        cfg = self.config
        dev = np.flatnonzero(self._mode == _DEVIATING)
        if dev.size:
            self._move_deviating(dev, h, t_next, robot, robot_vel)
        self.t = t_next
        self._sample_replayed()
        ended = (self._mode == _REPLAY) & (self.t - self._lag.take(self._peds) > self._last + 1e-9)
        if ended.any():
            self._end(np.flatnonzero(ended))

        if dev.size:
            agents = self._peds[dev]
            self._lag[agents] = self.t - self._tau[dev]
            done = self._tau[dev] >= self._last[dev] - 1e-9
            if done.any():
                self._end(dev[done])
                dev, agents = dev[~done], agents[~done]
            far = np.abs(self._pos[agents] - robot) > cfg.release_distance_m
            if far.any():
                cand, a = dev[far], agents[far]
                pos, vel, valid = self.replay.sample_z(a, self._tau[cand])
                back = valid & (np.abs(self._pos[a] - pos) <= cfg.rejoin_tolerance_m)
                if back.any():
                    self._mode[cand[back]] = _REPLAY
                    self._replayed[a[back]] = True
                    self._pos[a[back]], self._vel[a[back]] = pos[back], vel[back]

        near = (
            (self._mode == _REPLAY)
            & self._visible.take(self._peds)
            & (np.abs(self._pos.take(self._peds) - robot) < cfg.trigger_distance_m)
        )
        if near.any():
            j = np.flatnonzero(near)
            self._mode[j] = _DEVIATING
            self._perturbed[j] = True
            self._replayed[self._peds[j]] = False
            self._tau[j] = self.t - self._lag[self._peds[j]]

    def _end(self, j: np.ndarray) -> None:
        """Pedestrians ``j`` reached the end of their recording: they leave the scene."""
        self._mode[j] = _GONE
        self._replayed[self._peds[j]] = False
        self._visible[self._peds[j]] = False

    def _move_deviating(
        self, dev: np.ndarray, h: float, t_next: float, robot: complex, robot_vel: complex
    ) -> None:
        """One semi-implicit Euler social-force step of the deviating pedestrians, then their progress."""
        cfg, sf = self.config, self.config.social_force
        fps = self.replay.fps
        agents = self._peds[dev]
        tau = self._tau[dev]
        pos, vel = self._pos[agents], self._vel[agents]
        # One path look-up: the polyline of [tau, tau + lookahead] (vertices at tau, the native frames
        # after it and tau + lookahead, repeats harmless; the last is the goal, clamped to the track's
        # end) and, in the extra column, the recording at the new scene time for the statistics.
        u0 = (tau * fps)[:, None]
        u = np.minimum(np.maximum(np.floor(u0) + self._grid, u0), u0 + cfg.lookahead_s * fps)
        times = np.concatenate([u / fps, np.full((dev.size, 1), t_next)], axis=1)
        pts = self._path_at(dev[:, None], times)
        here, goal, rec_now = pts[:, 0], pts[:, -2], pts[:, -1]

        window = np.minimum(self._last[dev] - tau, cfg.lookahead_s)
        recorded_speed = np.abs(goal - here) / np.maximum(window, 1e-9)
        top = sf.max_speed_factor * np.maximum(recorded_speed, sf.desired_speed)
        want = np.abs(goal - pos) / np.maximum(window, _MIN_ARRIVAL_S)
        # Toward the end of its track it keeps at least the recorded pace: slowing down to arrive
        # "on time" would stall it short of the point where it leaves the scene.
        ending = window < cfg.lookahead_s
        want = np.minimum(np.where(ending, np.maximum(want, recorded_speed), want), top)

        # Sources: the deviating pedestrians first, then the other visible agents within the model's
        # cutoff of any of them, then the robot; only the deviating rows of the force are used.
        visible = self._visible.copy()
        visible[agents] = False
        src = np.flatnonzero(visible)
        src = src[(np.abs(self._pos[src][None, :] - pos[:, None]) < sf.interaction_cutoff).any(axis=0)]
        all_pos = np.concatenate([pos, self._pos[src], [robot]])
        all_vel = np.concatenate([vel, self._vel[src], [robot_vel]])
        radii = np.full(all_pos.size, sf.radius)
        radii[-1] = cfg.robot_radius_m
        pos_xy, vel_xy = _xy(pos), _xy(vel)
        force = desired_force(pos_xy, vel_xy, _xy(goal), want, sf)
        force += agent_repulsion(_xy(all_pos), _xy(all_vel), radii, sf)[: dev.size]
        if self._seg_centre.size:
            # Segments whose bounding box is beyond the wall reach of every deviating pedestrian push
            # with less than 5e-4 m/s^2; skipping them saves most of the wall cost in open space.
            off = pos[:, None] - self._seg_centre
            reach = (np.abs(off.real) < self._seg_half.real) & (np.abs(off.imag) < self._seg_half.imag)
            close = reach.any(axis=0)
            if close.any():
                force += obstacle_repulsion(pos_xy, self.segments[close], sf, sf.radius)
        limit = sf.max_speed_factor * np.maximum(want, sf.desired_speed)
        new_vel = _z(clamp_speed(vel_xy + h * force, limit))
        new_pos = pos + h * new_vel
        self._pos[agents], self._vel[agents] = new_pos, new_vel

        # Progress: the latest point of the polyline within 1 cm of the closest to the new position.
        a = pts[:, :-2]
        ab = pts[:, 1:-1] - a
        ap = new_pos[:, None] - a
        s = np.minimum(np.maximum((ap * ab.conj()).real / np.maximum((ab * ab.conj()).real, 1e-18), 0.0), 1.0)
        dist = np.abs(ap - s * ab)
        ok = dist <= dist.min(axis=1, keepdims=True) + _PROGRESS_TIE_M
        best = self._n_seg - 1 - np.argmax(ok[:, ::-1], axis=1)
        rows = np.arange(dev.size)
        t0, t1 = times[rows, best], times[rows, best + 1]
        progress = np.maximum(t0 + s[rows, best] * (t1 - t0), tau)
        self._tau[dev] = np.minimum(progress, tau + h)

        live = (t_next >= self._first[dev]) & (t_next <= self._last[dev])
        if live.any():
            disp = np.abs(new_pos[live] - rec_now[live])
            self._disp_sum += float(disp.sum())
            self._disp_max = max(self._disp_max, float(disp.max()))
            self._disp_count += int(disp.size)

    # ----------------------------------------------------------------- queries
    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(agent indices (n,), positions (n, 2) m, velocities (n, 2) m/s) of the agents present now."""
        idx = np.flatnonzero(self._visible)
        return idx, _xy(self._pos[idx]), _xy(self._vel[idx])

    def deviating(self) -> np.ndarray:
        """Agent indices of the pedestrians currently steered by the social-force model."""
        return self._peds[self._mode == _DEVIATING]

    def lags(self) -> np.ndarray:
        """(A,) lag ``t - tau_i`` of every agent, s (zero for those never perturbed)."""
        return self._lag.copy()

    def perturbation(self) -> dict:
        """This episode's disturbance of the recording: displacement (m), extra time (s), count."""
        count = self._disp_count
        return {
            "mean_displacement_m": self._disp_sum / count if count else 0.0,
            "max_displacement_m": self._disp_max,
            "extra_time_s": float(self._lag[self._peds[self._perturbed]].sum()),
            "n_perturbed": int(self._perturbed.sum()),
        }
