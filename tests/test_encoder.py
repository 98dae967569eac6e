"""The frozen image encoder (encoder.py, and encoder_train.py for pretraining and the probe): grid alignment, sampling, freezing, the file format and its errors,
the PCA, the DINOv2 adapter (with a fake of DINOv2's interface), pretraining and the ridge probe. Oracles:
flip equivariance, upsample-then-gather, numpy eigendecomposition and least squares, hand-built inputs."""

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from legau_min.encoder import (
    ENCODER_PATH,
    ConvEncoder,
    DinoV2Encoder,
    EncoderConfig,
    FeaturePCA,
    encoder_meta,
    feature_targets,
    load_feature_pca,
    load_image_encoder,
    sample_features,
    save_image_encoder,
)
from legau_min.encoder_train import (
    PretrainConfig,
    fit_pca_on_masked,
    linear_probe,
    load_split,
    masked_pool,
    pretrain,
    probe_inputs,
    ridge_fit,
    ridge_predict,
)

torch.set_num_threads(1)


def test_shapes_size_and_bad_input():
    enc = load_image_encoder("random")
    y = enc(torch.rand(2, 3, 64, 48))
    assert y.shape == (2, enc.out_dim, 16, 12) and 32 <= enc.out_dim <= 64
    assert sum(p.numel() for p in enc.parameters()) * 4 < 1_000_000  # well under 2 MB of float32 weights
    with pytest.raises(ValueError, match="channels first"):
        enc(torch.rand(2, 64, 64, 3))
    with pytest.raises(ValueError, match="255"):
        enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="multiples of 4"):
        enc(torch.rand(1, 3, 62, 64))


