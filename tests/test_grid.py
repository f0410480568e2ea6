"""benchmarks/grid: jobs, keys and records, the local runner, and the same grids on a local Ray.

The Ray tests start one Ray instance (2 CPUs, a small object store) for the module. Without Ray
installed they are skipped, except under CI (``CI`` set), where that is a failure: `.ci/run`
installs the ``ray`` extra.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import pytest

from benchmarks.grid import GridResult, Job, LocalRunner, RayRunner, Resources, job_keys, run_grid
from benchmarks.grid import runners as grid_runners

PROBE = "benchmarks.grid.kinds:probe"


def probe(name: str, value: object, marker: Path | None = None, **kw) -> Job:
    config = {"value": value, "marker": None if marker is None else str(marker), **kw}
    return Job(name, PROBE, config)


def attempts(marker: Path) -> int:
    return len(list(marker.glob("attempt-*"))) if marker.is_dir() else 0


# --------------------------------------------------------------------------- no Ray needed
def test_keys_follow_config_resources_inputs_and_code() -> None:
    a, b = probe("a", 1), Job("b", PROBE, {"value": 2}, after=("a",))
    keys = job_keys([a, b], version="v1")
    assert keys == job_keys([b, a], version="v1")  # the plan's order does not matter
    assert job_keys([probe("a", 9), b], version="v1")["b"] != keys["b"]  # an input changed
    assert job_keys([a, b], version="v2")["a"] != keys["a"]  # the code changed
    other = Job("a", PROBE, {"value": 1}, Resources(cpus=2))
    assert job_keys([other], version="v1")["a"] != keys["a"]  # threads change float results
    with pytest.raises(ValueError, match="two jobs of the grid are named 'a'"):
        job_keys([a, a])
    with pytest.raises(ValueError, match="takes \\['nope'\\]"):
        job_keys([Job("c", PROBE, {}, after=("nope",))])
    with pytest.raises(ValueError, match="wait for each other"):
        job_keys([Job("x", PROBE, {}, after=("y",)), Job("y", PROBE, {}, after=("x",))])
    assert Resources.for_device(None, "cuda:0") == Resources(1, 1.0)
    assert Resources.for_device(3, "cpu") == Resources(3, 0.0)


def test_local_runner_retries_reports_and_a_restart_skips_finished_jobs(tmp_path: Path) -> None:
    marks, records = tmp_path / "marks", tmp_path / "records"
    jobs = [
        probe("ok", {"x": [1, 2.5]}),
        probe("flaky", "second try", marks / "flaky", fail=1),
        probe("broken", None, marks / "broken", fail=99),
        Job("needs broken", PROBE, {"value": 0}, after=("broken",)),
        Job("needs ok", PROBE, {"value": 3}, after=("ok",)),
    ]
    grid = run_grid(jobs, LocalRunner(retries=2), records, progress=False, version="test")
    assert grid.results == {"ok": {"value": {"x": [1, 2.5]}, "attempt": 0},
                            "flaky": {"value": "second try", "attempt": 2},
                            "needs ok": {"value": 3, "attempt": 0}}  # fmt: skip
    assert set(grid.failed) == {"broken", "needs broken"} and attempts(marks / "broken") == 3
    assert grid.failed["broken"].type == "RuntimeError" and grid.failed["broken"].attempts == 3
    why = str(grid.failed["broken"])
    assert "failing on purpose" in why and "(after 3 attempts)" in why
    assert grid.failed["needs broken"].type == "NotRun"
    failed_text = list(records.glob("broken-*.failed.txt"))
    assert len(failed_text) == 1 and "Traceback" in failed_text[0].read_text()
    assert len(list(records.glob("*.json"))) == 3

    again = run_grid(jobs, LocalRunner(retries=0), records, progress=False, version="test")
    assert sorted(again.cached) == ["flaky", "needs ok", "ok"] and again.ran == []
    assert again.results == grid.results and attempts(marks / "flaky") == 2  # not run again
    assert attempts(marks / "broken") == 4 and set(again.failed) == {"broken", "needs broken"}
    # a changed config is another job: it runs
    third = run_grid([probe("ok", "new")], LocalRunner(), records, progress=False, version="test")
    assert third.ran == ["ok"] and third.results["ok"]["value"] == "new"


def test_a_job_runs_with_threads_of_its_cpus_and_a_permanent_error_is_not_retried(tmp_path: Path) -> None:
    import torch

    before = torch.get_num_threads()
    config = {"value": 0, "marker": str(tmp_path / "m"), "fail": 5}
    jobs = [Job("threads", "torch:get_num_threads", {}, Resources(cpus=1)),
            Job("missing", PROBE, config, permanent=("RuntimeError",))]  # fmt: skip
    grid = run_grid(jobs, LocalRunner(retries=3), progress=False, version="test")
    assert grid.results["threads"] == 1 and torch.get_num_threads() == before  # restored after the job
    assert grid.failed["missing"].permanent and attempts(tmp_path / "m") == 1


def test_backend_flags_fail_in_one_sentence_without_ray(monkeypatch, capsys) -> None:
    from benchmarks import horizon
    from benchmarks.cli.main import main as cli

    monkeypatch.setattr(grid_runners, "ray_installed", lambda: False)
    with pytest.raises(SystemExit):
        horizon.main(["--quick", "--backend", "ray"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith('the Ray backend needs Ray, which is not installed: pip install -e ".[ray]"')
    assert cli(["bench", "all", "--backend", "ray", "--quiet"]) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        horizon.main(["--quick", "--address", "auto"])
    assert "pass it with --backend ray" in capsys.readouterr().err


def test_the_suite_hands_the_backend_to_the_grid_benchmarks_only(tmp_path: Path, monkeypatch) -> None:
    import subprocess

    from benchmarks import suite

    seen = {}

    def fake_run(cmd, **kw):
        seen[cmd[2].split(".")[1]] = cmd[3:]
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(grid_runners, "ray_installed", lambda: True)
    monkeypatch.setattr(grid_runners, "import_ray", lambda: None)
    monkeypatch.setattr(suite.subprocess, "run", fake_run)
    address = "10.0.0.1:6379"
    record = suite.run_suite(tmp_path, True, progress=False, backend="ray", address=address, retries=1)
    assert record["backend"] == "ray" and set(seen) == set(suite.BENCHMARKS)
    for name, argv in seen.items():
        flags = ["--backend", "ray", "--address", address, "--retries", "1"]
        assert (argv[-6:] == flags) == (name in suite.GRIDS), (name, argv)


# --------------------------------------------------------------------------- on a local Ray
@pytest.fixture(scope="module")
def ray_address():
    try:
        import ray
    except ImportError:
        message = 'ray is not installed: pip install -e ".[ray]"'
        if os.environ.get("CI"):
            pytest.fail(message + " (CI is set, so this is an error, not a skip)")
        pytest.skip(message)
    ray.init(num_cpus=2, object_store_memory=100 * 2**20, include_dashboard=False,
             logging_level=logging.WARNING, log_to_driver=False)  # fmt: skip
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _tiny_grid(folder: Path) -> list[Job]:
    """Two tiny SB3 trainings and the navigation evaluation of one of them."""
    from agents.train_config import TrainConfig
    from benchmarks.grid.kinds import agent_training_job

    tiny = {"algo": "ppo", "total_steps": 64, "n_steps": 32, "batch_size": 32, "n_epochs": 1, "eval_freq": 0,
            "checkpoint_freq": 0, "n_eval_episodes": 1, "features_dim": 16, "robot_dim": 8, "agent_dim": 8,
            "forecast_dim": 8, "obstacle_dim": 8, "net_arch": [16]}  # fmt: skip
    jobs = [
        agent_training_job(f"train {f}", TrainConfig(**tiny, forecast=f, seed=s, out=str(folder / f)))
        for s, f in enumerate(("none", "cv"))
    ]
    evaluation = {"label": "ppo-cv", "manifest": "plaza-5", "max_episodes": 1, "seed": 0}
    jobs.append(Job("evaluate cv", "benchmarks.grid.kinds:evaluate_trained", evaluation, after=("train cv",)))
    return jobs


def _without_timings(grid: GridResult) -> dict:
    out = json.loads(json.dumps(grid.results))
    out["evaluate cv"].pop("seconds")
    return out


def _weights(run: Path) -> bytes:
    import zipfile

    with zipfile.ZipFile(run / "model.zip") as zf:
        return zf.read("policy.pth")


def test_ray_gives_the_local_runners_results(tmp_path: Path, ray_address: str, cache_dir: Path) -> None:
    folder = tmp_path / "runs"
    local = run_grid(_tiny_grid(folder), LocalRunner(), folder / "jobs", progress=False)
    assert not local.failed, local.failed
    weights = {f: _weights(folder / f) for f in ("none", "cv")}
    shutil.rmtree(folder)  # the same folders again, from scratch, on Ray
    remote = run_grid(_tiny_grid(folder), RayRunner(ray_address), folder / "jobs", progress=False)
    assert not remote.failed, remote.failed
    assert remote.backend == "ray" and sorted(remote.ran) == sorted(local.ran)
    assert _without_timings(remote) == _without_timings(local)
    assert {f: _weights(folder / f) for f in ("none", "cv")} == weights
    episodes = remote.results["evaluate cv"]["episodes"]
    assert len(episodes) == 1 and remote.results["evaluate cv"]["row"]["forecast"] == "cv"
    # the grid restarted, on the other runner: nothing runs again
    again = run_grid(_tiny_grid(folder), LocalRunner(), folder / "jobs", progress=False)
    assert sorted(again.cached) == sorted(j.name for j in _tiny_grid(folder)) and again.ran == []


def test_ray_retries_failing_and_killed_jobs_and_reports_the_rest(tmp_path: Path, ray_address: str) -> None:
    marks, records = tmp_path / "marks", tmp_path / "records"
    jobs = [
        probe("ok", 1, seconds=0.2),
        probe("flaky", 2, marks / "flaky", fail=1),
        probe("killed once", 3, marks / "killed", crash=1),
        probe("broken", 4, marks / "broken", fail=99),
        Job("needs broken", PROBE, {"value": 5}, after=("broken",)),
        Job("needs ok", PROBE, {"value": 6}, Resources(cpus=2), after=("ok",)),
        Job("on a GPU", PROBE, {"value": 7}, Resources(cpus=1, gpus=1)),  # the cluster has none
        Job("needs a GPU job", PROBE, {"value": 8}, after=("on a GPU",)),
    ]
    grid = run_grid(jobs, RayRunner(ray_address, retries=2), records, progress=False, version="test")
    assert {k: v["value"] for k, v in grid.results.items()} == {"ok": 1, "flaky": 2, "killed once": 3,
                                                                 "needs ok": 6}  # fmt: skip
    assert grid.results["killed once"]["attempt"] == 2 and attempts(marks / "flaky") == 2
    assert set(grid.failed) == {"broken", "needs broken", "on a GPU", "needs a GPU job"}
    assert attempts(marks / "broken") == 3 and grid.failed["broken"].type == "RuntimeError"
    assert "failing on purpose" in grid.failed["broken"].message
    assert grid.failed["on a GPU"].type == "Unplaceable" and "0 GPUs" in grid.failed["on a GPU"].message
    assert grid.failed["needs a GPU job"].type == "NotRun"
    # restarted: finished jobs are skipped, the failed one (only) runs again
    again = run_grid(jobs, RayRunner(ray_address, retries=0), records, progress=False, version="test")
    assert sorted(again.cached) == ["flaky", "killed once", "needs ok", "ok"]
    assert attempts(marks / "killed") == 2 and attempts(marks / "broken") == 4


def test_a_sweep_on_ray_writes_the_local_runners_json(tmp_path: Path, ray_address: str, cache_dir) -> None:
    from benchmarks import horizon

    out, runs = tmp_path / "out", tmp_path / "runs"
    argv = ["--quick", "--quiet", "--out", str(out), "--runs", str(runs)]
    assert horizon.main(argv) == 0
    local = json.loads((out / "horizon.json").read_text())
    shutil.rmtree(out)
    shutil.rmtree(runs)
    assert horizon.main([*argv, "--backend", "ray", "--address", ray_address]) == 0
    on_ray = json.loads((out / "horizon.json").read_text())
    # the same results to the last digit; only the wall time each training took may differ
    assert _without_wall_time(on_ray) == _without_wall_time(local)
    assert len(list((runs / "horizon-quick" / "jobs").glob("*.json"))) == 10


def _without_wall_time(payload: dict) -> dict:
    """A sweep's payload without what a rerun cannot repeat: training wall seconds (and the checksum
    over them)."""
    records = [{k: v for k, v in r.items() if k != "train_seconds"} for r in payload["records"]]
    return {**{k: v for k, v in payload.items() if k not in ("sha256", "records")}, "records": records}


def test_a_sweep_reports_a_failed_job_keeps_the_rest_and_reruns_only_it(tmp_path: Path, cache_dir) -> None:
    from benchmarks import horizon

    out, runs = tmp_path / "out", tmp_path / "runs"
    taken = runs / "horizon-quick" / "horizon_20s"
    taken.mkdir(parents=True)
    (taken / "config.json").write_text(json.dumps({"train_config": {"preset": "paper"}}))
    argv = ["--quick", "--quiet", "--out", str(out), "--runs", str(runs)]
    assert horizon.main(argv) == 1
    payload = json.loads((out / "horizon.json").read_text())
    assert sorted(payload["failed_jobs"]) == ["20 s: dilong", "20 s: dilong training"]
    assert "trained with other" in payload["failed_jobs"]["20 s: dilong training"]
    assert len(payload["records"]) == 7 and ("20 s", "dilong") not in {(r["horizon_s"], r["method"]) for r in
                                                                       payload["records"]}  # fmt: skip
    jobs = runs / "horizon-quick" / "jobs"
    finished = {p.name: p.stat().st_mtime_ns for p in jobs.glob("*.json")}
    assert len(finished) == 8 and len(list(jobs.glob("*.failed.txt"))) == 1
    shutil.rmtree(taken)
    assert horizon.main(argv) == 0
    payload = json.loads((out / "horizon.json").read_text())
    assert "failed_jobs" not in payload and len(payload["records"]) == 8
    after = {p.name: p.stat().st_mtime_ns for p in jobs.glob("*.json")}
    assert len(after) == 10 and all(after[name] == t for name, t in finished.items())  # not run again
    assert not list(jobs.glob("*.failed.txt"))
