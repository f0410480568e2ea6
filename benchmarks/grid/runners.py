"""The two runners of a grid: `LocalRunner` (this process, one job after another) and `RayRunner`.

Both execute a job through `execute`, which runs it as the job asks wherever it lands: the
driver's ``DILONG_*`` environment and working folder, torch threads equal to the job's CPUs,
the global RNGs (``random``, numpy, torch) seeded from the job's config, and the result turned
into JSON there. Ray is imported only by `RayRunner`, and only when it opens.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import logging
import os
import random
import time
import traceback
from collections.abc import Iterator, Sequence
from typing import Any

from benchmarks.grid.jobs import Resources, to_json

RAY_MISSING = 'the Ray backend needs Ray, which is not installed: pip install -e ".[ray]"'
#: Retries of a job that raises (or, under Ray, whose worker dies) before it is reported failed.
DEFAULT_RETRIES = 2
#: Object store of a Ray instance started here: results are small JSON, so it stays small.
LOCAL_OBJECT_STORE = 256 * 2**20

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- executing one job
def _resolve(fn: str) -> Any:
    module, sep, name = fn.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"a job's fn is 'package.module:function', got {fn!r}")
    return getattr(importlib.import_module(module), name)


@contextlib.contextmanager
def _job_context(spec: dict[str, Any]) -> Iterator[None]:
    """The driver's ``DILONG_*`` variables and folder, threads = CPUs, RNGs seeded; all restored."""
    import numpy as np
    import torch

    saved_env = {k: os.environ.get(k) for k in spec["env"]}
    saved_cwd, saved_threads = os.getcwd(), torch.get_num_threads()
    saved_random, saved_numpy = random.getstate(), np.random.get_state()  # noqa: NPY002
    saved_torch = torch.random.get_rng_state()
    os.environ.update(spec["env"])
    if os.path.isdir(spec["cwd"]):
        os.chdir(spec["cwd"])
    torch.set_num_threads(int(spec["cpus"]))
    random.seed(spec["seed"])
    np.random.seed(spec["seed"])  # noqa: NPY002  (the legacy global one, for code that uses it)
    torch.manual_seed(spec["seed"])
    try:
        yield
    finally:
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        with contextlib.suppress(OSError):
            os.chdir(saved_cwd)
        torch.set_num_threads(saved_threads)
        random.setstate(saved_random)
        np.random.set_state(saved_numpy)  # noqa: NPY002
        torch.random.set_rng_state(saved_torch)


def _is_permanent(exc: BaseException, names: Sequence[str]) -> bool:
    return any(cls.__name__ in names for cls in type(exc).__mro__)


