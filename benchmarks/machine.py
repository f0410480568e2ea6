"""What a benchmark ran on, and the one way every benchmark writes its results.

Each benchmark module of the suite writes ``<name>.json`` (a payload with ``benchmark``,
``quick``, ``machine``, ``data`` and its own keys) and ``<name>.md`` (its ``markdown(payload)``)
through `write_results`, so the README renderer can rebuild every table from the JSON alone;
`read_results` reads one back.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
from pathlib import Path
from typing import Any

from predictors.atomic import atomic_path, atomic_write_json, atomic_write_text
from predictors.integrity import sign_json, verify_json


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
    return round(pages * size / 2**30, 1)


def machine_info() -> dict[str, Any]:
    """CPU model, cores usable by this process, RAM, Python, torch and GPU (if any)."""
    import torch

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": _cpu_model(),
        "cores": cores,
        "memory_gib": _memory_gib(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "platform": f"{platform.system()} {platform.release()}",
    }


def describe_machine(info: dict[str, Any]) -> str:
    """One line for a README: ``2 cores of <cpu>, 24 GiB RAM, torch 2.13.0 (CPU)``."""
    gpu = info.get("gpu") or "CPU"
    mem = f", {info['memory_gib']:g} GiB RAM" if info.get("memory_gib") else ""
    return (
        f"{info['cores']} cores of {info['cpu']}{mem}, Python {info['python']}, torch {info['torch']} ({gpu})"
    )


def peak_rss_mb(pid: int | None = None) -> float | None:
    """Peak resident set size, MB: of this process (``pid`` None), or of the live process ``pid``.

    This process: ``getrusage``'s ``ru_maxrss``, which Linux reports in KiB and macOS in bytes.
    Another process: its ``VmHWM`` in ``/proc/<pid>/status`` (KiB); None where that is unknown
    (not Linux, or the process is gone).
    """
    if pid is None:
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return rss / 2**20 if sys.platform == "darwin" else rss / 1024
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def write_results(out: Path, name: str, payload: dict[str, Any], markdown: str) -> Path:
    """Write ``out/<name>.json`` (signed, `predictors.integrity`) and ``out/<name>.md`` atomically.

    Returns the JSON path. The README renderer verifies the signature before it trusts a number.
    """
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    atomic_write_json(path, sign_json(payload))
    atomic_write_text(out / f"{name}.md", markdown)
    return path


def read_results(path: Path, name: str) -> dict[str, Any]:
    """A benchmark's JSON as `write_results` wrote it: valid, its checksum checked (results from
    before they were signed are taken as they are) and saying ``benchmark: name``."""
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); rerun the benchmark") from None
    payload = verify_json(payload, path, required=False)
    if not isinstance(payload, dict) or payload.get("benchmark") != name:
        raise ValueError(
            f"{path} does not say benchmark {name!r}: not written by python -m benchmarks.{name}?"
        )
    return payload


def publish(out: Path, name: str, payload: dict[str, Any], markdown: str) -> Path:
    """`write_results`, then print the table and what was written (the lines a user quotes)."""
    path = write_results(out, name, payload, markdown)
    print(markdown)
    print(f"wrote {', '.join([path.name, f'{name}.md', *payload.get('plots', [])])} into {out}")
    return path


def save_figure(fig: Any, path: Path) -> None:
    """A matplotlib figure as a PNG (tight layout, 110 dpi), written atomically, then closed.

    ``bbox_inches="tight"`` grows the canvas to whatever the titles, labels and legends need, so
    none is cut at the figure's edge.
    """
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)


def add_io_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--data-root`` and ``--out`` every suite benchmark takes."""
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument(
        "--out", type=Path, default=Path("benchmarks/results"), help="folder for JSON, Markdown and PNG"
    )
