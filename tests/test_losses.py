"""Losses against independent definitions: brute-force search, hand (numpy) formulas, scikit-image's SSIM,
finite differences."""

import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from legau_min import losses as L
from legau_min.geometry import random_rotation, rot_y

torch.set_num_threads(1)


def _rand_nocs(g, B=3, N=50):
    return torch.rand(B, N, 3, generator=g, dtype=torch.float64)


def _rot_y_np(nocs, theta):
    """numpy reference: rotate NOCS about y through 0.5 with geometry.rot_y."""
    return (nocs - 0.5) @ rot_y(theta).T + 0.5


def _smooth_l1_np(d, beta):
    a = np.abs(d)
    return np.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


# --- NOCS ------------------------------------------------------------------------------------------


def test_best_y_angle_matches_dense_brute_force():
    g = torch.Generator().manual_seed(0)
    pred, gt = _rand_nocs(g), _rand_nocs(g)
    theta = L.best_y_angle(pred, gt).numpy()
    grid = np.linspace(-np.pi, np.pi, 20001)  # 0.018 degree steps
    Ry = np.stack([rot_y(a) for a in grid])  # geometry's Rodrigues, not the loss's formula
    for b in range(pred.shape[0]):
        p, q = pred[b].numpy(), gt[b].numpy()
        rotated = np.einsum("gij,nj->gni", Ry, q - 0.5) + 0.5  # every grid rotation at once
        cost = ((p[None] - rotated) ** 2).sum((1, 2))
        k = int(np.argmin(cost))
        best_closed = np.sum((p - _rot_y_np(q, theta[b])) ** 2)
        assert best_closed <= cost[k] + 1e-9  # never worse than the dense search
        gap = abs((theta[b] - grid[k] + np.pi) % (2 * np.pi) - np.pi)
        assert gap <= grid[1] - grid[0]


def test_best_y_angle_recovers_a_known_rotation_and_respects_mask():
    g = torch.Generator().manual_seed(1)
    gt = _rand_nocs(g, B=4)
    angles = np.array([0.3, -2.0, 3.0, 1.1])
    pred = torch.from_numpy(np.stack([_rot_y_np(gt[b].numpy(), angles[b]) for b in range(4)]))
    mask = torch.rand(4, 50, generator=g) > 0.3
    pred_noisy = pred.clone()
    pred_noisy[~mask] = torch.rand(int((~mask).sum()), 3, generator=g, dtype=torch.float64)  # junk, masked
    theta = L.best_y_angle(pred_noisy, gt, mask).numpy()
    np.testing.assert_allclose(np.angle(np.exp(1j * (theta - angles))), 0, atol=1e-9)


def test_nocs_loss_matches_hand_smooth_l1_with_mask():
    g = torch.Generator().manual_seed(2)
    pred, gt = _rand_nocs(g), _rand_nocs(g)
    mask = torch.rand(3, 50, generator=g) > 0.5
    got = L.nocs_loss(pred, gt, ["none"] * 3, mask=mask, beta=0.1)
    d = (pred - gt).numpy()
    m = mask.numpy()
    want = _smooth_l1_np(d, 0.1)[m].mean()
    assert float(got) == pytest.approx(want, rel=1e-12)
    # masked-out points do not matter
    pred2 = pred.clone()
    pred2[~mask] = 0.0
    assert float(L.nocs_loss(pred2, gt, ["none"] * 3, mask=mask)) == pytest.approx(float(got), rel=1e-12)
    # no mask = every point
    want_all = _smooth_l1_np(d, 0.1).mean()
    assert float(L.nocs_loss(pred, gt, ["none"] * 3)) == pytest.approx(want_all, rel=1e-12)


