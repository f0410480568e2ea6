"""Hyperparameter search for `agents.train` with Optuna, as rl-zoo3's ``--optimize`` does it.

rl-zoo3's own search replaces a hyperparameter file's ``policy_kwargs`` with its sampled network,
so it would drop DiLong-Crowd's features extractor, and it knows nothing of the goal curriculum
or the forecast; this module searches `TrainConfig` fields (and the observed forecast horizon)
with the same machinery: a TPE sampler, a median pruner fed by the run's held-apart evaluations,
and a journal file as storage, so a study survives a kill and several processes can share it.

Each trial trains one `TrainConfig` for ``trial_steps`` env steps (the goal curriculum takes the
same share of a trial as of a full run) and is scored by its success rate on **validation**
episodes: scenes held apart from training *and* from the scenes results are reported on
(``synthetic:plaza-4`` for the embedded plaza, whose test scene is ``plaza-5``), so choosing
hyperparameters does not select on the test numbers. A trial killed mid-run is found on the next
start (its process is gone), marked failed and queued again with the same parameters, and the
new trial resumes the killed one's run folder from its newest checkpoint.

    dilong agent tune --forecast dilong --trials 20 --trial-steps 300000 --jobs 2 --out runs/tune-dilong

writes ``tuning.json`` (every trial, the best parameters, their importances and the ``dilong agent
train`` command that uses them) in the study folder.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import multiprocessing
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from agents.train_config import FORECASTS, NORMALIZABLE_KEYS, TrainConfig

log = logging.getLogger(__name__)

#: The searched hyperparameters: name -> ("log", low, high) (log-uniform float), ("float", low,
#: high) or ("choice", options). All but ``normalize_obs`` and ``horizon_steps`` are `TrainConfig`
#: fields; ``normalize_obs`` sets ``normalize_obs_keys`` to every normalisable key the policy sees;
#: ``horizon_steps`` is the env's ``observation.horizon_steps``, the forecast steps observed (only
#: searched when the policy sees a forecast). Ranges are rl-zoo3's PPO ranges narrowed to what a
#: 1M-step run on a CPU can use (rollouts of 16 envs, batches that divide them).
SPACE: dict[str, tuple[Any, ...]] = {
    "learning_rate": ("log", 1e-4, 1e-3),
    # a linear decay to 0 at the trial's end removed most of the spread between seeds on the plaza
    # (README Agents); searched beside the rate so a study can weigh the two together
    "learning_rate_schedule": ("choice", ["constant", "linear"]),
    "n_steps": ("choice", [64, 128, 256]),
    "batch_size": ("choice", [128, 256, 512]),
    "n_epochs": ("choice", [3, 5, 10]),
    "gamma": ("choice", [0.98, 0.99, 0.995]),
    "gae_lambda": ("choice", [0.9, 0.95, 0.98]),
    "clip_range": ("choice", [0.1, 0.2, 0.3]),
    "ent_coef": ("log", 1e-6, 1e-2),
    "log_std_init": ("float", -2.0, -0.5),
    "net_arch": ("choice", ["small", "medium", "large"]),
    "normalize_obs": ("choice", [False, True]),
    "horizon_steps": ("choice", [4, 8, 15, 30]),
}
#: ``net_arch`` choices -> the policy and value MLPs (rl-zoo3's names).
NET_ARCHS: dict[str, list[int]] = {"small": [64, 64], "medium": [128, 128], "large": [256, 256]}
#: TrainConfig fields a study sets per trial itself, so ``base`` may not.
TRIAL_KEYS = ("seed", "out", "total_steps", "eval_scenes", "eval_episodes", "n_eval_episodes", "eval_seed",
              "eval_freq", "checkpoint_freq")  # fmt: skip
STUDY_FILE = "study.journal"
SUMMARY_FILE = "tuning.json"


@dataclass
class TuneConfig:
    """A hyperparameter study: what is searched, how each trial trains and where it is scored."""

    out: str  # study folder: the journal, one run folder per trial, tuning.json
    forecast: str = "dilong"  # TrainConfig.forecast of every trial
    base: dict[str, Any] = field(default_factory=dict)  # TrainConfig overrides every trial shares
    space: list[str] = field(default_factory=lambda: list(SPACE))  # which of SPACE to search
    n_trials: int = 20  # finished (complete or pruned) trials the study stops at
    trial_steps: int = 300_000  # env steps of one trial
    evals_per_trial: int = 3  # validation evaluations in a trial (the pruner sees all but the last)
    val_scenes: list[str] | None = None  # None: synthetic:plaza-4 for the plaza; required otherwise
    n_val_episodes: int = 60  # validation episodes, generated once per study (seed val_seed)
    val_seed: int = 0
    seed: int = 0  # training seed of every trial; the samplers' seeds derive from it
    jobs: int = 1  # processes running trials at once (each uses one core)

    def __post_init__(self) -> None:
        if self.forecast not in FORECASTS:
            raise ValueError(f"forecast must be one of {sorted(FORECASTS)}, got {self.forecast!r}")
        unknown = sorted(set(self.space) - set(SPACE))
        if unknown:
            raise ValueError(f"unknown hyperparameters to search {unknown}; known: {sorted(SPACE)}")
        if not self.space:
            raise ValueError("space must name at least one hyperparameter to search")
        if "horizon_steps" in self.space and self.forecast == "none":
            raise ValueError(
                "horizon_steps is the observed forecast's length: it needs a forecast, not 'none'"
            )
        clash = sorted(set(TRIAL_KEYS) & set(self.base))
        if clash:
            raise ValueError(f"base overrides may not set {clash}: the study sets them for every trial")
        fixed = set(self.base)  # what base sets, by the names of the space
        if "normalize_obs_keys" in self.base:
            fixed.add("normalize_obs")
        if "horizon_steps" in (self.base.get("env_config") or {}).get("observation", {}):
            fixed.add("horizon_steps")
        both = sorted(fixed & set(self.space))
        if both:
            raise ValueError(f"{both} are both fixed in base and searched: drop them from one")
        for name in ("n_trials", "trial_steps", "evals_per_trial", "n_val_episodes", "jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        # every trial config must be valid before any trains (unknown or ill-typed base keys)
        TrainConfig.from_dict({**self.base, "forecast": self.forecast, "total_steps": self.trial_steps})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def suggest(trial: Any, names: list[str]) -> dict[str, Any]:
    """The trial's values of the searched ``names`` (Optuna's suggest_* calls, one per name)."""
    values: dict[str, Any] = {}
    for name in names:
        kind, *spec = SPACE[name]
        if kind == "log":
            values[name] = trial.suggest_float(name, spec[0], spec[1], log=True)
        elif kind == "float":
            values[name] = trial.suggest_float(name, spec[0], spec[1])
        else:
            values[name] = trial.suggest_categorical(name, spec[0])
    return values


def overrides_for(
    params: dict[str, Any], base: dict[str, Any] | None = None, forecast: str = "dilong"
) -> dict[str, Any]:
    """TrainConfig overrides of sampled ``params`` on top of ``base`` (net_arch by name,
    normalize_obs as the keys, horizon_steps into ``env_config.observation``)."""
    out = copy.deepcopy(base or {})
    for name, value in params.items():
        if name == "net_arch":
            out["net_arch"] = list(NET_ARCHS[value])
        elif name == "normalize_obs":
            out["normalize_obs_keys"] = (
                [k for k in NORMALIZABLE_KEYS if k != "forecast" or forecast != "none"] if value else []
            )
        elif name == "horizon_steps":
            env = out.setdefault("env_config", {})
            env.setdefault("observation", {})["horizon_steps"] = int(value)
        else:
            out[name] = value
    return out


def trial_config(
    config: TuneConfig, params: dict[str, Any], folder: Path, val_scenes: list[str]
) -> TrainConfig:
    """The TrainConfig of one trial: base + params, trained ``trial_steps`` into ``folder``."""
    data = overrides_for(params, config.base, config.forecast)
    full = TrainConfig.from_dict({"forecast": config.forecast, **data})
    if "curriculum_steps" not in config.base and full.curriculum_start_seconds is not None:
        # the same share of a trial as of the full default run (600k of 1M)
        share = full.curriculum_steps / TrainConfig().total_steps
        data["curriculum_steps"] = max(1, round(share * config.trial_steps))
    # a whole number of rollouts between evaluations and the trial exactly that many intervals long
    # (``trial_steps`` rounded to them), so its last evaluation scores the policy it ends with
    rollout = full.n_steps * full.n_envs
    every = max(1, round(config.trial_steps / (config.evals_per_trial * rollout))) * rollout
    return TrainConfig.from_dict(
        {
            **data,
            "forecast": config.forecast,
            "seed": config.seed,
            "out": str(folder),
            "total_steps": every * config.evals_per_trial,
            "eval_scenes": list(val_scenes),
            "n_eval_episodes": config.n_val_episodes,
            "eval_seed": config.val_seed,
            "eval_freq": every,
            "checkpoint_freq": every,
        }
    )


def validation_scenes(config: TuneConfig, data_root: str | None = None) -> list[str]:
    """The study's validation scenes, checked to be apart from its training and test scenes."""
    from agents.envs import default_test_scenes
    from predictors.data import catalog
    from predictors.data.root import DataRoot

    root = DataRoot.resolve(data_root if data_root is not None else config.base.get("data_root"))
    scenes = TrainConfig.from_dict({"forecast": config.forecast, **config.base}).scenes
    train = catalog.expand_scenes(scenes, root)
    if config.val_scenes is None:
        if any(not s.startswith("synthetic:") for s in train):
            raise ValueError(
                "val_scenes (--val-scenes) is needed for training scenes other than the embedded plaza: "
                "name scenes held apart from both training and the scenes you report results on"
            )
        val = catalog.validation_scenes("synthetic")  # the scenes are the plaza's (checked above)
    else:
        val = catalog.expand_scenes(config.val_scenes, root)
    overlap = sorted(set(val) & set(train))
    if overlap:
        raise ValueError(f"validation scenes {overlap} are also training scenes; tune on held-apart scenes")
    test = sorted(set(val) & set(default_test_scenes(train, root)))
    if test:
        raise ValueError(
            f"validation scenes {test} are the default test scenes results are reported on; choosing "
            "hyperparameters on them would select on the test numbers"
        )
    return val


