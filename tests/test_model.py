"""The LEGAU model (model.py, issue 4), each behaviour checked against an independent computation: a hand-written
bilinear interpolation, brute-force farthest point sampling and nearest neighbours, per-cell means by loops,
permuted and translated inputs, closed-form initial Gaussians, and explicit attention sums."""

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from legau_min.model import (
    LEGAU,
    Attention,
    Config,
    farthest_point_sample,
    interp_matrix,
    nearest_centres,
    sample_triplane,
    sample_triplane_grid,
    scale_grad,
)

torch.set_num_threads(1)

MEAN_SIZES = [
    [0.08, 0.25, 0.08],
    [0.17, 0.08, 0.17],
    [0.12, 0.08, 0.07],
    [0.07, 0.12, 0.07],
    [0.3, 0.2, 0.3],
    [0.12, 0.1, 0.09],
]


def make_cfg(preset="tiny", **kw):
    return getattr(Config, preset)(mean_sizes=MEAN_SIZES, image_encoder="random", **kw)


def make_batch(B=2, N=1024, H=64, T=4, D=384, seed=0):
    """A synthetic batch: an anisotropic blob of points ~0.6 m in front of the camera, their projections as uv."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(B, N, 3, generator=g) * torch.tensor([0.05, 0.03, 0.02]) + torch.tensor([0.02, -0.01, 0.6])
    f = 100.0
    uv = (f * pts[..., :2] / pts[..., 2:] + H / 2).clamp(0.5, H - 0.5)
    return SimpleNamespace(
        rgb=torch.rand(B, 3, H, H, generator=g),
        points=pts,
        uv=uv,
        category_id=torch.arange(B) % 6,
        text_emb=torch.randn(B, T, D, generator=g) / 20,
    )


def bilinear_rgb(img, u, v):
    """img (3, H, W) read at continuous pixel coordinates (u, v), pixel centres at i + 0.5, edges held: by hand."""
    H, W = img.shape[-2:]
    x, y = min(max(u - 0.5, 0), W - 1), min(max(v - 0.5, 0), H - 1)  # continuous index between pixel centres
    x0, y0 = min(int(x), W - 2), min(int(y), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * img[:, y0, x0] + fx * (1 - fy) * img[:, y0, x0 + 1]
            + (1 - fx) * fy * img[:, y0 + 1, x0] + fx * fy * img[:, y0 + 1, x0 + 1])  # fmt: skip


def build(cfg, seed=0):
    torch.manual_seed(seed)
    return LEGAU(cfg).eval()


@pytest.fixture(scope="module")
def tiny():
    return build(make_cfg())


# --- presets ----------------------------------------------------------------------------------------


def test_presets_build_and_count():
    counts = {}
    for preset in ("tiny", "small", "paper"):
        cfg = make_cfg(preset)
        m = build(cfg)
        counts[preset] = m.num_params()
        print(f"{preset}: {counts[preset]:,} trainable parameters, {m.num_params(trainable=False):,} frozen (encoder)")
        assert m.num_params(trainable=False) > 0
        assert all(not p.requires_grad for p in m.image_encoder.parameters())
    assert counts["tiny"] < counts["small"] < counts["paper"]
    p = Config.paper()
    assert (p.n_blocks, p.width, p.plane_res, p.plane_channels, p.n_gaussians) == (12, 256, 32, 32, 131_072)
    assert p.n_local == p.n_points == 1024


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_forward_shapes(preset):
    cfg = make_cfg(preset)
    m = build(cfg)
    B, N, K, M, R, C = 2, cfg.n_points, cfg.n_gaussians, cfg.n_local, cfg.plane_res, cfg.width
    out = m(make_batch(B))
    shapes = dict(
        nocs=(B, N, 3), rot6d=(B, 6), rotation=(B, 3, 3), translation=(B, 3), size=(B, 3), means=(B, K, 3),
        quats=(B, K, 4), scales=(B, K, 3), opacities=(B, K), colors=(B, K, 3), features=(B, K, cfg.feature_dim),
        local_tokens=(B, M, C), local_index=(B, M), plane_tokens=(B, 3, R, R, C),
    )  # fmt: skip
    for name, shape in shapes.items():
        assert tuple(getattr(out, name).shape) == shape, name
    R_ = out.rotation.double()
    assert torch.allclose(R_.transpose(1, 2) @ R_, torch.eye(3, dtype=torch.float64).expand(B, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R_), torch.ones(B, dtype=torch.float64), atol=1e-5)


def test_tiny_step_is_fast(tiny):
    b = make_batch(2)
    tiny.train()
    times = []
    for _ in range(3):
        t0 = time.process_time()  # CPU time: robust to other jobs on a shared machine
        out = tiny(b)
        (out.nocs.sum() + out.rotation.sum() + out.opacities.sum()).backward()
        times.append(time.process_time() - t0)
    tiny.eval()
    assert min(times) < 1.0, times


# --- triplane sampling ------------------------------------------------------------------------------


def bilinear_by_hand(plane, u, v):
    """plane (C, R, R) with texel [j, i] centred at ((i+0.5)/R - 0.5, (j+0.5)/R - 0.5); border clamping."""
    C, R, _ = plane.shape
    s = min(max((u + 0.5) * R - 0.5, 0.0), R - 1.0)  # continuous column index
    t = min(max((v + 0.5) * R - 0.5, 0.0), R - 1.0)  # continuous row index
    i0, j0 = int(math.floor(s)), int(math.floor(t))
    i1, j1 = min(i0 + 1, R - 1), min(j0 + 1, R - 1)
    a, b = s - i0, t - j0
    return (
        (1 - a) * (1 - b) * plane[:, j0, i0]
        + a * (1 - b) * plane[:, j0, i1]
        + (1 - a) * b * plane[:, j1, i0]
        + a * b * plane[:, j1, i1]
    )


def test_sample_triplane_matches_hand_bilinear():
    g = torch.Generator().manual_seed(1)
    B, C, R, K = 2, 5, 6, 40
    planes = torch.randn(B, 3, C, R, R, generator=g, dtype=torch.float64)
    xyz = torch.rand(B, K, 3, generator=g, dtype=torch.float64) * 1.2 - 0.6  # some beyond the cube: border
    got = sample_triplane(planes, xyz)
    for b in range(B):
        for k in range(K):
            x, y, z = xyz[b, k].tolist()
            want = (
                bilinear_by_hand(planes[b, 0], x, y)
                + bilinear_by_hand(planes[b, 1], x, z)
                + bilinear_by_hand(planes[b, 2], y, z)
            )
            assert torch.allclose(got[b, k], want, atol=1e-10)


def test_triplane_grid_path_equals_pointwise_sampling():
    g = torch.Generator().manual_seed(2)
    B, C, R, grid = 2, 4, 5, (7, 3, 4)
    planes = torch.randn(B, 3, R, R, C, generator=g, dtype=torch.float64)  # channels last
    axes = [(torch.arange(n, dtype=torch.float64) + 0.5) / n - 0.5 for n in grid]
    xyz = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).view(1, -1, 3).expand(B, -1, -1)
    want = sample_triplane(planes.permute(0, 1, 4, 2, 3), xyz)
    got = sample_triplane_grid(planes, tuple(interp_matrix(a, R) for a in axes)).reshape(B, -1, C)
    assert torch.allclose(got, want, atol=1e-12)


# --- local tokens: farthest points, Voronoi cells, propagation --------------------------------------


def fps_brute(p, m):
    """Farthest point sampling by plain loops over numpy arrays (one sample)."""
    p = np.asarray(p, dtype=np.float64)
    chosen = [int(np.argmin(((p - p.mean(0)) ** 2).sum(1)))]
    for _ in range(m - 1):
        d = np.min([((p - p[c]) ** 2).sum(1) for c in chosen], axis=0)
        chosen.append(int(np.argmax(d)))
    return chosen


def test_fps_matches_brute_force_and_ignores_order():
    g = torch.Generator().manual_seed(3)
    p = torch.randn(2, 200, 3, generator=g, dtype=torch.float64)
    idx = farthest_point_sample(p, 16)
    for b in range(2):
        assert idx[b].tolist() == fps_brute(p[b].numpy(), 16)
    perm = torch.randperm(200, generator=g)
    idx_p = farthest_point_sample(p[:, perm], 16)
    for b in range(2):  # the same points, in the same sampling order
        assert torch.equal(p[b, perm][idx_p[b]], p[b][idx[b]])


def test_nearest_centres_and_cell_means_match_brute_force(tiny):
    g = torch.Generator().manual_seed(4)
    p = torch.randn(1, 300, 3, generator=g, dtype=torch.float64)
    c = p[:, :10]
    idx, w = nearest_centres(p, c, 3)
    d = torch.cdist(p[0], c[0])  # an independent distance computation
    want = d.argsort(1)[:, :3]
    assert torch.equal(idx[0], want)
    dw = 1 / (d.gather(1, want) ** 2 + 1e-6)
    assert torch.allclose(w[0], dw / dw.sum(1, keepdim=True))
    # tokens are the mean fused feature over each Voronoi cell (plus the centre's positional term)
    b = make_batch(1, seed=5)
    cfg = tiny.cfg
    with torch.no_grad():
        img = torch.randn(1, cfg.n_points, tiny.image_encoder.out_dim + 3 * cfg.point_rgb, generator=g)
        pts = (b.points - b.points.mean(1, keepdim=True)) / cfg.point_scale
        tokens, f, centre_idx, interp = tiny.local(pts, img)
        centres = pts[0, centre_idx[0]]
        cell = torch.cdist(pts[0].double(), centres.double()).argmin(1)
        from legau_min.model import fourier_features

        pos = tiny.local.pos(fourier_features(centres, cfg.n_freqs))
        for j in range(cfg.n_local):
            assert torch.allclose(tokens[0, j], f[0, cell == j].mean(0) + pos[j], atol=1e-5)
        assert torch.allclose(interp.sum(-1), torch.ones(1, cfg.n_points), atol=1e-6)
        assert ((interp > 0).sum(-1) == cfg.n_interp).all()


# --- invariances ------------------------------------------------------------------------------------


def test_permuting_points_permutes_nocs(tiny):
    b = make_batch(2, seed=6)
    perm = torch.randperm(1024, generator=torch.Generator().manual_seed(7))
    bp = SimpleNamespace(**vars(b))
    bp.points, bp.uv = b.points[:, perm], b.uv[:, perm]  # the image features sampled at uv move with the points
    with torch.no_grad():
        o, op = tiny(b), tiny(bp)
    assert torch.allclose(op.nocs, o.nocs[:, perm], atol=1e-5)
    for name in ("rotation", "translation", "size", "means", "opacities", "features"):
        assert torch.allclose(getattr(op, name), getattr(o, name), atol=1e-5), name
    # the same points became token centres, whatever their order
    assert torch.equal(perm[op.local_index].sort(1).values, o.local_index.sort(1).values)


def test_translating_points_moves_translation(tiny):
    b = make_batch(2, seed=8)
    d = torch.tensor([[0.3, -0.2, 0.5], [-0.1, 0.05, 1.0]])
    bt = SimpleNamespace(**vars(b))
    bt.points = b.points + d[:, None]  # the image (and uv) stay the same
    with torch.no_grad():
        o, ot = tiny(b), tiny(bt)
    assert torch.allclose(ot.translation, o.translation + d, atol=1e-5)
    for name in ("nocs", "rotation", "size", "means"):
        assert torch.allclose(getattr(ot, name), getattr(o, name), atol=1e-4), name


def test_category_reaches_the_network_only_through_text(tiny):
    """Changing only the id changes only the size, by exactly the mean-size difference."""
    b = make_batch(2, seed=9)
    b2 = SimpleNamespace(**vars(b))
    b2.category_id = torch.tensor([5, 2])
    with torch.no_grad():
        o, o2 = tiny(b), tiny(b2)
    ms = torch.tensor(MEAN_SIZES)
    assert torch.allclose(o2.size - o.size, ms[b2.category_id] - ms[b.category_id], atol=1e-6)
    for name in ("nocs", "rotation", "translation", "means", "colors"):
        assert torch.equal(getattr(o2, name), getattr(o, name)), name


def test_text_changes_the_output_unless_disabled():
    for use_text, mode in [(True, "adaln"), (True, "cross"), (True, "cross1"), (False, "adaln")]:
        m = build(make_cfg(use_text=use_text, text_mode=mode))
        for p in m.parameters():  # leave the zero/LayerScale init so the text path is not silent
            if p.requires_grad:
                p.data += 0.05 * torch.randn_like(p)
        b = make_batch(2, seed=10)
        b2 = SimpleNamespace(**vars(b))
        b2.text_emb = torch.randn_like(b.text_emb)
        with torch.no_grad():
            changed = (m(b).nocs - m(b2).nocs).abs().max().item()
        assert (changed > 1e-4) if use_text else (changed == 0.0), (use_text, mode, changed)


# --- attention and the single-text-token degeneracy --------------------------------------------------


def test_attention_equals_explicit_sums():
    torch.manual_seed(11)
    att = Attention(8, 2).double()
    x, ctx = torch.randn(2, 5, 8, dtype=torch.float64), torch.randn(2, 3, 8, dtype=torch.float64)
    hd = 4
    q = att.q(x).view(2, 5, 2, hd)
    k, v = att.kv(ctx).view(2, 3, 2, 2, hd).unbind(2)
    ln = lambda t, mod: (
        (t - t.mean(-1, keepdim=True)) / torch.sqrt(t.var(-1, unbiased=False, keepdim=True) + mod.eps) * mod.weight
        + mod.bias
    )
    q, k = ln(q, att.q_norm), ln(k, att.k_norm)
    out = torch.zeros(2, 5, 2, hd, dtype=torch.float64)
    for b in range(2):
        for h in range(2):
            for i in range(5):
                logits = torch.stack([(q[b, i, h] * k[b, j, h]).sum() / math.sqrt(hd) for j in range(3)])
                a = torch.exp(logits - logits.max())
                a = a / a.sum()
                out[b, i, h] = sum(a[j] * v[b, j, h] for j in range(3))
    want = att.proj(out.reshape(2, 5, 8))
    assert torch.allclose(att(x, ctx), want, atol=1e-10)
    assert torch.allclose(att.weights(x, ctx).sum(-1), torch.ones(2, 2, 5, dtype=torch.float64))


def test_one_text_token_adds_the_same_vector_to_every_token():
    torch.manual_seed(12)
    att = Attention(16, 2)
    x = torch.randn(1, 50, 16)
    one, four = torch.randn(1, 1, 16), torch.randn(1, 4, 16)
    out1 = att(x, one)
    _, _, v = att._qkv(x, one)  # with one key the softmax is 1: the output is proj(v) whatever the query
    assert torch.allclose(out1, att.proj(v.transpose(1, 2).reshape(1, 1, 16)).expand(1, 50, 16), atol=1e-6)
    assert (out1 - out1[:, :1]).abs().max() < 1e-6
    out4 = att(x, four)
    assert (out4 - out4[:, :1]).abs().max() > 1e-3  # several keys: each token gets its own mixture


# --- Gaussians ----------------------------------------------------------------------------------------


def test_initial_gaussians_follow_the_closed_form(tiny):
    cfg = tiny.cfg
    with torch.no_grad():
        out = tiny(make_batch(1))
    gx, gy, gz = cfg.gaussian_grid
    axes = [(torch.arange(n) + 0.5) / n - 0.5 for n in (gx, gy, gz)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).view(-1, 3)
    cell = (1 / (gx * gy * gz)) ** (1 / 3)
    lo, hi = cfg.scale_range
    assert torch.allclose(out.means[0], centres, atol=1e-6)  # zero last layer: no offset
    assert torch.allclose(out.scales, torch.full_like(out.scales, cell * (lo + hi) / 2), atol=1e-6)
    assert torch.allclose(out.opacities, torch.full_like(out.opacities, cfg.init_opacity), atol=1e-6)
    assert torch.allclose(out.quats, torch.tensor([1.0, 0, 0, 0]).expand_as(out.quats))
    b = make_batch(1)  # every Gaussian starts in the points' mean colour (bilinear at each point, by hand)
    mean_rgb = torch.stack([bilinear_rgb(b.rgb[0], *b.uv[0, i].tolist()) for i in range(cfg.n_points)]).mean(0)
    assert torch.allclose(out.colors[0], mean_rgb.expand_as(out.colors[0]), atol=1e-5)
    assert out.features.std() > 0  # small random feature rows: a cosine loss needs a direction


def test_gaussian_attributes_stay_bounded():
    m = build(make_cfg())
    torch.nn.init.normal_(m.gaussians.out.weight, std=30.0)  # drive every raw attribute far out
    with torch.no_grad():
        out = m(make_batch(2))
    cell = 1 / torch.tensor(m.cfg.gaussian_grid, dtype=torch.float32)
    lo, hi = m.cfg.scale_range
    c = cell.prod() ** (1 / 3)
    assert ((out.means - m.gaussians.centres).abs() <= cell * m.cfg.offset_cells + 1e-6).all()
    assert (out.scales >= lo * c - 1e-6).all() and (out.scales <= hi * c + 1e-6).all()
    assert ((out.opacities >= 0) & (out.opacities <= 1)).all() and ((out.colors >= 0) & (out.colors <= 1)).all()
    assert torch.allclose(out.quats.norm(dim=-1), torch.ones(2, m.cfg.n_gaussians), atol=1e-5)


def test_opacity_gain_matches_the_closed_form():
    m = build(make_cfg(opacity_gain=4.0))
    with torch.no_grad():
        m.gaussians.out.bias[10] = 0.3  # the raw opacity row (offset 3, quaternion 4, scale 3, then opacity)
        out = m(make_batch(1))
    want = 1 / (1 + math.exp(-(4.0 * 0.3 + math.log(0.1 / 0.9))))
    assert torch.allclose(out.opacities, torch.full_like(out.opacities, want), atol=1e-6)


def test_point_rgb_is_the_bilinear_pixel_colour(tiny):
    """With point_rgb the local embedding's input ends with each point's colour, bilinear between pixel centres
    (computed here by hand); the image features are passed precomputed, so the colour is the only new input."""
    b = make_batch(1, seed=2)
    seen = {}
    h = tiny.local.fuse.register_forward_hook(lambda mod, inp, out: seen.update(x=inp[0].detach()))
    with torch.no_grad():
        feats = tiny.image_encoder(b.rgb)
        tiny(b, image_features=feats)
    h.remove()
    C = tiny.image_encoder.out_dim
    for i in (0, 7, 500):
        assert torch.allclose(seen["x"][0, i, C : C + 3], bilinear_rgb(b.rgb[0], *b.uv[0, i].tolist()), atol=1e-5)


def test_scale_grad_keeps_the_value_and_scales_the_gradient():
    x = torch.randn(5, 3, requires_grad=True)
    w = torch.randn(5, 3)
    for f in (1.0, 0.3, 0.0):
        y = scale_grad(x, f)
        assert torch.equal(y, x)
        (g,) = torch.autograd.grad((y * w).sum() + x.sum(), x)  # a second, unscaled path through x
        assert torch.allclose(g, f * w + 1)


# --- ablations, gradients, frozen encoder ------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [dict(), dict(use_field=False), dict(semantic_features=False), dict(use_text=False), dict(text_mode="cross"),
     dict(text_mode="cross1"), dict(use_field=False, use_text=False, semantic_features=False)],
)  # fmt: skip
def test_ablations_build_and_backpropagate(kw):  # the variants' own: tests/test_variants.py
    assert_builds_and_backpropagates(build(make_cfg(**kw)).train())


def assert_builds_and_backpropagates(m):
    """m (train mode) on a batch of 2: every output that exists is finite and reaches every trainable parameter,
    and none of the frozen encoder's."""
    out = m(make_batch(2))
    loss = out.nocs.square().mean() + out.rot6d.square().mean() + out.translation.sum() + out.size.sum()
    if m.cfg.use_field:
        loss = loss + out.means.sum() + out.scales.sum() + out.opacities.sum() + out.colors.sum() + out.quats.sum()
        assert (out.features is not None) == m.cfg.semantic_features
        if out.features is not None:
            loss = loss + out.features.square().sum()
    else:
        assert out.means is None and out.plane_tokens is None
    if out.nocs_log_b is not None:
        loss = loss + out.nocs_log_b.sum()
    loss.backward()
    trainable = [(n, p) for n, p in m.named_parameters() if p.requires_grad]
    missing = [n for n, p in trainable if p.grad is None]
    assert not missing, f"parameters without gradient: {missing}"
    assert all(torch.isfinite(p.grad).all() for _, p in trainable)
    assert all(p.grad is None for p in m.image_encoder.parameters())
    assert not m.image_encoder.training  # train() leaves the frozen encoder in eval mode


