"""Goal and waypoint sampling from heatmap logits (Y-Net), batched and driven by one torch.Generator.

All coordinates are crop cells (x = column, y = row, origin at the top-left corner); a sampled
cell is returned as its centre ``(j + 0.5, i + 0.5)``. Maps are ``sigmoid(logits / temperature)``
as in Y-Net (temperature 1.8 long-term, 1.0 short-term). Every random draw takes the passed
``generator`` (which must live on the logits' device), never the global RNG, so forecasts repeat
exactly under a reseeded generator.
"""

from __future__ import annotations

import torch

#: Y-Net's conditional waypoint sampling (``CWS_params`` of its long-term configs).
CWS_SIGMA_FACTOR = 6.0
CWS_RATIO = 2.0
CWS_PAD = 5.0  # Y-Net pads the goal distance by 5 px of its resized map; here in cells
CWS_THRESHOLD = 0.05  # Y-Net's rel_threshold when drawing the waypoint
_FLOAT32_CDF_CELLS = 4096  # maps up to this many cells sum their CDF in float32 (see `_draw`)


def cell_centres(
    grid: int, device: torch.device | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """(G*G, 2) centres (x, y) of the cells in row-major order."""
    c = torch.arange(grid, device=device, dtype=dtype) + 0.5
    ys, xs = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)


def softargmax(logits: torch.Tensor) -> torch.Tensor:
    """Expected cell centre (..., 2) under the spatial softmax of logits (..., G, G) (Y-Net's)."""
    grid = logits.shape[-1]
    probs = torch.softmax(logits.flatten(-2), dim=-1)
    return probs @ cell_centres(grid, logits.device, probs.dtype)


def _threshold(probs: torch.Tensor, rel: float) -> torch.Tensor:
    """Zero the cells of each row (N, P) below ``rel`` x its maximum (Y-Net's ``rel_threshold``)."""
    if rel <= 0:
        return probs
    return probs * (probs >= rel * probs.amax(dim=-1, keepdim=True))


def _map_probs(logits: torch.Tensor, temperature: float) -> torch.Tensor:
    """sigmoid(logits / T) per row (N, P), rescaled to a row maximum of 1 (the draws are unchanged).

    Working from the log-sigmoid keeps a map whose logits are all very negative from underflowing
    to all zeros, which ``torch.multinomial`` would refuse.
    """
    log_p = torch.nn.functional.logsigmoid(logits / temperature)
    return torch.exp(log_p - log_p.amax(dim=-1, keepdim=True))


