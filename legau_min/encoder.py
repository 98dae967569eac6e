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
    continuous pixel coordinates.

Reading order: config, ConvEncoder, `sample_features`, the DINOv2 adapter, FeaturePCA, saving and loading.
How the shipped encoder was pretrained, the linear probe and their two commands are in encoder_train.py
(they read the dataset; the model, which imports this module, does not):
    python -m legau_min train-encoder --data DIR --out data_samples/image_encoder.pt
    python -m legau_min probe-encoder --data DIR
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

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
"""How the shipped data_samples/image_encoder.pt was made."""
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
    """Bilinear read of a feature map at continuous pixel coordinates.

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