def test_precomputed_image_features_give_the_same_output(tiny):
    b = make_batch(2)
    with torch.no_grad():
        feats = tiny.image_encoder(b.rgb)
        o1, o2 = tiny(b), tiny(b, image_features=feats)
        b3 = SimpleNamespace(**vars(b))
        b3.rgb = torch.rand_like(b.rgb)
        o3 = tiny(b3)
    assert torch.equal(o1.nocs, o2.nocs)
    assert (o3.nocs - o1.nocs).abs().max() > 1e-5  # the image does reach the NOCS


def test_tokens_are_the_sequence_forward_refines(tiny):
    """LEGAU.tokens is forward's first stage: running the blocks, the norm and the heads on it by hand gives forward's
    output exactly, and the sequence is [plane xy | plane xz | plane yz | local], each group with its embedding."""
    b = make_batch(2)
    cfg, M = tiny.cfg, tiny.cfg.n_local
    with torch.no_grad():
        t = tiny.tokens(b)
        out = tiny(b)
        x = t.sequence
        for blk in tiny.blocks:
            x = blk(x, t.n_groups, t.text_tokens, t.text_vec)
        local = tiny.norm(x)[:, -M:]
        nocs = tiny.nocs_head(t.interp @ local, t.point_feats)
        planes = tiny.field.tokens(2).view(2, 3, M, -1) + tiny.group_embed[:3, None]
        pooled, _, idx, interp = tiny.local(t.points, torch.cat([tiny_img(tiny, b), t.point_rgb], -1))
    assert t.sequence.shape == (2, 4 * M, cfg.width)
    assert torch.equal(local, out.local_tokens) and torch.equal(nocs, out.nocs)
    assert torch.equal(t.sequence[:, : 3 * M], planes.flatten(1, 2))
    assert torch.equal(t.sequence[:, 3 * M :], pooled + tiny.group_embed[3])
    assert (
        torch.equal(t.centre_idx, out.local_index) and torch.equal(t.interp, interp) and torch.equal(idx, t.centre_idx)
    )
    assert torch.allclose(t.centroid, b.points.mean(1)) and torch.allclose(t.interp.sum(-1), torch.ones(2, 1024))


