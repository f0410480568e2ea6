"""Jobs, their keys and durable records, and `run_grid`: the driver both runners share.

The driver (this process) plans, submits the jobs whose inputs are ready to a runner, collects
each outcome, writes every finished job's record atomically and shows one progress display
(jobs done of all, running, failed, with an ETA). Results are always read back from the JSON the
record holds, so the local runner, the Ray runner and a record from an earlier run hand the
benchmark the very same values.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from tqdm.auto import tqdm

from predictors.atomic import atomic_write_text

#: The packages whose sources go into every job key: a change of code reruns the grid.
SOURCE_PACKAGES = ("predictors", "dilong_env", "agents", "benchmarks")


@dataclass(frozen=True)
class Resources:
    """What one job needs: CPUs (its torch threads follow them) and GPUs (0, a fraction or more)."""

    cpus: int = 1
    gpus: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.cpus, int) or self.cpus < 1:
            raise ValueError(f"a job needs at least 1 CPU, got {self.cpus!r}")
        if self.gpus < 0:
            raise ValueError(f"a job's GPUs cannot be negative, got {self.gpus!r}")

    @classmethod
    def for_device(cls, cpus: int | None, device: str | None) -> Resources:
        """``cpus`` (None: 1) and one GPU where ``device`` asks for CUDA (``cuda``, ``cuda:0``)."""
        return cls(cpus=cpus or 1, gpus=1.0 if str(device or "").startswith("cuda") else 0.0)


@dataclass(frozen=True)
class Job:
    """One training or one evaluation of a grid.

    ``fn`` (``"package.module:function"``, importable where the job runs) is called with
    ``config`` as keyword arguments, plus ``inputs={name: result}`` of the jobs named in
    ``after`` when there are any. ``config`` must be JSON-ready (paths become strings) and hold
    everything the result depends on: seed, output folder, data root. An exception whose class
    (or a base class) is named in ``permanent`` is the job's answer, reported without retries
    (a missing model file stays missing).
    """

    name: str
    fn: str
    config: dict[str, Any] = field(default_factory=dict)
    resources: Resources = Resources()
    after: tuple[str, ...] = ()
    permanent: tuple[str, ...] = ()


@dataclass(frozen=True)
class JobFailure:
    """Why a job has no result: the exception's class name and message, and how often it ran."""

    type: str
    message: str
    permanent: bool = False
    attempts: int | None = None
    trace: str = field(default="", repr=False, compare=False)  # the traceback's end, if any

    def __str__(self) -> str:
        tries = f" (after {self.attempts} attempts)" if self.attempts and self.attempts > 1 else ""
        return f"{self.type}: {self.message}{tries}"


@dataclass
class GridResult:
    """What a grid gave: results and failures by job name, which ran now and which were recorded."""

    order: list[str]
    results: dict[str, Any] = field(default_factory=dict)
    failed: dict[str, JobFailure] = field(default_factory=dict)
    seconds: dict[str, float | None] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)  # run now (finished), in completion order
    cached: list[str] = field(default_factory=list)  # finished in an earlier run of the grid
    backend: str = "local"

    def summary(self) -> str:
        """``7 jobs: 5 ran, 1 from earlier runs, 1 failed (name)``."""
        text = f"{len(self.order)} jobs: {len(self.ran)} ran, {len(self.cached)} from earlier runs"
        if self.failed:
            text += f", {len(self.failed)} failed ({', '.join(self.failed)})"
        return text


class Runner(Protocol):
    """How jobs are executed; see `benchmarks.grid.runners`."""

    name: str

    def __enter__(self) -> Runner: ...
    def __exit__(self, *exc: object) -> None: ...
    def has_room(self, busy: Sequence[Resources], wanted: Resources) -> bool: ...
    def submit(self, spec: dict[str, Any]) -> Any: ...
    def wait(self, handles: Sequence[Any]) -> tuple[Any, dict[str, Any]]: ...


# --------------------------------------------------------------------------- keys and records
def to_json(obj: Any, indent: int | None = None) -> str:
    """``obj`` as JSON; paths, tuples, dataclasses and numpy values become plain JSON values."""
    return json.dumps(obj, indent=indent, default=_plain, allow_nan=True)


def _plain(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, set | frozenset):
        return sorted(value)
    for attribute in ("tolist", "item"):  # numpy arrays and scalars (and torch tensors)
        if hasattr(value, attribute):
            return getattr(value, attribute)()
    raise TypeError(f"{type(value).__name__} is not JSON-ready: {value!r}")


