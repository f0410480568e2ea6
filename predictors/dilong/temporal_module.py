"""The temporal module: a GPT-style decoder-only transformer over the agent's trajectory tokens.

Coordinates here are *normalised*: crop cells relative to the agent's current position (the
crop centre), divided by a scale (the caller, :class:`~predictors.dilong.model.DiLongNet`, uses
half the crop side). The token sequence is the observed positions followed by the future ones
(one token per future step, or ``chunk`` consecutive future positions per token); causal
self-attention runs over it, and every block cross-attends to a memory of

- map tokens ``Proj(Patch(Cat(z_hat, M)))``: ViT patches of the re-encoded goal/waypoint
  heatmaps ``z_hat`` and the semantic crop ``M``, a learned embedding per patch position;
- social tokens, one per neighbour, embedding its observed positions relative to the agent
  (padding rows zeroed, their mask as extra inputs); neighbours with no valid row are masked keys.

Attention may share key/value heads between query heads (``kv_heads``; multi-query attention
at 1, Shazeer 2019): decoding 400 sequences on a CPU is bound by reading the caches, and one
shared head reads a quarter of what four do.

Agent awareness (AgentFormer's point that attention must know whose token it sees) is kept with
token-type embeddings: the agent's own tokens, neighbour tokens and map tokens each add their
own learned type vector.

With ``goal_coords`` every own token also embeds the vectors from its (last) position to the
goal and the waypoint, given as coordinates with the memory (`Memory.targets`). Without them the
goal reaches the decoder only through the patches of its heatmap, and a small decoder on a
coarse crop barely follows it: the shipped `cpu` checkpoint, decoded from the *true* goal and
waypoint, ends 131 px from the true goal on the SDD test windows (its best-of-20 FDE is 113 px).

Each output predicts the *displacement* to the next position (to each of the next ``chunk``; a
residual added to the previous position, with a zero-initialised head so an untrained model
stands still), which trains better
than absolute positions. Training runs one teacher-forced pass with a causal mask
(:meth:`TemporalModule.forward`); inference decodes autoregressively with a preallocated
key/value cache and cross-attention keys/values computed once (:meth:`TemporalModule.generate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

_TYPE_SELF, _TYPE_NEIGHBOUR, _TYPE_MAP = 0, 1, 2


@dataclass
class Memory:
    """The cross-attention memory of N sequences: tokens (N, L, d) and validity (N, L) or None."""

    tokens: torch.Tensor
    valid: torch.Tensor | None = None  # True where a key may be attended; None when all may
    targets: torch.Tensor | None = None  # (N, goal_channels, 2) normalised goal (and waypoint), or None


_NEG_INF = float("-inf")


def _attend(
    q: torch.Tensor, kt: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None, p: float
) -> torch.Tensor:
    """Softmax attention: q (N, g, R, hd) (pre-scaled), kt (N, g, hd, L), v (N, g, L, hd) -> (N, g, R, hd).

    ``bias`` (broadcast to (N, g, R, L)) is 0 where a key may be attended and -inf where not.
    Written out rather than ``F.scaled_dot_product_attention``, whose CPU kernel costs ~5 ms per
    call for the one-query steps of autoregressive decoding (400 sequences); keys are kept
    transposed so the products run as plain batched GEMMs without copies.
    """
    s = q @ kt
    if bias is not None:
        s = s + bias
    a = torch.softmax(s, dim=-1)
    if p > 0:
        a = F.dropout(a, p)
    return a @ v


class _Block(nn.Module):
    """Pre-LN decoder block: causal self-attention, cross-attention to the memory, MLP.

    Attention has ``n_heads`` query heads sharing ``kv_heads`` key/value heads (grouped-query
    attention; ``kv_heads == n_heads`` is standard multi-head attention). The ``r = n_heads /
    kv_heads`` query heads of a group are stacked along the query axis, so one batched GEMM per
    (sequence, group) serves them all.
    """

    def __init__(self, d_model: int, n_heads: int, kv_heads: int, ff_mult: int, dropout: float):
        super().__init__()
        if d_model % n_heads or n_heads % kv_heads:
            raise ValueError(
                f"d_model {d_model} must be divisible by n_heads {n_heads}, "
                f"and n_heads by kv_heads {kv_heads}"
            )
        self.h, self.g, self.hd, self.p = n_heads, kv_heads, d_model // n_heads, dropout
        self.r = n_heads // kv_heads
        kv = 2 * kv_heads * self.hd
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d_model), nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, d_model + kv)
        self.out1 = nn.Linear(d_model, d_model)
        self.q2 = nn.Linear(d_model, d_model)
        self.kv2 = nn.Linear(d_model, kv)
        self.out2 = nn.Linear(d_model, d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, ff_mult * d_model),
            nn.GELU(),
            nn.Linear(ff_mult * d_model, d_model),
        )
        self.drop = nn.Dropout(dropout)

    def _queries(self, q: torch.Tensor) -> torch.Tensor:
        """(N, T, d) -> (N, g, r * T, hd), scaled; rows ordered (head in group, step)."""
        n, t, _ = q.shape
        q = q * (self.hd**-0.5)
        if t == 1:
            return q.view(n, self.g, self.r, self.hd)
        return q.view(n, t, self.g, self.r, self.hd).permute(0, 2, 3, 1, 4).reshape(n, self.g, self.r * t, -1)

    def _merge(self, a: torch.Tensor, t: int) -> torch.Tensor:
        """(N, g, r * T, hd) -> (N, T, d)."""
        n = a.shape[0]
        if t == 1:
            return a.reshape(n, 1, self.h * self.hd)
        return a.view(n, self.g, self.r, t, self.hd).permute(0, 3, 1, 2, 4).reshape(n, t, -1)

    def _kv(self, kv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, L, 2 g hd) -> keys transposed (N, g, hd, L) and values (N, g, L, hd), contiguous."""
        n, length, _ = kv.shape
        k, v = kv.view(n, length, 2, self.g, self.hd).unbind(2)
        return k.permute(0, 2, 3, 1).contiguous(), v.transpose(1, 2).contiguous()

    def cross_kv(self, memory: Memory) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Keys (N, g, hd, L), values (N, g, L, hd) and key bias (N, 1, 1, L) of the memory, computed once."""
        kt, v = self._kv(self.kv2(memory.tokens))
        bias = None
        if memory.valid is not None and not bool(memory.valid.all()):
            bias = torch.zeros(memory.valid.shape, dtype=kt.dtype, device=kt.device)
            bias = bias.masked_fill(~memory.valid, _NEG_INF)[:, None, None, :]
        return kt, v, bias

    def _causal(self, t: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        bias = torch.full((t, t), _NEG_INF, device=device, dtype=dtype).triu(1)
        return bias.repeat(self.r, 1)  # rows ordered (head in group, step)

    def forward(
        self,
        x: torch.Tensor,
        cross: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
        cache: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """A whole sequence x (N, T, d), causally; fills ``cache`` (keys, values) rows 0..T-1 if given."""
        p = self.p if self.training else 0.0
        t = x.shape[1]
        qkv = self.qkv(self.ln1(x))
        d = self.h * self.hd
        q = self._queries(qkv[..., :d])
        kt, v = self._kv(qkv[..., d:])
        if cache is not None:
            cache[0][..., :t] = kt
            cache[1][:, :, :t] = v
        a = _attend(q, kt, v, self._causal(t, x.device, x.dtype) if t > 1 else None, p)
        x = x + self.drop(self.out1(self._merge(a, t)))
        return self._cross_mlp(x, cross, p)

    def _cross_mlp(
        self, x: torch.Tensor, cross: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None], p: float
    ) -> torch.Tensor:
        t = x.shape[1]
        kt, v, bias = cross
        a = _attend(self._queries(self.q2(self.ln2(x))), kt, v, bias, p)
        x = x + self.drop(self.out2(self._merge(a, t)))
        return x + self.drop(self.mlp(self.ln3(x)))


class _DecodeBlock:
    """One :class:`_Block` prepared for autoregressive decoding of N sequences against one memory.

    Decoding is a long chain of small ops whose cost on a CPU is mostly per-op overhead and
    reading the caches, so the attention scale is folded into the query weights once per call,
    and a step at position ``pos`` attends to cache rows ``0..pos`` as slices (no causal bias to
    add, and on average about half the rows of the full cache). Folding the output projections
    into the values as well was measured slower: it multiplies the cache by ``n_heads^2 / kv_heads``.
    The results equal :meth:`_Block.forward` up to float rounding (a test decodes and checks that
    teacher forcing reproduces the output).
    """

    def __init__(
        self, block: _Block, cross: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None], length: int
    ):
        n = cross[0].shape[0]
        g, hd, d = block.g, block.hd, block.h * block.hd
        self.block, self.cross = block, cross
        scale = torch.ones_like(block.qkv.bias)
        scale[:d] = hd**-0.5
        self.w_qkv = (block.qkv.weight * scale[:, None]).t().contiguous()
        self.b_qkv = block.qkv.bias * scale
        self.w_q2 = (block.q2.weight * hd**-0.5).t().contiguous()
        self.b_q2 = block.q2.bias * hd**-0.5
        # rows 0..T-1 come from the observed prefix (the block's forward, given these as its cache)
        self.keys = block.qkv.weight.new_empty(n, g, hd, length)  # transposed, like the memory's
        self.values = block.qkv.weight.new_empty(n, g, length, hd)

    def step(self, x: torch.Tensor, pos: int) -> torch.Tensor:
        """One token x (N, d) at sequence position ``pos``."""
        n, d = x.shape
        blk = self.block
        g, r, hd = blk.g, blk.r, blk.hd
        qkv = torch.addmm(self.b_qkv, blk.ln1(x), self.w_qkv)
        kv = qkv[:, d:].view(n, 2, g, hd)
        self.keys[..., pos] = kv[:, 0]
        self.values[:, :, pos] = kv[:, 1]
        q = qkv[:, :d].view(n, g, r, hd)
        a = _attend(q, self.keys[..., : pos + 1], self.values[:, :, : pos + 1], None, 0.0)
        x = x + blk.out1(a.view(n, d))
        kt, v, cbias = self.cross
        q = torch.addmm(self.b_q2, blk.ln2(x), self.w_q2).view(n, g, r, hd)
        x = x + blk.out2(_attend(q, kt, v, cbias, 0.0).view(n, d))
        return x + blk.mlp(blk.ln3(x))


class TemporalModule(nn.Module):
    """T(u_p, u_G): observed positions (N, obs_len, 2) -> future positions (N, pred_len, 2), normalised.

    ``goal_channels`` is the channel count of ``z_hat`` (1 goal, or goal + waypoint) and
    ``n_semantic`` that of the crop ``M`` (0 without the map). ``neighbour_len`` is the number
    of observed rows of each neighbour, or 0 to build no social tokens. ``kv_heads`` (default
    ``n_heads``, standard multi-head attention) key/value heads are shared by the query heads.

    ``chunk`` future positions share one token (default 1: one token per step, GPT-style). With
    ``chunk = c`` each future token embeds c consecutive positions and their displacements, and
    each output predicts the next c displacements at once, so decoding takes ``ceil(pred_len / c)``
    steps instead of ``pred_len``: the decode's cost is per step (a chain of small ops), and the
    observed rows stay one token each. When c does not divide ``pred_len`` the last token's chunk
    runs past the horizon and its extra positions are dropped (only the last chunk is never fed back).

    ``goal_coords`` adds to every own token an embedding of the vectors from its last position to
    the goal/waypoint coordinates of :meth:`memory`'s ``targets`` (which it then requires).
    """

    def __init__(
        self,
        obs_len: int,
        pred_len: int,
        grid: int,
        goal_channels: int = 2,
        n_semantic: int = 6,
        neighbour_len: int = 0,
        d_model: int = 64,
        n_layers: int = 2,
        n_heads: int = 4,
        kv_heads: int | None = None,
        patch_size: int = 8,
        ff_mult: int = 4,
        dropout: float = 0.0,
        chunk: int = 1,
        goal_coords: bool = False,
    ):
        super().__init__()
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1, got {chunk}")
        if grid % patch_size:
            raise ValueError(f"patch_size {patch_size} must divide the grid {grid}")
        if obs_len < 1 or pred_len < 1 or goal_channels < 0:
            raise ValueError(
                f"need obs_len, pred_len >= 1 and goal_channels >= 0; got {obs_len, pred_len, goal_channels}"
            )
        if goal_coords and not goal_channels:
            raise ValueError("goal_coords needs goal channels (a goal to embed the vectors to)")
        self.obs_len, self.pred_len, self.grid = obs_len, pred_len, grid
        self.goal_channels, self.n_semantic, self.neighbour_len = goal_channels, n_semantic, neighbour_len
        self.d_model, self.n_heads, self.chunk = d_model, n_heads, chunk
        self.n_chunks = -(-pred_len // chunk)
        self.kv_heads = n_heads if kv_heads is None else kv_heads
        # Proj(Patch(Cat(z_hat, M))) split by linearity into a z_hat part and an M part, so the map
        # part is computed once per agent and shared by all its samples
        self.patch_goal = None
        if goal_channels:
            self.patch_goal = nn.Conv2d(goal_channels, d_model, kernel_size=patch_size, stride=patch_size)
        self.patch_map = (
            nn.Conv2d(n_semantic, d_model, kernel_size=patch_size, stride=patch_size, bias=False)
            if n_semantic
            else None
        )
        self.patch_pos = nn.Parameter(torch.zeros((grid // patch_size) ** 2, d_model))
        self.social = (
            nn.Sequential(
                nn.Linear(3 * neighbour_len, d_model),
                nn.GELU(),
                nn.Linear(d_model, d_model),
            )
            if neighbour_len
            else None
        )
        self.type_emb = nn.Embedding(3, d_model)
        # the one memory token of a module with neither goal, map nor valid neighbours to attend to
        empty = not (goal_channels or n_semantic)
        self.null_token = nn.Parameter(torch.zeros(1, 1, d_model)) if empty else None
        self.token = nn.Linear(4, d_model)  # (position, displacement from the previous row)
        # future tokens of c > 1 positions: (c positions, c displacements); with c = 1 they are
        # embedded like the observed rows, which keeps one-step checkpoints loadable unchanged
        self.chunk_token = nn.Linear(4 * chunk, d_model) if chunk > 1 else None
        self.step_pos = nn.Parameter(torch.zeros(obs_len + self.n_chunks, d_model))
        # (target - position) for each goal channel, embedded and added to the own tokens
        self.goal_in = nn.Linear(2 * goal_channels, d_model, bias=False) if goal_coords else None
        self.blocks = nn.ModuleList(
            _Block(d_model, n_heads, self.kv_heads, ff_mult, dropout) for _ in range(n_layers)
        )
        self.ln_f = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, 2 * chunk)
        nn.init.normal_(self.patch_pos, std=0.02)
        nn.init.normal_(self.step_pos, std=0.02)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def memory(
        self,
        z_hat: torch.Tensor | None,
        semantic: torch.Tensor | None = None,
        neighbours: torch.Tensor | None = None,
        neighbour_mask: torch.Tensor | None = None,
        targets: torch.Tensor | None = None,
        sequences: int | None = None,
    ) -> Memory:
        """The memory of N = B * S sequences (S samples per agent, agent-major).

        ``z_hat`` (N, goal_channels, G, G); ``semantic`` (B, n_semantic, G, G); ``neighbours``
        (B, M, neighbour_len, 2) normalised like the trajectory, ``neighbour_mask`` (B, M,
        neighbour_len) bool (True = valid row; None = all valid). ``targets`` (N, goal_channels, 2):
        the normalised points z_hat encodes, required with ``goal_coords``. Per-agent parts are
        computed once and repeated over the S samples. A module without goal channels takes
        ``z_hat=None`` and builds ``sequences`` (one per agent: no samples to tell apart).
        """
        if (z_hat is None) != (self.patch_goal is None):
            need = "no z_hat (it has no goal channels)" if self.patch_goal is None else "z_hat"
            raise ValueError(f"this temporal module takes {need}")
        if z_hat is not None:
            n = z_hat.shape[0]
        elif sequences is None:
            raise ValueError("a temporal module without goal channels needs the number of sequences")
        else:
            n = sequences
        if self.goal_in is not None:
            expected = (n, self.goal_channels, 2)
            if targets is None or tuple(targets.shape) != expected:
                got = None if targets is None else tuple(targets.shape)
                raise ValueError(
                    f"this temporal module embeds goal coordinates: targets must be {expected}, got {got}"
                )
        else:
            targets = None
        for extra in (semantic, neighbours):
            if extra is not None and n % extra.shape[0]:
                raise ValueError(
                    f"{n} sequences are not a whole number of samples per agent ({extra.shape[0]})"
                )
        dtype = self.type_emb.weight.dtype
        tokens = None if z_hat is None else self.patch_goal(z_hat).flatten(2).transpose(1, 2)  # (N, P, d)
        b = n
        if self.patch_map is not None:
            if semantic is None:
                raise ValueError("this temporal module was built with a semantic map but got none")
            b = semantic.shape[0]
            per_agent = self.patch_map(semantic.to(dtype)).flatten(2).transpose(1, 2)
            per_agent = per_agent.repeat_interleave(n // b, dim=0)
            tokens = per_agent if tokens is None else tokens + per_agent
        if tokens is None:
            tokens = self.null_token.expand(n, 1, -1)
        else:
            tokens = tokens + self.patch_pos + self.type_emb.weight[_TYPE_MAP]
        if self.social is None or neighbours is None or neighbours.shape[1] == 0:
            return Memory(tokens, targets=targets)
        b, m, k = neighbours.shape[:3]
        if k != self.neighbour_len:
            raise ValueError(
                f"neighbours must have {self.neighbour_len} rows each, got {tuple(neighbours.shape)}"
            )
        if neighbour_mask is None:
            neighbour_mask = torch.ones(b, m, k, dtype=torch.bool, device=neighbours.device)
        valid_rows = neighbour_mask[..., None].to(tokens.dtype)
        rows = (neighbours.to(tokens.dtype) * valid_rows).flatten(2)
        social = self.social(torch.cat([rows, valid_rows.flatten(2)], dim=-1))
        social = social + self.type_emb.weight[_TYPE_NEIGHBOUR]  # (B, M, d)
        map_valid = torch.ones(b, tokens.shape[1], dtype=torch.bool, device=tokens.device)
        valid = torch.cat([map_valid, neighbour_mask.any(-1)], dim=1)
        reps = n // b
        tokens = torch.cat([tokens, social.repeat_interleave(reps, dim=0)], dim=1)
        return Memory(tokens, valid.repeat_interleave(reps, dim=0), targets)

    def _goal_term(self, positions: torch.Tensor, memory: Memory) -> torch.Tensor | int:
        """Embedded vectors (N, T, d) from positions (N, T, 2) to the memory's targets; 0 without."""
        if self.goal_in is None:
            return 0
        assert memory.targets is not None  # memory() enforces it
        to_targets = memory.targets[:, None].to(positions.dtype) - positions[:, :, None]  # (N, T, G, 2)
        return self.goal_in(to_targets.flatten(-2))

    def _embed_obs(self, obs: torch.Tensor, memory: Memory) -> torch.Tensor:
        """Tokens (N, obs_len, d) of the observed rows: (position, displacement), position, type."""
        prev = torch.cat([obs[:, :1], obs[:, :-1]], dim=1)
        x = self.token(torch.cat([obs, obs - prev], dim=-1)) + self._goal_term(obs, memory)
        return x + self.step_pos[: self.obs_len] + self.type_emb.weight[_TYPE_SELF]

    def _future_token(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight (4c, d) transposed and constant part (n_chunks, d) of the future tokens' embedding.

        A future token's input is its c positions then their c displacements, flattened.
        """
        lin = self.token if self.chunk_token is None else self.chunk_token
        const = lin.bias + self.step_pos[self.obs_len :] + self.type_emb.weight[_TYPE_SELF]
        return lin.weight.t(), const

    def _to_positions(self, out: torch.Tensor, base: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Head outputs (N, T, d) -> displacements and positions (N, T, c, 2) after ``base`` (N, T, 2)."""
        delta = self.head(self.ln_f(out)).unflatten(-1, (self.chunk, 2))
        return delta, base[..., None, :] + delta.cumsum(dim=-2)

    def forward(self, obs: torch.Tensor, future: torch.Tensor, memory: Memory) -> torch.Tensor:
        """Teacher-forced predictions (N, pred_len, 2): each token's from the true rows before it."""
        if obs.shape[1] != self.obs_len or future.shape[1] != self.pred_len:
            raise ValueError(
                f"expected obs (N, {self.obs_len}, 2) and future (N, {self.pred_len}, 2), "
                f"got {tuple(obs.shape)} and {tuple(future.shape)}"
            )
        n, c, k = obs.shape[0], self.chunk, self.n_chunks
        fed = future[:, : (k - 1) * c]  # every chunk but the last is fed back (only the last may be partial)
        prev = torch.cat([obs[:, -1:], fed], dim=1)[:, :-1]
        chunks = torch.stack([fed, fed - prev], dim=2)  # (N, (k-1) c, 2 [position, displacement], 2)
        chunks = chunks.view(n, k - 1, c, 2, 2).transpose(2, 3).reshape(n, k - 1, 4 * c)
        w, const = self._future_token()
        fut_x = chunks @ w + const[:-1] + self._goal_term(fed[:, c - 1 :: c], memory)
        x = torch.cat([self._embed_obs(obs, memory), fut_x], dim=1)
        for block in self.blocks:
            x = block(x, block.cross_kv(memory))
        # each chunk continues from the true position before it
        base = torch.cat([obs[:, -1:], fed[:, c - 1 :: c]], dim=1)  # (N, k, 2)
        _, pos = self._to_positions(x[:, self.obs_len - 1 :], base)
        return pos.reshape(n, k * c, 2)[:, : self.pred_len]

    def generate(self, obs: torch.Tensor, memory: Memory) -> torch.Tensor:
        """Autoregressive future (N, pred_len, 2), each token's output fed back, with a key/value cache.

        The observed prefix runs as one causal pass; each of the ``n_chunks - 1`` later steps runs
        the blocks as :class:`_DecodeBlock`, and the head's displacements feed the next token
        directly (its input is the new positions and those displacements).
        """
        if obs.shape[1] != self.obs_len:
            raise ValueError(f"expected obs (N, {self.obs_len}, 2), got {tuple(obs.shape)}")
        n, length = obs.shape[0], self.obs_len + self.n_chunks - 1
        crosses = [block.cross_kv(memory) for block in self.blocks]
        decoders = [_DecodeBlock(b, c, length) for b, c in zip(self.blocks, crosses, strict=True)]
        x = self._embed_obs(obs, memory)
        for block, cross, fold in zip(self.blocks, crosses, decoders, strict=True):
            x = block(x, cross, (fold.keys, fold.values))
        w, const = self._future_token()
        delta, pos = self._to_positions(x[:, -1], obs[:, -1])  # (N, c, 2) each
        out = [pos]
        for step in range(self.obs_len, length):
            x = torch.addmm(const[step - self.obs_len], torch.cat([pos, delta], dim=1).view(n, -1), w)
            if self.goal_in is not None:
                x = x + self._goal_term(pos[:, -1:], memory)[:, 0]
            for fold in decoders:
                x = fold.step(x, step)
            delta, pos = self._to_positions(x, pos[:, -1])
            out.append(pos)
        return torch.cat(out, dim=1)[:, : self.pred_len]