def test_local_attention_runs_within_each_of_the_four_groups(tiny):
    """The paper's local step: xy, xz, yz and the local tokens each attend only among themselves. Checked on the
    first block as forward runs it (with `tokens().n_groups`), its global attention and MLP switched off (their
    LayerScales zeroed): perturbing one group's tokens then moves that group's outputs and leaves every other
    group's bit-for-bit unchanged."""
    import copy

    b = make_batch(2)
    M = tiny.cfg.n_local
    with torch.no_grad():
        t = tiny.tokens(b)
        assert t.n_groups == 4
        blk = copy.deepcopy(tiny.blocks[0])
        blk.ls_global.zero_()
        blk.ls_mlp.zero_()
        x = t.sequence
        ref = blk(x, t.n_groups, t.text_tokens, t.text_vec)
        assert (ref - x).abs().max() > 1e-5  # the local branch does act
        for g in range(4):
            y = x.clone()
            y[:, g * M : (g + 1) * M] += torch.randn_like(y[:, g * M : (g + 1) * M])
            d = (blk(y, t.n_groups, t.text_tokens, t.text_vec) - ref).abs()
            for h in range(4):
                moved = float(d[:, h * M : (h + 1) * M].max())
                assert (moved > 1e-4) if h == g else (moved == 0), (g, h, moved)