class PruneCallback(BaseCallback):
    """Reports each held-apart evaluation's success rate to the Optuna trial; stops a pruned one."""

    def __init__(self, trial: Any, final_steps: int | None = None):
        super().__init__()
        self.trial = trial
        self.final_steps = final_steps  # the trial's length: its last evaluation is scored, not pruned
        self.pruned = False
        self.last_success: float | None = None

    def _on_step(self) -> bool:
        successes = list(getattr(self.parent, "_is_success_buffer", []))
        if not successes:  # the env's final info carries is_success; without it nothing to report
            return True
        self.last_success = float(np.mean(successes))
        steps = int(self.parent.num_timesteps)
        self.trial.report(self.last_success, steps)
        if self.final_steps is not None and steps >= self.final_steps:
            return True
        if self.trial.should_prune():
            self.pruned = True
            return False
        return True


def _storage(out: Path) -> Any:
    import optuna
    from optuna.storages.journal import JournalFileBackend

    return optuna.storages.JournalStorage(JournalFileBackend(str(out / STUDY_FILE)))


def _study(config: TuneConfig, worker: int = 0) -> Any:
    import optuna

    sampler = optuna.samplers.TPESampler(
        seed=config.seed * 1000 + worker, n_startup_trials=max(4, config.n_trials // 3), multivariate=True
    )
    pruner = optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=_first_eval(config))
    return optuna.create_study(
        study_name="dilong-tune",
        storage=_storage(Path(config.out)),
        sampler=sampler,
        pruner=pruner,
        direction="maximize",
        load_if_exists=True,
    )


