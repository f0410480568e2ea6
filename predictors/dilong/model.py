"""Di-Long (Das et al.): a student forecaster distilled from a teacher that observes longer.

Units: everything here is in crop cells (float, x = column, y = row, origin at the top-left
corner of the crop, see :mod:`predictors.dilong.heatmaps`); the caller converts metres to cells
and back and builds the agent-centred crops. Windows follow the paper: the student observes
steps ``0..K_p-1`` of a window and forecasts ``K_p..K_p+K_f-1``; the teacher observes
``0..K_p+K_a-1`` and forecasts ``K_p+K_a..K_p+K_f-1``. Only the student runs at inference.

A batch is a dict of tensors (B agents, M neighbour slots, C = ``n_semantic`` classes):

- ``traj`` (B, K_p + K_f, 2): the whole window, for :meth:`DiLongNet.loss`; :meth:`DiLongNet.predict`
  takes ``obs`` (B, K_p, 2) instead (or the first K_p rows of ``traj``);
- ``semantic`` (B, C, G, G) one-hot crop centred on the agent's current position (step K_p-1),
  not needed when ``use_semantic_map`` is off;
- ``neighbours`` (B, M, T, 2) cells and ``neighbour_mask`` (B, M, T) bool (True = valid row),
  optional (no social tokens without them), with T >= K_p rows from the window's start: the
  student reads rows 0..K_p-1 only, the teacher rows 0..K_p+K_a-1 (those the batch lacks are
  masked), so a batch may carry the whole window (T = K_p + K_f) without leaking the future.

Other keys are ignored.

Where the paper is silent we follow Y-Net / Goal-SAR, and say so where it matters:

- heatmaps are peak-1 Gaussians (Goal-SAR), the goal loss is the per-cell mean BCE times
  ``goal_bce_scale`` (a scale, not a ``pos_weight``: the optimum stays the calibrated target
  map, which the samplers draw from);
- during training both temporal modules are conditioned on the ground-truth goal and waypoint
  heatmaps (Y-Net / Goal-SAR teacher forcing), and run teacher-forced over the true rows;
- the teacher's ``x^TS`` view takes the student's *sigmoid* maps ``z^S[0:K_a]`` (peak-1 like the
  Gaussians they replace) with gradients flowing into the student;
- ``v^T`` is detached in the trajectory distillation term, so the student follows the teacher
  and not the reverse (the paper's term reaches the student either way);
- the teacher's waypoint is the middle of its own horizon, step ``(K_f - K_a) // 2`` of its
  output, mirroring the student's ``K_f // 2`` (the paper builds teacher and student alike);
- teacher modules that no loss term of the chosen ``distillation`` needs are not built: the
  student's parameters never depend on them (the goal and temporal parts share no weights and
  the temporal modules see ground-truth goals in training), so dropping them changes nothing
  the student learns and saves their compute;
- positions enter the temporal module relative to the agent's current position, divided by
  half the crop side; ``L_traj`` is measured in cells squared;
- ``goal_bce_scale`` and ``lambda_traj``: Y-Net scales its BCE by 1000 (on sum-to-one maps),
  Goal-SAR more; with peak-1 maps a mean-BCE scale of 100 gives goal terms of a few units, like
  the trajectory terms in cells^2 at lambda 1. As the goal and temporal modules share no weights,
  under Adam these two mostly set the logged magnitudes (they matter for gradient clipping).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from predictors.dilong.goal_module import CENTRE_CHANNELS, DECODER_CHANNELS, ENCODER_CHANNELS, GoalModule
from predictors.dilong.heatmaps import GaussianTemplate
from predictors.dilong.sampling import (
    CWS_PAD,
    CWS_RATIO,
    CWS_SIGMA_FACTOR,
    CWS_THRESHOLD,
    sample_goals,
    sample_waypoints,
)
from predictors.dilong.temporal_module import TemporalModule

Distillation = Literal["none", "goal", "trajectory", "full"]
_DISTILLATIONS = ("none", "goal", "trajectory", "full")
Batch = dict[str, torch.Tensor]


@dataclass
class DiLongConfig:
    """Sizes, loss weights and ablation switches of a :class:`DiLongNet` (lengths: steps, sizes: cells)."""

    obs_len: int = 5  # K_p, student observation (current position included)
    pred_len: int = 30  # K_f, student forecast
    anchor: int | None = None  # K_a, extra steps the teacher observes; None -> K_f // 2 (the paper's)
    grid: int = 64  # G, crop side in cells; a multiple of 2 ** len(unet_encoder) and of patch_size
    n_semantic: int = 6  # C, semantic classes of the crop
    sigma: float = 2.0  # heatmap Gaussian standard deviation, cells
    heatmap_radius: int | None = None  # template half-size, cells; None -> ceil(4 sigma)
    unet_encoder: tuple[int, ...] = ENCODER_CHANNELS  # Y-Net's
    unet_decoder: tuple[int, ...] = DECODER_CHANNELS
    unet_centre: int = CENTRE_CHANNELS
    d_model: int = 64  # temporal module width
    n_layers: int = 2
    n_heads: int = 4
    kv_heads: int = 1  # key/value heads shared by the query heads: 1 = multi-query, n_heads = standard
    ff_mult: int = 4  # MLP hidden width = ff_mult * d_model
    dropout: float = 0.0
    chunk: int = 1  # future positions per temporal token (1: one token per step, as in the paper)
    patch_size: int = 8  # ViT patch side, cells
    temperature: float = 1.8  # on the logits before the sigmoid when sampling (Y-Net: 1.8 long, 1.0 short)
    ttst: bool = True  # Y-Net's test-time sampling trick for the goals
    ttst_draws: int = 10000
    ttst_threshold: float = 0.002  # relative to the map maximum (Y-Net: 0.002 long, 0.01 short)
    kmeans_iters: int = 10  # fixed Lloyd iterations after k-means++
    waypoint_sigma_factor: float = CWS_SIGMA_FACTOR  # Y-Net's conditional waypoint sampling
    waypoint_ratio: float = CWS_RATIO
    waypoint_pad: float = CWS_PAD  # cells
    waypoint_threshold: float = CWS_THRESHOLD
    waypoint_expectation: bool = False  # take the conditioned map's mean instead of a draw
    lambda_traj: float = 1.0  # lambda in L = L_goal + lambda L_traj (L_traj in cells^2)
    goal_bce_scale: float = 100.0  # multiplies every per-cell mean BCE
    w_goal_student: float = 1.0  # weights of the six terms (the paper: all 1)
    w_goal_teacher: float = 1.0
    w_goal_distill: float = 1.0
    w_traj_student: float = 1.0
    w_traj_teacher: float = 1.0
    w_traj_distill: float = 1.0
    distillation: Distillation = "full"  # which distillation terms: none, goal, trajectory, full
    use_semantic_map: bool = True  # feed M to the goal and temporal modules
    use_social: bool = True  # social tokens from the neighbours
    use_waypoint: bool = True  # condition on the K_f // 2 waypoint besides the goal
    use_goal: bool = True  # the goal module at all (off: the ablation's goal-free rows, one trajectory)
    goal_coords: bool = False  # the decoder's own tokens also embed the vectors to goal and waypoint

    def __post_init__(self) -> None:
        if self.anchor is None:
            self.anchor = self.pred_len // 2
        self.unet_encoder, self.unet_decoder = tuple(self.unet_encoder), tuple(self.unet_decoder)
        if self.obs_len < 1 or self.pred_len < 2:
            raise ValueError(f"need obs_len >= 1 and pred_len >= 2, got {self.obs_len}, {self.pred_len}")
        if not 0 <= self.anchor < self.pred_len:
            raise ValueError(f"anchor K_a must be in [0, pred_len = {self.pred_len}), got {self.anchor}")
        if self.chunk < 1:
            raise ValueError(
                f"chunk (future positions per temporal token) must be at least 1, got {self.chunk}"
            )
        if self.distillation not in _DISTILLATIONS:
            raise ValueError(f"distillation must be one of {_DISTILLATIONS}, got {self.distillation!r}")
        if not self.use_goal and (self.distillation != "none" or self.use_waypoint or self.goal_coords):
            raise ValueError(
                "use_goal False (no goal module) needs distillation 'none', use_waypoint False and "
                f"goal_coords False, got {self.distillation!r}, {self.use_waypoint}, {self.goal_coords}"
            )
        multiple = 2 ** len(self.unet_encoder)
        if self.grid % multiple or self.grid % self.patch_size:
            raise ValueError(
                f"grid {self.grid} must be a multiple of {multiple} (U-Net depth) "
                f"and of patch_size {self.patch_size}"
            )

    @classmethod
    def short_term(cls, **overrides: object) -> DiLongConfig:
        """The short-term protocol (8 observed, 12 forecast steps) with Y-Net's short-term sampling."""
        base = {"obs_len": 8, "pred_len": 12, "temperature": 1.0, "ttst_threshold": 0.01}
        return cls(**{**base, **overrides})  # type: ignore[arg-type]

    def cpu(self) -> DiLongConfig:
        """This config with the U-Net halved in width (about 4x fewer U-Net FLOPs), for CPU training."""
        return replace(
            self,
            unet_encoder=tuple(c // 2 for c in self.unet_encoder),
            unet_decoder=tuple(c // 2 for c in self.unet_decoder),
            unet_centre=self.unet_centre // 2,
        )

    @property
    def k_a(self) -> int:
        """K_a, resolved."""
        assert self.anchor is not None
        return self.anchor

    @property
    def distill_goal(self) -> bool:
        """Whether the goal distillation (teacher goal module and its x^TS view) is on."""
        return self.distillation in ("goal", "full")

    @property
    def distill_trajectory(self) -> bool:
        """Whether the temporal distillation (teacher temporal module) is on."""
        return self.distillation in ("trajectory", "full")


class DiLongNet(nn.Module):
    """Student and teacher goal and temporal modules, the paper's losses, and student sampling."""

    def __init__(self, config: DiLongConfig):
        super().__init__()
        self.config = c = config
        self.template = GaussianTemplate(c.sigma, c.heatmap_radius)
        n_sem = c.n_semantic if c.use_semantic_map else 0
        unet = {"encoder": c.unet_encoder, "decoder": c.unet_decoder, "centre": c.unet_centre}
        self.student_goal = GoalModule(c.obs_len, c.pred_len, n_sem, **unet) if c.use_goal else None
        self.student_temporal = self._temporal(c.obs_len, c.pred_len)
        teacher_obs, teacher_pred = c.obs_len + c.k_a, c.pred_len - c.k_a
        self.teacher_goal = GoalModule(teacher_obs, teacher_pred, n_sem, **unet) if c.distill_goal else None
        self.teacher_temporal = self._temporal(teacher_obs, teacher_pred) if c.distill_trajectory else None

    def _temporal(self, obs_len: int, pred_len: int) -> TemporalModule:
        c = self.config
        return TemporalModule(
            obs_len,
            pred_len,
            c.grid,
            goal_channels=(2 if c.use_waypoint else 1) if c.use_goal else 0,
            n_semantic=c.n_semantic if c.use_semantic_map else 0,
            neighbour_len=obs_len if c.use_social else 0,  # a neighbour is seen over the same rows
            d_model=c.d_model,
            n_layers=c.n_layers,
            n_heads=c.n_heads,
            kv_heads=c.kv_heads,
            patch_size=c.patch_size,
            ff_mult=c.ff_mult,
            dropout=c.dropout,
            chunk=c.chunk,
            goal_coords=c.goal_coords,
        )

    # ----------------------------------------------------------------- helpers
    @property
    def scale(self) -> float:
        """Cells per normalised unit of the temporal module: half the crop side."""
        return self.config.grid / 2.0

    def _semantic(self, batch: Batch) -> torch.Tensor | None:
        c = self.config
        if not c.use_semantic_map:
            return None
        sem = batch.get("semantic")
        if sem is None or sem.shape[1:] != (c.n_semantic, c.grid, c.grid):
            got = None if sem is None else tuple(sem.shape)
            raise ValueError(f"batch['semantic'] must be (B, {c.n_semantic}, {c.grid}, {c.grid}), got {got}")
        return sem

    def _social(
        self, batch: Batch, origin: torch.Tensor, rows: int
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Normalised neighbour rows 0..rows-1 (B, M, rows, 2) relative to ``origin`` (B, 2), and their mask.

        The batch may carry more rows (the whole window): only the first ``rows`` are read, so
        the student never sees a neighbour's future. Rows the batch lacks (the teacher's anchor
        span when only K_p rows are given) are masked.
        """
        c = self.config
        nb = batch.get("neighbours")
        if not c.use_social or nb is None:
            return None, None
        b = origin.shape[0]
        if nb.ndim != 4 or nb.shape[0] != b or nb.shape[3] != 2 or nb.shape[2] < c.obs_len:
            raise ValueError(
                f"batch['neighbours'] must be (B={b}, M, >= K_p={c.obs_len}, 2), got {tuple(nb.shape)}"
            )
        mask = batch.get("neighbour_mask")
        if mask is None:
            mask = torch.ones(nb.shape[:3], dtype=torch.bool, device=nb.device)
        if mask.shape != nb.shape[:3] or mask.dtype != torch.bool:
            raise ValueError(
                f"batch['neighbour_mask'] must be bool {tuple(nb.shape[:3])}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        nb, mask = nb[:, :, :rows], mask[:, :, :rows]
        if nb.shape[2] < rows:
            missing = rows - nb.shape[2]
            nb = F.pad(nb, (0, 0, 0, missing))
            mask = F.pad(mask, (0, missing), value=False)
        nb = (nb - origin[:, None, None]) / self.scale
        nb = torch.where(mask[..., None], nb, torch.zeros_like(nb))  # NaN padding must not leak
        return nb, mask

    def _norm(self, p: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        return (p - origin[:, None]) / self.scale

    def _bce(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(logits, target) * self.config.goal_bce_scale

    @staticmethod
    def _sq(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Squared L2 per step, averaged over steps and agents."""
        return ((pred - target) ** 2).sum(-1).mean()

    def goal_logits(self, obs: torch.Tensor, semantic: torch.Tensor | None) -> torch.Tensor:
        """The student's heatmap logits z^S (B, K_f, G, G) from its K_p observed rows (B, K_p, 2)."""
        if self.student_goal is None:
            raise ValueError("this Di-Long has no goal module (use_goal False): it has no goal heatmaps")
        return self.student_goal(self.template.encode(obs, self.config.grid), semantic)

    # ----------------------------------------------------------------- training
    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss ``L_goal + lambda L_traj`` and its named (detached) terms, as in the paper."""
        c = self.config
        k_p, k_f, k_a, g = c.obs_len, c.pred_len, c.k_a, c.grid
        traj = batch["traj"]
        if traj.ndim != 3 or traj.shape[1:] != (k_p + k_f, 2):
            raise ValueError(
                f"batch['traj'] must be (B, K_p + K_f = {k_p + k_f}, 2) cells, got {tuple(traj.shape)}"
            )
        sem = self._semantic(batch)
        zero = traj.new_zeros(())
        # (B, K_p + K_f, G, G) heatmaps: the goal modules' inputs and targets, the decoders' z_hat
        heat = self.template.encode(traj, g) if c.use_goal else None
        u_f = heat[:, k_p:] if heat is not None else None

        # goal modules
        goal_s = goal_t = goal_d = zero
        if self.student_goal is not None:
            z_s = self.student_goal(heat[:, :k_p], sem)
            goal_s = self._bce(z_s, u_f)
        if self.teacher_goal is not None:
            x_t = heat[:, : k_p + k_a]
            x_ts = torch.cat([heat[:, :k_p], torch.sigmoid(z_s[:, :k_a])], dim=1)
            sem2 = None if sem is None else torch.cat([sem, sem])
            z_t, z_ts = self.teacher_goal(torch.cat([x_t, x_ts]), sem2).chunk(2)
            target = u_f[:, k_a:]
            goal_t = self._bce(z_t, target)
            # The paper writes BCE(z^TS[k], U_f[k]); the teacher's k-th output is step K_a + k (as in
            # its L_goal^T), so the target is U_f[K_a + k]: the paper's index is a typo.
            goal_d = self._bce(z_ts, target)

        # temporal modules, conditioned on the true goal (and waypoint), teacher-forced
        origin = traj[:, k_p - 1]
        nb, nb_mask = self._social(batch, origin, k_p)
        wp_s = k_f // 2
        cond_s = [k_f - 1, wp_s] if c.use_waypoint else [k_f - 1]
        fut = self._norm(traj[:, k_p:], origin)
        if c.use_goal:
            mem_s = self.student_temporal.memory(u_f[:, cond_s], sem, nb, nb_mask, fut[:, cond_s])
        else:
            mem_s = self.student_temporal.memory(None, sem, nb, nb_mask, sequences=traj.shape[0])
        # v and targets in cells relative to the current position (a shift leaves the loss unchanged)
        v_s = self.student_temporal(self._norm(traj[:, :k_p], origin), fut, mem_s) * self.scale
        fut_cells = fut * self.scale
        traj_s = self._sq(v_s, fut_cells)
        traj_t = traj_d = zero
        if self.teacher_temporal is not None:
            wp_t = k_a + (k_f - k_a) // 2
            cond_t = [k_f - 1, wp_t] if c.use_waypoint else [k_f - 1]
            nb_t, nb_mask_t = self._social(batch, origin, k_p + k_a)
            mem_t = self.teacher_temporal.memory(u_f[:, cond_t], sem, nb_t, nb_mask_t, fut[:, cond_t])
            obs_t = self._norm(traj[:, : k_p + k_a], origin)
            v_t = self.teacher_temporal(obs_t, fut[:, k_a:], mem_t) * self.scale
            traj_t = self._sq(v_t, fut_cells[:, k_a:])
            traj_d = self._sq(v_s[:, k_a:], v_t.detach())  # the student follows the teacher

        l_goal = c.w_goal_student * goal_s + c.w_goal_teacher * goal_t + c.w_goal_distill * goal_d
        l_traj = c.w_traj_student * traj_s + c.w_traj_teacher * traj_t + c.w_traj_distill * traj_d
        total = l_goal + c.lambda_traj * l_traj
        terms = {
            "goal_student": goal_s,
            "goal_teacher": goal_t,
            "goal_distill": goal_d,
            "traj_student": traj_s,
            "traj_teacher": traj_t,
            "traj_distill": traj_d,
            "goal": l_goal,
            "traj": l_traj,
            "total": total,
        }
        return total, {k: v.detach() for k, v in terms.items()}

    # ----------------------------------------------------------------- inference
    @torch.inference_mode()
    def predict(self, batch: Batch, num_samples: int, generator: torch.Generator) -> torch.Tensor:
        """S sampled futures (B, S, K_f, 2) in cells from the student alone; randomness from ``generator``.

        Goal module -> S goals (TTST or plain draws) -> one waypoint per goal (Y-Net's conditional
        sampling) -> re-encoded ``z_hat`` -> the temporal module decoded autoregressively per sample.
        """
        c = self.config
        obs = batch.get("obs")
        if obs is None:
            obs = batch["traj"][:, : c.obs_len]
        if obs.ndim != 3 or obs.shape[1:] != (c.obs_len, 2):
            raise ValueError(f"batch['obs'] must be (B, K_p = {c.obs_len}, 2) cells, got {tuple(obs.shape)}")
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        was_training = self.training
        if was_training:  # eval() walks every submodule: ~6 % of an online forecast in the env
            self.eval()
        try:
            b, s = obs.shape[0], num_samples
            sem = self._semantic(batch)
            origin = obs[:, -1]
            if not c.use_goal:  # nothing to sample: one trajectory per agent, repeated
                nb, nb_mask = self._social(batch, origin, c.obs_len)
                memory = self.student_temporal.memory(None, sem, nb, nb_mask, sequences=b)
                future = self.student_temporal.generate(self._norm(obs, origin), memory) * self.scale
                return (future + origin[:, None])[:, None].expand(b, s, c.pred_len, 2).clone()
            logits = self.goal_logits(obs, sem)
            goals = sample_goals(
                logits[:, c.pred_len - 1],
                s,
                c.temperature,
                generator,
                ttst=c.ttst,
                ttst_draws=c.ttst_draws,
                ttst_threshold=c.ttst_threshold,
                kmeans_iters=c.kmeans_iters,
            )
            waypoints = None
            if c.use_waypoint:
                waypoints = sample_waypoints(
                    logits[:, c.pred_len // 2],
                    goals,
                    obs[:, -1],
                    c.temperature,
                    generator,
                    sigma_factor=c.waypoint_sigma_factor,
                    ratio=c.waypoint_ratio,
                    pad=c.waypoint_pad,
                    rel_threshold=c.waypoint_threshold,
                    expectation=c.waypoint_expectation,
                )
            points = goals[:, :, None] if waypoints is None else torch.stack([goals, waypoints], dim=2)
            z_hat = self.template.encode(points, c.grid).flatten(0, 1)  # (B * S, 1 or 2, G, G)
            nb, nb_mask = self._social(batch, origin, c.obs_len)
            targets = ((points - origin[:, None, None]) / self.scale).flatten(0, 1)  # (B * S, 1 or 2, 2)
            memory = self.student_temporal.memory(z_hat, sem, nb, nb_mask, targets)
            obs_n = self._norm(obs, origin).repeat_interleave(s, dim=0)
            future = self.student_temporal.generate(obs_n, memory) * self.scale
            return future.view(b, s, c.pred_len, 2) + origin[:, None, None]
        finally:
            if was_training:
                self.train()