def tiny_img(model, b):
    """The frozen image features sampled at the points' pixels, as forward computes them."""
    from legau_min.encoder import sample_features

    return sample_features(model.image_encoder(b.rgb), b.uv, b.rgb.shape[-2:])


# --- bad input -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("points", torch.zeros(2, 1000, 3), "batch.points must be"),
        ("points", torch.zeros(2, 1024, 2), "batch.points must be"),
        ("uv", torch.zeros(2, 1024), "batch.uv must be"),
        ("rgb", torch.zeros(2, 64, 64, 3), "batch.rgb must be"),
        ("rgb", torch.zeros(2, 3, 64, 64, dtype=torch.uint8), "batch.rgb must be a float"),
        ("category_id", torch.tensor([0, 6]), "outside the registry"),
        ("category_id", torch.tensor([0.0, 1.0]), "batch.category_id must be"),
        ("text_emb", torch.zeros(2, 4, 100), "batch.text_emb must be"),
        ("text_emb", None, "batch.text_emb must be a tensor"),
    ],
)
def test_bad_input_names_the_field(tiny, field, value, match):
    b = make_batch(2)
    setattr(b, field, value)
    with pytest.raises(ValueError, match=match):
        tiny(b)


def test_non_finite_points_are_rejected(tiny):
    b = make_batch(2)
    b.points[1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match="batch.points contains NaN"):
        tiny(b)


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="text_mode"):
        Config(text_mode="film")
    with pytest.raises(ValueError, match="n_points"):
        Config(plane_res=40)
    with pytest.raises(ValueError, match="mean_sizes"):
        LEGAU(Config.tiny(mean_sizes=[[0.1, 0.1, 0.1]], image_encoder="random"))
    with pytest.raises(ValueError, match="plane_upsample must be 1, 2, 4 or 8"):
        Config(plane_upsample=3)
    with pytest.raises(ValueError, match="finer than two Gaussians per decoded texel"):
        Config(plane_upsample=1, gaussian_grid=(17, 16, 16))  # 8 texels x 1: at most 16 per axis
    Config(plane_upsample=1, gaussian_grid=(16, 16, 16))  # the limit itself is allowed
    with pytest.raises(ValueError, match="need use_field=True"):
        Config(use_field=False, pose_reads_field=True)
    with pytest.raises(ValueError, match="choose one"):
        Config(nocs_from_field=True, nocs_second_pass=True)


