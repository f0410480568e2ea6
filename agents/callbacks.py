"""SB3 callbacks of a training run: manifest-replaying evaluation, checkpoints a run resumes from,
the episode log and a plain tqdm progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecNormalize

#: File names of a checkpoint taken after N env steps (SB3's CheckpointCallback names, prefix "model").
CHECKPOINT_MODEL = "model_{}_steps.zip"
CHECKPOINT_NORMALIZATION = "model_vecnormalize_{}_steps.pkl"
CHECKPOINT_STATE = "model_{}_steps.json"


class ManifestEvalCallback(EvalCallback):
    """``EvalCallback`` that rewinds the eval manifest before each evaluation and times it."""

    eval_seconds: float = 0.0

    def restore(self, path: str | Path, until: int) -> int:
        """Take up the evaluations of ``path`` (an earlier segment's evaluations.npz) made at or
        before ``until`` env steps, so a resumed run's file and best model continue them; how many."""
        with np.load(path) as data:
            keep = np.asarray(data["timesteps"]) <= until
            self.evaluations_timesteps = [int(t) for t in np.asarray(data["timesteps"])[keep]]
            self.evaluations_results = [list(r) for r in np.asarray(data["results"])[keep]]
            self.evaluations_length = [list(r) for r in np.asarray(data["ep_lengths"])[keep]]
            if "successes" in data:
                self.evaluations_successes = [list(r) for r in np.asarray(data["successes"])[keep]]
        if self.evaluations_results:
            self.best_mean_reward = max(float(np.mean(r)) for r in self.evaluations_results)
            self.last_mean_reward = float(np.mean(self.evaluations_results[-1]))
        return len(self.evaluations_timesteps)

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

    def __init__(self, path: str, verbose: int = 0, rows: list[dict] | None = None):
        super().__init__(verbose)
        self.path = path
        self.rows: list[dict] = list(rows or [])  # an earlier segment's rows, when a run resumes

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


def read_episode_log(path: str | Path, until: int) -> list[dict]:
    """The rows of an episode log (``logs/episodes.csv``) up to ``until`` env steps, as read (a
    resumed run drops the episodes after its checkpoint; `EpisodeLogCallback` writes them back
    unchanged)."""
    import csv

    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["timesteps"]) <= until]


class RunCheckpointCallback(BaseCallback):
    """Every ``save_freq`` calls (x n_envs env steps) a checkpoint a run resumes from (`agents.train`).

    ``checkpoints/model_<N>_steps.zip``, the VecNormalize statistics beside it when the run
    normalises, and ``model_<N>_steps.json`` (steps, learn() and evaluation seconds so far), each written
    atomically with a ``.sha256`` sidecar, the state file last: a checkpoint counts only once its
    state file exists, so a kill mid-write leaves the previous one to resume from. The episode log
    is flushed first, so it holds every episode up to the checkpoint.
    """

    def __init__(self, save_freq: int, folder: str | Path, seconds_before: tuple[float, float] = (0.0, 0.0),
                 episode_log: EpisodeLogCallback | None = None, evaluator: ManifestEvalCallback | None = None,
                 verbose: int = 0):  # fmt: skip
        super().__init__(verbose)
        self.save_freq = int(save_freq)
        self.folder = Path(folder)
        self.seconds_before = seconds_before  # (learn(), evaluation) seconds of earlier segments
        self.episode_log = episode_log
        self.evaluator = evaluator

    def _on_training_start(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self._start = time.perf_counter()

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            self.save()
        return True

    def save(self) -> Path:
        """Write the checkpoint of now; its state file's path."""
        from predictors.atomic import atomic_path, atomic_write_json
        from predictors.integrity import write_sidecar

        steps = int(self.num_timesteps)
        if self.episode_log is not None:
            self.episode_log.write()
        model = self.folder / CHECKPOINT_MODEL.format(steps)
        with atomic_path(model, suffix=".zip") as tmp:
            self.model.save(tmp)
        write_sidecar(model)
        venv = self.model.get_vec_normalize_env()
        if isinstance(venv, VecNormalize):
            stats = self.folder / CHECKPOINT_NORMALIZATION.format(steps)
            with atomic_path(stats) as tmp:
                venv.save(str(tmp))
            write_sidecar(stats)
        state = self.folder / CHECKPOINT_STATE.format(steps)
        learn = self.seconds_before[0] + time.perf_counter() - self._start
        evaluation = self.seconds_before[1] + (self.evaluator.eval_seconds if self.evaluator else 0.0)
        atomic_write_json(state, {"timesteps": steps, "learn_seconds": learn, "eval_seconds": evaluation})
        write_sidecar(state)
        return state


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


class ForecastGateCallback(BaseCallback):
    """Opens the policy's forecast gate (`CrowdFeaturesExtractor.open_forecast_gate`) at the first
    rollout that starts at or after ``from_steps`` env steps (a resumed run past it finds it open
    already: the gate is saved with the model)."""

    def __init__(self, from_steps: int, verbose: int = 0):
        super().__init__(verbose)
        self.from_steps = int(from_steps)

    def _extractors(self) -> list:
        policy = self.model.policy
        names = ("features_extractor", "pi_features_extractor", "vf_features_extractor")
        found = {id(e): e for e in (getattr(policy, n, None) for n in names) if e is not None}
        return [e for e in found.values() if hasattr(e, "open_forecast_gate")]

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps < self.from_steps:
            return
        for extractor in self._extractors():
            if not extractor.forecast_open:
                extractor.open_forecast_gate()
                if self.verbose:
                    print(f"forecast let in at {self.model.num_timesteps:,} env steps")

    def _on_rollout_end(self) -> None:
        open_ = all(e.forecast_open for e in self._extractors())
        self.logger.record("train/forecast_gate_open", float(open_))

    def _on_step(self) -> bool:
        return True