def plain_config(job: Job) -> dict[str, Any]:
    """The job's config as it travels: through JSON, so every runner calls with the same values."""
    return json.loads(to_json(job.config))


@functools.cache
def code_version() -> str:
    """A hash of every ``.py`` file of the project's packages (paths and bytes)."""
    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    for package in SOURCE_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def fingerprint(path: str | Path | None) -> str | None:
    """What a job's key records of an input file it reads: a file's bytes (hash), a folder's
    files' names, sizes and modification times (hash); None where ``path`` does not exist."""
    if path is None:
        return None
    path = Path(path)
    digest = hashlib.sha256()
    if path.is_file():
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    elif path.is_dir():
        for item in sorted(p for p in path.rglob("*") if p.is_file()):
            stat = item.stat()
            digest.update(f"{item.relative_to(path)}\0{stat.st_size}\0{stat.st_mtime_ns}\0".encode())
    else:
        return None
    return digest.hexdigest()[:16]


def _ordered(jobs: Sequence[Job]) -> list[Job]:
    """The jobs in an order where each comes after those it takes; names must be unique."""
    by_name: dict[str, Job] = {}
    for job in jobs:
        if job.name in by_name:
            raise ValueError(f"two jobs of the grid are named {job.name!r}")
        by_name[job.name] = job
    for job in jobs:
        unknown = [d for d in job.after if d not in by_name]
        if unknown:
            raise ValueError(f"job {job.name!r} takes {unknown}, which are not jobs of the grid")
    done: list[Job] = []
    placed: set[str] = set()
    while len(done) < len(jobs):
        ready = [j for j in jobs if j.name not in placed and all(d in placed for d in j.after)]
        if not ready:
            stuck = sorted(j.name for j in jobs if j.name not in placed)
            raise ValueError(f"the jobs {stuck} wait for each other (a cycle in 'after')")
        done += ready
        placed.update(j.name for j in ready)
    return done


def job_keys(jobs: Sequence[Job], version: str | None = None) -> dict[str, str]:
    """Each job's key: a hash of its function, config, resources, the keys of the jobs it takes
    and ``version`` (default: `code_version`)."""
    version = code_version() if version is None else version
    keys: dict[str, str] = {}
    for job in _ordered(jobs):
        identity = {
            "fn": job.fn,
            "config": plain_config(job),
            "resources": dataclasses.asdict(job.resources),
            "after": [keys[d] for d in job.after],
            "version": version,
        }
        keys[job.name] = hashlib.sha256(to_json(identity).encode()).hexdigest()[:24]
    return keys


def job_seed(job: Job) -> int:
    """The seed of the global RNGs while ``job`` runs: from its function and config alone."""
    text = to_json({"fn": job.fn, "config": plain_config(job)})
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


