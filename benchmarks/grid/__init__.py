"""Benchmark grids as independent jobs, run one after another here or spread over a Ray cluster.

A grid-shaped benchmark (the navigation rows, the Di-Long sweeps: horizon, teacher length, seeds,
ablations) describes its work as `Job`s: one training or one evaluation each, named, with a
``module:function`` and its keyword arguments (config, seed and output folder among them), the
`Resources` it needs and the jobs whose results it takes (``after``). `run_grid` runs them with a
runner (`benchmarks.grid.runners`): `LocalRunner` (the default: in this process, one after
another, as before) or `RayRunner` (``--backend ray [--address ADDR]``: Ray places each job on a
worker with the CPUs and GPU it declared). Both runners give the same results: every job runs
with torch threads equal to its CPUs and the global RNGs seeded from its config, and its result
goes through the same JSON the driver writes.

A finished job's result is recorded durably by the driver (``<records>/<name>-<key>.json``,
written atomically; the key hashes the job's function, config, resources, the keys of the jobs it
takes and the package sources), so a restarted grid, under either runner, skips it. A job that
raises (or whose worker dies, under Ray) is retried ``retries`` times; one that still fails is
reported by name in `GridResult.failed`, and every other job's result is kept.
"""

from __future__ import annotations

from benchmarks.grid.jobs import (
    GridResult,
    Job,
    JobFailure,
    Resources,
    code_version,
    fingerprint,
    job_keys,
    run_grid,
)
from benchmarks.grid.runners import (
    RAY_MISSING,
    LocalRunner,
    RayRunner,
    add_backend_arguments,
    runner_from_args,
)

__all__ = [
    "RAY_MISSING",
    "GridResult",
    "Job",
    "JobFailure",
    "LocalRunner",
    "RayRunner",
    "Resources",
    "add_backend_arguments",
    "code_version",
    "fingerprint",
    "job_keys",
    "run_grid",
    "runner_from_args",
]