def _first_eval(config: TuneConfig) -> int:
    # the median pruner waits past the first evaluation: the curriculum's short goals make early
    # success rates say little about the trial's end
    return math.ceil(config.trial_steps / config.evals_per_trial) + 1


def _check_study(config: TuneConfig) -> None:
    """Refuse a study folder made with other settings (its trials would not compare)."""
    import json

    from predictors.integrity import sign_json, verify_json

    out = Path(config.out)
    saved = out / "tune_config.json"
    mine = {k: v for k, v in config.to_dict().items() if k not in ("n_trials", "jobs")}
    if saved.is_file():
        # checked when read back; required=False takes a study folder written before it was signed
        stored = verify_json(json.loads(saved.read_text()), saved, required=False)
        theirs = {k: v for k, v in stored.items() if k not in ("n_trials", "jobs")}
        if theirs != mine:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ValueError(
                f"{saved}: the study there was made with other settings ({', '.join(diff)} differ); "
                "use another --out or the same settings"
            )
    else:
        from predictors.atomic import atomic_write_json

        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(saved, sign_json(config.to_dict()))


def default_params(config: TuneConfig) -> dict[str, Any]:
    """The searched parameters' values in the study's base config (TrainConfig's defaults under
    ``base``), so the first trial measures the defaults; floats clipped into the searched range
    (``ent_coef`` 0 becomes the range's 1e-6), a choice left out when the default is not one."""
    from dilong_env.config import DEFAULT_CONFIG

    base = TrainConfig.from_dict({"forecast": config.forecast, **config.base})
    observation = {**DEFAULT_CONFIG["observation"], **(base.env_config.get("observation") or {})}
    current = {
        **{name: getattr(base, name) for name in SPACE if hasattr(base, name)},
        "net_arch": next((k for k, v in NET_ARCHS.items() if v == list(base.net_arch)), None),
        "normalize_obs": bool(base.normalize_obs_keys),
        "horizon_steps": observation["horizon_steps"],
    }
    values: dict[str, Any] = {}
    for name in config.space:
        kind, *spec = SPACE[name]
        value = current[name]
        if kind in ("log", "float"):
            values[name] = min(max(float(value), spec[0]), spec[1])
        elif value in spec[0]:
            values[name] = value
    return values


