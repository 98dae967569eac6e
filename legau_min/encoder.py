"""The frozen image encoder: a small CNN standing in for the paper's frozen DINOv2, and its feature PCA.

The paper reads dense DINOv2-S patch features (384-d, patch 14) from the RGB crop twice: as the image half
of the local embedding, and (PCA-reduced) as the target of the Gaussians' feature loss. DINOv2 weights
cannot be downloaded here, so by default we use `ConvEncoder`, a 166k-parameter CNN pretrained once on the
synthetic renders (to predict the visible mask, the NOCS and the category from RGB, with small heads that
are discarded afterwards), frozen, and shipped with a fixed PCA in `data_samples/image_encoder.pt`. A real
DINOv2 from a local weight file drops in through `DinoV2Encoder`, which fills the same interface.

The interface every image encoder here keeps:
    forward(rgb: (B, 3, H, W) in [0, 1]) -> (B, out_dim, H / stride, W / stride), `.out_dim`, `.stride`;
    feature cell (k, l) covers the image pixels [stride k, stride (k + 1)) x [stride l, stride (l + 1)), so
    its centre is at pixel coordinate (stride k + stride / 2); `sample_features` reads the map at the points'
    continuous pixel coordinates (GUIDE section 3).

Reading order: config, ConvEncoder, the DINOv2 adapter, FeaturePCA, saving and loading, pretraining, the
linear probe, and the two commands:
    python -m legau_min train-encoder --data DIR --out data_samples/image_encoder.pt
    python -m legau_min probe-encoder --data DIR
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from .categories import CATEGORY_NAMES
from .files import atomic_write, read_tagged

ENCODER_PATH = Path(__file__).resolve().parent.parent / "data_samples" / "image_encoder.pt"
FILE_FORMAT = "legau_min.image_encoder"
FILE_VERSION = 1  # bump when the architecture or the file layout changes: old files then fail to load
DATA_RECIPE = (
    "python -m legau_min make-data --out /tmp/enc_data --instances-per-category 20 --samples-per-instance 20 "
    "--val-instances-per-category 6 --val-samples-per-instance 20 --seed 0"
)
TRAIN_RECIPE = (
    "python -m legau_min train-encoder --data /tmp/enc_data --out data_samples/image_encoder.pt "
    "--steps 1200 --seed 0 --threads 1 --probe"
)
"""How the shipped data_samples/image_encoder.pt was made (about 9 minutes on one loaded CPU thread)."""
REBUILD = f"rebuild it with: {DATA_RECIPE} && {TRAIN_RECIPE}"


# --- the encoder -----------------------------------------------------------------------------------


@dataclass
class EncoderConfig:
    stem: int = 32  # channels at full and half resolution
    width: int = 64  # channels of the stride-4 residual stage
    out_dim: int = 64  # C_img, the feature width the model reads
    dilations: tuple[int, ...] = (1, 2, 4)  # one residual 3x3 block per entry; dilation widens the receptive
    # field to ~70 px, about a whole 64 px crop, so a pixel's feature can know where on the object it lies
    groups: int = 8  # GroupNorm groups (no batch statistics: the same output at any batch size)
    seed: int = 0  # initialisation seed


class ResBlock(nn.Module):
    """x + conv3x3_dilated(GELU(GroupNorm(x))): (B, C, h, w) -> (B, C, h, w)."""

    def __init__(self, c: int, dilation: int, groups: int):
        super().__init__()
        self.norm = nn.GroupNorm(groups, c)
        self.conv = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation)

    def forward(self, x):
        return x + self.conv(F.gelu(self.norm(x)))


class ConvEncoder(nn.Module):
    """A small stride-4 CNN: rgb (B, 3, H, W) in [0, 1] -> features (B, out_dim, H/4, W/4); H, W multiples of 4.

    The two downsampling convolutions are 4x4 with stride 2 and padding 1 (not the usual 3x3): an even kernel
    centres output cell k on input pixels (2k, 2k + 1), so after both the cell centre is exactly at pixel
    coordinate 4k + 2, the centre of the 4 x 4 block it summarises. A 3x3 stride-2 convolution would put it
    at 4k + 0.5, a 1.5 px shift that sampling at the points' pixel coordinates would inherit.
    (tests/test_encoder.py checks this by flip equivariance.)
    """

    stride = 4

    def __init__(self, cfg: EncoderConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or EncoderConfig()
        g = cfg.groups
        self.stem = nn.Sequential(nn.Conv2d(3, cfg.stem, 3, padding=1), nn.GroupNorm(g, cfg.stem), nn.GELU())
        self.down = nn.Sequential(
            nn.Conv2d(cfg.stem, cfg.stem, 4, stride=2, padding=1),
            nn.GroupNorm(g, cfg.stem),
            nn.GELU(),
            nn.Conv2d(cfg.stem, cfg.width, 4, stride=2, padding=1),
        )
        self.blocks = nn.Sequential(*[ResBlock(cfg.width, d, g) for d in cfg.dilations])
        self.head = nn.Sequential(nn.GroupNorm(g, cfg.width), nn.GELU(), nn.Conv2d(cfg.width, cfg.out_dim, 1))
        self.out_dim = cfg.out_dim

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        _check_rgb(rgb, self.stride)
        x = (rgb - 0.5) / 0.25  # fixed normalisation: the renders' colours are roughly 0.5 +- 0.25
        return self.head(self.blocks(self.down(self.stem(x))))


def _check_rgb(rgb, multiple: int) -> None:
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[1] != 3:
        shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
        raise ValueError(f"rgb must be a float tensor (B, 3, H, W) in [0, 1] (channels first), got {shape}")
    if not rgb.is_floating_point():
        raise ValueError(f"rgb must be float in [0, 1], got dtype {rgb.dtype} (divide uint8 images by 255)")
    if rgb.shape[2] % multiple or rgb.shape[3] % multiple:
        raise ValueError(f"rgb height and width must be multiples of {multiple}, got {tuple(rgb.shape[2:])}")


def freeze(module: nn.Module) -> nn.Module:
    """Eval mode and requires_grad False on every parameter; returns the module."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