def test_nocs_loss_y_cone_is_zero_for_any_spin_and_beats_a_discrete_search():
    g = torch.Generator().manual_seed(3)
    gt = _rand_nocs(g, B=2, N=200)
    spins = [0.4, 2.9]  # neither a multiple of 30 degrees
    pred = torch.from_numpy(np.stack([_rot_y_np(gt[b].numpy(), spins[b]) for b in range(2)]))
    assert float(L.nocs_loss(pred, gt, ["y-cone", "y-cone"])) < 1e-20
    assert float(L.nocs_loss(pred, gt, ["none", "none"])) > 1e-3
    # the 12-rotation search of earlier prototypes leaves a quantisation error
    for b in range(2):
        p, q = pred[b].numpy(), gt[b].numpy()
        disc = min(_smooth_l1_np(p - _rot_y_np(q, 2 * np.pi * k / 12), 0.1).mean() for k in range(12))
        assert disc > 1e-4
    # mixed batch: only the cone sample is rotated
    mixed = float(L.nocs_loss(pred, gt, ["y-cone", "none"]))
    want = 0.5 * _smooth_l1_np((pred[1] - gt[1]).numpy(), 0.1).mean()
    assert mixed == pytest.approx(want, rel=1e-9)


def test_nocs_loss_gradient_is_the_hand_smooth_l1_gradient_with_the_cone_target_held_fixed():
    """d loss / d pred = clip((pred - target) / beta, -1, 1) / numel, the target of a y-cone sample being the ground
    truth turned by the least-squares angle (numpy, from the sums A and B) and held fixed (no gradient through the
    angle); also where that angle is degenerate (pred at the centre: A = B = 0), where the gradient stays finite."""
    g = torch.Generator().manual_seed(4)
    gt = _rand_nocs(g, B=3, N=40)
    sym = ["y-cone", "none", "y-cone"]
    for p0 in (_rand_nocs(g, B=3, N=40), torch.full((3, 40, 3), 0.5, dtype=torch.float64)):
        pred = p0.clone().requires_grad_()
        L.nocs_loss(pred, gt, sym, beta=0.1).backward()
        P, G = p0.numpy() - 0.5, gt.numpy() - 0.5
        target = gt.numpy().copy()
        for b in (0, 2):  # the cone samples: R_y(theta) g = (c gx + s gz, gy, -s gx + c gz)
            A = (P[b, :, 0] * G[b, :, 0] + P[b, :, 2] * G[b, :, 2]).sum()
            B = (P[b, :, 0] * G[b, :, 2] - P[b, :, 2] * G[b, :, 0]).sum()
            c, s = np.cos(np.arctan2(B, A)), np.sin(np.arctan2(B, A))
            target[b] = np.stack([c * G[b, :, 0] + s * G[b, :, 2], G[b, :, 1], -s * G[b, :, 0] + c * G[b, :, 2]], -1)
            target[b] += 0.5
        d = p0.numpy() - target
        assert np.isfinite(pred.grad.numpy()).all()
        np.testing.assert_allclose(pred.grad.numpy(), np.clip(d / 0.1, -1, 1) / d.size, rtol=1e-10, atol=1e-15)


def test_nocs_loss_bad_input():
    x = torch.rand(2, 5, 3)
    with pytest.raises(ValueError, match="symmetry labels"):
        L.nocs_loss(x, x, ["none", "y-cylinder"])
    with pytest.raises(ValueError, match="one per sample"):
        L.nocs_loss(x, x, ["none"])
    with pytest.raises(ValueError, match="one per sample"):
        L.nocs_loss(x, x, "none")
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        L.nocs_loss(x, x[:, :, :2], ["none", "none"])


# --- pose ------------------------------------------------------------------------------------------