def test_untrained_plane_upsample_is_bilinear_interpolation_at_texel_centres():
    """A fresh PlaneUpsample (zero-initialised convolution) is exactly bilinear upsampling: a plane that is linear in
    (u, v) stays that linear function at the new texel centres (i + 0.5) / 2R - 0.5 (inside the outer half-texel,
    where border padding holds the edge value), and the decoder then reads its planes at 2R x 2R texels."""
    from legau_min.model import PlaneUpsample

    R, C = 4, 3
    c = (torch.arange(R, dtype=torch.float64) + 0.5) / R - 0.5
    vv, uu = torch.meshgrid(c, c, indexing="ij")
    plane = torch.stack([uu, vv, 2 * uu - 3 * vv + 1], -1)  # (R, R, 3) linear in (u, v): [row j (v), col i (u)]
    up = PlaneUpsample(C).double()
    out = up(plane.expand(1, 3, R, R, C))  # (1, 3, 2R, 2R, C)
    c2 = (torch.arange(2 * R, dtype=torch.float64) + 0.5) / (2 * R) - 0.5
    v2, u2 = torch.meshgrid(c2, c2, indexing="ij")
    inner = slice(1, 2 * R - 1)  # the outermost new texels lie beyond the old centres: held at the edge
    want = torch.stack([u2, v2, 2 * u2 - 3 * v2 + 1], -1)
    assert out.shape == (1, 3, 2 * R, 2 * R, C)
    assert torch.allclose(out[0, 1, inner, inner], want[inner, inner], atol=1e-12)
    m = LEGAU(make_cfg(plane_upsample=2))
    assert m.gaussians.wx.shape == (m.cfg.gaussian_grid[0], 2 * m.cfg.plane_res)