def _symmetrise_kernels(module):
    """Make every conv kernel symmetric under left-right and up-down flips (a flip-equivariant network
    exactly when its sampling grid is centred on the image)."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Conv2d):
                w = m.weight
                w.copy_((w + w.flip(-1) + w.flip(-2) + w.flip(-1, -2)) / 4)


def test_feature_grid_is_centred_on_the_image():
    torch.manual_seed(0)
    enc = ConvEncoder()
    _symmetrise_kernels(enc)
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        y = enc(x)
        torch.testing.assert_close(enc(x.flip(-1)), y.flip(-1), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(enc(x.flip(-2)), y.flip(-2), atol=1e-5, rtol=1e-5)
        # The test has teeth: the usual 3x3 stride-2 downsampling is off-centre and fails it.
        conv = nn.Conv2d(3, 3, 3, stride=2, padding=1)
        _symmetrise_kernels(conv)
        assert (conv(x.flip(-1)) - conv(x).flip(-1)).abs().max() > 1e-2


def test_sample_features_equals_upsample_then_gather():
    torch.manual_seed(1)
    feats = torch.randn(2, 5, 6, 8, dtype=torch.float64)
    H, W = 24, 32  # stride 4
    up = F.interpolate(feats, size=(H, W), mode="bilinear", align_corners=False)  # (2, 5, 24, 32)
    jj, ii = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    uv = torch.stack([ii + 0.5, jj + 0.5], -1).reshape(1, -1, 2).expand(2, -1, -1).double()
    got = sample_features(feats, uv, (H, W))  # (2, H*W, 5)
    torch.testing.assert_close(got, up.flatten(2).transpose(1, 2))
    # At a cell centre (4k + 2, 4l + 2) the read is the cell itself.
    centre = torch.tensor([[[4 * 3 + 2.0, 4 * 1 + 2.0]]], dtype=torch.float64).expand(2, 1, 2)
    torch.testing.assert_close(sample_features(feats, centre, (H, W))[:, 0], feats[:, :, 1, 3])


def test_random_encoder_is_frozen_seeded_and_leaves_global_rng_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    a = load_image_encoder("random", seed=0)
    assert torch.equal(torch.rand(3), expected)
    b = load_image_encoder("random", seed=0)
    c = load_image_encoder("random", seed=1)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.stem[0].weight, c.stem[0].weight)
    assert not a.training and not any(p.requires_grad for p in a.parameters())
    nn.Sequential(a).train()  # a parent switching to train mode leaves the frozen encoder in eval
    assert not a.training


def _pca_of(enc):
    torch.manual_seed(2)
    return FeaturePCA.fit(torch.randn(500, enc.out_dim), 16)


def test_save_load_round_trip_and_errors(tmp_path):
    enc = load_image_encoder("random", seed=3)
    pca = _pca_of(enc)
    path = tmp_path / "enc.pt"
    save_image_encoder(path, enc, pca, {"steps": 7, "torch": torch.__version__, "loss": torch.tensor([0.5])})
    assert [p.name for p in tmp_path.iterdir()] == ["enc.pt"]  # the temp file was renamed away
    enc2, pca2 = load_image_encoder(path), load_feature_pca(path)
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(enc2(x), enc(x), atol=0, rtol=0)
    torch.testing.assert_close(pca2.components, pca.components, atol=0, rtol=0)
    assert not enc2.training and not any(p.requires_grad for p in enc2.parameters())
    assert encoder_meta(path) == {"steps": 7, "torch": str(torch.__version__), "loss": [0.5]}

    with pytest.raises(FileNotFoundError, match=r"missing\.pt.*train-encoder"):
        load_image_encoder(tmp_path / "missing.pt")
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RuntimeError, match=r"cut\.pt.*truncated.*train-encoder"):
        load_image_encoder(tmp_path / "cut.pt")
    blob = torch.load(path, weights_only=True)
    blob["version"] = 0
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(RuntimeError, match=r"old\.pt.*stale.*train-encoder"):
        load_feature_pca(tmp_path / "old.pt")
    blob = torch.load(path, weights_only=True)
    blob["config"]["width"] = 32  # the architecture changed under the weights
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(RuntimeError, match=r"(?s)other\.pt.*does not match.*train-encoder"):
        load_image_encoder(tmp_path / "other.pt")


def test_shipped_encoder_file():
    assert ENCODER_PATH.exists(), f"{ENCODER_PATH} is not shipped"
    assert ENCODER_PATH.stat().st_size <= 2_000_000
    enc, pca = load_image_encoder(), load_feature_pca()
    assert not any(p.requires_grad for p in enc.parameters()) and pca.out_dim == 16
    f = feature_targets(enc, pca, torch.rand(2, 3, 32, 32), out_hw=(32, 32))
    assert f.shape == (2, 16, 32, 32) and torch.isfinite(f).all()


def test_pca_matches_numpy_eigendecomposition():
    rng = np.random.default_rng(4)
    C, M = 12, 4000
    Q, _ = np.linalg.qr(rng.standard_normal((C, C)))
    sd = np.linspace(3.0, 0.2, C)  # distinct variances
    X = (rng.standard_normal((M, C)) * sd) @ Q.T + rng.standard_normal(C)
    pca = FeaturePCA.fit(torch.tensor(X), 5)
    evals, evecs = np.linalg.eigh(np.cov(X.T))
    order = np.argsort(evals)[::-1][:5]
    comps = pca.components.double().numpy()
    np.testing.assert_allclose(np.abs(np.sum(comps * evecs[:, order].T, 1)), 1, atol=1e-5)  # same axes
    np.testing.assert_allclose(comps @ comps.T, np.eye(5), atol=1e-5)
    np.testing.assert_allclose(pca.explained.numpy(), evals[order] / evals.sum(), rtol=1e-5)
    assert np.all(comps[np.arange(5), np.abs(comps).argmax(1)] > 0)  # the sign rule
    feats = torch.tensor(X[:6].T.reshape(1, C, 2, 3), dtype=torch.float32)
    manual = (X[:6] - X.mean(0)) @ comps.T  # (6, 5)
    np.testing.assert_allclose(pca.project(feats)[0].reshape(5, 6).T.numpy(), manual, atol=1e-4)
    with pytest.raises(ValueError, match="expected"):
        pca.project(torch.zeros(1, C + 1, 2, 2))


# --- the DINOv2 adapter, with a fake of DINOv2's interface ------------------------------------------


class FakeDino(nn.Module):
    """DINOv2's interface (patch_size, embed_dim, forward_features -> x_norm_patchtokens (B, h*w, C)); its
    token (k, l) is a learned linear map of the pixel at the centre of patch (k, l)."""

    patch_size = 14
    embed_dim = 3

    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(3, 3)

    def forward_features(self, x):
        centres = x[:, :, 7 :: self.patch_size, 7 :: self.patch_size]  # (B, 3, h, w)
        return {"x_norm_patchtokens": self.proj(centres.flatten(2).transpose(1, 2))}


def test_dinov2_adapter_with_a_fake_model(tmp_path):
    (tmp_path / "repo").mkdir()
    (tmp_path / "repo" / "hubconf.py").write_text("# stand-in for the dinov2 clone\n")
    weights = FakeDino().state_dict()
    weights["proj.weight"], weights["proj.bias"] = torch.eye(3), torch.zeros(3)
    torch.save(weights, tmp_path / "w.pth")
    calls = []

    def hub_load(repo, name, source, pretrained):
        calls.append((repo, name, source, pretrained))
        return FakeDino()

    enc = DinoV2Encoder(tmp_path / "repo", tmp_path / "w.pth", hub_load=hub_load)
    assert calls == [(str(tmp_path / "repo"), "dinov2_vits14", "local", False)]
    assert enc.out_dim == 3 and not enc.training and not any(p.requires_grad for p in enc.parameters())
    # An image that is constant on 4 x 4 blocks: each output cell must be its block's (normalised) colour.
    blocks = torch.rand(2, 3, 16, 24)  # h = 16, w = 24: non-square, so an h/w swap would show
    rgb = blocks.repeat_interleave(4, 2).repeat_interleave(4, 3)
    out = enc(rgb)
    assert out.shape == (2, 3, 16, 24)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(out, (blocks - mean) / std, atol=1e-5, rtol=1e-5)

    with pytest.raises(FileNotFoundError, match="hubconf.py"):
        DinoV2Encoder(tmp_path / "nowhere", tmp_path / "w.pth", hub_load=hub_load)
    with pytest.raises(FileNotFoundError, match="weights not found"):
        DinoV2Encoder(tmp_path / "repo", tmp_path / "none.pth", hub_load=hub_load)
    torch.save({"other.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(RuntimeError, match="do not fit"):
        DinoV2Encoder(tmp_path / "repo", tmp_path / "bad.pth", hub_load=hub_load)


# --- pretraining pieces and the probe ---------------------------------------------------------------


def test_masked_pool_is_a_mask_weighted_mean():
    torch.manual_seed(6)
    feats = torch.randn(2, 4, 3, 3)
    mask = torch.zeros(2, 1, 12, 12, dtype=torch.bool)
    mask[0, :, :4, :4] = True  # exactly cell (0, 0)
    mask[1, :, 4:8, :] = True  # the middle row of cells
    pooled = masked_pool(feats, mask)
    torch.testing.assert_close(pooled[0], feats[0, :, 0, 0])
    torch.testing.assert_close(pooled[1], feats[1, :, 1, :].mean(-1))


def _toy_data(n=24, seed=0):
    """Discs of one of three colours on grey; category = colour, NOCS = the point's position in the disc."""
    g = torch.Generator().manual_seed(seed)
    S, N = 32, 64
    jj, ii = torch.meshgrid(torch.arange(S) + 0.5, torch.arange(S) + 0.5, indexing="ij")
    cat = torch.randint(0, 3, (n,), generator=g)
    colours = torch.eye(3) * 0.8 + 0.1
    centre = 10 + 12 * torch.rand(n, 2, generator=g)
    r = 6 + 3 * torch.rand(n, generator=g)
    mask = ((ii - centre[:, 0, None, None]) ** 2 + (jj - centre[:, 1, None, None]) ** 2) < r[:, None, None] ** 2
    rgb = torch.where(mask[:, None], colours[cat][:, :, None, None], torch.full((n, 3, S, S), 0.5))
    uv, nocs = torch.zeros(n, N, 2), torch.zeros(n, N, 3)
    for k in range(n):
        pix = torch.nonzero(mask[k])[torch.randint(0, int(mask[k].sum()), (N,), generator=g)]
        uv[k] = pix.flip(-1).float() + 0.5
        nocs[k, :, :2] = ((uv[k] - centre[k]) / (2 * r[k]) + 0.5).clamp(0, 1)
        nocs[k, :, 2] = 0.5
    return {
        "rgb": (rgb * 255).round().to(torch.uint8),
        "mask": mask[:, None],
        "uv": uv,
        "nocs": nocs,
        "category": cat,
        "symmetric": torch.zeros(n, dtype=torch.bool),
    }