def enqueue_defaults(study: Any, config: TuneConfig) -> bool:
    """Queue the defaults as a trial once per study (a baseline in its table); whether it did."""
    if study.user_attrs.get("defaults_enqueued"):
        return False
    study.enqueue_trial(default_params(config), user_attrs={"defaults": True})
    study.set_user_attr("defaults_enqueued", True)
    return True


def requeue_stale(study: Any) -> list[int]:
    """Trials of ``study`` left RUNNING by a process of this host that is gone: mark them failed and
    queue their parameters again, the new trial resuming the old one's run folder. Returns their
    numbers."""
    from optuna.trial import TrialState

    stale = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        host, pid = t.user_attrs.get("host"), t.user_attrs.get("pid")
        if host != socket.gethostname() or pid is None or _alive(int(pid)):
            continue
        study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
        folder = t.user_attrs.get("folder")
        study.enqueue_trial(t.params, user_attrs={"resume_folder": folder, "retry_of": t.number})
        stale.append(t.number)
    return stale


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _objective(config: TuneConfig, val_scenes: list[str], data_root: str | None) -> Any:
    import optuna

    from agents.train import train

    def objective(trial: optuna.Trial) -> float:
        params = suggest(trial, config.space)
        folder = Path(
            trial.user_attrs.get("resume_folder") or Path(config.out) / "trials" / f"trial-{trial.number:03d}"
        )
        trial.set_user_attr("host", socket.gethostname())
        trial.set_user_attr("pid", os.getpid())
        trial.set_user_attr("folder", str(folder))
        tc = trial_config(config, params, folder, val_scenes)
        if data_root is not None and tc.data_root is None:
            tc.data_root = data_root
        pruning = PruneCallback(trial, final_steps=tc.total_steps)
        start = time.perf_counter()
        train(tc, progress=False, resume=True, after_eval=pruning)
        trial.set_user_attr("wall_s", round(time.perf_counter() - start, 1))
        trial.set_user_attr("train_success", _train_success(folder, tc.total_steps))
        if pruning.pruned:
            raise optuna.TrialPruned()
        if pruning.last_success is None:
            raise RuntimeError(f"{folder}: the trial's evaluations logged no success rate")
        return pruning.last_success

    return objective


def _train_success(folder: Path, until: int, share: float = 0.1) -> float | None:
    """Success rate of the last ``share`` of a run's training episodes up to ``until`` env steps
    (its logs/episodes.csv)."""
    from agents.callbacks import read_episode_log

    path = folder / "logs" / "episodes.csv"
    if not path.is_file():
        return None
    rows = read_episode_log(path, until)
    if not rows:
        return None
    tail = rows[-max(1, int(len(rows) * share)) :]
    return round(float(np.mean([r["success"] == "True" for r in tail])), 3)


