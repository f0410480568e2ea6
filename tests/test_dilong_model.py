"""Di-Long model parts: heatmaps, U-Net, sampling, temporal module, losses, distillation, predict."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch

from predictors.dilong.goal_module import GoalModule, UNet
from predictors.dilong.heatmaps import GaussianTemplate
from predictors.dilong.model import DiLongConfig, DiLongNet
from predictors.dilong.sampling import sample_goals, sample_waypoints, weighted_kmeans
from predictors.dilong.temporal_module import TemporalModule

TINY_UNET = {"unet_encoder": (8, 8, 8, 8, 8), "unet_decoder": (8, 8, 8, 8, 8), "unet_centre": 8}


def tiny(**overrides: object) -> DiLongConfig:
    """A small config (G = 32, 3 observed, 6 forecast steps) that runs in milliseconds."""
    base: dict[str, object] = {
        "obs_len": 3,
        "pred_len": 6,
        "grid": 32,
        "sigma": 1.5,
        "d_model": 16,
        "n_layers": 1,
        "n_heads": 2,
        "patch_size": 8,
        "ttst_draws": 500,
        **TINY_UNET,
    }
    return DiLongConfig(**{**base, **overrides})  # type: ignore[arg-type]


def make_batch(cfg: DiLongConfig, b: int = 4, m: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """Straight walks through the crop centre at step K_p - 1, random one-hot maps, neighbours."""
    g = torch.Generator().manual_seed(seed)
    steps = cfg.obs_len + cfg.pred_len
    vel = torch.randn(b, 1, 2, generator=g) * 1.5
    t = torch.arange(steps)[None, :, None] - (cfg.obs_len - 1)
    traj = cfg.grid / 2 + vel * t
    labels = torch.randint(0, cfg.n_semantic, (b, cfg.grid, cfg.grid), generator=g)
    semantic = torch.nn.functional.one_hot(labels, cfg.n_semantic).permute(0, 3, 1, 2).float()
    neighbours = cfg.grid / 2 + torch.randn(b, m, steps, 2, generator=g) * 4
    mask = torch.rand(b, m, steps, generator=g) > 0.3
    mask[0] = False  # an agent without any neighbour
    return {"traj": traj, "semantic": semantic, "neighbours": neighbours, "neighbour_mask": mask}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Run on one torch thread: these tiny ops gain nothing from more, and lose a lot on a busy box."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ------------------------------------------------------------------ heatmaps
def test_template_is_peak_one_and_truncated() -> None:
    tpl = GaussianTemplate(2.0)
    assert tpl.radius == 8
    k = tpl.kernel
    assert k.shape == (17, 17)
    assert float(k.max()) == pytest.approx(1.0)
    assert float(k[8, 8]) == pytest.approx(1.0)
    assert float(k[8, 10]) == pytest.approx(math.exp(-0.5))


def test_round_heatmap_matches_the_gaussian_at_the_containing_cell() -> None:
    tpl = GaussianTemplate(1.5, radius=4, placement="round")
    maps = tpl.encode(torch.tensor([[[10.3, 5.7]]]), 32)
    assert maps.shape == (1, 1, 32, 32)
    m = maps[0, 0]
    assert divmod(int(m.argmax()), 32) == (5, 10)  # (row, col) = (floor y, floor x)
    rows, cols = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    expected = torch.exp(-0.5 * ((rows - 5) ** 2 + (cols - 10) ** 2) / 1.5**2)
    expected[((rows - 5).abs() > 4) | ((cols - 10).abs() > 4)] = 0.0
    torch.testing.assert_close(m, expected)


def test_bilinear_heatmap_peaks_at_the_nearest_centre() -> None:
    tpl = GaussianTemplate(1.5)
    maps = tpl.encode(torch.tensor([[[10.5, 5.5], [10.3, 5.7], [3.9, 20.2]]]), 32)[0]
    assert float(maps[0, 5, 10]) == pytest.approx(1.0)  # exactly at a cell centre
    assert divmod(int(maps[1].argmax()), 32) == (5, 10)
    assert divmod(int(maps[2].argmax()), 32) == (20, 3)
    assert float(maps.max()) <= 1.0 + 1e-6


@pytest.mark.parametrize("placement", ["round", "bilinear"])
def test_heatmap_clamps_off_grid_points_to_the_border(placement: str) -> None:
    tpl = GaussianTemplate(1.0, placement=placement)  # type: ignore[arg-type]
    pts = torch.tensor([[[-5.0, 100.0], [40.0, 16.5], [1e6, -1e6]]])
    maps = tpl.encode(pts, 32)[0]
    assert divmod(int(maps[0].argmax()), 32) == (31, 0)
    assert divmod(int(maps[1].argmax()), 32) == (16, 31)
    assert divmod(int(maps[2].argmax()), 32) == (0, 31)
    assert torch.allclose(maps.amax(dim=(1, 2)), torch.ones(3))


def test_heatmap_batches_any_leading_shape() -> None:
    maps = GaussianTemplate(1.0).encode(torch.rand(2, 3, 4, 2) * 16, 16)
    assert maps.shape == (2, 3, 4, 16, 16)


# ------------------------------------------------------------------ U-Net / goal module
def test_unet_shapes_and_side_check() -> None:
    net = UNet(5, 7, (4, 4, 8, 8, 8), (8, 8, 8, 4, 4), 8)
    assert net(torch.rand(2, 5, 64, 64)).shape == (2, 7, 64, 64)
    with pytest.raises(ValueError, match="multiple of 32"):
        net(torch.rand(1, 5, 48, 48))


def test_goal_module_concatenates_the_semantic_crop() -> None:
    gm = GoalModule(3, 6, 6, (4, 4, 4, 4, 4), (4, 4, 4, 4, 4), 4)
    out = gm(torch.rand(2, 3, 32, 32), torch.rand(2, 6, 32, 32))
    assert out.shape == (2, 6, 32, 32)
    with pytest.raises(ValueError, match="semantic"):
        gm(torch.rand(2, 3, 32, 32))
    no_map = GoalModule(3, 6, 0, (4, 4, 4, 4, 4), (4, 4, 4, 4, 4), 4)
    assert no_map(torch.rand(2, 3, 32, 32)).shape == (2, 6, 32, 32)


# ------------------------------------------------------------------ sampling
def _blob_logits(b: int, grid: int, seed: int, width: float = 6.0) -> torch.Tensor:
    g = gen(seed)
    c = torch.rand(b, 1, 1, 2, generator=g) * grid
    cells = torch.arange(grid) + 0.5
    yy, xx = torch.meshgrid(cells, cells, indexing="ij")
    d2 = (xx - c[..., 0]) ** 2 + (yy - c[..., 1]) ** 2
    return 4.0 - d2 / (2 * width**2) * 6.0


@pytest.mark.parametrize("ttst", [False, True])
def test_sample_goals_is_reproducible_from_the_generator(ttst: bool) -> None:
    logits = _blob_logits(3, 32, 0)
    a = sample_goals(logits, 20, 1.8, gen(7), ttst=ttst, ttst_draws=2000)
    b = sample_goals(logits, 20, 1.8, gen(7), ttst=ttst, ttst_draws=2000)
    c = sample_goals(logits, 20, 1.8, gen(8), ttst=ttst, ttst_draws=2000)
    assert a.shape == (3, 20, 2)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert bool(((a >= 0) & (a <= 32)).all())


def test_ttst_returns_softargmax_and_distinct_cluster_centres() -> None:
    logits = _blob_logits(4, 32, 1, width=8.0)
    goals = sample_goals(logits, 20, 1.8, gen(0), ttst=True, ttst_draws=5000)
    assert goals.shape == (4, 20, 2)
    assert bool(((goals >= 0) & (goals <= 32)).all())
    probs = torch.softmax(logits.flatten(1), -1)
    cells = torch.arange(32) + 0.5
    yy, xx = torch.meshgrid(cells, cells, indexing="ij")
    expected = torch.stack([probs @ xx.flatten(), probs @ yy.flatten()], -1)
    torch.testing.assert_close(goals[:, 0], expected)  # Y-Net's first goal
    for row in goals:
        d = torch.cdist(row[1:], row[1:]) + torch.eye(19) * 1e9
        assert float(d.min()) > 0.1  # 19 distinct centres
    # fewer clusters: the rest are plain draws, still n_samples in all
    assert sample_goals(logits, 20, 1.8, gen(0), ttst=True, ttst_draws=500, clusters=5).shape == (4, 20, 2)


def test_weighted_kmeans_finds_separated_blobs() -> None:
    g = gen(3)
    centres = torch.tensor([[5.0, 5.0], [25.0, 5.0], [15.0, 25.0]])
    pts = (centres[:, None] + torch.randn(3, 50, 2, generator=g) * 0.5).reshape(1, 150, 2)
    found = weighted_kmeans(pts, torch.ones(1, 150), 3, gen(0), iters=10)[0]
    d = torch.cdist(centres, found)
    assert float(d.min(dim=1).values.max()) < 0.5


def test_sample_waypoints_conditioned_on_goals() -> None:
    flat = torch.zeros(2, 32, 32)
    goals = torch.tensor([[[28.0, 16.0]] * 5, [[16.0, 4.0]] * 5])
    last = torch.tensor([[4.0, 16.0], [16.0, 28.0]])
    mean = sample_waypoints(flat, goals, last, 1.0, gen(0), expectation=True)
    torch.testing.assert_close(mean, (goals + last[:, None]) / 2, atol=0.3, rtol=0)
    a = sample_waypoints(flat, goals, last, 1.0, gen(1))
    b = sample_waypoints(flat, goals, last, 1.0, gen(1))
    c = sample_waypoints(flat, goals, last, 1.0, gen(2))
    assert a.shape == (2, 5, 2) and torch.equal(a, b) and not torch.equal(a, c)
    assert float((a - mean).norm(dim=-1).max()) < 12.0
    # a waypoint map with all its mass far from the prior still yields finite samples
    far = torch.full((2, 32, 32), -500.0)
    far[:, 0, 0] = 0.0
    assert torch.isfinite(sample_waypoints(far, goals, last, 1.0, gen(0))).all()


# ------------------------------------------------------------------ temporal module
@pytest.mark.parametrize(
    ("chunk", "goal_coords"), [(1, False), (3, False), (4, False), (1, True), (3, True), (4, True)]
)  # 4 does not divide the 6 steps: the last chunk is cut
def test_temporal_module_cache_decoding_matches_teacher_forcing(chunk: int, goal_coords: bool) -> None:
    torch.manual_seed(0)
    tm = TemporalModule(
        3, 6, 32, 2, 6, 3, d_model=16, n_layers=2, n_heads=4, kv_heads=2, patch_size=8, chunk=chunk,
        goal_coords=goal_coords,
    ).eval()  # fmt: skip
    torch.nn.init.normal_(tm.head.weight, std=0.3)
    z_hat = torch.rand(6, 2, 32, 32)
    sem = torch.rand(2, 6, 32, 32)
    nb = torch.randn(2, 4, 3, 2)
    mask = torch.rand(2, 4, 3) > 0.5
    mask[1] = False
    obs = torch.randn(6, 3, 2) * 0.1
    targets = torch.randn(6, 2, 2) if goal_coords else None
    with torch.no_grad():
        mem = tm.memory(z_hat, sem, nb, mask, targets)
        out = tm.generate(obs, mem)
        again = tm(obs, out, mem)  # teacher-forced on its own outputs reproduces them
    assert out.shape == (6, 6, 2)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(again, out, atol=1e-5, rtol=1e-5)


def test_goal_coordinates_reach_the_decoder_and_are_required() -> None:
    """With goal_coords the decoded future depends on the given goal coordinates, not only z_hat."""
    torch.manual_seed(0)
    tm = TemporalModule(
        3, 6, 32, 2, 0, 0, d_model=16, n_layers=1, n_heads=2, chunk=3, goal_coords=True
    ).eval()
    torch.nn.init.normal_(tm.head.weight, std=0.3)
    z_hat, obs = torch.rand(2, 2, 32, 32), torch.randn(2, 3, 2) * 0.1
    near, far = torch.zeros(2, 2, 2), torch.full((2, 2, 2), 0.8)
    with torch.no_grad():
        a = tm.generate(obs, tm.memory(z_hat, targets=near))
        b = tm.generate(obs, tm.memory(z_hat, targets=far))
    assert (a - b).abs().amax() > 1e-3
    with pytest.raises(ValueError, match=r"embeds goal coordinates: targets must be \(2, 2, 2\), got None"):
        tm.memory(z_hat)
    plain = TemporalModule(3, 6, 32, 2, 0, 0, d_model=16, n_layers=1, n_heads=2, chunk=3).eval()
    assert plain.memory(z_hat, targets=near).targets is None  # ignored by a module without them


def test_chunked_tokens_see_only_earlier_chunks() -> None:
    """With 3 positions a token, changing a future position moves only the later chunks' outputs."""
    torch.manual_seed(0)
    tm = TemporalModule(3, 6, 32, 2, 0, 0, d_model=16, n_layers=1, n_heads=2, patch_size=8, chunk=3).eval()
    torch.nn.init.normal_(tm.head.weight, std=0.3)
    mem = tm.memory(torch.rand(2, 2, 32, 32))
    obs, fut = torch.randn(2, 3, 2) * 0.1, torch.randn(2, 6, 2) * 0.1
    moved = fut.clone()
    moved[:, 1] += 0.5  # inside the first chunk
    with torch.no_grad():
        a, b = tm(obs, fut, mem), tm(obs, moved, mem)
    torch.testing.assert_close(a[:, :3], b[:, :3])  # the first chunk sees only the observed rows
    assert (a[:, 3:] - b[:, 3:]).abs().amax() > 1e-3
    with pytest.raises(ValueError, match="chunk must be at least 1, got 0"):
        TemporalModule(3, 6, 32, chunk=0)
    with pytest.raises(ValueError, match=r"chunk .* must be at least 1"):
        DiLongConfig(chunk=0)