def test_pretrain_lowers_the_loss_on_a_toy_set():
    data = _toy_data()
    cfg = PretrainConfig(steps=40, batch=8, lr=3e-3, log_every=10, encoder=EncoderConfig(stem=8, width=16, out_dim=16))
    enc, hist = pretrain(data, cfg, n_categories=3, log=lambda s: None)
    assert hist[-1]["total"] < 0.6 * hist[0]["total"]
    assert not any(p.requires_grad for p in enc.parameters())


def test_ridge_fit_matches_numpy_least_squares():
    rng = np.random.default_rng(7)
    X = rng.standard_normal((200, 6)) * rng.uniform(0.1, 10, 6) + rng.standard_normal(6)
    Y = rng.standard_normal((200, 2))
    lam = 0.3
    fit = ridge_fit(torch.tensor(X), torch.tensor(Y), lam)
    Z = (X - X.mean(0)) / X.std(0, ddof=1)
    # Ridge as an augmented least-squares problem: [Z; sqrt(lam M) I] W = [Y - mean; 0].
    A = np.vstack([Z, np.sqrt(lam * len(Z)) * np.eye(6)])
    B = np.vstack([Y - Y.mean(0), np.zeros((6, 2))])
    W = np.linalg.lstsq(A, B, rcond=None)[0]
    np.testing.assert_allclose(fit["W"].numpy(), W, atol=1e-10)
    np.testing.assert_allclose(ridge_predict(fit, torch.tensor(X)).numpy(), Z @ W + Y.mean(0), atol=1e-10)


