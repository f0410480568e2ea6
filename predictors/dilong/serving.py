"""The ``dilong`` predictor: a trained student behind the `Predictor` protocol, for the env and eval.

It forecasts a whole batch of agents in one call: agent-centred crops of the scene's semantic map
(from the request's `SceneContext`; an all-unlabeled map without one), histories and neighbours
converted to crop cells, the student's goal sampling and autoregressive decoding, and the
samples back to metres. Neighbours: those of the request, or, when it has none, the other agents
of the same request (the env forecasts every pedestrian present at once). Randomness: a torch
generator seeded from the numpy generator passed in, so equal generators give equal forecasts.

Positions beyond the crop are clamped to its border by the heatmap encoder (documented in
`predictors.dilong.heatmaps`); forecasts can still leave the crop, the decoder is not bounded.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from predictors.dilong.crops import (
    SceneMaps,
    crop_batch,
    crop_centres,
    heading_rotations,
    to_cells,
    to_meters,
)
from predictors.dilong.training import build_model, load_checkpoint
from predictors.protocol import BasePredictor, Forecast, PredictionRequest, SceneContext

#: Where the shipped checkpoints live; each may be named without folder or ``.pt`` suffix.
SHIPPED_DIR = Path(__file__).with_name("checkpoints")
#: The shipped long-term SDD checkpoint (trained with the ``cpu`` preset, its sampling temperature
#: and waypoint draw chosen on validation; see the README).
DEFAULT_CHECKPOINT = SHIPPED_DIR / "sdd_long_cpu_v3.pt"
#: The default before it (the ``cpu-v1`` preset: crops centred on the agent), still shipped by name.
PREVIOUS_DEFAULT = "sdd_long_cpu_v2"
#: The first default (``sdd_long_cpu_v2``'s weights at Y-Net's temperature 1.8): what every env
#: config and policy run that named no checkpoint used until training began to pin the default by name.
FIRST_DEFAULT = "sdd_long_cpu"
#: The shipped checkpoint a predictor without one is given, by the setting's frames per second
#: (long term 1 fps, short term 2.5 fps), where one is shipped.
DEFAULT_BY_FPS = {1.0: DEFAULT_CHECKPOINT, 2.5: SHIPPED_DIR / "sdd_short_cpu.pt"}


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints shipped with the package (usable as ``checkpoint=NAME``)."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.pt"))


def resolve_checkpoint(checkpoint: str | Path | None, fps: float | None = None) -> Path:
    """The file a ``checkpoint`` argument names: a path, a shipped checkpoint's name, or None
    for the shipped default of the setting ``fps`` asks for (long term without it)."""
    if not checkpoint:
        return DEFAULT_BY_FPS.get(float(fps), DEFAULT_CHECKPOINT) if fps is not None else DEFAULT_CHECKPOINT
    path = Path(checkpoint)
    named = SHIPPED_DIR / f"{checkpoint}.pt"
    if not path.is_file() and path.name == str(checkpoint) and path.suffix == "" and named.is_file():
        return named
    return path


class DiLongPredictor(BasePredictor):
    """Di-Long's student as a `Predictor` (metres in and out); registered as ``"dilong"``."""

    _name = "dilong"
    needs_context = True

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        fps: float | None = None,
        obs_len: int | None = None,
        pred_len: int | None = None,
        max_neighbours: int = 16,
        neighbour_radius: float = 20.0,
        batch_size: int = 256,
        threads: int | None = None,
    ):
        """``threads``: torch intra-op threads while forecasting (restored after each call); None
        leaves torch's setting. Decoding is a long chain of small ops, and one thread is faster
        than two whenever another process (an env worker, a training job) holds a core."""
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be None or at least 1, got {threads}")
        self.threads = threads
        path = resolve_checkpoint(checkpoint, fps)
        if not path.is_file():
            hint = (
                "no Di-Long checkpoint for this setting is shipped with this install; train one with "
                "`dilong predict train` and pass checkpoint=... (env: predictor_kwargs={'checkpoint': ...})"
                if not checkpoint
                else f"check the path, or name a shipped checkpoint ({', '.join(shipped_checkpoints())})"
            )
            raise FileNotFoundError(f"Di-Long checkpoint {path} does not exist: {hint}")
        payload = load_checkpoint(path)
        self.net, self.spec, self.train_config = build_model(payload, path)
        self.net.eval()
        self.checkpoint = str(path)
        #: what forecast caches key on: the weights' content, whichever file they came from
        self.cache_identity = "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        cfg = self.net.config
        super().__init__(float(payload["fps"]), int(cfg.obs_len), int(cfg.pred_len))
        asked = (fps, obs_len, pred_len)
        have = (self._fps, self._obs_len, self._pred_len)
        for name, want, got in zip(("fps", "obs_len", "pred_len"), asked, have, strict=True):
            if want is not None and not np.isclose(want, got):
                raise ValueError(
                    f"checkpoint {path} was trained for fps {have[0]:g} with {have[1]} + {have[2]} steps, "
                    f"but {name} {want} was requested"
                )
        self.max_neighbours = max_neighbours
        self.neighbour_radius = neighbour_radius
        self.batch_size = batch_size
        self._maps = SceneMaps()
        self._known: set[str] = set()

    def __repr__(self) -> str:
        return f"DiLongPredictor({self.checkpoint!r}, fps={self._fps:g}, {self._obs_len}+{self._pred_len})"

    # ----------------------------------------------------------------- helpers
    def _scene_key(self, context: SceneContext | None) -> str:
        """The crop cache's key for this context's map (registered on first sight)."""
        if context is None:
            key, labels, mpp = "none", None, 1.0
        else:
            key = f"{context.scene_id}@{context.meters_per_pixel:.9g}"
            labels, mpp = context.labels(), context.meters_per_pixel
        if key not in self._known:
            self._maps.add(key, labels, mpp)
            self._known.add(key)
        return key

    def _batch_neighbours(self, history: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each agent's neighbours = the other agents of the request within ``neighbour_radius``."""
        a = history.shape[0]
        m = min(self.max_neighbours, max(a - 1, 0))
        nb = np.zeros((a, m, self._obs_len, 2))
        mask = np.zeros((a, m, self._obs_len), bool)
        if m == 0:
            return nb, mask
        d = np.linalg.norm(history[:, None, -1] - history[None, :, -1], axis=-1)
        np.fill_diagonal(d, np.inf)
        order = np.argsort(d, axis=1)[:, :m]
        near = np.take_along_axis(d, order, axis=1) <= self.neighbour_radius
        nb[:] = history[order]
        mask[:] = near[..., None]
        nb[~mask] = 0.0
        return nb, mask

    # ----------------------------------------------------------------- protocol
    @torch.inference_mode()
    def predict(
        self, request: PredictionRequest, num_samples: int, generator: np.random.Generator
    ) -> Forecast:
        request.validate(self._obs_len, self._pred_len)
        history = np.asarray(request.history, np.float64)
        a = history.shape[0]
        if a == 0:
            return Forecast(np.zeros((0, num_samples, self._pred_len, 2)))
        if request.neighbours is not None:
            nb = np.asarray(request.neighbours, np.float64)
            nb_mask = np.asarray(request.neighbour_mask, bool) if request.neighbour_mask is not None else None
            if nb_mask is None:
                nb_mask = np.isfinite(nb).all(axis=-1)
        else:
            nb, nb_mask = self._batch_neighbours(history)
        key = self._scene_key(request.context)
        torch_gen = torch.Generator().manual_seed(int(generator.integers(2**63 - 1)))
        previous = torch.get_num_threads()
        if self.threads is not None and self.threads != previous:
            torch.set_num_threads(self.threads)
        try:
            return Forecast(self._forecast(history, nb, nb_mask, key, num_samples, torch_gen))
        finally:
            if torch.get_num_threads() != previous:
                torch.set_num_threads(previous)

    def _forecast(
        self, history: np.ndarray, nb: np.ndarray, nb_mask: np.ndarray, key: str, num_samples: int,
        torch_gen: torch.Generator,
    ) -> np.ndarray:  # fmt: skip
        a = history.shape[0]
        out = np.empty((a, num_samples, self._pred_len, 2))
        for start in range(0, a, self.batch_size):
            sl = slice(start, start + self.batch_size)
            centres = crop_centres(history[sl], self.spec)
            rotation = heading_rotations(history[sl], self.spec)
            semantic = crop_batch(self._maps, [key] * len(centres), centres, self.spec, rotation=rotation)
            valid_nb = np.where(nb_mask[sl][..., None], nb[sl], centres[:, None, None])
            nb_cells = to_cells(valid_nb, centres, self.spec, rotation=rotation)
            batch = {
                "obs": torch.as_tensor(
                    to_cells(history[sl], centres, self.spec, rotation=rotation), dtype=torch.float32
                ),
                "semantic": torch.as_tensor(semantic),
                "neighbours": torch.as_tensor(nb_cells, dtype=torch.float32),
                "neighbour_mask": torch.as_tensor(nb_mask[sl]),
            }
            cells = self.net.predict(batch, num_samples, torch_gen).numpy().astype(np.float64)
            out[sl] = to_meters(cells, centres, self.spec, rotation=rotation)
        return out
