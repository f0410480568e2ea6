"""Job functions shared by grids: an SB3 agent training, the evaluation of a trained agent, and a
probe that checks a runner (or a cluster) retries and reports as it should.

The Di-Long sweeps' unit is `benchmarks.sweeps.train_point_job`; the navigation rows' is
`benchmarks.navigation.evaluate_row`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from benchmarks.grid.jobs import Job, Resources


def train_agent(config: dict[str, Any]) -> dict[str, Any]:
    """Train one SB3 agent (`agents.train.train`) as ``config`` (a `TrainConfig` dict) says; a job
    retried after a kill goes on from the run's newest checkpoint."""
    from agents.train import train
    from agents.train_config import TrainConfig

    out = train(TrainConfig.from_dict(config), progress=False, resume=True)
    return {"run": str(out), "model": str(out / "model.zip")}


def agent_training_job(name: str, config: Any) -> Job:
    """A `train_agent` job for ``config`` (a `TrainConfig`), with the CPUs its threads and env
    workers take and a GPU where its device asks for CUDA. Its ``out`` should be set."""
    from agents.train_config import TrainConfig

    config = config if isinstance(config, TrainConfig) else TrainConfig.from_dict(config)
    cpus = max(config.torch_threads or 1, config.workers)
    return Job(name, "benchmarks.grid.kinds:train_agent", {"config": config.to_dict()},
               Resources.for_device(cpus, config.device))  # fmt: skip


def evaluate_trained(
    label: str,
    manifest: str,
    inputs: dict[str, Any],
    max_episodes: int | None = None,
    data_root: str | None = None,
    seed: int = 0,
    mode: str = "replay",
    guidance: str = "direct",
) -> dict[str, Any]:
    """The navigation benchmark's evaluation of the agent a `train_agent` job (its one input)
    trained, on ``manifest``: `benchmarks.navigation.evaluate_row`'s result plus the row."""
    from benchmarks.navigation import evaluate_row, trained_row

    (trained,) = inputs.values()
    row = trained_row(label, trained["model"]).to_dict()
    out = evaluate_row(row, manifest, max_episodes, data_root, seed, mode, None, guidance)
    return {"row": row, **out}


def probe(
    value: Any,
    marker: str | None = None,
    fail: int = 0,
    crash: int = 0,
    seconds: float = 0.0,
    inputs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Return ``value`` after ``seconds``; with ``marker`` (a folder counting the attempts), its
    first ``crash`` attempts kill their process and the next ``fail`` raise. ``inputs`` (the
    results of the jobs it comes after) are ignored."""
    attempt = 0
    if marker is not None:
        folder = Path(marker)
        folder.mkdir(parents=True, exist_ok=True)
        while True:
            attempt += 1
            try:
                os.close(os.open(folder / f"attempt-{attempt}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                break
            except FileExistsError:
                continue
    if attempt and attempt <= crash:
        os._exit(3)  # as a killed worker: no exception, no cleanup
    if attempt and attempt <= crash + fail:
        raise RuntimeError(f"probe failing on purpose (attempt {attempt})")
    time.sleep(seconds)
    return {"value": value, "attempt": attempt}