def _work(config_dict: dict[str, Any], worker: int, val_scenes: list[str], data_root: str | None) -> None:
    """One process's share of a study: trials until the study has ``n_trials`` finished ones."""
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = TuneConfig(**config_dict)
    study = _study(config, worker)
    done = MaxTrialsCallback(config.n_trials, states=(TrialState.COMPLETE, TrialState.PRUNED))
    if _finished(study) < config.n_trials:
        study.optimize(_objective(config, val_scenes, data_root), callbacks=[done], gc_after_trial=True)


def _finished(study: Any) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def tune(config: TuneConfig, data_root: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Run (or go on with) the study in ``config.out``; return and write its summary."""
    import optuna
    from tqdm import tqdm

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    val = validation_scenes(config, data_root)
    _check_study(config)
    study = _study(config)
    enqueue_defaults(study, config)
    stale = requeue_stale(study)
    if stale:
        log.warning("trials %s were left running by a process that is gone: queued again, resuming", stale)
    bar = tqdm(
        total=config.n_trials, desc="trials", unit="trial", disable=not progress, initial=_finished(study)
    )
    ctx = multiprocessing.get_context("spawn")
    procs = [
        ctx.Process(target=_work, args=(config.to_dict(), w, val, data_root), daemon=False)
        for w in range(config.jobs)
    ]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            time.sleep(5)
            finished = _finished(study)
            if finished > bar.n:  # redrawn only when a trial ends, so a log file is not flooded
                best = _best(study)
                if best is not None:
                    bar.set_postfix(best=f"{best.value:.2f} (#{best.number})", refresh=False)
                bar.update(finished - bar.n)
    finally:
        for p in procs:
            p.join()
        bar.close()
    failed = [p.exitcode for p in procs if p.exitcode]
    if failed:
        raise RuntimeError(f"{len(failed)} tuning process(es) failed (exit {failed}); see the log above")
    return write_summary(config, study)


def _best(study: Any) -> Any:
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(complete, key=lambda t: t.value) if complete else None


def train_command(forecast: str, overrides: dict[str, Any]) -> str:
    """The ``dilong agent train`` command line of a config: flags where the CLI has them, the rest
    as --overrides JSON, each shell-quoted."""
    import json
    import shlex

    from agents.cli import TRAIN_FLAGS

    parts = ["dilong", "agent", "train", "--forecast", forecast]
    rest = {}
    for key, value in overrides.items():
        flag = TRAIN_FLAGS.get(key)
        if flag is None:
            rest[key] = value
        elif key == "env_config":
            parts += [flag, shlex.quote(json.dumps(value))]
        elif key == "scenes":
            parts += [flag, *(shlex.quote(str(v)) for v in value)]
        else:
            parts += [flag, shlex.quote(str(value))]
    if rest:
        parts += ["--overrides", shlex.quote(json.dumps(rest))]
    return " ".join(parts)


def write_summary(config: TuneConfig, study: Any) -> dict[str, Any]:
    """``tuning.json``: every trial, the best one, parameter importances and the command to train it."""
    import optuna

    from predictors.atomic import atomic_write_json
    from predictors.integrity import sign_json

    trials = [
        {
            "number": t.number,
            "state": t.state.name.lower(),
            "success": t.value,
            "reported": {str(k): v for k, v in sorted(t.intermediate_values.items())},
            "params": t.params,
            "train_success": t.user_attrs.get("train_success"),
            "wall_s": t.user_attrs.get("wall_s"),
            "retry_of": t.user_attrs.get("retry_of"),
            "defaults": bool(t.user_attrs.get("defaults")),
        }
        for t in study.get_trials(deepcopy=False)
    ]
    best = _best(study)
    summary: dict[str, Any] = {"config": config.to_dict(), "trials": trials, "best": None, "importance": None}
    if best is not None:
        overrides = overrides_for(best.params, config.base, config.forecast)
        summary["best"] = {
            "number": best.number,
            "success": best.value,
            "params": best.params,
            "overrides": overrides,
            "command": train_command(config.forecast, overrides),
        }
        complete = [t for t in trials if t["state"] == "complete"]
        if len(complete) >= 4 and len(config.space) > 1:
            try:
                imp = optuna.importance.get_param_importances(study)
                summary["importance"] = {k: round(float(v), 3) for k, v in imp.items()}
            except (RuntimeError, ValueError) as exc:  # too few distinct values to fit
                log.warning("parameter importances not computed: %s", exc)
    atomic_write_json(Path(config.out) / SUMMARY_FILE, sign_json(summary))
    return summary