# ------------------------------------------------------------------ model
def test_config_defaults_and_validation() -> None:
    cfg = DiLongConfig()
    assert (cfg.obs_len, cfg.pred_len, cfg.k_a, cfg.grid) == (5, 30, 15, 64)
    assert cfg.unet_encoder == (32, 32, 64, 64, 64) and cfg.unet_decoder == (64, 64, 64, 32, 32)
    short = DiLongConfig.short_term()
    assert (short.obs_len, short.pred_len, short.k_a, short.temperature) == (8, 12, 6, 1.0)
    assert cfg.cpu().unet_encoder == (16, 16, 32, 32, 32)
    with pytest.raises(ValueError, match="distillation"):
        DiLongConfig(distillation="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="anchor"):
        DiLongConfig(anchor=30)
    with pytest.raises(ValueError, match="multiple"):
        DiLongConfig(grid=48)


@pytest.mark.parametrize("chunk", [1, 3, 2])  # 2 does not divide the teacher's 3 steps
def test_student_and_teacher_shapes(chunk: int) -> None:
    cfg = tiny(chunk=chunk)
    net = DiLongNet(cfg)
    k_p, k_f, k_a, g = cfg.obs_len, cfg.pred_len, cfg.k_a, cfg.grid
    batch = make_batch(cfg, b=2)
    heat = net.template.encode(batch["traj"], g)
    assert net.student_goal(heat[:, :k_p], batch["semantic"]).shape == (2, k_f, g, g)
    assert net.teacher_goal is not None and net.teacher_temporal is not None
    assert net.teacher_goal(heat[:, : k_p + k_a], batch["semantic"]).shape == (2, k_f - k_a, g, g)
    obs = torch.zeros(2, k_p + k_a, 2)
    mem = net.teacher_temporal.memory(heat[:, [-1, -2]], batch["semantic"])
    assert net.teacher_temporal(obs, torch.zeros(2, k_f - k_a, 2), mem).shape == (2, k_f - k_a, 2)
    assert net.teacher_temporal.generate(obs, mem).shape == (2, k_f - k_a, 2)
    total, terms = net.loss(batch)
    assert set(terms) == {
        "goal_student", "goal_teacher", "goal_distill", "traj_student", "traj_teacher", "traj_distill",
        "goal", "traj", "total",
    }  # fmt: skip
    assert torch.isfinite(total) and all(torch.isfinite(v) for v in terms.values())
    assert float(terms["total"]) == pytest.approx(
        float(terms["goal"]) + cfg.lambda_traj * float(terms["traj"])
    )
    samples = net.predict(batch, 4, torch.Generator().manual_seed(0))
    assert samples.shape == (2, 4, k_f, 2) and torch.isfinite(samples).all()


def test_a_tiny_batch_can_be_overfitted() -> None:
    torch.manual_seed(0)
    cfg = tiny()
    net = DiLongNet(cfg)
    batch = make_batch(cfg, b=4)
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    first = last = None
    for _ in range(120):
        total, _ = net.loss(batch)
        opt.zero_grad()
        total.backward()
        opt.step()
        first = float(total.detach()) if first is None else first
        last = float(total.detach())
    assert first is not None and last is not None
    assert last < first / 10, (first, last)


def _grad_norm(module: torch.nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("mode", ["none", "goal", "trajectory", "full"])
def test_student_learns_through_the_teacher_only_when_distilling(mode: str) -> None:
    torch.manual_seed(0)
    cfg = tiny(distillation=mode, w_goal_student=0.0, w_traj_student=0.0)
    net = DiLongNet(cfg)
    # untrained zero heads make student and teacher agree exactly (both repeat the last true row)
    torch.nn.init.normal_(net.student_temporal.head.weight, std=0.3)
    total, _ = net.loss(make_batch(cfg))
    total.backward()
    goal_grad, temporal_grad = _grad_norm(net.student_goal), _grad_norm(net.student_temporal)
    assert (goal_grad > 0) == (mode in ("goal", "full")), goal_grad
    assert (temporal_grad > 0) == (mode in ("trajectory", "full")), temporal_grad
    if net.teacher_temporal is not None:
        assert _grad_norm(net.teacher_temporal) > 0


def test_predict_is_reproducible_and_ignores_future_rows() -> None:
    torch.manual_seed(0)
    cfg = tiny()
    net = DiLongNet(cfg)
    torch.nn.init.normal_(net.student_temporal.head.weight, std=0.3)
    batch = make_batch(cfg, b=3)
    a = net.predict(batch, 5, gen(11))
    b = net.predict(batch, 5, gen(11))
    c = net.predict(batch, 5, gen(12))
    assert a.shape == (3, 5, cfg.pred_len, 2)
    assert torch.isfinite(a).all()
    assert torch.equal(a, b) and not torch.equal(a, c)
    k_p = cfg.obs_len
    obs_only = {
        "obs": batch["traj"][:, :k_p],
        "semantic": batch["semantic"],
        "neighbours": batch["neighbours"][:, :, :k_p],
        "neighbour_mask": batch["neighbour_mask"][:, :, :k_p],
    }
    assert torch.equal(net.predict(obs_only, 5, gen(11)), a)  # no peeking at the future
    assert net.training  # predict restores the mode


NO_GOAL = {"use_waypoint": False, "distillation": "none"}


@pytest.mark.parametrize(
    "overrides",
    [
        {"distillation": "none"},
        {"distillation": "goal"},
        {"distillation": "trajectory"},
        {"use_semantic_map": False},
        {"use_social": False},
        {"use_waypoint": False},
        {"ttst": False},
        {"anchor": 0},
        {"kv_heads": 2, "waypoint_expectation": True},
        {"use_semantic_map": False, "use_social": False, "use_waypoint": False, "distillation": "none"},
        {"goal_coords": True},
        # the component ablation's goal-free rows: plain, + semantic map, + social tokens
        {"use_goal": False, "use_semantic_map": False, "use_social": False, **NO_GOAL},
        {"use_goal": False, "use_social": False, **NO_GOAL},
        {"use_goal": False, **NO_GOAL},
    ],
)
def test_each_ablation_trains_and_predicts(overrides: dict[str, object]) -> None:
    torch.manual_seed(0)
    cfg = tiny(**overrides)
    net = DiLongNet(cfg)
    batch = make_batch(cfg, b=2)
    if not cfg.use_semantic_map:
        del batch["semantic"]
    total, terms = net.loss(batch)
    total.backward()
    assert torch.isfinite(total)
    if cfg.distillation == "none":
        assert net.teacher_goal is None and net.teacher_temporal is None
        assert float(terms["goal_teacher"]) == 0.0 and float(terms["traj_distill"]) == 0.0
    out = net.predict(batch, 4, gen(0))
    assert out.shape == (2, 4, cfg.pred_len, 2) and torch.isfinite(out).all()
    if not cfg.use_goal:  # nothing to sample: every sample is the one decoded trajectory
        assert net.student_goal is None and float(terms["goal"]) == 0.0
        assert torch.equal(out, out[:, :1].expand_as(out))
        with pytest.raises(ValueError, match="has no goal module"):
            net.goal_logits(batch["traj"][:, : cfg.obs_len], None)


def test_a_goal_free_config_refuses_what_needs_a_goal() -> None:
    with pytest.raises(ValueError, match=r"use_goal False \(no goal module\) needs distillation 'none'"):
        DiLongConfig(use_goal=False, use_waypoint=False)
    with pytest.raises(ValueError, match="use_waypoint False"):
        DiLongConfig(use_goal=False, distillation="none")
    with pytest.raises(ValueError, match="goal_coords needs goal channels"):
        TemporalModule(3, 6, 32, 0, 0, 0, goal_coords=True)
    plain = TemporalModule(3, 6, 32, 0, 0, 0, d_model=16, n_heads=2)
    with pytest.raises(ValueError, match="takes no z_hat"):
        plain.memory(torch.rand(2, 1, 32, 32))
    with pytest.raises(ValueError, match="needs the number of sequences"):
        plain.memory(None)
    assert plain.memory(None, sequences=3).tokens.shape == (3, 1, 16)  # the one null token


def test_no_neighbour_slots_and_no_neighbour_keys() -> None:
    cfg = tiny()
    net = DiLongNet(cfg)
    batch = make_batch(cfg, b=2, m=0)
    total, _ = net.loss(batch)
    assert torch.isfinite(total)
    assert net.predict(batch, 3, gen(0)).shape == (2, 3, cfg.pred_len, 2)
    del batch["neighbours"], batch["neighbour_mask"]
    assert net.predict(batch, 3, gen(0)).shape == (2, 3, cfg.pred_len, 2)


def test_batch_errors_are_clear() -> None:
    cfg = tiny()
    net = DiLongNet(cfg)
    batch = make_batch(cfg, b=2)
    with pytest.raises(ValueError, match="traj"):
        net.loss({**batch, "traj": batch["traj"][:, :-1]})
    with pytest.raises(ValueError, match="semantic"):
        net.loss({**batch, "semantic": batch["semantic"][:, :3]})
    with pytest.raises(ValueError, match="neighbour_mask"):
        net.loss({**batch, "neighbour_mask": batch["neighbour_mask"].float()})