def test_rotation_loss_hand_and_y_cone_uses_y_column_only():
    rng = np.random.default_rng(5)
    R = random_rotation(rng, 3)
    pred6 = rng.normal(size=(3, 6))
    gt6 = np.concatenate([R[:, :, 0], R[:, :, 1]], -1)  # [x column, y column]
    got = L.rotation_loss(torch.from_numpy(pred6), torch.from_numpy(R), ["none", "y-cone", "none"])
    per = [
        np.abs(pred6[0] - gt6[0]).mean(),
        np.abs(pred6[1, 3:] - gt6[1, 3:]).mean(),
        np.abs(pred6[2] - gt6[2]).mean(),
    ]
    assert float(got) == pytest.approx(np.mean(per), rel=1e-12)
    # a y-cone ground truth spun about its own y axis leaves the loss unchanged; a `none` one does not
    R_spun = R @ rot_y(1.0)
    a = L.rotation_loss(torch.from_numpy(pred6), torch.from_numpy(R_spun), ["y-cone"] * 3)
    b = L.rotation_loss(torch.from_numpy(pred6), torch.from_numpy(R), ["y-cone"] * 3)
    assert float(a) == pytest.approx(float(b), rel=1e-12)
    c = L.rotation_loss(torch.from_numpy(pred6), torch.from_numpy(R_spun), ["none"] * 3)
    assert abs(float(c) - float(L.rotation_loss(torch.from_numpy(pred6), torch.from_numpy(R), ["none"] * 3))) > 1e-3
    # matrices are accepted and the true rotation costs 0
    assert float(L.rotation_loss(torch.from_numpy(R), torch.from_numpy(R), ["none"] * 3)) < 1e-15


def test_translation_size_and_pose_losses_hand():
    t_p, t_g = torch.tensor([[0.1, 0.2, 0.3]]), torch.tensor([[0.0, 0.25, 0.5]])
    assert float(L.translation_loss(t_p, t_g)) == pytest.approx((0.1 + 0.05 + 0.2) / 3)
    s_p, s_g = (
        torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]]),
        torch.tensor([[0.1, 0.2, 0.1], [0.2, 0.2, 0.5]]),
    )
    assert float(L.size_loss(s_p, s_g)) == pytest.approx((0.1 + 0.3) / 6)
    terms = L.pose_losses(torch.eye(3)[None], t_p, s_p[:1], torch.eye(3)[None], t_g, s_g[:1], ["none"])
    assert set(terms) == {"rot", "trans", "size"} and float(terms["rot"]) == 0.0
    with pytest.raises(ValueError, match="shapes differ"):
        L.translation_loss(t_p, t_g[:, :2])
    # canonical units: each sample's error divided by its object's diagonal (training's units)
    scale = torch.tensor([0.5, 0.25])
    assert float(L.translation_loss(t_p, t_g, scale[:1])) == pytest.approx((0.1 + 0.05 + 0.2) / 0.5 / 3)
    assert float(L.size_loss(s_p, s_g, scale)) == pytest.approx((0.1 / 0.5 + 0.3 / 0.25) / 6)
    scaled = L.pose_losses(torch.eye(3)[None], t_p, s_p[:1], torch.eye(3)[None], t_g, s_g[:1], ["none"], scale[:1])
    assert float(scaled["trans"]) == pytest.approx(float(terms["trans"]) / 0.5)


# --- SSIM ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(32, 32), (17, 23), (11, 40)])
def test_ssim_equals_scikit_image(shape):
    rng = np.random.default_rng(6)
    H, W = shape
    a = rng.random((H, W, 3))
    b = np.clip(a + 0.2 * rng.normal(size=a.shape), 0, 1)  # correlated, so SSIM is far from 0
    c = rng.random((H, W, 3))  # independent
    for x, y in [(a, b), (a, c)]:
        ref = structural_similarity(
            x, y, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1
        )
        ours64 = L.ssim(torch.from_numpy(x).permute(2, 0, 1), torch.from_numpy(y).permute(2, 0, 1))
        ours32 = L.ssim(torch.from_numpy(x).permute(2, 0, 1).float(), torch.from_numpy(y).permute(2, 0, 1).float())
        assert abs(float(ours64) - ref) < 1e-10
        assert abs(float(ours32) - ref) < 1e-4


def test_ssim_batched_identity_and_bad_input():
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 3, 3, 16, 16, generator=g, dtype=torch.float64)
    s = L.ssim(x, x)
    assert s.shape == (2, 3)
    np.testing.assert_allclose(s.numpy(), 1.0, atol=1e-12)
    y = torch.rand(2, 3, 3, 16, 16, generator=g, dtype=torch.float64)
    s_xy = L.ssim(x, y)
    for b in range(2):  # batched = one image at a time
        assert float(s_xy[b, 1]) == pytest.approx(float(L.ssim(x[b, 1], y[b, 1])), rel=1e-12)
    with pytest.raises(ValueError, match="11 x 11"):
        L.ssim(torch.rand(3, 8, 8), torch.rand(3, 8, 8))
    with pytest.raises(ValueError, match="same shape"):
        L.ssim(torch.rand(3, 16, 16), torch.rand(3, 16, 17))