def _draw(probs: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """n cell indices per row of probs (N, P) >= 0, with replacement, by inverse-CDF lookup.

    Same distribution as ``torch.multinomial(probs, n, replacement=True)``, but one uniform per
    draw instead of one exponential per cell (the latter costs ~60 ms for 400 rows of 4096 cells).
    The CDF is summed in the maps' float32 up to 4096 cells (a cell's mass is then off by at most
    ~1e-4 of the total, far below what a draw resolves) and in float64 beyond, where the error of
    a float32 running sum would grow with the paper's 256 x 256 maps; float64 costs ~3x here.
    """
    cdf = (probs.double() if probs.shape[-1] > _FLOAT32_CDF_CELLS else probs).cumsum(-1)
    u = torch.rand(probs.shape[0], n, generator=generator, dtype=cdf.dtype, device=probs.device)
    # right=True skips zero-mass cells: the first index whose CDF exceeds u has mass
    idx = torch.searchsorted(cdf, u * cdf[:, -1:], right=True)
    return idx.clamp_max(probs.shape[-1] - 1)


def weighted_kmeans(
    points: torch.Tensor, weights: torch.Tensor, k: int, generator: torch.Generator, iters: int = 10
) -> torch.Tensor:
    """Batched Lloyd k-means of weighted points (B, P, 2), weights (B, P) >= 0 -> centres (B, k, 2).

    Initialised by weighted k-means++ (each new centre drawn with probability ~ w * D^2) from the
    generator, then ``iters`` fixed Lloyd iterations (no tolerance test, so the cost is fixed and
    the result deterministic). A cluster that empties keeps its previous centre.
    """
    b = points.shape[0]
    rows = torch.arange(b, device=points.device)
    w = weights.to(points.dtype)
    px, py = points[..., 0], points[..., 1]

    def dist2(c: torch.Tensor) -> torch.Tensor:  # (B, 2) -> (B, P)
        return (px - c[:, :1]) ** 2 + (py - c[:, 1:]) ** 2

    first = _draw(w, 1, generator).squeeze(1)
    centres = [points[rows, first]]
    d2 = dist2(centres[0])
    for _ in range(1, k):
        score = w * d2
        # fewer distinct support points than clusters: fall back to the weights (a duplicate centre)
        score = torch.where(score.sum(-1, keepdim=True) > 0, score, w)
        nxt = points[rows, _draw(score, 1, generator).squeeze(1)]
        centres.append(nxt)
        d2 = torch.minimum(d2, dist2(nxt))
    c = torch.stack(centres, dim=1)  # (B, k, 2)
    wp = points * w[..., None]
    for _ in range(iters):
        # |p - c|^2 up to the per-point |p|^2, which argmin over c ignores: |c|^2 - 2 p.c
        assign = ((c * c).sum(-1)[:, None, :] - 2.0 * (points @ c.transpose(1, 2))).min(dim=-1).indices
        mass = w.new_zeros(b, k).scatter_add_(1, assign, w)
        sums = wp.new_zeros(b, k, 2).scatter_add_(1, assign[..., None].expand(-1, -1, 2), wp)
        c = torch.where(mass[..., None] > 0, sums / mass.clamp_min(1e-12)[..., None], c)
    return c


def sample_goals(
    logits: torch.Tensor,
    n_samples: int,
    temperature: float,
    generator: torch.Generator,
    ttst: bool,
    ttst_draws: int = 10000,
    ttst_threshold: float = 0.002,
    clusters: int | None = None,
    kmeans_iters: int = 10,
) -> torch.Tensor:
    """``n_samples`` goals (B, n_samples, 2) in cells from goal logits (B, G, G).

    Plain sampling draws cells from ``sigmoid(logits / temperature)`` with replacement. The
    test-time sampling trick (Y-Net's TTST) draws ``ttst_draws`` cells with replacement after
    zeroing those below ``ttst_threshold`` x the map's maximum, clusters them with k-means into
    ``clusters`` centres (default ``n_samples - 1``) and prepends the softargmax of the raw logits
    (Y-Net's first goal). With fewer clusters than ``n_samples - 1`` the rest are plain draws
    from the thresholded map. Drawing ``ttst_draws`` samples and clustering them is computed
    exactly as weighted k-means over the cells, weighted by how often each was drawn.
    """
    if logits.ndim != 3 or logits.shape[-1] != logits.shape[-2]:
        raise ValueError(f"logits must be (B, G, G), got shape {tuple(logits.shape)}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    grid = logits.shape[-1]
    centres = cell_centres(grid, logits.device, logits.dtype)
    probs = _map_probs(logits.flatten(1), temperature)
    if not ttst:
        return centres[_draw(probs, n_samples, generator)]
    clusters = n_samples - 1 if clusters is None else clusters
    if not 0 <= clusters <= n_samples - 1:
        raise ValueError(f"clusters must be in [0, n_samples - 1 = {n_samples - 1}], got {clusters}")
    probs = _threshold(probs, ttst_threshold)
    parts = [softargmax(logits)[:, None]]
    if clusters:
        draws = _draw(probs, ttst_draws, generator)
        counts = torch.zeros_like(probs).scatter_add_(1, draws, torch.ones_like(draws, dtype=probs.dtype))
        # cluster only the drawn cells (most of the map is never drawn), most-drawn first
        support = int((counts > 0).sum(1).max())
        counts, order = torch.sort(counts, dim=1, descending=True, stable=True)
        counts, order = counts[:, :support], order[:, :support]
        parts.append(weighted_kmeans(centres[order], counts, clusters, generator, kmeans_iters))
    extra = n_samples - 1 - clusters
    if extra:
        parts.append(centres[_draw(probs, extra, generator)])
    return torch.cat(parts, dim=1)


def waypoint_prior(
    goals: torch.Tensor,
    last_obs: torch.Tensor,
    grid: int,
    sigma_factor: float = CWS_SIGMA_FACTOR,
    ratio: float = CWS_RATIO,
    pad: float = CWS_PAD,
    fraction: float = 0.5,
) -> torch.Tensor:
    """Log of Y-Net's anisotropic Gaussian (B, S, G*G) between the last observation and each goal.

    Its mean lies ``fraction`` of the way from the goal to the last observation (the midpoint
    for Di-Long's single waypoint, as in Y-Net). With ``n = |last - goal| + pad``, the standard
    deviation is ``n / (sigma_factor * ratio)`` along the goal direction and ``n / sigma_factor``
    across it: the orientation of Y-Net's default ``rot=True``. Unnormalised (the caller
    normalises the product with the waypoint map).
    """
    return _prior_quadratic(goals, last_obs, grid, sigma_factor, ratio, pad, fraction).mul_(-0.5).flatten(-2)


def _prior_quadratic(
    goals: torch.Tensor,
    last_obs: torch.Tensor,
    grid: int,
    sigma_factor: float,
    ratio: float,
    pad: float,
    fraction: float,
) -> torch.Tensor:
    """The prior's squared Mahalanobis distance (B, S, G, G): ``-2 x`` its log, row-major cells.

    In the rotated frame the distance is ``a^2 + c^2`` with ``a`` and ``c`` affine in the cell
    centre ``(x_j, y_i)``; each is a column term plus a row term, so the full maps come from
    outer sums of (B, S, G) vectors: two full-size passes per coordinate instead of five.
    """
    d = last_obs[:, None, :] - goals  # (B, S, 2)
    mean = goals + fraction * d
    length = d.norm(dim=-1, keepdim=True)
    along = torch.where(length > 1e-6, d / length.clamp_min(1e-6), torch.tensor([1.0, 0.0]).to(d))
    across = torch.stack([-along[..., 1], along[..., 0]], dim=-1)
    n = length + pad
    s_along, s_across = n / (sigma_factor * ratio), n / sigma_factor  # (B, S, 1)
    c = torch.arange(grid, device=goals.device, dtype=goals.dtype) + 0.5  # cell centres along an axis
    dx, dy = c - mean[..., :1], c - mean[..., 1:]  # (B, S, G): column and row offsets from the mean
    total = None
    for axis, sd in ((along, s_along), (across, s_across)):
        col = dx * (axis[..., :1] / sd)  # (B, S, G), varies with the column j
        row = dy * (axis[..., 1:] / sd)  # varies with the row i
        u = (row[..., :, None] + col[..., None, :]).square_()  # (B, S, G, G)
        total = u if total is None else total.add_(u)
    return total


def sample_waypoints(
    logits: torch.Tensor,
    goals: torch.Tensor,
    last_obs: torch.Tensor,
    temperature: float,
    generator: torch.Generator,
    sigma_factor: float = CWS_SIGMA_FACTOR,
    ratio: float = CWS_RATIO,
    pad: float = CWS_PAD,
    rel_threshold: float = CWS_THRESHOLD,
    fraction: float = 0.5,
    expectation: bool = False,
) -> torch.Tensor:
    """One waypoint (B, S, 2) per goal (B, S, 2) from waypoint logits (B, G, G) (Y-Net's CWS).

    The waypoint map ``sigmoid(logits / temperature)`` is multiplied by :func:`waypoint_prior`
    around the midpoint of ``last_obs`` (B, 2) and each goal, cells below ``rel_threshold`` x the
    maximum are zeroed, and one cell is drawn. ``expectation=True`` returns the mean of the
    conditioned map instead (what Y-Net does for its first trajectory per goal). The product is
    formed in log space so a prior far from the map's mass never underflows to an all-zero map.
    """
    if logits.ndim != 3:
        raise ValueError(f"logits must be (B, G, G), got shape {tuple(logits.shape)}")
    b, grid = logits.shape[0], logits.shape[-1]
    if goals.ndim != 3 or goals.shape[0] != b or last_obs.shape != (b, 2):
        raise ValueError(
            f"goals must be (B={b}, S, 2) and last_obs (B, 2), "
            f"got {tuple(goals.shape)}, {tuple(last_obs.shape)}"
        )
    s = goals.shape[1]
    log_map = torch.nn.functional.logsigmoid(logits / temperature)[:, None]  # (B, 1, G, G)
    quad = _prior_quadratic(goals, last_obs, grid, sigma_factor, ratio, pad, fraction)
    log_p = torch.add(log_map, quad, alpha=-0.5).reshape(b * s, -1)  # log(map x prior)
    probs = log_p.sub_(log_p.amax(dim=-1, keepdim=True)).exp_()  # row maximum exactly 1
    centres = cell_centres(grid, logits.device, probs.dtype)
    if expectation:
        return ((probs / probs.sum(-1, keepdim=True)) @ centres).reshape(b, s, 2)
    idx = _draw(_threshold(probs, rel_threshold), 1, generator).squeeze(1)
    return centres[idx].reshape(b, s, 2)