def execute(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one job: ``{"ok": True, "result": JSON text, "seconds"}``. An exception of a class the
    job names permanent (or a result that is not JSON) is the job's answer, ``{"ok": False, ...,
    "permanent": True}``; any other exception propagates, so the runner retries the job."""
    t0 = time.perf_counter()
    with _job_context(spec):
        try:
            fn = _resolve(spec["fn"])
            kwargs = dict(spec["config"])
            if spec.get("inputs") is not None:
                kwargs["inputs"] = spec["inputs"]
            result = fn(**kwargs)
        except Exception as exc:
            if not _is_permanent(exc, spec.get("permanent", ())):
                raise
            return {**failure(exc, 1), "permanent": True, "seconds": round(time.perf_counter() - t0, 3)}
        try:
            text = to_json(result)
        except (TypeError, ValueError) as exc:
            return {**failure(exc, 1), "permanent": True, "seconds": round(time.perf_counter() - t0, 3)}
    return {"ok": True, "result": text, "seconds": round(time.perf_counter() - t0, 3)}


def failure(exc: BaseException, attempts: int | None, trace: str | None = None) -> dict[str, Any]:
    """The outcome of a job that raised ``exc`` on its last attempt (``trace``: its traceback)."""
    if trace is None:
        trace = "".join(traceback.format_exception(exc))
    return {"ok": False, "type": type(exc).__name__, "error": str(exc) or repr(exc), "permanent": False,
            "attempts": attempts, "trace": trace[-8000:]}  # fmt: skip


# --------------------------------------------------------------------------- runners
class LocalRunner:
    """Jobs in this process, one after another (the default, as the benchmarks always ran)."""

    name = "local"

    def __init__(self, retries: int = DEFAULT_RETRIES) -> None:
        if retries < 0:
            raise ValueError(f"retries must be at least 0, got {retries}")
        self.retries = retries
        self._queue: dict[int, dict[str, Any]] = {}
        self._next = 0

    def __enter__(self) -> LocalRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self._queue.clear()

    def has_room(self, busy: Sequence[Resources], wanted: Resources) -> bool:
        return not busy

    def submit(self, spec: dict[str, Any]) -> int:
        self._next += 1
        self._queue[self._next] = spec
        return self._next

    def wait(self, handles: Sequence[int]) -> tuple[int, dict[str, Any]]:
        handle = min(handles)
        spec = self._queue.pop(handle)
        for attempt in range(1, self.retries + 2):
            try:
                return handle, execute(spec)
            except Exception as exc:
                if attempt > self.retries:
                    return handle, failure(exc, attempt)
                log.warning("job %r failed (attempt %d of %d): %s: %s; retrying", spec["name"], attempt,
                            self.retries + 1, type(exc).__name__, exc)  # fmt: skip
        raise AssertionError("unreachable")


class RayRunner:
    """Jobs as Ray tasks, each with the CPUs and GPUs it declares, retried by Ray.

    Without ``address`` a local Ray instance is started on this machine (``num_cpus``: the
    cores this process may use) and stopped afterwards; with it (``auto``, ``HOST:6379`` or a
    ``ray://`` client address) the jobs go to that cluster, whose nodes must see the project's
    packages and the data, runs and output folders at the same paths. A Ray already initialised
    in this process is used as it is. Jobs are submitted while the cluster's CPUs and GPUs have
    room for them, so "running" counts jobs that hold resources, not queued ones.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        retries: int = DEFAULT_RETRIES,
        num_cpus: int | None = None,
        object_store_memory: int | None = LOCAL_OBJECT_STORE,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be at least 0, got {retries}")
        self.address, self.retries = address, retries
        self.num_cpus, self.object_store_memory = num_cpus, object_store_memory
        self._ray: Any = None
        self._remote: Any = None
        self._owned = False

    def __enter__(self) -> RayRunner:
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(**ray_init_kwargs(self.address, self.num_cpus, self.object_store_memory))
            self._owned = True
        self._ray = ray
        self._remote = ray.remote(execute)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._owned and self._ray is not None:
            self._ray.shutdown()
        self._owned, self._ray, self._remote = False, None, None

    def refuse(self, wanted: Resources) -> str | None:
        """Why the cluster can never place a job needing ``wanted`` (None: it can)."""
        total = self._ray.cluster_resources()
        if wanted.cpus > total.get("CPU", 0) or wanted.gpus > total.get("GPU", 0) + 1e-9:
            return (f"needs {wanted.cpus} CPUs and {wanted.gpus:g} GPUs; the Ray cluster has "
                    f"{total.get('CPU', 0):g} CPUs and {total.get('GPU', 0):g} GPUs")  # fmt: skip
        return None

    def has_room(self, busy: Sequence[Resources], wanted: Resources) -> bool:
        total = self._ray.cluster_resources()
        cpus = sum(r.cpus for r in busy) + wanted.cpus
        gpus = sum(r.gpus for r in busy) + wanted.gpus
        return cpus <= total.get("CPU", 0) and gpus <= total.get("GPU", 0) + 1e-9

    def submit(self, spec: dict[str, Any]) -> Any:
        options = {"num_cpus": spec["cpus"], "num_gpus": spec["gpus"], "max_retries": self.retries,
                   "retry_exceptions": True, "name": spec["name"][:100]}  # fmt: skip
        return self._remote.options(**options).remote(spec)

    def wait(self, handles: Sequence[Any]) -> tuple[Any, dict[str, Any]]:
        ready, _ = self._ray.wait(list(handles), num_returns=1)
        handle = ready[0]
        attempts = self.retries + 1
        try:
            return handle, self._ray.get(handle)
        except self._ray.exceptions.RayTaskError as exc:  # the job raised on its last attempt
            cause = getattr(exc, "cause", None)
            return handle, failure(cause if isinstance(cause, BaseException) else exc, attempts, str(exc))
        except self._ray.exceptions.RayError as exc:  # its worker died, ran out of memory, ...
            out = failure(exc, attempts, str(exc))
            out["error"] = (str(exc).strip().splitlines() or [repr(exc)])[0]
            return handle, out


def ray_installed() -> bool:
    """Whether ``import ray`` would find Ray (without importing it)."""
    return importlib.util.find_spec("ray") is not None


def import_ray() -> Any:
    """The ``ray`` module, or a `RuntimeError` saying in one sentence how to install it."""
    if not ray_installed():
        raise RuntimeError(RAY_MISSING)
    import ray

    return ray


def ray_init_kwargs(address: str | None, num_cpus: int | None, object_store_memory: int | None) -> dict:
    """``ray.init`` arguments: connect to ``address``, or start a small local instance."""
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
    if address is not None:
        return {"address": address, **quiet}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    kwargs = {"num_cpus": num_cpus or cores or 1, "include_dashboard": False, **quiet}
    if object_store_memory is not None:
        kwargs["object_store_memory"] = object_store_memory
    return kwargs


# --------------------------------------------------------------------------- command line
def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--address`` and ``--retries``, as every grid benchmark takes them."""
    parser.add_argument("--backend", choices=["local", "ray"], default="local",
                        help="where the jobs run: here one after another (local) or on Ray")  # fmt: skip
    parser.add_argument(
        "--address", default=None, help="Ray cluster for the jobs (auto, HOST:PORT; default: Ray starts here)"
    )
    parser.add_argument("--retries", type=int, default=DEFAULT_RETRIES,
                        help=f"retries of a failing job (default {DEFAULT_RETRIES})")  # fmt: skip


def check_backend_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` (one sentence) for a bad combination or a missing Ray."""
    if args.retries < 0:
        parser.error(f"--retries must be at least 0, got {args.retries}")
    if args.address is not None and args.backend != "ray":
        parser.error("--address names a Ray cluster: pass it with --backend ray")
    if args.backend == "ray" and not ray_installed():
        parser.error(RAY_MISSING)


def runner_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> LocalRunner | RayRunner:
    """The runner ``--backend`` / ``--address`` / ``--retries`` ask for (errors via ``parser``)."""
    check_backend_args(parser, args)
    if args.backend == "ray":
        return RayRunner(args.address, args.retries)
    return LocalRunner(args.retries)


def backend_argv(args: argparse.Namespace, address: str | None = None) -> list[str]:
    """The flags that hand ``args``' backend to a benchmark subprocess (``address`` overrides)."""
    if getattr(args, "backend", "local") != "ray":
        return []
    address = address or args.address
    return ["--backend", "ray", *(["--address", address] if address else []), "--retries", str(args.retries)]