def test_linear_probe_reads_linear_information_and_beats_the_constant():
    g = torch.Generator().manual_seed(8)
    M, C = 600, 10

    def split():
        x = torch.randn(M, C, generator=g)
        nocs = (x[:, :3] * 0.1 + 0.5).clamp(0, 1)  # a linear function of the features (inside [0, 1])
        cat = torch.randint(0, 3, (60,), generator=g)
        x_obj = torch.randn(60, C, generator=g) * 0.1 + F.one_hot(cat, C).float()
        return {"x_pix": x, "nocs": nocs, "sym_pix": torch.zeros(M, dtype=torch.bool), "x_obj": x_obj, "category": cat}

    r = linear_probe(split(), split(), n_categories=3, lam=1e-6)
    assert r["nocs_err"] < 2e-3 and r["nocs_y_err"] < 2e-3 and r["category_acc"] == 1.0
    assert r["const_nocs_err"] > 0.04 and r["const_category_acc"] < 0.7


def test_probe_inputs_shapes():
    data = _toy_data(6)
    enc = load_image_encoder("random")
    p = probe_inputs(enc, data, points_per_sample=16)
    assert p["x_pix"].shape == (6 * 16, enc.out_dim) and p["nocs"].shape == (96, 3)
    assert p["x_obj"].shape == (6, enc.out_dim) and p["sym_pix"].shape == (96,)


def test_pca_is_fitted_on_object_cells_only():
    # Object cells vary along channel 0, background cells (much more) along channel 1: the masked PCA must
    # pick channel 0 first, an unmasked one would pick channel 1.
    g = torch.Generator().manual_seed(9)
    feats = torch.zeros(4, 3, 4, 4)
    mask = torch.zeros(4, 1, 16, 16, dtype=torch.bool)
    mask[:, :, :8, :] = True  # the top two rows of cells are object
    feats[:, 0, :2] = torch.randn(4, 2, 4, generator=g)
    feats[:, 1, 2:] = 10 * torch.randn(4, 2, 4, generator=g)
    pca = fit_pca_on_masked(feats, mask, n_components=1, n_pixels=1000, seed=0)
    torch.testing.assert_close(pca.components[0], torch.tensor([1.0, 0.0, 0.0]))


def test_load_split_matches_the_dataset_rows(tmp_path):
    from legau_min.data import DataConfig, LegauDataset, make_dataset

    cfg = DataConfig(sup_views=1, sup_res=8, n_points=32)
    make_dataset(tmp_path / "d", ["mug", "bowl"], 1, 3, 1, 2, cfg, seed=0, progress=False)
    data = load_split(tmp_path / "d", "val")
    ds = LegauDataset(tmp_path / "d", "val")
    assert len(data["rgb"]) == len(ds) == 4
    for i in range(len(ds)):
        row = ds[i]
        assert torch.equal(data["rgb"][i].float() / 255, row["rgb"])
        assert torch.equal(data["mask"][i], row["mask"]) and torch.equal(data["uv"][i], row["uv"])
        assert torch.equal(data["nocs"][i], row["nocs"]) and data["category"][i] == row["category_id"]
        assert bool(data["symmetric"][i]) == (row["sym"] == "y-cone")
