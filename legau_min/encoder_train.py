"""Pretraining the frozen image encoder, and the linear probe that checks what its features know.

`python -m legau_min train-encoder` trains encoder.ConvEncoder once on the synthetic renders (to predict the
visible mask, the NOCS at the points and the category from RGB, with small heads discarded afterwards),
fits the feature PCA, and saves both (encoder.save_image_encoder); `python -m legau_min probe-encoder` fits
ridge probes from frozen features to NOCS and category, against a random-init encoder. The model never
imports this module: it reads the shipped encoder file through encoder.load_image_encoder.

The learning-rate schedule is train.warmup_cosine (linear warm-up over 5 % of the steps, cosine to 5 %), and
the NOCS term is losses.nocs_error, the symmetry-aware L1 the NOCS head is trained on (as Smooth-L1).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from .categories import CATEGORY_NAMES
from .data import LegauDataset
from .encoder import (
    ENCODER_PATH,
    ConvEncoder,
    EncoderConfig,
    FeaturePCA,
    freeze,
    load_image_encoder,
    sample_features,
    save_image_encoder,
)
from .errors import ArgumentParser
from .losses import nocs_error
from .train import warmup_cosine

# --- pretraining on the synthetic renders -----------------------------------------------------------


@dataclass
class PretrainConfig:
    steps: int = 1200  # optimisation steps
    batch: int = 32  # samples per step
    lr: float = 2e-3  # AdamW peak learning rate; linear warm-up over 5% of the steps, cosine decay to 5%
    weight_decay: float = 1e-4  # AdamW weight decay
    seed: int = 0  # initialisation, batch order and PCA pixel subset
    w_mask: float = 1.0  # weight of the visible-mask BCE
    w_nocs: float = 4.0  # weight of the NOCS L1 (symmetry-aware, at the points' pixels)
    w_cat: float = 0.5  # weight of the category cross-entropy
    pca_dim: int = 16  # C_f, the PCA width (the Gaussians' feature channels)
    pca_pixels: int = 50_000  # masked feature pixels the PCA is fitted on
    log_every: int = 50  # print the running losses every this many steps
    encoder: EncoderConfig = field(default_factory=EncoderConfig)  # the architecture being trained


class PretrainHeads(nn.Module):
    """Small heads on the features, used only for pretraining and then discarded.

    mask: 1x1 MLP -> 1 logit per cell; nocs: 1x1 MLP -> 3 (sigmoid); category: MLP on mask-pooled features.
    Two layers each, so the features need not be the pretraining targets themselves (the probe stays a
    different, linear readout).
    """

    def __init__(self, c_img: int, n_categories: int, hidden: int = 64):
        super().__init__()
        mlp1x1 = lambda o: nn.Sequential(nn.Conv2d(c_img, hidden, 1), nn.GELU(), nn.Conv2d(hidden, o, 1))
        self.mask = mlp1x1(1)
        self.nocs = mlp1x1(3)
        self.category = nn.Sequential(nn.Linear(c_img, hidden), nn.GELU(), nn.Linear(hidden, n_categories))


def masked_pool(feats: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean feature over the visible object: feats (B, C, h, w), mask (B, 1, H, W) -> (B, C).

    The mask is area-downsampled to (h, w) and used as weights (a cell half covered counts half).
    """
    w = F.adaptive_avg_pool2d(mask.to(feats.dtype), feats.shape[-2:])
    return (feats * w).sum((2, 3)) / w.sum((2, 3)).clamp_min(1e-6)


def pretrain_losses(encoder, heads, rgb, mask, uv, nocs, category, symmetric, cfg: PretrainConfig) -> dict:
    """The three pretraining losses and their weighted total, for one batch.

    rgb (B, 3, H, W) [0, 1], mask (B, 1, H, W) bool, uv (B, N, 2) pixels, nocs (B, N, 3), category (B,),
    symmetric (B,) bool. The mask logit map is upsampled to (H, W) for the BCE; NOCS is read at the points.
    """
    H, W = rgb.shape[-2:]
    f = encoder(rgb)
    mask_logit = F.interpolate(heads.mask(f), size=(H, W), mode="bilinear", align_corners=False)
    l_mask = F.binary_cross_entropy_with_logits(mask_logit, mask.float())
    pred = torch.sigmoid(sample_features(heads.nocs(f), uv, (H, W)))
    l_nocs = nocs_error(pred, nocs, symmetric).mean()
    l_cat = F.cross_entropy(heads.category(masked_pool(f, mask)), category)
    total = cfg.w_mask * l_mask + cfg.w_nocs * l_nocs + cfg.w_cat * l_cat
    return {"total": total, "mask": l_mask, "nocs": l_nocs, "category": l_cat}