def test_ssim_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(8)
    x = torch.rand(1, 11, 12, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 11, 12, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: L.ssim(a, y), (x,))
    flat = torch.zeros(1, 3, 16, 16, dtype=torch.float64, requires_grad=True)  # constant images: finite grads
    L.rgb_losses(flat[None], torch.zeros(1, 1, 3, 16, 16, dtype=torch.float64))["rgb_ssim"].backward()
    assert torch.isfinite(flat.grad).all()


def test_rgb_losses_hand():
    g = torch.Generator().manual_seed(9)
    r = torch.rand(2, 2, 3, 12, 12, generator=g, dtype=torch.float64)
    t = torch.rand(2, 2, 3, 12, 12, generator=g, dtype=torch.float64)
    terms = L.rgb_losses(r, t)
    assert float(terms["rgb_l1"]) == pytest.approx(np.abs(r.numpy() - t.numpy()).mean(), rel=1e-12)
    want = np.mean(
        [
            1
            - structural_similarity(
                r[b, v].permute(1, 2, 0).numpy(),
                t[b, v].permute(1, 2, 0).numpy(),
                gaussian_weights=True,
                sigma=1.5,
                use_sample_covariance=False,
                data_range=1,
                channel_axis=-1,
            )
            for b in range(2)
            for v in range(2)
        ]
    )
    assert float(terms["rgb_ssim"]) == pytest.approx(want, abs=1e-10)
    with pytest.raises(ValueError, match=r"\(B, V, C, h, w\)"):
        L.rgb_losses(r[0], t[0])


# --- depth and features ----------------------------------------------------------------------------


def test_depth_loss_hand_and_mask_respected():
    g = torch.Generator().manual_seed(10)
    d_r = torch.rand(2, 3, 1, 8, 8, generator=g, dtype=torch.float64, requires_grad=True)
    d_t = torch.rand(2, 3, 1, 8, 8, generator=g, dtype=torch.float64)
    m = torch.rand(2, 3, 1, 8, 8, generator=g) > 0.6
    got = L.depth_loss(d_r, d_t, m)
    want = np.abs(d_r.detach().numpy() - d_t.numpy())[m.numpy()].mean()
    assert float(got.detach()) == pytest.approx(want, rel=1e-12)
    got.backward()
    assert (d_r.grad[~m] == 0).all() and (d_r.grad[m] != 0).all()
    empty = torch.zeros_like(m)
    assert float(L.depth_loss(d_r, d_t, empty).detach()) == 0.0
    with pytest.raises(ValueError, match="mask"):
        L.depth_loss(d_r, d_t, m[:, :, 0])


def test_feature_loss_hand_mask_and_finite_gradient():
    g = torch.Generator().manual_seed(11)
    f_r = torch.randn(2, 2, 5, 6, 6, generator=g, dtype=torch.float64)
    f_t = torch.randn(2, 2, 5, 6, 6, generator=g, dtype=torch.float64)
    m = torch.rand(2, 2, 1, 6, 6, generator=g) > 0.5
    got = L.feature_loss(f_r, f_t, m)
    a, b = f_r.numpy(), f_t.numpy()
    cos = (a * b).sum(2) / (np.linalg.norm(a, axis=2) * np.linalg.norm(b, axis=2))
    want = (1 - cos)[m[:, :, 0].numpy()].mean()
    assert float(got) == pytest.approx(want, rel=1e-10)
    # scale invariance of cosine, and the same features cost 0
    assert float(L.feature_loss(3.0 * f_r, f_t, m)) == pytest.approx(float(got), rel=1e-10)
    assert float(L.feature_loss(f_t, f_t, m)) == pytest.approx(0.0, abs=1e-12)
    zero = torch.zeros_like(f_r, requires_grad=True)  # a pixel no Gaussian covers renders feature 0
    L.feature_loss(zero, f_t, m).backward()
    assert torch.isfinite(zero.grad).all()