class Records:
    """Finished jobs' records: ``<folder>/<name>-<key>.json``, one a job, written atomically."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def path(self, name: str, key: str) -> Path:
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")[:80] or "job"
        return self.folder / f"{slug}-{key[:16]}.json"

    def load(self, name: str, key: str) -> dict[str, Any] | None:
        """The record of ``name`` with ``key``; None when absent or unreadable (then it reruns)."""
        path = self.path(name, key)
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(record, dict) or record.get("key") != key or "result" not in record:
            return None
        return record

    def save(self, job: Job, key: str, result: Any, seconds: float | None) -> Path:
        record = {
            "job": job.name,
            "key": key,
            "fn": job.fn,
            "config": plain_config(job),
            "resources": dataclasses.asdict(job.resources),
            "after": list(job.after),
            "seconds": seconds,
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "result": result,
        }
        path = self.path(job.name, key)
        atomic_write_text(path, to_json(record, indent=2) + "\n")
        self.failure_path(job.name, key).unlink(missing_ok=True)
        return path

    def failure_path(self, name: str, key: str) -> Path:
        return self.path(name, key).with_suffix(".failed.txt")

    def save_failure(self, job: Job, key: str, failure: JobFailure) -> Path:
        """``<name>-<key>.failed.txt``: what the last failed run of a job said (no record: it reruns)."""
        text = f"job {job.name!r} ({job.fn}) failed: {failure}\n\n{failure.trace}".rstrip() + "\n"
        path = self.failure_path(job.name, key)
        atomic_write_text(path, text)
        return path


# --------------------------------------------------------------------------- the driver
def run_grid(
    jobs: Iterable[Job],
    runner: Runner | None = None,
    records: str | Path | None = None,
    progress: bool = True,
    desc: str = "jobs",
    version: str | None = None,
) -> GridResult:
    """Run ``jobs`` with ``runner`` (default `LocalRunner`); the results and failures by name.

    With ``records`` (a folder), a job whose record is there (same key) is not run again, and
    every job that finishes is recorded there at once. A job whose input job failed is reported
    failed too (``NotRun``); every other job still runs.
    """
    from benchmarks.grid.runners import LocalRunner

    jobs = list(jobs)  # submitted in the plan's order, each once its inputs are there
    keys = job_keys(jobs, version)
    store = Records(records) if records is not None else None
    runner = runner if runner is not None else LocalRunner()
    result = GridResult(order=[j.name for j in jobs], backend=runner.name)
    pending: list[Job] = []
    for job in jobs:
        found = store.load(job.name, keys[job.name]) if store is not None else None
        if found is None:
            pending.append(job)
            continue
        result.results[job.name], result.seconds[job.name] = found["result"], found.get("seconds")
        result.cached.append(job.name)
    bar = tqdm(total=len(jobs), initial=len(result.cached), desc=desc, unit="job", disable=not progress)

    def give_up(job: Job, failure: JobFailure) -> None:
        pending.remove(job)
        result.failed[job.name] = failure
        bar.update(1)

    in_flight: dict[Any, Job] = {}
    try:
        with runner if pending else contextlib.nullcontext():
            while pending or in_flight:
                before = len(pending)
                for job in list(pending):
                    failed_input = next((d for d in job.after if d in result.failed), None)
                    if failed_input is not None:
                        give_up(job, JobFailure("NotRun", f"needs {failed_input!r}, which failed", True, 0))
                for job in list(pending):
                    if not all(d in result.results for d in job.after):
                        continue
                    refused = runner.refuse(job.resources) if hasattr(runner, "refuse") else None
                    if refused is not None:
                        give_up(job, JobFailure("Unplaceable", refused, True, 0))
                        continue
                    busy = [j.resources for j in in_flight.values()]
                    if in_flight and not runner.has_room(busy, job.resources):
                        continue
                    in_flight[runner.submit(_spec(job, keys, result.results))] = job
                    pending.remove(job)
                _postfix(bar, in_flight, result)
                if not in_flight:
                    if len(pending) < before:
                        continue  # jobs were given up: those waiting on them go next round
                    break  # (cannot happen: _ordered refused cycles)
                handle, outcome = runner.wait(list(in_flight))
                job = in_flight.pop(handle)
                _collect(job, keys[job.name], outcome, result, store, bar if progress else None)
                bar.update(1)
            _postfix(bar, in_flight, result)
    finally:
        bar.close()
    return result


def _spec(job: Job, keys: dict[str, str], results: dict[str, Any]) -> dict[str, Any]:
    """What a runner needs to execute ``job`` (plain data: it travels to Ray workers)."""
    import os

    return {
        "name": job.name,
        "key": keys[job.name],
        "fn": job.fn,
        "config": plain_config(job),
        "inputs": {d: results[d] for d in job.after} if job.after else None,
        "cpus": job.resources.cpus,
        "gpus": job.resources.gpus,
        "seed": job_seed(job),
        "permanent": list(job.permanent),
        "env": {k: v for k, v in os.environ.items() if k.startswith("DILONG_")},
        "cwd": os.getcwd(),
    }


def _collect(
    job: Job,
    key: str,
    outcome: dict[str, Any],
    result: GridResult,
    store: Records | None,
    bar: Any,
) -> None:
    if outcome["ok"]:
        value = json.loads(outcome["result"])
        if store is not None:
            store.save(job, key, value, outcome.get("seconds"))
        result.results[job.name], result.seconds[job.name] = value, outcome.get("seconds")
        result.ran.append(job.name)
        return
    failure = JobFailure(outcome["type"], outcome["error"], bool(outcome.get("permanent")),
                         outcome.get("attempts"), outcome.get("trace") or "")  # fmt: skip
    result.failed[job.name] = failure
    if store is not None:
        store.save_failure(job, key, failure)
    if bar is not None:
        bar.write(f"job {job.name!r} failed: {failure}")


def _postfix(bar: Any, in_flight: dict[Any, Job], result: GridResult) -> None:
    running = [j.name for j in in_flight.values()]
    text = f"running {len(running)}" + (f" ({running[0]})" if len(running) == 1 else "")
    text += f", failed {len(result.failed)}"
    if result.cached:
        text += f", {len(result.cached)} from earlier runs"
    bar.set_postfix_str(text, refresh=True)
