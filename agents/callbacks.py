"""SB3 callbacks of a training run: manifest-replaying evaluation and a plain tqdm progress bar."""

from __future__ import annotations

import time

from stable_baselines3.common.callbacks import BaseCallback, EvalCallback


class ManifestEvalCallback(EvalCallback):
    """``EvalCallback`` that rewinds the eval manifest before each evaluation and times it."""

    eval_seconds: float = 0.0

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return super()._on_step()
        self.eval_env.env_method("rewind")
        start = time.perf_counter()
        result = super()._on_step()
        self.eval_seconds += time.perf_counter() - start
        return result


class TqdmCallback(BaseCallback):
    """A plain tqdm progress bar (SB3's own bar needs ``rich``)."""

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.pbar = tqdm(total=total, unit="step", desc="train", dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


#: Columns of ``logs/episodes.csv``, one row per finished training episode.
EPISODE_COLUMNS = (
    "timesteps", "env", "return", "length", "success", "collision", "collision_kind", "timeout",
    "time_s", "mean_speed", "mean_abs_action", "action_saturation",
)  # fmt: skip


class EpisodeLogCallback(BaseCallback):
    """One row per finished training episode in ``logs/episodes.csv`` (the learning curves' source).

    Besides SB3's return and length (from ``VecMonitor``): the outcome (success, collision and
    the kind of the first contact: pedestrian, agent or obstacle, which includes the walls,
    timeout), the robot's mean speed and the action statistics of the episode (mean |a| and the
    share of components at the [-1, 1] bounds, which tells a policy that creeps or saturates).
    The file is rewritten atomically at the end of each rollout, so it is never half-written.
    """

    def __init__(self, path: str, verbose: int = 0):
        super().__init__(verbose)
        self.path = path
        self.rows: list[dict] = []

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._abs = [0.0] * n
        self._sat = [0.0] * n
        self._count = [0] * n

    def _on_step(self) -> bool:
        import numpy as np

        actions = np.asarray(self.locals["actions"], np.float64).reshape(self.training_env.num_envs, -1)
        clipped = np.clip(actions, -1.0, 1.0)
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"], strict=True)):
            self._abs[i] += float(np.abs(clipped[i]).mean())
            self._sat[i] += float((np.abs(actions[i]) >= 1.0).mean())
            self._count[i] += 1
            if not done or "episode" not in info:
                continue
            contacts = info.get("contacts") or []
            steps = max(self._count[i], 1)
            self.rows.append({
                "timesteps": self.num_timesteps, "env": i, "return": float(info["episode"]["r"]),
                "length": int(info["episode"]["l"]), "success": bool(info.get("success", False)),
                "collision": bool(info.get("collision", False)),
                "collision_kind": contacts[0]["kind"] if contacts else "",
                "timeout": bool(info.get("timeout", False)), "time_s": info.get("time"),
                "mean_speed": info["path_length"] / info["time"] if info.get("time") else 0.0,
                "mean_abs_action": self._abs[i] / steps, "action_saturation": self._sat[i] / steps,
            })  # fmt: skip
            self._abs[i] = self._sat[i] = 0.0
            self._count[i] = 0
        return True

    def _on_rollout_end(self) -> None:
        self.write()

    def _on_training_end(self) -> None:
        self.write()

    def write(self) -> None:
        import csv
        import io

        from predictors.atomic import atomic_write_text

        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=EPISODE_COLUMNS)
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.path, buf.getvalue())


class ThreadSplitCallback(BaseCallback):
    """Torch threads by phase: ``collect`` while worker processes step the envs, ``update`` for PPO's update.

    While workers step the envs the cores are theirs, and a multi-threaded policy forward in this
    process only competes with them for every step; during the update the workers wait, so the
    update may use every core.
    """

    def __init__(self, collect: int = 1, update: int = 1, verbose: int = 0):
        super().__init__(verbose)
        self.collect, self.update = int(collect), int(update)

    def _on_rollout_start(self) -> None:
        import torch

        torch.set_num_threads(self.collect)

    def _on_rollout_end(self) -> None:
        import torch

        torch.set_num_threads(self.update)

    def _on_step(self) -> bool:
        return True