def test_features_geometry_default_is_what_training_uses():
    means = torch.randn(4, 3, requires_grad=True)
    opac = torch.rand(4, requires_grad=True)
    m2, o2 = L.features_geometry(means, opac, grad_to_geometry=False)
    assert not m2.requires_grad and not o2.requires_grad and torch.equal(m2, means) and torch.equal(o2, opac)
    m3, o3 = L.features_geometry(means, opac)  # the default: the feature loss reaches geometry and opacity
    assert torch.equal(m3, means) and torch.equal(o3, opac)  # the same values
    (2 * m3.sum() + 3 * o3.sum()).backward()
    assert torch.equal(means.grad, torch.full_like(means, 2.0)) and torch.equal(opac.grad, torch.full_like(opac, 3.0))
    assert L.LossWeights().feature_grad_to_geometry is True  # the same default: one splat for all channels


# --- the total -------------------------------------------------------------------------------------


def test_loss_weights_paper_and_training_defaults():
    p = L.LossWeights.paper()
    assert (p.nocs, p.pose, p.rgb, p.ssim, p.depth, p.feature) == (2.0, 0.3, 5.0, 1.0, 0.02, 0.3)
    assert p.mask == 0.0 and p.render_to_trunk == 1.0  # the paper's plain sum, no silhouette term
    w = L.LossWeights()  # what training uses: the paper's weights, a silhouette term, a raised depth weight and
    assert (w.nocs, w.pose, w.rgb, w.ssim, w.feature) == (p.nocs, p.pose, p.rgb, p.ssim, p.feature)
    assert w.mask > 0 and w.depth > p.depth and 0 < w.render_to_trunk < 1  # a reduced rendered share in the trunk
    assert L.LossWeights.paper(depth=0.5).depth == 0.5


def test_silhouette_loss_hand_balanced():
    alpha = torch.zeros(1, 1, 1, 2, 4)
    alpha[..., 0, :] = torch.tensor([1.0, 0.5, 0.2, 0.0])
    alpha[..., 1, :] = torch.tensor([0.3, 0.0, 0.0, 0.1])
    mask = torch.zeros(1, 1, 1, 2, 4, dtype=torch.bool)
    mask[..., 0, :2] = True  # 2 object pixels with alpha 1.0, 0.5; 6 background pixels with 0.2, 0, .3, 0, 0, .1
    want = 0.5 * ((0.0 + 0.5) / 2 + (0.2 + 0.0 + 0.3 + 0.0 + 0.0 + 0.1) / 6)
    assert float(L.silhouette_loss(alpha, mask)) == pytest.approx(want)
    assert float(L.silhouette_loss(mask.float(), mask)) == 0.0
    assert float(L.silhouette_loss(1 - mask.float(), mask)) == pytest.approx(1.0)
    # the object counts as much as the background however small it is: one pixel of 8 fully missed costs 0.5
    one = torch.zeros_like(mask)
    one[..., 0, 0] = True
    assert float(L.silhouette_loss(torch.zeros_like(alpha), one)) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="silhouette_loss"):
        L.silhouette_loss(alpha[0], mask[0])


def test_total_loss_hand_sum_and_errors():
    vals = {
        "nocs": 0.1,
        "rot": 0.2,
        "trans": 0.3,
        "size": 0.4,
        "rgb_l1": 0.5,
        "rgb_ssim": 0.6,
        "depth": 0.7,
        "feature": 0.8,
        "mask": 0.9,
    }
    terms = {k: torch.tensor(v, requires_grad=True) for k, v in vals.items()}
    w = L.LossWeights(ssim=0.5, depth=0.02, mask=1.5)
    total, back = L.total_loss(terms, w)
    want = 2.0 * 0.1 + 0.3 * (0.2 + 0.3 + 0.4) + 5.0 * (0.5 + 0.5 * 0.6) + 0.02 * 0.7 + 0.3 * 0.8 + 1.5 * 0.9
    assert float(total.detach()) == pytest.approx(want, rel=1e-6)
    assert back is terms
    total.backward()
    assert float(terms["rgb_ssim"].grad) == pytest.approx(2.5)
    # a subset is fine (a step without renders)
    sub, _ = L.total_loss({"nocs": torch.tensor(1.0)})
    assert float(sub) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown loss terms"):
        L.total_loss({"nocs": torch.tensor(1.0), "ssim": torch.tensor(1.0)})
    with pytest.raises(FloatingPointError, match="rot"):
        L.total_loss({"rot": torch.tensor(math.nan)})
    with pytest.raises(ValueError, match="scalar"):
        L.total_loss({"nocs": torch.ones(3)})
    with pytest.raises(ValueError, match="at least one"):
        L.total_loss({})