def pretrain(data: dict, cfg: PretrainConfig, n_categories: int, log=print) -> tuple[ConvEncoder, list[dict]]:
    """Train a ConvEncoder (plus throw-away heads) on in-memory samples; returns the encoder and the loss log.

    data: rgb (S, 3, H, W) uint8, mask (S, 1, H, W) bool, uv (S, N, 2), nocs (S, N, 3), category (S,) int64,
    symmetric (S,) bool (see `load_split`). No flip augmentation: a mirrored crop shows a mirrored object,
    whose NOCS target depends on each category's mirror plane (and a camera's shutter button has none).
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.encoder.seed)
        encoder = ConvEncoder(cfg.encoder)
        heads = PretrainHeads(cfg.encoder.out_dim, n_categories)
    params = list(encoder.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    S = len(data["rgb"])
    history, running, t0 = [], {}, time.perf_counter()
    for step in range(cfg.steps):
        idx = torch.randint(0, S, (cfg.batch,), generator=gen)
        rgb, mask = data["rgb"][idx].float() / 255, data["mask"][idx]
        uv, nocs = data["uv"][idx], data["nocs"][idx]
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(step, cfg.steps, cfg.lr, max(1, cfg.steps // 20), 0.05)
        losses = pretrain_losses(
            encoder, heads, rgb, mask, uv, nocs, data["category"][idx], data["symmetric"][idx], cfg
        )
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()
        for k, v in losses.items():
            running[k] = running.get(k, 0.0) + float(v.detach())
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            n = (step % cfg.log_every) + 1
            rec = {"step": step + 1, "seconds": round(time.perf_counter() - t0, 1)}
            rec.update({k: round(v / n, 5) for k, v in running.items()})
            history.append(rec)
            running = {}
            log("  ".join(f"{k} {v}" for k, v in rec.items()))
    return freeze(encoder), history


@torch.no_grad()
def encode_all(encoder: nn.Module, rgb_u8: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """Features of every image: rgb (S, 3, H, W) uint8 -> (S, C_img, H/4, W/4) float32, in chunks."""
    return torch.cat([encoder(rgb_u8[i : i + batch].float() / 255) for i in range(0, len(rgb_u8), batch)])


def fit_pca_on_masked(feats: torch.Tensor, mask: torch.Tensor, n_components: int, n_pixels: int, seed: int):
    """FeaturePCA fitted on up to `n_pixels` feature cells that lie mostly (> 50%) on the visible object.

    feats (S, C, h, w), mask (S, 1, H, W). The cells are drawn with `seed`.
    """
    cover = F.adaptive_avg_pool2d(mask.float(), feats.shape[-2:])[:, 0] > 0.5  # (S, h, w)
    rows = feats.permute(0, 2, 3, 1)[cover]  # (M, C)
    if len(rows) > n_pixels:
        pick = torch.randperm(len(rows), generator=torch.Generator().manual_seed(seed))[:n_pixels]
        rows = rows[pick]
    return FeaturePCA.fit(rows, n_components)


# --- the linear probe -------------------------------------------------------------------------------


def ridge_fit(X: torch.Tensor, Y: torch.Tensor, lam: float = 1e-3):
    """Closed-form ridge regression Y ~ standardise(X) W + b, in float64.

    X (M, C), Y (M, K). Features are standardised with X's own mean and std (so one lam suits encoders whose
    features have different scales), then W = (Z^T Z / M + lam I)^-1 Z^T (Y - mean Y) / M; b = mean Y.
    Returns a dict (mu, sd, W, b) for `ridge_predict`.
    """
    X, Y = X.double(), Y.double()
    mu, sd = X.mean(0), X.std(0).clamp_min(1e-8)
    Z = (X - mu) / sd
    b = Y.mean(0)
    A = Z.T @ Z / len(Z) + lam * torch.eye(Z.shape[1], dtype=Z.dtype)
    W = torch.linalg.solve(A, Z.T @ (Y - b) / len(Z))
    return {"mu": mu, "sd": sd, "W": W, "b": b}


def ridge_predict(fit: dict, X: torch.Tensor) -> torch.Tensor:
    return ((X.double() - fit["mu"]) / fit["sd"]) @ fit["W"] + fit["b"]


@torch.no_grad()
def probe_inputs(encoder: nn.Module, data: dict, points_per_sample: int = 64) -> dict:
    """Frozen features for the probe: per point (the first `points_per_sample` points of each sample) and
    per object (mask-pooled). Returns x_pix (S*P, C), nocs (S*P, 3), sym_pix (S*P,), x_obj (S, C), category (S,).
    """
    feats = encode_all(encoder, data["rgb"])
    H, W = data["rgb"].shape[-2:]
    P = min(points_per_sample, data["uv"].shape[1])
    x_pix = sample_features(feats, data["uv"][:, :P], (H, W))  # (S, P, C)
    return {
        "x_pix": x_pix.reshape(-1, x_pix.shape[-1]),
        "nocs": data["nocs"][:, :P].reshape(-1, 3),
        "sym_pix": data["symmetric"][:, None].expand(-1, P).reshape(-1),
        "x_obj": masked_pool(feats, data["mask"]),
        "category": data["category"],
    }


def linear_probe(train: dict, test: dict, n_categories: int, lam: float = 1e-3) -> dict:
    """Ridge probes from `probe_inputs` of a train split to a test split (held-out instances).

    Returns (NOCS errors are mean absolute errors in NOCS units, i.e. fractions of the bounding-box diagonal):
    - nocs_err: the symmetry-aware per-point error of `losses.nocs_error`, all samples;
    - nocs_y_err: error of the height coordinate alone (defined for every category);
    - category_acc: accuracy of argmax of a ridge fit to one-hot labels from the mask-pooled feature;
    and the same for the constant predictor (the train mean / the most frequent class), prefixed `const_`.
    """
    fit = ridge_fit(train["x_pix"], train["nocs"], lam)
    pred = ridge_predict(fit, test["x_pix"]).float()
    gt, sym = test["nocs"], test["sym_pix"]
    const = train["nocs"].mean(0).expand_as(gt)
    # One "sample" per point, so each point carries its own symmetry flag.
    sym_err = lambda p: float(nocs_error(p[:, None], gt[:, None], sym).mean())
    onehot = F.one_hot(train["category"], n_categories).double()
    cfit = ridge_fit(train["x_obj"], onehot, lam)
    acc = float((ridge_predict(cfit, test["x_obj"]).argmax(1) == test["category"]).double().mean())
    majority = int(torch.bincount(train["category"], minlength=n_categories).argmax())
    return {
        "nocs_err": sym_err(pred),
        "nocs_y_err": float((pred[:, 1] - gt[:, 1]).abs().mean()),
        "category_acc": acc,
        "const_nocs_err": sym_err(const),
        "const_nocs_y_err": float((const[:, 1] - gt[:, 1]).abs().mean()),
        "const_category_acc": float((test["category"] == majority).double().mean()),
    }


# --- data and the two commands ----------------------------------------------------------------------


def load_split(root, split: str, max_samples: int | None = None, chunk: int = 256) -> dict:
    """What pretraining and the probe read from a `make-data` split, in memory and compact.

    Returns rgb (S, 3, H, W) uint8, mask (S, 1, H, W) bool, uv (S, N, 2), nocs (S, N, 3), category (S,) int64,
    symmetric (S,) bool (the sample's cutoop label is `y-cone`: bottle, bowl, can, a mug with its handle hidden).
    """
    ds = LegauDataset(root, split)
    n = len(ds) if max_samples is None else min(len(ds), max_samples)
    parts = []
    for i in range(0, n, chunk):
        b = ds.batch(range(i, min(n, i + chunk)))
        parts.append(
            {
                "rgb": (b.rgb * 255).round().to(torch.uint8),
                "mask": b.mask.bool(),
                "uv": b.uv,
                "nocs": b.nocs,
                "category": b.category_id,
                "symmetric": torch.tensor([s == "y-cone" for s in b.sym]),
            }
        )
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def train_main(argv=None) -> int:
    """`python -m legau_min train-encoder`: pretrain the ConvEncoder on a make-data folder, fit the PCA, save."""
    d = PretrainConfig()
    ap = ArgumentParser(prog="python -m legau_min train-encoder", description=train_main.__doc__)
    ap.add_argument("--data", required=True, help="a folder written by `python -m legau_min make-data`")
    # required: a default of the shipped file would silently replace the tracked data_samples/image_encoder.pt
    ap.add_argument("--out", required=True,
                    help=f"output file, e.g. runs/encoder.pt (the shipped one is {ENCODER_PATH.name}: "
                         "pass its path to replace it on purpose)")  # fmt: skip
    ap.add_argument("--steps", type=int, default=d.steps, help="optimisation steps (default %(default)s)")
    ap.add_argument("--batch", type=int, default=d.batch, help="samples per step (default %(default)s)")
    ap.add_argument("--lr", type=float, default=d.lr, help="AdamW peak learning rate (default %(default)s)")
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of the initialisation, batches and PCA")
    ap.add_argument("--pca-dim", type=int, default=d.pca_dim, help="C_f, PCA components (default %(default)s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    ap.add_argument("--max-samples", type=int, default=None, help="use at most this many training samples")
    ap.add_argument("--probe", action="store_true", help="run the probe afterwards (needs the data's val split)")
    a = ap.parse_args(argv)
    from .files import check_writable_file

    check_writable_file(a.out, "--out")  # before the training, not when it saves
    torch.set_num_threads(a.threads)
    cfg = PretrainConfig(
        steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed, pca_dim=a.pca_dim, encoder=EncoderConfig(seed=a.seed)
    )
    data = load_split(a.data, "train", a.max_samples)
    print(f"training on {len(data['rgb'])} samples of {a.data}/train, {cfg.steps} steps, {a.threads} thread(s)")
    t0 = time.perf_counter()
    encoder, history = pretrain(data, cfg, len(CATEGORY_NAMES), log=lambda m: print(m, flush=True))
    train_s = time.perf_counter() - t0
    feats = encode_all(encoder, data["rgb"])
    pca = fit_pca_on_masked(feats, data["mask"], cfg.pca_dim, cfg.pca_pixels, cfg.seed)
    print(f"PCA: {cfg.pca_dim} components explain {float(pca.explained.sum()):.3f} of the masked-pixel variance")
    cfg_dict = asdict(cfg)
    meta = {"data": str(a.data), "n_train": len(data["rgb"]), "train_seconds": round(train_s, 1), "threads": a.threads}
    meta.update({"pretrain": {k: v for k, v in cfg_dict.items() if k != "encoder"}, "history": history})
    meta["torch"] = str(torch.__version__)
    if a.probe:
        meta["probe"] = run_probe(encoder, a.data, seed=a.seed)
    save_image_encoder(a.out, freeze(encoder), pca, meta)
    print(f"wrote {a.out} ({Path(a.out).stat().st_size / 1e6:.2f} MB) after {train_s:.0f} s of training")
    return 0


def run_probe(encoder, data_dir, seed: int = 0, max_samples: int | None = None, log=print) -> dict:
    """Linear probes of `encoder` and of a random-init frozen ConvEncoder (seed `seed`), trained on the
    data's train split and scored on its val split (held-out instances); prints and returns both."""

    train, test = load_split(data_dir, "train", max_samples), load_split(data_dir, "val", max_samples)
    out = {}
    for name, enc in (("trained", encoder), ("random", load_image_encoder("random", seed=seed))):
        out[name] = linear_probe(probe_inputs(enc, train), probe_inputs(enc, test), len(CATEGORY_NAMES))
    log(f"linear probe: fit on {len(train['rgb'])} training samples, scored on {len(test['rgb'])} held-out")
    log(f"{'encoder':<10}{'NOCS err':>10}{'NOCS-y err':>12}{'category acc':>14}")
    for name, r in out.items():
        log(f"{name:<10}{r['nocs_err']:>10.4f}{r['nocs_y_err']:>12.4f}{r['category_acc']:>14.3f}")
    c = out["random"]
    log(f"{'constant':<10}{c['const_nocs_err']:>10.4f}{c['const_nocs_y_err']:>12.4f}{c['const_category_acc']:>14.3f}")
    log("(NOCS errors: mean absolute, in NOCS units = fractions of the box diagonal; symmetry-aware for y-cone)")
    return out


@torch.no_grad()
def bench_forward(encoder: nn.Module, batch: int = 16, size: int = 64, repeats: int = 10) -> float:
    """Median wall time in milliseconds of one frozen forward pass at (batch, 3, size, size) (after a warm-up)."""
    x = torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(0))
    encoder(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        encoder(x)
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def probe_main(argv=None) -> int:
    """`python -m legau_min probe-encoder`: linear probe of the shipped (or given) encoder vs a random one."""
    ap = ArgumentParser(prog="python -m legau_min probe-encoder", description=probe_main.__doc__)
    ap.add_argument("--data", required=True, help="a make-data folder with train and val splits")
    ap.add_argument("--encoder", default=None, help=f"encoder file (default {ENCODER_PATH})")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random-init baseline encoder")
    ap.add_argument("--max-samples", type=int, default=None, help="at most this many samples per split")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    enc = load_image_encoder(a.encoder)
    n_par = sum(p.numel() for p in enc.parameters())
    ms = bench_forward(enc)
    print(f"encoder: {n_par} parameters, C_img {enc.out_dim}; forward at batch 16, 64 x 64: {ms:.1f} ms "
          f"(median of 10, {torch.get_num_threads()} thread(s))")  # fmt: skip
    run_probe(enc, a.data, seed=a.seed, max_samples=a.max_samples)
    return 0