class _Frozen:
    """Mixin: a frozen encoder stays in eval mode when its parent calls .train()."""

    def train(self, mode: bool = True):
        return super().train(False)


class FrozenConvEncoder(_Frozen, ConvEncoder):
    """A ConvEncoder that `load_image_encoder` returns: eval mode, no gradients to its weights."""


def sample_features(feats: torch.Tensor, uv: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear read of a feature map at continuous pixel coordinates (GUIDE section 3).

    feats: (B, C, h, w) covering an image of image_hw = (H, W) pixels;  uv: (B, N, 2) pixels (u right, v down;
    a pixel centre is i + 0.5). Returns (B, N, C). grid_sample at (2u/W - 1, 2v/H - 1) with align_corners=False
    and border padding equals upsampling the map to (H, W) bilinearly and gathering the pixel, without
    building the big map; zero padding would blend zeros into the outer half cell.
    """
    if feats.ndim != 4 or uv.ndim != 3 or uv.shape[-1] != 2 or uv.shape[0] != feats.shape[0]:
        raise ValueError(
            f"sample_features: feats (B, C, h, w) and uv (B, N, 2), got {tuple(feats.shape)}, {tuple(uv.shape)}"
        )
    H, W = image_hw
    grid = torch.stack([2 * uv[..., 0] / W - 1, 2 * uv[..., 1] / H - 1], -1)[:, :, None, :].to(feats.dtype)
    out = F.grid_sample(feats, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[..., 0].transpose(1, 2)


# --- a real DINOv2 from a local file ---------------------------------------------------------------


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DinoV2Encoder(_Frozen, nn.Module):
    """Frozen DINOv2 patch features behind the ConvEncoder interface, loaded from local files only.

    repo_dir: a local clone of facebookresearch/dinov2 (it holds hubconf.py); weights: the matching state
    dict (e.g. dinov2_vits14_pretrain.pth). Built with torch.hub.load(repo_dir, name, source="local",
    pretrained=False), so nothing is downloaded. forward(rgb (B, 3, H, W) in [0, 1]) resizes the crop to
    (H/4 * patch, W/4 * patch) pixels (a 64 px crop -> 224 px, DINOv2's native size), normalises with the
    ImageNet statistics and returns the normalised patch tokens as a (B, 384, H/4, W/4) map: each patch then
    covers the same 4 x 4 block of the crop as a ConvEncoder cell, so `sample_features` and the PCA work
    unchanged. `hub_load` can be replaced (tests pass a fake with the same interface).
    """

    stride = 4

    def __init__(self, repo_dir, weights, name: str = "dinov2_vits14", hub_load=None):
        super().__init__()
        repo_dir, weights = Path(repo_dir), Path(weights)
        if not (repo_dir / "hubconf.py").exists():
            raise FileNotFoundError(
                f"DINOv2 code not found: {repo_dir / 'hubconf.py'} is missing; clone "
                "https://github.com/facebookresearch/dinov2 somewhere and pass that folder as repo_dir"
            )
        if not weights.exists():
            raise FileNotFoundError(
                f"DINOv2 weights not found at {weights}; download {name}_pretrain.pth once (from the DINOv2 "
                "README) and pass its path as weights"
            )
        hub_load = hub_load or torch.hub.load
        self.model = hub_load(str(repo_dir), name, source="local", pretrained=False)
        state = torch.load(weights, map_location="cpu", weights_only=True)
        try:
            self.model.load_state_dict(state)
        except RuntimeError as e:
            raise RuntimeError(f"the weights in {weights} do not fit the {name} model: {e}") from e
        self.patch = int(self.model.patch_size)
        self.out_dim = int(self.model.embed_dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        freeze(self)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        _check_rgb(rgb, self.stride)
        B, _, H, W = rgb.shape
        h, w = H // self.stride, W // self.stride
        x = F.interpolate(rgb, size=(h * self.patch, w * self.patch), mode="bilinear", align_corners=False)
        tokens = self.model.forward_features((x - self.mean) / self.std)["x_norm_patchtokens"]  # (B, h*w, C)
        return tokens.reshape(B, h, w, self.out_dim).permute(0, 3, 1, 2).contiguous()


# --- the feature PCA -------------------------------------------------------------------------------


class FeaturePCA(nn.Module):
    """A fixed linear map from C_img encoder channels to C_f principal components (the feature-loss targets).

    mean: (C_img,), components: (C_f, C_img) orthonormal rows, largest variance first; explained: (C_f,)
    fraction of the total variance each component explains. Fitted once on masked pixels of training renders.
    """

    def __init__(self, mean: torch.Tensor, components: torch.Tensor, explained: torch.Tensor | None = None):
        super().__init__()
        if components.ndim != 2 or mean.shape != (components.shape[1],):
            raise ValueError(
                f"FeaturePCA: mean (C_img,) and components (C_f, C_img), got {tuple(mean.shape)}, {tuple(components.shape)}"
            )
        self.register_buffer("mean", mean.float())
        self.register_buffer("components", components.float())
        self.register_buffer(
            "explained", (explained if explained is not None else torch.zeros(len(components))).float()
        )

    @property
    def out_dim(self) -> int:
        return self.components.shape[0]

    @classmethod
    def fit(cls, feats: torch.Tensor, n_components: int = 16) -> FeaturePCA:
        """PCA of feats (M, C_img) (rows are pixels) by an eigendecomposition of the covariance, in float64.

        Each component's sign is fixed so that its largest-magnitude loading is positive (deterministic).
        """
        if feats.ndim != 2 or n_components > feats.shape[1] or n_components > feats.shape[0]:
            raise ValueError(f"FeaturePCA.fit: feats (M, C) with M, C >= n_components, got {tuple(feats.shape)}")
        X = feats.double()
        mean = X.mean(0)
        cov = (X - mean).T @ (X - mean) / max(len(X) - 1, 1)
        evals, evecs = torch.linalg.eigh(cov)  # ascending
        order = torch.argsort(evals, descending=True)[:n_components]
        comps = evecs[:, order].T  # (C_f, C_img)
        sign = torch.sign(comps.gather(1, comps.abs().argmax(1, keepdim=True)))
        explained = evals[order].clamp_min(0) / evals.clamp_min(0).sum()
        return cls(mean, comps * sign, explained)

    def project(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, C_img, h, w) -> (B, C_f, h, w): components @ (feature - mean) at every pixel."""
        if feats.ndim != 4 or feats.shape[1] != self.components.shape[1]:
            raise ValueError(
                f"FeaturePCA.project: expected (B, {self.components.shape[1]}, h, w), got {tuple(feats.shape)}"
            )
        centred = feats - self.mean.view(1, -1, 1, 1).to(feats.dtype)
        return torch.einsum("fc,bchw->bfhw", self.components.to(feats.dtype), centred)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.project(feats)


def feature_targets(encoder: nn.Module, pca: FeaturePCA, rgb: torch.Tensor, out_hw=None) -> torch.Tensor:
    """The feature-loss targets of images rgb (B, 3, H, W): PCA(encoder(rgb)), (B, C_f, H/4, W/4) or, with
    out_hw = (h, w), bilinearly resized to that size (e.g. the supervision views' resolution). No gradients."""
    with torch.no_grad():
        f = pca.project(encoder(rgb))
        if out_hw is not None and tuple(f.shape[-2:]) != tuple(out_hw):
            f = F.interpolate(f, size=tuple(out_hw), mode="bilinear", align_corners=False)
    return f


# --- saving and loading ----------------------------------------------------------------------------


def _plain(x):
    """meta as plain Python (dict, list, str, int, float, bool, None), which torch.load(weights_only=True)
    reads back; anything else (e.g. a TorchVersion) becomes its str."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if x is None or type(x) in (str, int, float, bool):
        return x
    return str(x)


def save_image_encoder(path, encoder: ConvEncoder, pca: FeaturePCA, meta: dict | None = None) -> None:
    """Write encoder + PCA + config + version to `path` atomically (temp file in the same folder, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FILE_FORMAT,
        "version": FILE_VERSION,
        "config": asdict(encoder.cfg),
        "state_dict": {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()},
        "pca": {"mean": pca.mean.cpu(), "components": pca.components.cpu(), "explained": pca.explained.cpu()},
        "meta": _plain(dict(meta or {})),
    }
    with atomic_write(path) as f:
        torch.save(blob, f)


def _read_file(path) -> dict:
    path = Path(path) if path is not None else ENCODER_PATH
    return read_tagged(path, FILE_FORMAT, FILE_VERSION, "image encoder file", REBUILD)


def load_image_encoder(path=None, seed: int = 0) -> ConvEncoder:
    """The frozen image encoder (eval mode, requires_grad False).

    path: None -> data_samples/image_encoder.pt; a file written by `save_image_encoder`; or "random" -> a
    randomly initialised frozen ConvEncoder (initialised from `seed`; the baseline of the linear probe).
    A missing, truncated or stale file raises an error naming the file and the command that rebuilds it.
    """
    if isinstance(path, str) and path == "random":
        return _build(EncoderConfig(seed=seed))
    blob = _read_file(path)
    cfg_dict = dict(blob["config"])
    cfg_dict["dilations"] = tuple(cfg_dict["dilations"])
    try:
        enc = _build(EncoderConfig(**cfg_dict))
        enc.load_state_dict(blob["state_dict"])
    except (TypeError, RuntimeError) as e:
        raise RuntimeError(
            f"the image encoder in {path or ENCODER_PATH} does not match this code; {REBUILD}. Details: {e}"
        ) from e
    return freeze(enc)


def _build(cfg: EncoderConfig) -> FrozenConvEncoder:
    """A FrozenConvEncoder initialised from cfg.seed without touching the global torch RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        enc = FrozenConvEncoder(cfg)
    return freeze(enc)


def load_feature_pca(path=None) -> FeaturePCA:
    """The PCA shipped with the encoder (same file; same errors as `load_image_encoder`)."""
    p = _read_file(path)["pca"]
    return FeaturePCA(p["mean"], p["components"], p["explained"])


def encoder_meta(path=None) -> dict:
    """The training record stored with the encoder (steps, seed, data, losses, probe figures)."""
    return dict(_read_file(path)["meta"])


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


def symmetric_nocs_error(pred: torch.Tensor, gt: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """Per-point L1 NOCS error (B, N) that ignores what a y-symmetric object cannot show.

    pred, gt: (B, N, 3) NOCS in [0, 1]; symmetric: (B,) bool (cutoop `y-cone`). For symmetric samples the
    canonical x axis is arbitrary, so only the height y and the distance from the axis sqrt(x^2 + z^2) (in
    centred coordinates) are compared; the others compare all three coordinates. Mean over the compared terms.
    """
    full = (pred - gt).abs().mean(-1)
    d, g = pred - 0.5, gt - 0.5
    radius = lambda c: torch.sqrt(c[..., 0] ** 2 + c[..., 2] ** 2 + 1e-8)
    sym = 0.5 * ((d[..., 1] - g[..., 1]).abs() + (radius(d) - radius(g)).abs())
    return torch.where(symmetric[:, None], sym, full)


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
    l_nocs = symmetric_nocs_error(pred, nocs, symmetric).mean()
    l_cat = F.cross_entropy(heads.category(masked_pool(f, mask)), category)
    total = cfg.w_mask * l_mask + cfg.w_nocs * l_nocs + cfg.w_cat * l_cat
    return {"total": total, "mask": l_mask, "nocs": l_nocs, "category": l_cat}


def _lr_at(step: int, cfg: PretrainConfig) -> float:
    warm = max(1, cfg.steps // 20)
    if step < warm:
        return cfg.lr * (step + 1) / warm
    p = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p)))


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
            g["lr"] = _lr_at(step, cfg)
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
    - nocs_err: the symmetry-aware per-point error of `symmetric_nocs_error`, all samples;
    - nocs_y_err: error of the height coordinate alone (defined for every category);
    - category_acc: accuracy of argmax of a ridge fit to one-hot labels from the mask-pooled feature;
    and the same for the constant predictor (the train mean / the most frequent class), prefixed `const_`.
    """
    fit = ridge_fit(train["x_pix"], train["nocs"], lam)
    pred = ridge_predict(fit, test["x_pix"]).float()
    gt, sym = test["nocs"], test["sym_pix"]
    const = train["nocs"].mean(0).expand_as(gt)
    # One "sample" per point, so each point carries its own symmetry flag.
    sym_err = lambda p: float(symmetric_nocs_error(p[:, None], gt[:, None], sym).mean())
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
    from .data import LegauDataset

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
    from .errors import ArgumentParser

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
    from .errors import ArgumentParser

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