def test_nocs_error_ignores_rotation_about_y_only_for_symmetric_samples():
    torch.manual_seed(5)
    gt = torch.rand(2, 50, 3)
    a = 0.7
    c, s = np.cos(a), np.sin(a)
    Ry = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float32)
    spun = (gt - 0.5) @ Ry.T + 0.5  # the same object turned about its axis
    err = L.nocs_error(spun, gt, torch.tensor([True, False]))
    assert err[0].abs().max() < 1e-5  # symmetric: no error
    assert err[1].mean() > 0.05  # non-symmetric: a real error
    torch.testing.assert_close(err[1], (spun[1] - gt[1]).abs().mean(-1))
    # the NOCS loss is the Smooth-L1 of the same residual: zero for the spun symmetric sample too
    assert float(L.nocs_loss(spun[:1], gt[:1], ["y-cone"])) < 1e-9


# --- the field's 3D terms ---


def test_surface_cells_by_a_loop_over_the_points():
    """The shell and its centroids, against a plain Python loop that files each point into its cell."""
    g = torch.Generator().manual_seed(0)
    grid = (3, 4, 5)
    pts = torch.rand(2, 200, 3, generator=g, dtype=torch.float64) - 0.5
    pts[0, :3] = torch.tensor([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [0.4999, -0.25, 0.0]], dtype=torch.float64)
    occ, cen = L.surface_cells(pts, grid)
    for b in range(2):
        cells: dict = {}
        for p in pts[b].tolist():
            ijk = tuple(min(int((c + 0.5) * n), n - 1) for c, n in zip(p, grid))
            cells.setdefault(ijk, []).append(p)
        for ix in range(grid[0]):
            for iy in range(grid[1]):
                for iz in range(grid[2]):
                    k = (ix * grid[1] + iy) * grid[2] + iz
                    if (ix, iy, iz) in cells:
                        assert occ[b, k]
                        assert torch.allclose(cen[b, k], torch.tensor(cells[(ix, iy, iz)], dtype=torch.float64).mean(0))
                    else:
                        centre = [((i + 0.5) / n - 0.5) for i, n in zip((ix, iy, iz), grid)]
                        assert not occ[b, k] and torch.allclose(cen[b, k], torch.tensor(centre, dtype=torch.float64))


def test_shape_losses_closed_form():
    """Opacity a on the shell and c elsewhere gives the balanced BCE -(log a + log(1 - c)) / 2; means on the
    centroids give anchor 0, and moving every shell mean by d along x gives |d|."""
    grid = (4, 4, 4)
    g = torch.Generator().manual_seed(1)
    surf = torch.rand(1, 300, 3, generator=g) * 0.6 - 0.3
    occ, cen = L.surface_cells(surf, grid)
    a, c = 0.8, 0.1
    opac = torch.where(occ, torch.tensor(a), torch.tensor(c))
    r = L.shape_losses(cen, opac, surf, grid)
    assert float(r["occupancy"]) == pytest.approx(-(math.log(a) + math.log(1 - c)) / 2, rel=1e-5)
    assert float(r["anchor"]) == pytest.approx(0.0, abs=1e-7)
    r = L.shape_losses(cen + torch.tensor([0.01, 0.0, 0.0]), opac, surf, grid)
    assert float(r["anchor"]) == pytest.approx(0.01, rel=1e-4)
