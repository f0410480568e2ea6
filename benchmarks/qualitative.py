"""The paper's qualitative figure (Fig. 6): forecasts drawn on SDD reference images.

For a few long-term test windows (Y-Net's split, 5 observed + 30 future seconds), each panel
shows on the scene's reference image the observed track, the ground truth, and the samples of
every model given (``--compare LABEL=CKPT``, e.g. a no-distillation checkpoint) and of the full
model (``--full``, default the shipped checkpoint). The windows are **not hand-picked**: the full
model's best-of-S FDE is computed on every test window, and the windows at the evenly spaced
quantiles ``(i + 0.5) / n`` of that FDE are taken, at most one per video (the next-ranked window
of an unused video stands in), so the panels run from its good to its bad forecasts.

SDD imagery is CC BY-NC-SA 3.0: the figure is written locally (default ``runs/qualitative/``,
ignored by git) and must not be committed. Besides the PNG, ``qualitative.json`` records the rule,
the windows picked (scene, track id, first frame) and each model's FDE on them.

    python -m benchmarks.qualitative --compare "no distillation=runs/seeds/c3_none_s0/best.pt"
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from predictors.atomic import atomic_write_json
from predictors.data.errors import DataNotFoundError
from predictors.data.root import DataRoot

#: Colours of the compared models' samples, in order; the full model is drawn in red on top.
COMPARE_COLOURS = ("#1f77b4", "#9467bd", "#ff7f0e", "#17becf")
FULL_COLOUR = "#d62728"


def pick_windows(fde: np.ndarray, videos: list[str], n: int) -> list[int]:
    """Rows at the evenly spaced quantiles ``(i + 0.5) / n`` of ``fde``, at most one per video.

    For each quantile in turn the window of that rank is taken, or, if its video is used, the
    window of the nearest rank (ties: the better one) from a video not used yet.
    """
    if n < 1:
        raise ValueError(f"the number of windows must be at least 1, got {n}")
    order = np.argsort(fde, kind="stable")
    n = min(n, len(set(videos)))
    picked: list[int] = []
    used: set[str] = set()
    for i in range(n):
        target = round((i + 0.5) / n * (len(order) - 1))
        for rank in sorted(range(len(order)), key=lambda r: (abs(r - target), r)):
            row = int(order[rank])
            if videos[row] not in used:
                picked.append(row)
                used.add(videos[row])
                break
    return picked


def reference_image_path(root: DataRoot, scene_id: str) -> Path:
    """``<root>/sdd/<scene>/<videoN>/reference.jpg`` of an ``sdd:<scene>/<videoN>`` id."""
    if not scene_id.startswith("sdd:"):
        raise ValueError(f"the qualitative figure draws SDD scenes, got {scene_id!r}")
    return root.folder("sdd") / scene_id[4:] / "reference.jpg"


def _read_image(path: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise DataNotFoundError(f"SDD reference image {path} is missing", [str(path)])
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataNotFoundError(f"SDD reference image {path} cannot be read as an image", [str(path)])
    return image[:, :, ::-1]  # BGR -> RGB


def run(
    root: DataRoot,
    full: str | None,
    compare: dict[str, str],
    n_windows: int,
    samples: int,
    seed: int,
    max_windows: int | None = None,
) -> dict[str, Any]:
    """Forecast every test window with each model; pick the windows; return what the figure draws."""
    from predictors.data import catalog
    from predictors.evaluation import forecast_windows
    from predictors.metrics import displacement_errors
    from predictors.protocol import SETTINGS
    from predictors.registry import make_predictor

    windows = catalog.load_windows("sdd-processed", "long", "test", root)
    if max_windows is not None:
        windows = windows.select(np.arange(min(max_windows, len(windows))))
    setting = SETTINGS["long"]
    models = {**compare, "full": full}
    forecasts = {}
    for label, checkpoint in models.items():
        kwargs = {"checkpoint": checkpoint} if checkpoint else {}
        predictor = make_predictor("dilong", setting=setting, **kwargs)
        forecasts[label] = forecast_windows(predictor, windows, samples, seed, data_root=root)
    px = 1.0 / windows.meters_per_pixel
    fde = {label: displacement_errors(f, windows.fut)[1] * px for label, f in forecasts.items()}
    videos = [windows.scene_of(i) for i in range(len(windows))]
    rows = pick_windows(fde["full"], videos, n_windows)
    ranks = np.argsort(np.argsort(fde["full"], kind="stable"), kind="stable")
    panels = []
    for row in rows:
        panels.append({
            "scene": videos[row],
            "track_id": int(windows.agent_id[row]),
            "start_frame": int(windows.start_frame[row]),
            "full_fde_rank": int(ranks[row]),
            "fde_px": {label: float(f[row]) for label, f in fde.items()},
            "meters_per_pixel": float(windows.meters_per_pixel[row]),
            "observed_px": (windows.obs[row] * px[row]).tolist(),
            "future_px": (windows.fut[row] * px[row]).tolist(),
            "samples_px": {label: (f[row] * px[row]).tolist() for label, f in forecasts.items()},
        })  # fmt: skip
    return {
        "rule": "windows at the quantiles (i + 0.5) / n of the full model's best-of-S FDE over the test "
        "split, at most one per video",
        "windows_considered": len(windows),
        "samples": samples,
        "seed": seed,
        "models": {label: checkpoint or "shipped" for label, checkpoint in models.items()},
        "mean_fde_px": {label: float(np.mean(f)) for label, f in fde.items()},
        "panels": panels,
    }


def plot(result: dict[str, Any], root: DataRoot, path: Path) -> None:
    """One panel a window: the reference image cropped around the track, forecasts on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from benchmarks.machine import save_figure

    panels = result["panels"]
    labels = list(result["models"])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.8), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        image = _read_image(reference_image_path(root, panel["scene"]))
        points = np.concatenate(
            [np.asarray(panel["observed_px"]), np.asarray(panel["future_px"]),
             *(np.asarray(s).reshape(-1, 2) for s in panel["samples_px"].values())]
        )  # fmt: skip
        lo = np.maximum(points.min(axis=0) - 40, 0)
        hi = np.minimum(points.max(axis=0) + 40, [image.shape[1], image.shape[0]])
        ax.imshow(image)
        for label, colour in zip(labels, [*COMPARE_COLOURS[: len(labels) - 1], FULL_COLOUR], strict=True):
            for sample in np.asarray(panel["samples_px"][label]):
                ax.plot(sample[:, 0], sample[:, 1], color=colour, lw=0.8, alpha=0.55)
        obs, fut = np.asarray(panel["observed_px"]), np.asarray(panel["future_px"])
        ax.plot(obs[:, 0], obs[:, 1], color="white", lw=2.5, marker="o", ms=3)
        ax.plot(np.r_[obs[-1:, 0], fut[:, 0]], np.r_[obs[-1:, 1], fut[:, 1]], color="#2ca02c", lw=2.5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        fdes = ", ".join(f"{k} {v:.0f}" for k, v in panel["fde_px"].items())
        ax.set_title(f"{panel['scene'][4:]} track {panel['track_id']}\nFDE px: {fdes}", fontsize=8.5)
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [
        Line2D([], [], color="white", marker="o", lw=2.5, markeredgecolor="black", label="observed 5 s"),
        Line2D([], [], color="#2ca02c", lw=2.5, label="ground truth 30 s"),
    ]
    handles += [
        Line2D([], [], color=c, lw=1.5, label=f"{label} ({result['samples']} samples)")
        for label, c in zip(labels, [*COMPARE_COLOURS[: len(labels) - 1], FULL_COLOUR], strict=True)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8.5, frameon=False)
    fig.suptitle(
        "Di-Long long-term forecasts on SDD test windows (picked by FDE quantile, not by hand)", fontsize=11
    )
    fig.subplots_adjust(bottom=0.12)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default=None, help="data root (default: $DILONG_DATA_ROOT)")
    parser.add_argument("--out", type=Path, default=Path("runs/qualitative"), help="folder (not committed)")
    parser.add_argument("--full", default=None, help="the full model's checkpoint (default: the shipped one)")
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="LABEL=CKPT",
        help="another Di-Long checkpoint to draw, e.g. 'no distillation=PATH' (repeatable, at most 4)",
    )
    parser.add_argument("--windows", type=int, default=4, help="panels (default 4)")
    parser.add_argument(
        "--samples", type=int, default=5, help="samples drawn per model (the FDE is the best of these)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--max-windows", type=int, default=None, help="consider only the first N test windows"
    )
    args = parser.parse_args(argv)
    bad = [item for item in args.compare if "=" not in item or not item.split("=", 1)[1]]
    if bad:
        parser.error(f"--compare expects LABEL=CKPT, got {bad[0]!r}")
    compare = dict(item.split("=", 1) for item in args.compare)
    if len(compare) > len(COMPARE_COLOURS) or "full" in compare:
        parser.error(f"--compare takes at most {len(COMPARE_COLOURS)} models, none labelled 'full'")
    for label, checkpoint in [*compare.items(), ("--full", args.full)]:
        if checkpoint and not Path(checkpoint).is_file():
            parser.error(f"checkpoint {checkpoint!r} ({label}) does not exist")
    if args.windows < 1 or args.samples < 1 or (args.max_windows is not None and args.max_windows < 1):
        parser.error("--windows, --samples and --max-windows must be at least 1")
    root = DataRoot.resolve(args.data_root)
    try:
        result = run(root, args.full, compare, args.windows, args.samples, args.seed, args.max_windows)
        args.out.mkdir(parents=True, exist_ok=True)
        plot(result, root, args.out / "qualitative.png")
    except DataNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    atomic_write_json(args.out / "qualitative.json", result)
    for panel in result["panels"]:
        fdes = ", ".join(f"{k} {v:.1f}" for k, v in panel["fde_px"].items())
        print(f"{panel['scene']} track {panel['track_id']} (rank {panel['full_fde_rank']} of "
              f"{result['windows_considered']}): FDE px {fdes}")  # fmt: skip
    print(f"wrote {args.out / 'qualitative.png'} and qualitative.json (SDD imagery, CC BY-NC-SA: "
          "do not commit)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
