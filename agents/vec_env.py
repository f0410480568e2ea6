"""`BatchedSubprocVecEnv`: many envs in few worker processes, each worker stepping its envs in turn.

SB3's ``SubprocVecEnv`` gives every env its own process: with more envs than cores (what PPO
wants, for decorrelated batches and batched policy inference) the processes mostly wait on each
other and on the pipes. Here ``n_workers`` processes (one a core) each hold a ``DummyVecEnv`` of
their share of the envs: one message per worker and step carries all its envs' actions and
returns their stacked observations. The main process runs the policy on the whole batch.

The semantics are SB3's (auto-reset with ``terminal_observation``, ``TimeLimit.truncated``, seeds
and options used once at the next reset), and env ``i`` is the same env, with the same seed
``seed + i``, as env ``i`` of a ``DummyVecEnv`` over the same functions, so a run is identical
whatever the number of workers.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import (
    CloudpickleWrapper,
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)


def _worker(remote: Any, parent_remote: Any, env_fns: CloudpickleWrapper) -> None:
    parent_remote.close()
    venv = DummyVecEnv(env_fns.var)
    try:
        while True:
            try:
                cmd, data = remote.recv()
            except EOFError:
                break
            if cmd == "step":
                venv.step_async(data)
                remote.send(venv.step_wait())
            elif cmd == "reset":
                venv._seeds, venv._options = list(data[0]), list(data[1])
                obs = venv.reset()
                remote.send((obs, list(venv.reset_infos)))
            elif cmd == "spaces":
                remote.send((venv.observation_space, venv.action_space, venv.render_mode))
            elif cmd == "get_attr":
                remote.send(venv.get_attr(data[0], data[1]))
            elif cmd == "set_attr":
                remote.send(venv.set_attr(data[0], data[1], data[2]))
            elif cmd == "env_method":
                remote.send(venv.env_method(data[0], *data[1], indices=data[2], **data[3]))
            elif cmd == "is_wrapped":
                remote.send(venv.env_is_wrapped(data[0], data[1]))
            elif cmd == "render":
                remote.send(venv.get_images())
            elif cmd == "close":
                break
            else:
                raise NotImplementedError(f"unknown command {cmd!r}")
    except KeyboardInterrupt:
        pass
    finally:
        venv.close()
        remote.close()


class BatchedSubprocVecEnv(VecEnv):
    """``len(env_fns)`` envs over ``n_workers`` processes (env ``i`` in worker ``i * n_workers // n``)."""

    def __init__(
        self, env_fns: list[Callable[[], gym.Env]], n_workers: int, start_method: str = "forkserver"
    ):
        n = len(env_fns)
        if not 1 <= n_workers <= n:
            raise ValueError(f"n_workers must be between 1 and the number of envs ({n}), got {n_workers}")
        # contiguous shares, as even as they come: env i lives in worker owner[i] at slot local[i]
        bounds = np.linspace(0, n, n_workers + 1).round().astype(int)
        self._slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        self._owner = np.repeat(np.arange(n_workers), np.diff(bounds))
        self._local = np.concatenate([np.arange(b - a) for a, b in itertools.pairwise(bounds)])
        ctx = mp.get_context(start_method)
        pipes = [ctx.Pipe() for _ in range(n_workers)]
        self.remotes = [p[0] for p in pipes]
        self.processes = []
        for (remote, work_remote), share in zip(pipes, self._slices, strict=True):
            proc = ctx.Process(
                target=_worker, args=(work_remote, remote, CloudpickleWrapper(env_fns[share])), daemon=True
            )
            proc.start()
            self.processes.append(proc)
            work_remote.close()
        self.waiting = False
        self.closed = False
        self.remotes[0].send(("spaces", None))
        observation_space, action_space, self.render_mode = self.remotes[0].recv()
        super().__init__(n, observation_space, action_space)

    # ----------------------------------------------------------------- stepping
    def step_async(self, actions: np.ndarray) -> None:
        for remote, share in zip(self.remotes, self._slices, strict=True):
            remote.send(("step", actions[share]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        results = [remote.recv() for remote in self.remotes]
        self.waiting = False
        obs = _concat_obs([r[0] for r in results])
        rewards = np.concatenate([r[1] for r in results])
        dones = np.concatenate([r[2] for r in results])
        infos = [info for r in results for info in r[3]]
        return obs, rewards, dones, infos

    def reset(self) -> VecEnvObs:
        for remote, share in zip(self.remotes, self._slices, strict=True):
            remote.send(("reset", (self._seeds[share], self._options[share])))
        results = [remote.recv() for remote in self.remotes]
        self.reset_infos = [info for r in results for info in r[1]]
        self._reset_seeds()
        self._reset_options()
        return _concat_obs([r[0] for r in results])

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for remote in self.remotes:
                remote.recv()
        for remote in self.remotes:
            remote.send(("close", None))
        for proc in self.processes:
            proc.join()
        for remote in self.remotes:
            remote.close()
        self.closed = True

    def get_images(self) -> Sequence[np.ndarray | None]:
        for remote in self.remotes:
            remote.send(("render", None))
        return [img for remote in self.remotes for img in remote.recv()]

    # ----------------------------------------------------------------- attributes and methods
    def _route(self, indices: VecEnvIndices) -> list[tuple[int, list[int]]]:
        """(worker, its local env indices) for global ``indices``, workers in order."""
        chosen = self._get_indices(indices)
        by_worker: dict[int, list[int]] = {}
        for i in chosen:
            by_worker.setdefault(int(self._owner[i]), []).append(int(self._local[i]))
        return sorted(by_worker.items())

    def _ask(self, cmd: str, indices: VecEnvIndices, make: Callable[[list[int]], tuple]) -> list[Any]:
        routes = self._route(indices)
        for w, local in routes:
            self.remotes[w].send((cmd, make(local)))
        return [x for w, _ in routes for x in self.remotes[w].recv()]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._ask("get_attr", indices, lambda local: (attr_name, local))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        routes = self._route(indices)
        for w, local in routes:
            self.remotes[w].send(("set_attr", (attr_name, value, local)))
        for w, _ in routes:
            self.remotes[w].recv()

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        def message(local: list[int]) -> tuple:
            return method_name, method_args, local, method_kwargs

        return self._ask("env_method", indices, message)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._ask("is_wrapped", indices, lambda local: (wrapper_class, local))


def _concat_obs(parts: list[VecEnvObs]) -> VecEnvObs:
    if isinstance(parts[0], dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)
