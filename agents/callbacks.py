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