def test_field_rows_decodes_the_first_rows_only(tiny):
    """forward(field_rows=k) gives the first k samples' Gaussians, equal to those of the full decode; 0 decodes none."""
    b = make_batch(3)
    with torch.no_grad():
        full, part, none = tiny(b), tiny(b, field_rows=2), tiny(b, field_rows=0)
    assert part.means.shape[0] == 2 and torch.equal(part.means, full.means[:2])
    assert torch.equal(part.opacities, full.opacities[:2]) and torch.equal(part.nocs, full.nocs)
    assert none.means is None and none.plane_tokens is not None


def test_gaussians_render_and_train_through_the_splatter(tiny):
    """The canonical Gaussians feed splat.rasterize as they are; an image loss reaches the decoder and the planes."""
    from legau_min.geometry import look_at
    from legau_min.splat import rasterize

    m = build(make_cfg()).train()
    out = m(make_batch(1))
    view = torch.tensor(look_at([0.0, 0.6, 2.0]), dtype=torch.float32)  # 2 units away: the cube fills the view
    K = torch.tensor([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    colors = torch.cat([out.colors[0], out.features[0]], -1)  # RGB and features in one pass
    r = rasterize(out.means[0], out.quats[0], out.scales[0], out.opacities[0], colors, view, K, 32, 32)
    assert r.color.shape[-1] == 3 + m.cfg.feature_dim and r.alpha.max() > 0.05  # the initial cloud is visible
    r.color.square().mean().backward()
    assert m.gaussians.out.weight.grad.abs().sum() > 0 and m.field.planes.grad.abs().sum() > 0


def test_text_free_model_needs_no_text_and_bad_features_are_named():
    m = build(make_cfg(use_text=False))
    b = make_batch(2)
    del b.text_emb  # a text-free model never reads it
    with torch.no_grad():
        assert m(b).nocs.shape == (2, 1024, 3)
        with pytest.raises(ValueError, match="image_features must be"):
            m(b, image_features=torch.zeros(3, 64, 16, 16))
    b.category_id = torch.tensor([True, False])
    with pytest.raises(ValueError, match="batch.category_id must be"):
        m(b)
