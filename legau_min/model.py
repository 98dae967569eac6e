"""The LEGAU model in one file, in the order the paper describes it (section 3, "Method").

The paper: "LEGAU: Learning Semantic Gaussian Priors for Scalable Category-level Pose Estimation" (Xu et al.; its source is not in this repository). Sections are cited by number and title,
equations by their number in the paper (numbered in order: eq. 1 is the alternating-attention block), and
each function's docstring states the equation it implements and where this code differs.

Given a cropped RGB image, the partial point cloud from depth (N points, camera frame, metres), the
pixel of each point and the category's text embedding, LEGAU predicts the NOCS of every point, the
pose (R, t) and size of the object, and a field of feature Gaussians in the canonical frame:

    1. Config                          every size and switch, with three presets (tiny, small, paper)
    2. building blocks                 MLP, Fourier features, Attention (qk-norm), LayerScale
    3. local embedding  (sec. 3.4)     frozen image features at the points + PointNet, grouped into R*R tokens
    4. text embedding   (sec. 3.4)     the category prompt's sentence embedding, as tokens or as AdaLN
    5. field embedding  (sec. 3.4)     learnable triplane xy, xz, yz of R x R texels, each texel a token
    6. backbone         (sec. 3.5)     L alternating blocks: global attention, local attention, text step, MLP
    7. Gaussian decoder (sec. 3.6)     planes upsampled 8 -> 16, plus the observed points' own planes (ObservedPlanes),
                                       sampled at K = 16^3 grid centres, MLP to attributes
    8. NOCS and pose heads (sec. 3.7)  NOCS per point; rotation (6D), translation and size from pooled features
    9. LEGAU                           the module that wires 3-8 together
    10. input checks                   check_batch: what a batch must hold, each mistake named

Variants that a study tried and rejected (couplings of the field to pose, an earlier way of writing the observed
points into the planes, the paper's three pose MLPs, a per-point NOCS confidence) are not here: they are subclasses in variants.py, whose
`build_model(cfg)` builds any Config; only their switches stay in Config, off, so that checkpoints can name them.

References: LEGAU (the paper); VGGT (alternating attention, qk-norm, LayerScale);
EG3D (triplanes); DiT (adaLN conditioning); PointNet / PointNet++ (point encoder, farthest point
sampling, grouping, inverse-distance feature propagation); Zhou et al. 2019 (6D rotations); GPV-Pose
and AG-Pose (translation and size as residuals, y-first 6D decoding). Conventions: the README's "Conventions".

Choices the paper leaves open, decided here (each is repeated where it is implemented):
- Local tokens: M = R*R farthest-point-sampled centres (started from the point nearest the centroid, so
  the choice does not depend on the points' order), each token the mean of its Voronoi cell (the points
  nearest its centre); refined tokens go back to every point by inverse-distance weighting of its 3
  nearest tokens.
- Every point-side quantity is computed from *centred* points, and translation is the centroid plus a
  residual, so moving the points by d moves the predicted translation by exactly d.
- Rotation is always decoded y-first from the 6D output (y = the exact second column): the symmetry
  axis of y-symmetric categories is then exactly the supervised column, and no per-sample switch that
  would need the ground-truth symmetry at test time is required.
- One MLP per block after the three attention steps (the paper's equation has none; VGGT has one after
  each attention), to keep the step cheap on a CPU.
- Gaussian decoder: the refined planes are upsampled (`PlaneUpsample`, x `plane_upsample` = 2) before eq. 2 reads
  them at a 16^3 grid, since one token per eighth of the cube cannot hold an object's shape; training adds a 3D
  target from the mesh (losses.shape_losses); the observed points, placed at their predicted NOCS, are scattered
  into planes of their own (`ObservedPlanes`, after ConvONet), added to the decoded ones, so that the field reads
  this instance and not only its category's average (data_samples/results/field.md). Opacity learns `opacity_gain` (10) times faster than the other attributes, and colours are
  residuals around the observed points' mean colour (`colour_from_points`); each point's image feature is extended
  by its pixel's colour (`point_rgb`). Without the first two, short runs faded to an empty field
  (data_samples/results/shipped_model.md, "The collapse") and every field was one dark grey (README, "Deviations").
- Text: `text_mode="cross1"` is the paper's cross-attention to a single text token (degenerate: with one
  key the softmax is 1 and every token receives the same vector); "cross" attends to all T prompt
  embeddings; "adaln" (default) modulates every sub-layer by a scale, shift and gate computed from the
  text vector (DiT's adaLN, with the gate as 1 + g behind the branch's LayerScale), which changes each token
  differently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from .encoder import sample_features
from .geometry import rotation_6d_to_matrix

# --------------------------------------------------------------------------------------------------
# 1. Config
# --------------------------------------------------------------------------------------------------


@dataclass
class Config:
    """Every size and switch of the model. Presets: `Config.tiny()`, `Config.small()` (= the defaults), `Config.paper()`."""

    # --- inputs ---
    n_points: int = 1024  # N, points per sample; the batch must carry exactly this many
    n_categories: int = 6  # categories in the registry; category ids index `mean_sizes`
    mean_sizes: tuple | None = None  # (n_categories, 3) metres; None: categories.mean_sizes() when built
    text_dim: int = 384  # D, width of the shipped sentence embeddings (MiniLM)
    image_encoder: str | None = None  # frozen encoder weights: None = shipped file, "random" = random init
    point_scale: float = 0.1  # metres per network unit: centred points are divided by this (objects ~0.1-0.5 m)
    # --- transformer ---
    width: int = 64  # C, token width
    n_heads: int = 2  # attention heads (width / n_heads channels each; 32 per head is faster on a CPU than 16)
    n_blocks: int = 4  # L, alternating blocks
    mlp_ratio: float = 2.0  # hidden width of each block's MLP, as a multiple of C
    layerscale_init: float = 0.01  # LayerScale on every residual branch (VGGT): blocks start near identity
    n_freqs: int = 6  # Fourier frequencies of the positional features (xyz of local tokens, uv of texels)
    # --- local embedding ---
    pointnet_hidden: tuple = (64, 128)  # PointNet 3 -> h1 -> h2 (then -> C with the max-pooled global feature)
    point_rgb: bool = True  # the observed colour at each point's pixel joins its image features (see LEGAU)
    colour_from_points: bool = True  # Gaussian colours are residuals around the points' mean observed colour
    plane_res: int = 8  # R: each plane is R x R texels, and there are R*R local tokens (one reshape for both)
    n_interp: int = 3  # refined tokens are interpolated back to each point from its n_interp nearest
    # --- field embedding and Gaussians ---
    use_field: bool = True  # ablation: False = no triplane tokens and no Gaussian branch
    plane_channels: int = 32  # C_F: channels of the learned planes (projected to C) and of the decoded planes
    plane_upsample: int = 2  # the decoder upsamples the refined R x R planes to (R f) x (R f) texels (f a power of 2)
    gaussian_grid: tuple = (16, 16, 16)  # (gx, gy, gz) regular grid of Gaussian centres in the cube: K = product
    semantic_features: bool = True  # ablation: False = no per-Gaussian feature channels (no feature loss)
    feature_dim: int = 16  # C_f, feature channels per Gaussian; must equal the FeaturePCA width of the targets
    decoder_hidden: int = 64  # hidden width of the Gaussian attribute MLP
    field_from_points: bool = False  # a variant, in variants.py; off: no measurable gain on val over 2 seeds (field.md)
    observed_planes: bool = True  # the observed points at their predicted NOCS, scattered into planes by a U-Net of
    # their own and added to the decoded planes (ObservedPlanes): the field reads this instance (field.md)
    observed_channels: int = 16  # width of ObservedPlanes' per-point MLP and of its U-Net's top level
    offset_cells: float = 1.0  # a Gaussian moves at most this many cells from its grid centre (tanh bound)
    scale_range: tuple = (0.1, 1.1)  # per-axis scale = cell * (lo + (hi - lo) sigmoid(.)): starts at 0.6 cell
    init_opacity: float = 0.1  # opacity at initialisation (mostly transparent)
    opacity_gain: float = 10.0  # opacity = sigmoid(gain raw + logit(init)): it learns gain x faster (as 3DGS's lr)
    # --- text ---
    use_text: bool = True  # ablation: False = no text at all; the category enters only via the mean size
    text_mode: str = "adaln"  # "cross1" (paper, one token), "cross" (all T prompts) or "adaln" (see docstring)
    # --- heads ---
    head_hidden: int = 64  # hidden width of the NOCS head
    pose_hidden: int = 32  # H of the pose head (its three per-point MLPs output 2H each: the costliest per-point part)
    pose_heads: str = "one"  # one MLP outputs R, t and s; "three" (MLP_R, MLP_t, MLP_s) is a variant, in variants.py;
    # off: screened with two loss options, no real change on val at 5,000 steps over 2 seeds (front_pose.md)
    nocs_confidence: bool = False  # a variant, in variants.py; off: its estimators lost to the head (front_pose.md)
    # --- couplings of the field to pose (the field ones need use_field; data_samples/results/couplings.md) ---
    nocs_from_field: bool = False  # a variant, in variants.py; off: no pose gain over 2 seeds (5deg2cm -1.0 points)
    nocs_second_pass: bool = False  # a variant, in variants.py (nocs_from_field's control); off: 5deg2cm -2.2 points
    pose_reads_field: bool = False  # a variant, in variants.py; off: no pose gain over 2 seeds (5deg2cm -1.3 points)

    @property
    def n_local(self) -> int:
        """M, the number of local tokens (= R*R texels of one plane)."""
        return self.plane_res**2

    @property
    def n_gaussians(self) -> int:
        """K, the number of Gaussians (= gx * gy * gz)."""
        return math.prod(self.gaussian_grid)

    @classmethod
    def tiny(cls, **kw) -> Config:
        """Tests and notebooks: forward+backward of a batch of 2 in a few tens of milliseconds."""
        d = dict(width=32, n_heads=2, n_blocks=2, pointnet_hidden=(32, 64), plane_res=4)
        d.update(
            plane_channels=16, gaussian_grid=(8, 8, 8), feature_dim=8, decoder_hidden=32, head_hidden=32, pose_hidden=16
        )
        return cls(**{**d, **kw})

    @classmethod
    def small(cls, **kw) -> Config:
        """The CPU training default (the field defaults): width 64, 4 blocks, 3 x 8 x 8 planes, K = 16^3 = 4,096."""
        return cls(**kw)

    @classmethod
    def paper(cls, **kw) -> Config:
        """The paper's dimensions (section 4): L = 12, width 256, planes 3 x 32 x 32 x 32, K = 131,072.

        K is a regular 64 x 32 x 64 grid (x, y, z) of the canonical cube (the paper says "uniformly sampled grid
        centres" without the layout); the decoder reads the refined planes alone (no `ObservedPlanes`). M = 32*32 =
        1024 local tokens = N, so every point is a token. The text step is the paper's cross-attention to one token.
        Constructible and countable; not meant for a CPU.
        """
        d = dict(width=256, n_heads=8, n_blocks=12, mlp_ratio=4.0, pointnet_hidden=(128, 128), plane_res=32)
        d.update(plane_channels=32, plane_upsample=1, gaussian_grid=(64, 32, 64), text_mode="cross1")
        d.update(decoder_hidden=128, head_hidden=256, pose_hidden=128, observed_planes=False)
        return cls(**{**d, **kw})

    def __post_init__(self):
        if self.text_mode not in ("cross1", "cross", "adaln"):
            raise ValueError(f"Config.text_mode must be 'cross1', 'cross' or 'adaln', got {self.text_mode!r}")
        if self.width % self.n_heads:
            raise ValueError(f"Config.width ({self.width}) must be divisible by n_heads ({self.n_heads})")
        if self.n_local > self.n_points:
            raise ValueError(f"plane_res**2 = {self.n_local} local tokens exceed n_points = {self.n_points}")
        if not 1 <= self.n_interp <= self.n_local:
            raise ValueError(f"Config.n_interp must be in [1, plane_res**2 = {self.n_local}], got {self.n_interp}")
        if len(self.gaussian_grid) != 3 or min(self.gaussian_grid) < 1:
            raise ValueError(f"Config.gaussian_grid must be three positive counts, got {self.gaussian_grid}")
        if self.pose_heads not in ("one", "three"):
            raise ValueError(f"Config.pose_heads must be 'one' or 'three', got {self.pose_heads!r}")
        if self.use_field and self.field_from_points and self.observed_planes:
            raise ValueError(
                "Config.observed_planes (on by default) and field_from_points both write the points into the planes: "
                "with field_from_points=True set observed_planes=False"
            )
        if self.nocs_from_field and self.nocs_second_pass:
            raise ValueError(
                "Config.nocs_from_field and nocs_second_pass are two inputs of one second pass: choose one"
            )
        if (self.nocs_from_field or self.pose_reads_field) and not self.use_field:
            raise ValueError("Config.nocs_from_field and pose_reads_field read the field: they need use_field=True")
        f = self.plane_upsample
        if not (isinstance(f, int) and f in (1, 2, 4, 8)):
            raise ValueError(f"Config.plane_upsample must be 1, 2, 4 or 8 (x2 pixel-shuffle stages), got {f!r}")
        if max(self.gaussian_grid) > 2 * self.plane_res * f:
            raise ValueError(
                f"Config.gaussian_grid {tuple(self.gaussian_grid)} is finer than two Gaussians per decoded texel "
                f"(planes {self.plane_res} x {f} = {self.plane_res * f} texels): raise plane_upsample or coarsen the grid"
            )


FIELD_CONFIG = ("plane_channels", "plane_upsample", "gaussian_grid", "semantic_features", "decoder_hidden",
                "field_from_points", "offset_cells", "scale_range", "init_opacity", "opacity_gain", "colour_from_points",
                "nocs_from_field", "pose_reads_field", "observed_planes", "observed_channels")  # fmt: skip
"""Config fields that only the field (the learnable planes, the Gaussian decoder) reads: a model with
use_field=False has no module they shape, so two no-field configs that differ only here build the same network."""


VARIANT_SWITCHES = {"nocs_from_field": True, "nocs_second_pass": True, "pose_reads_field": True,
                    "field_from_points": True, "pose_heads": "three", "nocs_confidence": True}  # fmt: skip
"""Config switches of the rejected variants, each with the value that turns it on: LEGAU refuses them,
variants.build_model builds them."""


def variant_switches(cfg: Config) -> list[str]:
    """The VARIANT_SWITCHES on in cfg that change the model: field_from_points only with the field (without it there
    is no decoder to write into; the 5,000-step no-field checkpoint, legau_small_nofield_5000.pt, was saved with
    field_from_points on, its default then)."""
    return [s for s, on in VARIANT_SWITCHES.items()
            if getattr(cfg, s) == on and (s != "field_from_points" or cfg.use_field)]  # fmt: skip


# --------------------------------------------------------------------------------------------------
# 2. Building blocks
# --------------------------------------------------------------------------------------------------


def mlp(dims: list[int], norm: bool = True) -> nn.Sequential:
    """Linear layers dims[0] -> ... -> dims[-1], LayerNorm + SiLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers += [nn.LayerNorm(dims[i + 1]), nn.SiLU()] if norm else [nn.SiLU()]
    return nn.Sequential(*layers)


def fourier_features(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """x: (..., d) -> (..., d * 2 * n_freqs): sin and cos of pi 2^k x for k < n_freqs (NeRF's encoding).

    Inputs are O(1): texel centres in [-1, 1] (twice the canonical coordinate), local token centres in units
    of point_scale (a few units across an object). The lowest frequency varies slowly over either range,
    the highest (2^(n_freqs-1) pi) resolves a small fraction of it.
    """
    freqs = math.pi * 2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)  # (F,)
    a = x[..., None] * freqs  # (..., d, F)
    return torch.cat([a.sin(), a.cos()], -1).flatten(-2)


class Attention(nn.Module):
    """Multi-head attention with qk-norm (LayerNorm of each head's q and k, as in VGGT).

    forward(x: (B, S, C), ctx: (B, T, C) or None) -> (B, S, C). With ctx None it is self-attention over
    the S tokens; otherwise the S tokens attend to the T context tokens (cross-attention).
    qk-norm bounds the logits, which keeps attention from saturating early in training.
    """

    def __init__(self, dim: int, n_heads: int):
        super().__init__()
        self.n_heads, self.head_dim = n_heads, dim // n_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.q_norm, self.k_norm = nn.LayerNorm(self.head_dim), nn.LayerNorm(self.head_dim)
        self.proj = nn.Linear(dim, dim)

    def _qkv(self, x: torch.Tensor, ctx: torch.Tensor | None):
        B, S, C = x.shape
        ctx = x if ctx is None else ctx
        q = self.q(x).view(B, S, self.n_heads, self.head_dim).transpose(1, 2)  # (B, H, S, hd)
        k, v = self.kv(ctx).view(B, ctx.shape[1], 2, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return self.q_norm(q), self.k_norm(k), v  # q (B, H, S, hd); k, v (B, H, T, hd)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = self._qkv(x, ctx)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, H, S, hd)
        return self.proj(out.transpose(1, 2).reshape(x.shape))

    def weights(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """The attention map softmax(q k^T / sqrt(hd)), (B, H, S, T), for inspection (notebook 04)."""
        q, k, _ = self._qkv(x, ctx)
        return torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.head_dim), -1)


# --------------------------------------------------------------------------------------------------
# 3. Local embedding: image features at the points + PointNet, grouped into R*R tokens
# --------------------------------------------------------------------------------------------------


@torch.no_grad()
def farthest_point_sample(points: torch.Tensor, m: int) -> torch.Tensor:
    """Indices (B, m) int64 of m farthest-point-sampled points of points (B, N, 3).

    Starts from the point nearest the centroid, then repeatedly takes the point farthest from those taken.
    Every step compares distances only (computed per element, coordinate by coordinate), so the chosen
    *set* does not depend on the points' order; exact distance ties, which have probability zero for real
    depth, go to the lower index.
    """
    B, N, _ = points.shape
    if m >= N:  # every point is a token: nothing to choose
        return torch.arange(N, device=points.device).expand(B, N).clone()
    x, y, z = (c.contiguous() for c in points.unbind(-1))  # (B, N) each: contiguous rows are faster
    cur = (points - points.mean(1, keepdim=True)).square().sum(-1).argmin(1, keepdim=True)  # (B, 1)
    idx = torch.empty(B, m, dtype=torch.long, device=points.device)
    dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    for i in range(m):
        idx[:, i : i + 1] = cur
        d = (x - x.gather(1, cur)).square_() + (y - y.gather(1, cur)).square_() + (z - z.gather(1, cur)).square_()
        torch.minimum(dist, d, out=dist)
        cur = dist.argmax(1, keepdim=True)
    return idx


@torch.no_grad()
def nearest_centres(points: torch.Tensor, centres: torch.Tensor, n: int):
    """The n nearest centres of every point, nearest first, and their inverse-squared-distance weights.

    points: (B, N, 3), centres: (B, M, 3). Returns idx (B, N, n) int64 and w (B, N, n), rows summing to 1
    (PointNet++ feature propagation). idx[..., 0] is the point's Voronoi cell. Distances are computed per
    element (no matrix-product shortcut, whose rounding could depend on the position in the matrix).
    """
    d2 = torch.zeros(points.shape[0], points.shape[1], centres.shape[1], dtype=points.dtype, device=points.device)
    for i in range(3):  # coordinate by coordinate, in place: several times faster than one (B, N, M, 3) tensor
        d2 += (points[..., i].contiguous()[:, :, None] - centres[..., i].contiguous()[:, None]).square_()
    idx, dist = [], []
    for _ in range(n):  # n rounds of min are cheaper than topk for n = 3
        d, i = d2.min(2, keepdim=True)
        idx.append(i)
        dist.append(d)
        d2.scatter_(2, i, float("inf"))
    w = 1.0 / (torch.cat(dist, 2) + 1e-6)
    return torch.cat(idx, 2), w / w.sum(-1, keepdim=True)


class PointEncoder(nn.Module):
    """PointNet with LayerNorm (BatchNorm is fragile at small batch) on centred, scaled points.

    points: (B, N, 3) -> (B, N, C): a shared MLP 3 -> h1 -> h2 per point (h), the max-pooled global feature
    (g), and W [h, g] written as W_h h + W_g g so the global half is projected once per sample, not per point.
    """

    def __init__(self, hidden: tuple, out_dim: int):
        super().__init__()
        h1, h2 = hidden
        self.local = nn.Sequential(mlp([3, h1, h2]), nn.LayerNorm(h2), nn.SiLU())
        self.out_local, self.out_global = nn.Linear(h2, out_dim), nn.Linear(h2, out_dim, bias=False)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        h = self.local(points)  # (B, N, h2)
        return self.out_local(h) + self.out_global(h.amax(1, keepdim=True))  # (B, N, C)


class LocalEmbedding(nn.Module):
    """The paper's local embedding phi_L: image + geometry per point, grouped into M = R*R tokens.

    Paper, sec. 3.4 "Multimodal Representation": F_rgb = F_vis(I) (H' x W' x C), F_pc = F_geo(P) (N x C), and
    "we then sample and align corresponding spatial locations" into phi_L (K x C_f). Here F_rgb is sampled at
    each point's pixel (encoder.sample_features), concatenated with PointEncoder's F_pc and fused by an MLP;
    the paper leaves the grouping open, so the N fused points are pooled into M tokens as described below.

    forward(points (B, N, 3) centred and scaled, img (B, N, C_img) image features at the points) returns
      tokens  (B, M, C): the mean fused feature of each token's Voronoi cell (the points nearer to its
        centre than to any other), plus Fourier features of its centre;
      point_feats (B, N, C): the fused per-point features (the NOCS head's skip connection);
      centre_idx (B, M): the point at each token's centre (farthest point sampling);
      interp (B, N, M): the propagation matrix, each row holding a point's weights on its n_interp nearest
        tokens (zero elsewhere), so that `interp @ tokens` gives per-point features.
    Grouping and propagation are both written as (mostly zero) matrices applied by one batched product:
    on a CPU that is several times faster than gathering neighbours, and it reads as what it is, a fixed
    linear map per sample. Mean rather than max pooling for the same reason (max over cells needs a
    scatter-max, slower here); Voronoi cells use every point exactly once.
    """

    def __init__(self, cfg: Config, img_dim: int):
        super().__init__()
        self.cfg = cfg
        C = cfg.width
        self.points = PointEncoder(cfg.pointnet_hidden, C)
        self.fuse = nn.Sequential(mlp([img_dim + C, C, C]), nn.LayerNorm(C), nn.SiLU())
        self.pos = nn.Linear(3 * 2 * cfg.n_freqs, C)

    def forward(self, points: torch.Tensor, img: torch.Tensor):
        cfg = self.cfg
        B, N, _ = points.shape
        M = cfg.n_local
        f = self.fuse(torch.cat([img, self.points(points)], -1))  # (B, N, C)
        with torch.no_grad():  # which point goes with which token: discrete choices from the positions alone
            centre_idx = farthest_point_sample(points, M)  # (B, M)
            centres = torch.gather(points, 1, centre_idx[..., None].expand(-1, -1, 3))  # (B, M, 3)
            idx, w = nearest_centres(points, centres, cfg.n_interp)  # (B, N, n) each
            interp = f.new_zeros(B, N, M).scatter_(2, idx, w)  # (B, N, M)
            pool = f.new_zeros(B, N, M).scatter_(2, idx[..., :1], 1.0).transpose(1, 2)  # (B, M, N) cell one-hot
            pool = pool / pool.sum(2, keepdim=True).clamp_min(1)  # rows average their cell
        tokens = pool @ f + self.pos(fourier_features(centres, cfg.n_freqs))  # (B, M, C)
        return tokens, f, centre_idx, interp


# --------------------------------------------------------------------------------------------------
# 4. Text embedding
# --------------------------------------------------------------------------------------------------


class TextEmbedding(nn.Module):
    """The category prompt(s) phi_C, projected to the token width.

    Paper, sec. 3.4 "Multimodal Representation": a CLIP text embedding phi_C (1 x C) of the category label.
    Here: the shipped MiniLM embeddings of T prompt variants (text.py), and by default used by adaLN rather
    than by cross-attention to one token (see the module docstring for why).

    text_emb: (B, T, D) sentence embeddings of the category's T prompt variants (prompt 0 is the paper's).
    Returns tokens (B, T', C) for cross-attention (T' = 1 in "cross1" mode, T in "cross" mode) and the
    vector (B, C) of prompt 0 for "adaln" mode. This is the model's only knowledge of the category.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.mode = cfg.text_mode
        self.proj = nn.Sequential(nn.LayerNorm(cfg.text_dim), nn.Linear(cfg.text_dim, cfg.width))

    def forward(self, text_emb: torch.Tensor):
        if self.mode == "cross1":
            text_emb = text_emb[:, :1]
        tokens = self.proj(text_emb)  # (B, T', C)
        return tokens, F.silu(tokens[:, 0])


# --------------------------------------------------------------------------------------------------
# 5. Field embedding: the learnable triplane
# --------------------------------------------------------------------------------------------------

PLANE_AXES = ((0, 1), (0, 2), (1, 2))
"""The (u, v) coordinate axes of the planes xy, xz and yz (EG3D's released code has xy, xz, zx: a bug)."""


def sample_triplane(planes: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """Sum over the planes xy, xz, yz of bilinear samples at the projections of xyz.

    Paper, sec. 3.6 "Gaussians Decoder", eq. 2: psi_k = sum over p in {xy, yz, zx} of Interp(Phi_p, x_k).
    The paper's zx plane is our xz (the same plane, axes swapped); EG3D's released code has no yz plane.

    planes: (B, 3, C, R, R); plane p's texel [j, i] (row j, column i) has its centre at
      (u, v) = ((i + 0.5)/R - 0.5, (j + 0.5)/R - 0.5), where (u, v) = (x, y), (x, z), (y, z) for p = 0, 1, 2.
    xyz: (B, K, 3) canonical coordinates in [-0.5, 0.5]^3. Returns (B, K, C).
    Sampling is bilinear, align_corners=False (texel centres as above), padding_mode="border" (outside the
    outermost texel centres the edge value is held).
    """
    B, P, C, R, _ = planes.shape
    uv = torch.stack([xyz[..., list(a)] for a in PLANE_AXES], 1)  # (B, 3, K, 2)
    grid = (2 * uv).reshape(B * P, 1, -1, 2)  # grid x = u indexes columns, grid y = v indexes rows
    out = F.grid_sample(planes.reshape(B * P, C, R, R), grid, padding_mode="border", align_corners=False)
    return out.view(B, P, C, -1).sum(1).transpose(1, 2)  # (B*3, C, 1, K) -> (B, K, C)


def interp_matrix(coords: torch.Tensor, res: int) -> torch.Tensor:
    """(g, res) 1D linear-interpolation weights from res texel centres to the coordinates coords (g,).

    The same rule as `sample_triplane` along one axis: texel a has its centre at (a + 0.5)/res - 0.5, and
    coordinates beyond the outermost centres take the edge texel (border padding). Rows sum to 1.
    """
    s = ((coords + 0.5) * res - 0.5).clamp(0, res - 1)  # continuous texel index
    a0 = s.floor().long().clamp(max=res - 1)
    a1 = (a0 + 1).clamp(max=res - 1)
    w1 = s - a0
    W = torch.zeros(len(coords), res, dtype=coords.dtype)
    W.scatter_add_(1, a0[:, None], (1 - w1)[:, None])
    return W.scatter_add_(1, a1[:, None], w1[:, None])


def sample_triplane_grid(planes: torch.Tensor, weights: tuple) -> torch.Tensor:
    """`sample_triplane` at every centre of a regular grid, in three small matrix products and one broadcast.

    planes: (B, 3, R, R, C) channels last, [b, p, row j (v), column i (u), c]; weights: (Wx (gx, R), Wy (gy, R),
    Wz (gz, R)) from `interp_matrix`. Returns (B, gx, gy, gz, C). On a grid, bilinear sampling of a plane is
    separable (interpolate the rows, then the columns), and each plane ignores one axis, so
    psi[i, j, k] = A_xy[i, j] + A_xz[i, k] + A_yz[j, k]: the grid costs O(g^2 R) per plane instead of O(g^3).
    """
    Wx, Wy, Wz = weights
    a_xy = torch.einsum("ia,jb,nbac->nijc", Wx, Wy, planes[:, 0])  # (B, gx, gy, C): u = x, v = y
    a_xz = torch.einsum("ia,kb,nbac->nikc", Wx, Wz, planes[:, 1])  # (B, gx, gz, C): u = x, v = z
    a_yz = torch.einsum("ja,kb,nbac->njkc", Wy, Wz, planes[:, 2])  # (B, gy, gz, C): u = y, v = z
    return a_xy[:, :, :, None] + a_xz[:, :, None] + a_yz[:, None]


class TriplaneField(nn.Module):
    """The field embedding Phi_G: three learnable planes of R x R texels with C_F channels.

    Paper, sec. 3.4: Phi_G = {Phi_xy, Phi_yz, Phi_zx} in R^(3 x H_f x W_f x C_f), learnable (one for all
    samples; the transformer makes it sample-specific). Here planes xy, xz, yz (see `sample_triplane`).

    tokens(B) -> (B, 3 R^2, C): each texel is a token, projected from C_F to the width C, plus a fixed 2D
    Fourier encoding of its centre (through a learned linear map), so attention sees the geometry from the
    start; the group embedding that tells the three planes apart is added by the model.
    The decoded planes are sampled with `sample_triplane` (any points) or `sample_triplane_grid` (a grid).
    """

    def __init__(self, cfg: Config):
        super().__init__()
        R, CF = cfg.plane_res, cfg.plane_channels
        self.planes = nn.Parameter(0.02 * torch.randn(3, R, R, CF))  # (3, R, R, C_F): [p, row j, col i]
        self.proj = nn.Linear(CF, cfg.width)
        c = (torch.arange(R) + 0.5) / R - 0.5
        vv, uu = torch.meshgrid(c, c, indexing="ij")  # row j <-> v, column i <-> u
        self.register_buffer("texel_uv", torch.stack([uu, vv], -1).view(R * R, 2), persistent=False)
        self.pos = nn.Linear(2 * 2 * cfg.n_freqs, cfg.width)
        self.n_freqs = cfg.n_freqs

    def tokens(self, batch_size: int) -> torch.Tensor:
        pe = self.pos(fourier_features(2 * self.texel_uv, self.n_freqs))  # (R^2, C), shared by the planes
        t = self.proj(self.planes).flatten(1, 2) + pe  # (3, R^2, C)
        return t.flatten(0, 1).expand(batch_size, -1, -1)  # (B, 3 R^2, C)


# --------------------------------------------------------------------------------------------------
# 6. Backbone: alternating attention
# --------------------------------------------------------------------------------------------------


class AlternatingBlock(nn.Module):
    """One alternating block over the token sequence (paper, sec. 3.5 "Unified Transformer Backbone", eq. 1):

        T' = GlobalAttn(LN(T)) + T,   T'' = LocalAttn(LN(T')) + T',   T+ = CrossAttn(LN(T''), phi_C) + T''.

    Differences: every branch is scaled by LayerScale, an MLP sub-layer follows (VGGT's blocks have one), and
    the text step is adaLN by default (`text_mode`) instead of cross-attention. What runs:

        x = x + GlobalAttn(LN(x))              all G*M tokens of a sample attend to each other
        x = x + LocalAttn(LN(x))               within each group: (B, G*M, C) -> (B*G, M, C), one reshape
        x = x + CrossAttn(LN(x), text)         only in text_mode "cross1"/"cross"
        x = x + MLP(LN(x))

    x: (B, G*M, C) with G groups of M tokens (the planes xy, xz, yz and the local tokens: G = 4, or G = 1
    without the field). Pre-norm, qk-norm, LayerScale (every branch starts scaled by 0.01). In "adaln" mode
    the text vector (B, C) instead sets, per sub-layer, LN(x) (1 + scale) + shift and a gate on the branch:
        x = x + ls (1 + g) f(LN(x) (1 + scale) + shift),
    DiT's adaLN with the gate written as 1 + g behind LayerScale ls. Its linear map starts at zero, so the block
    starts text-blind (scale, shift and g are 0), but not as an identity: the branch is ls f(LN(x)), small
    because ls starts at 0.01. (DiT's adaLN-Zero starts its gate itself at 0, which silences the branch; that is
    not what this computes.)
    """

    def __init__(self, cfg: Config):
        super().__init__()
        C, hidden = cfg.width, int(cfg.mlp_ratio * cfg.width)
        self.mode = cfg.text_mode if cfg.use_text else None
        ls = lambda: nn.Parameter(cfg.layerscale_init * torch.ones(C))  # LayerScale of one branch
        self.norm_global, self.global_attn, self.ls_global = nn.LayerNorm(C), Attention(C, cfg.n_heads), ls()
        self.norm_local, self.local_attn, self.ls_local = nn.LayerNorm(C), Attention(C, cfg.n_heads), ls()
        if self.mode in ("cross1", "cross"):
            self.norm_cross, self.cross_attn, self.ls_cross = nn.LayerNorm(C), Attention(C, cfg.n_heads), ls()
        self.norm_mlp, self.ls_mlp = nn.LayerNorm(C), ls()
        self.mlp = nn.Sequential(nn.Linear(C, hidden), nn.SiLU(), nn.Linear(hidden, C))
        if self.mode == "adaln":  # (shift, scale, gate) for the global, local and MLP sub-layers
            self.ada = nn.Linear(C, 9 * C)
            nn.init.zeros_(self.ada.weight)
            nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, n_groups: int, text_tokens=None, text_vec=None) -> torch.Tensor:
        """x: (B, G*M, C); text_tokens (B, T, C) for the cross modes, text_vec (B, C) for adaln."""
        B, S, C = x.shape
        G, M = n_groups, S // n_groups
        ada = self.ada(text_vec)[:, None].chunk(9, -1) if self.mode == "adaln" else None  # 9 x (B, 1, C)

        def branch(j, norm, fn, ls, h):  # the residual branch j (0 global, 1 local, 2 MLP) of the block
            h = norm(h)
            if ada is not None:
                shift, scale, gate = ada[3 * j : 3 * j + 3]
                return ls * (1 + gate) * fn(h * (1 + scale) + shift)
            return ls * fn(h)

        x = x + branch(0, self.norm_global, self.global_attn, self.ls_global, x)  # over all G*M tokens
        local_attn = lambda h: self.local_attn(h.reshape(B * G, M, C)).reshape(B, S, C)  # within each group
        x = x + branch(1, self.norm_local, local_attn, self.ls_local, x)
        if self.mode in ("cross1", "cross"):
            x = x + self.ls_cross * self.cross_attn(self.norm_cross(x), text_tokens)
        x = x + branch(2, self.norm_mlp, self.mlp, self.ls_mlp, x)
        return x


# --------------------------------------------------------------------------------------------------
# 7. Gaussian decoder
# --------------------------------------------------------------------------------------------------


class PlaneUpsample(nn.Module):
    """One x2 upsampling stage of the decoded planes (LRM's idea; the paper decodes its 32 x 32 planes as they are).

    forward(planes (B, 3, R, R, C) channels last) -> (B, 3, 2R, 2R, C). Each plane is upsampled on its own (the
    three planes are stacked as a batch of 3B images and share the weights):
        out = bilinear_x2(p) + PixelShuffle_x2(Conv3x3(SiLU(p)))  with Conv3x3: C -> 4C,
    a residual around bilinear interpolation whose convolution starts at zero, so an untrained stage is exactly
    bilinear upsampling and the texels it adds learn the detail that one token per eighth of the cube cannot hold.
    Bilinear with align_corners=False keeps `sample_triplane`'s texel-centre convention at every resolution.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, 4 * channels, 3, padding=1)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)
        self.shuffle = nn.PixelShuffle(2)

    def forward(self, planes: torch.Tensor) -> torch.Tensor:
        B, P, R, _, C = planes.shape
        x = planes.reshape(B * P, R, R, C).permute(0, 3, 1, 2)  # (3B, C, R, R)
        up = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = up + self.shuffle(self.conv(F.silu(x)))  # (3B, C, 2R, 2R)
        return x.permute(0, 2, 3, 1).reshape(B, P, 2 * R, 2 * R, C)


def project_to_planes(xyz: torch.Tensor, feats: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Scatter-mean point features into the three planes: the inverse of `sample_triplane`'s read (ConvONet).

    xyz: (B, N, 3) canonical positions in [-0.5, 0.5]^3 (outside: held at the border texel); feats: (B, N, D).
    Returns (mean (B, 3, res, res, D) channels last, [b, p, row j (v), column i (u)] with (u, v) = PLANE_AXES[p] as
    in `sample_triplane`: texel (j, i) of plane p holds the mean feature of the points whose projection falls in it
    (nearest texel), zero where none does; count (B, 3, res, res), how many points fell in each texel).
    """
    B, N, D = feats.shape
    cells = ((xyz + 0.5) * res).floor().long().clamp(0, res - 1)  # (B, N, 3) texel index per axis
    means, counts = [], []
    for a, b in PLANE_AXES:
        k = cells[..., b] * res + cells[..., a]  # (B, N): row v = axis b, column u = axis a
        total = feats.new_zeros(B, res * res, D).scatter_add_(1, k[..., None].expand(-1, -1, D), feats)
        count = feats.new_zeros(B, res * res).scatter_add_(1, k, torch.ones_like(k, dtype=feats.dtype))
        means.append((total / count.clamp_min(1)[..., None]).view(B, res, res, D))
        counts.append(count.view(B, res, res))
    return torch.stack(means, 1), torch.stack(counts, 1)


class ObservedPlanes(nn.Module):
    """The observation as three planes: what this instance's surface looks like where it was seen (ConvONet).

    Not in the paper (Config.observed_planes; ConvONet). The transformer's plane tokens reach the decoder behind the
    trunk's 0.01 gradient factor, shaped for pose, and decoded alone they give each category's average shape: a field
    nearly as close to another instance of its category as to its own (data_samples/results/field.md).
    These planes carry the instance: each observed point, at its predicted canonical position (the NOCS head's
    output, without its gradient, so the field's losses do not move the NOCS), gets a per-point MLP of
    [position, refined token, fused feature, colour]; the features are scatter-averaged into the three planes at
    the decoder's resolution R' (`project_to_planes`), joined by the mean position in each texel (where inside the
    cell the surface was seen: the sub-cell offset) and log(1 + count), and refined by a small U-Net
    (R' -> R'/2 -> R'/4 and back, skip connections; the planes are stacked as a batch and share its weights, a learned
    per-plane bias tells them apart) whose receptive field spans the plane, so the hidden side can be completed from
    the seen one. Its parameters get the field's losses at full weight; the point features it reads come from the
    trunk behind the same factor as the plane tokens (LEGAU.decoder_inputs), so the trunk stays shaped for pose.
    The output layer starts at zero: untrained, the decoder reads the transformer's planes alone.

    forward(xyz (B, N, 3), feats (B, N, F)) -> (B, 3, R', R', C_F) channels last, added to the decoded planes.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        D, CF = cfg.observed_channels, cfg.plane_channels
        self.res = cfg.plane_res * cfg.plane_upsample
        self.point_mlp = mlp([3 + 2 * cfg.width + 3, 2 * D, D])
        self.plane_bias = nn.Parameter(torch.zeros(3, D + 4, 1, 1))
        conv = lambda i, o, s=1: nn.Conv2d(i, o, 3, stride=s, padding=1)  # noqa: E731
        self.top = conv(D + 4, D)  # R'
        self.down1, self.down2 = conv(D, 2 * D, 2), conv(2 * D, 2 * D, 2)  # R'/2, R'/4
        self.up2, self.up1 = conv(4 * D, 2 * D), conv(3 * D, D)  # back to R'/2, then R'
        self.out = nn.Conv2d(D, CF, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        B, res = len(xyz), self.res
        h = self.point_mlp(torch.cat([xyz, feats], -1))  # (B, N, D)
        mean, count = project_to_planes(xyz, torch.cat([h, xyz], -1), res)  # (B, 3, R', R', D + 3), (B, 3, R', R')
        x = torch.cat([mean, torch.log1p(count)[..., None]], -1).permute(0, 1, 4, 2, 3)  # (B, 3, D + 4, R', R')
        x = (x + self.plane_bias).flatten(0, 1)  # (3B, D + 4, R', R')
        up = lambda t: F.interpolate(t, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        x0 = F.silu(self.top(x))
        x1 = F.silu(self.down1(x0))
        x2 = F.silu(self.down2(x1))
        x1 = F.silu(self.up2(torch.cat([up(x2), x1], 1)))
        x0 = F.silu(self.up1(torch.cat([up(x1), x0], 1)))
        return self.out(x0).view(B, 3, -1, res, res).permute(0, 1, 3, 4, 2)  # (B, 3, R', R', C_F)


class GaussianDecoder(nn.Module):
    """Feature Gaussians from the refined triplane, in the canonical cube [-0.5, 0.5]^3.

    Paper, sec. 3.6 "Gaussians Decoder", eq. 3: {mu_k, sigma_k, alpha_k, q_k, c_k, f_k} = MLP_dec(psi_k), with
    psi_k from eq. 2 at K grid centres x_k. The form is kept (planes -> eq. 2's sum of bilinear reads -> an MLP per
    centre); the differences, each because one token per eighth of the cube cannot hold an object's shape:
    - Upsampling (LRM): the R x R refined plane tokens, projected to C_F channels, pass through
      log2(plane_upsample) `PlaneUpsample` stages (8 -> 16 texels by default) before eq. 2 reads them, and the
      grid is 16^3 (the paper: 32 x 32 planes read as they are, 131,072 Gaussians).
    - mu_k is the grid centre plus a bounded offset (not a free position), each attribute goes through a bounded
      activation, and the colour is a residual around the observed points' mean colour (the paper leaves the
      activations open).
    - The observation (Config.observed_planes, `ObservedPlanes`): the observed points, placed at their predicted
      NOCS, are scattered into three planes of their own, refined by a small U-Net and added to the decoded planes,
      so the field reads this instance and not only the category's average (the paper's planes are learned tokens
      refined by attention alone).
    Training also gives the field a 3D target from the mesh (losses.shape_losses): the paper supervises it by
    rendering alone. What it returns:

    forward(plane_tokens: (B, 3, R, R, C), base_colour, points) = attributes(planes(plane_tokens) [+ observed(*points)],
    base_colour), a dict of (B, K, .) tensors:
      means (B, K, 3)      grid centre + offset, |offset| <= offset_cells cells per axis (tanh bound)
      quats (B, K, 4)      (w, x, y, z), normalize(raw + (1, 0, 0, 0)): identity at initialisation
      scales (B, K, 3)     linear, cell * (lo + (hi - lo) sigmoid(raw)), with cell the geometric-mean cell side
      opacities (B, K)     sigmoid(opacity_gain raw + logit(init_opacity)): mostly transparent at initialisation;
                           the gain lets opacity move faster than the other attributes (3DGS gives opacity its
                           own, much larger learning rate), so the silhouette is learned before the field fades
      colors (B, K, 3)     sigmoid(raw + logit(base colour)), RGB in [0, 1]: a residual around the observed points'
                           mean colour (as translation is a residual around their centroid); grey without it
      features (B, K, C_f) linear (None when semantic_features is off)
    The K centres are a regular gx x gy x gz grid (`centres`, (K, 3), x slowest, z fastest), where the triplane is
    sampled by `sample_triplane_grid` (equal to `sample_triplane` at the centres, much cheaper). The last layer
    is zero-initialised, so every Gaussian starts identical (centred in its cell, 0.6 cell wide, opacity
    0.1, in the base colour), except the feature rows, which get a small random init: a cosine loss has no useful gradient
    at an all-zero feature.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.build_planes(cfg)
        gx, gy, gz = cfg.gaussian_grid
        axes = [(torch.arange(g) + 0.5) / g - 0.5 for g in (gx, gy, gz)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).view(-1, 3)  # (K, 3)
        self.register_buffer("centres", centres, persistent=False)
        self.register_buffer("cell", 1.0 / torch.tensor([gx, gy, gz], dtype=torch.float32), persistent=False)
        for name, a in zip("xyz", axes):  # the fixed bilinear weights from texels to the grid, per axis
            self.register_buffer(f"w{name}", interp_matrix(a, cfg.plane_res * cfg.plane_upsample), persistent=False)
        self.n_feat = cfg.feature_dim if cfg.semantic_features else 0
        self.mlp = mlp([cfg.plane_channels, cfg.decoder_hidden, cfg.decoder_hidden], norm=False)
        self.act = nn.SiLU()
        self.out = nn.Linear(cfg.decoder_hidden, 3 + 4 + 3 + 1 + 3 + self.n_feat)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        if self.n_feat:
            nn.init.normal_(self.out.weight[-self.n_feat :], std=0.1)

    def build_planes(self, cfg: Config) -> None:
        """The layers of `planes`: the projection of the tokens to C_F channels, the upsampling stages and the
        observation's planes. (A method so that a subclass can add layers to the planes whose initialisation is drawn
        here, before the MLP's.)"""
        self.to_planes = nn.Sequential(nn.LayerNorm(cfg.width), nn.Linear(cfg.width, cfg.plane_channels))
        self.upsample = nn.ModuleList(
            PlaneUpsample(cfg.plane_channels) for _ in range(int(math.log2(cfg.plane_upsample)))
        )
        self.observed = ObservedPlanes(cfg) if cfg.observed_planes else None

    def planes(self, plane_tokens: torch.Tensor) -> torch.Tensor:
        """The decoded planes that eq. 2 reads: (B, 3, R, R, C) refined tokens -> (B, 3, R', R', C_F), channels last,
        R' = R plane_upsample (projected to C_F, then each `PlaneUpsample` stage)."""
        planes = self.to_planes(plane_tokens)  # (B, 3, R, R, C_F)
        for up in self.upsample:  # (B, 3, R', R', C_F) -> (B, 3, 2R', 2R', C_F), each plane on its own
            planes = up(planes)
        return planes

    def forward(self, plane_tokens: torch.Tensor, base_colour: torch.Tensor | None = None, points=None) -> dict:
        """plane_tokens (B, 3, R, R, C); base_colour (B, 3) in (0, 1) or None: the colour every Gaussian starts from
        (the observed points' mean colour, Config.colour_from_points), else grey 0.5; points (Config.observed_planes):
        (xyz (B, N, 3) the points' predicted canonical positions, feats (B, N, 2C + 3)), from `observed_points`."""
        planes = self.planes(plane_tokens)
        if self.observed is not None:
            if points is None:
                raise ValueError("Config.observed_planes: the decoder needs points=(xyz, feats) (LEGAU passes them)")
            planes = planes + self.observed(*points)
        return self.attributes(planes, base_colour)

    def attributes(self, planes: torch.Tensor, base_colour: torch.Tensor | None = None) -> dict:
        """Eq. 2 at the K grid centres of the decoded planes (B, 3, R', R', C_F), then eq. 3: the attribute MLP and
        the activations -> the dict that `forward` returns."""
        cfg = self.cfg
        B = planes.shape[0]
        psi = sample_triplane_grid(planes, (self.wx, self.wy, self.wz)).reshape(B, -1, planes.shape[-1])  # (B, K, C_F)
        raw = self.out(self.act(self.mlp(psi)))  # (B, K, 14 + C_f)
        off, q, s, o, c, f = raw.split([3, 4, 3, 1, 3, self.n_feat], -1)
        lo, hi = cfg.scale_range
        cell = self.cell.prod() ** (1 / 3)
        return dict(
            means=self.centres + torch.tanh(off) * cfg.offset_cells * self.cell,
            quats=F.normalize(q + q.new_tensor([1.0, 0.0, 0.0, 0.0]), dim=-1),
            scales=cell * (lo + (hi - lo) * torch.sigmoid(s)),
            opacities=torch.sigmoid(cfg.opacity_gain * o[..., 0] + math.log(cfg.init_opacity / (1 - cfg.init_opacity))),
            colors=torch.sigmoid(c if base_colour is None else c + torch.logit(base_colour.clamp(0.02, 0.98))[:, None]),
            features=f if self.n_feat else None,
        )


# --------------------------------------------------------------------------------------------------
# 8. NOCS and pose heads
# --------------------------------------------------------------------------------------------------


class NOCSHead(nn.Module):
    """NOCS per point from the refined local tokens.

    Paper, sec. 3.7 "NOCS and Pose Decoders", eq. 5: X_hat = MLP_nocs(t_L), X_hat in R^(N x 3). Differences: the
    M refined tokens are interpolated to the N points first, the MLP also reads each point's pre-transformer
    feature, and its output is a residual around the cube's centre 0.5.

    forward(point_tokens (B, N, C) refined tokens interpolated to the points, point_feats (B, N, C) the
    pre-transformer fused features (skip connection: the tokens are coarse, the points are not))
    -> nocs (B, N, 3), 0.5 + MLP(.): a residual around the cube's centre (untrained, it scatters around 0.5).
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.mlp = mlp([2 * cfg.width, cfg.head_hidden, cfg.head_hidden, 3])

    def forward(self, point_tokens: torch.Tensor, point_feats: torch.Tensor) -> torch.Tensor:
        return 0.5 + self.mlp(torch.cat([point_tokens, point_feats], -1))


class PoseHead(nn.Module):
    """Rotation (6D), translation and size from concat[MLP(tokens), MLP(NOCS), MLP(points)].

    Paper, sec. 3.7 "NOCS and Pose Decoders": eq. 6 f_pose = concat[MLP(t_L), MLP(X_hat), MLP(P)]; eq. 7
    R = [r1_hat, r2_hat, r1_hat x r2_hat], (r1, r2) = MLP_R(f_pose); eq. 8 t = MLP_t(f_pose), s = MLP_s(f_pose).
    Differences: f_pose is per point and pooled (below); R is decoded y-first (geometry.rotation_6d_to_matrix);
    t and s are residuals from the points' centroid and the category's mean size (GPV-Pose, AG-Pose).

    forward(tokens (B, M, C) refined local tokens, interp (B, N, M) the local embedding's propagation matrix,
    nocs (B, N, 3), points (B, N, 3) centred and scaled) -> (rot6d (B, 6), dt (B, 3), ds (B, 3)).
    MLP(tokens) runs on the M tokens (the paper's local embeddings) and is then interpolated to the N points
    like the tokens themselves (M << N: cheaper than running it per point). Per point, the three MLPs' outputs
    are concatenated and mixed by a linear layer
    before pooling, so that a point's NOCS and its position meet (that pairing is what fixes the rotation).
    A linear layer after an MLP's last linear layer is one linear layer, so concat + mix is written as
    the sum of the three MLPs with 2H outputs: W [a; b; c] = W_a a + W_b b + W_c c, with no concatenated
    copy. The mixed features are max- and mean-pooled over the points (order-independent) and mapped to
    12 numbers. rot6d = raw + (1, 0, 0, 0, 1, 0), the identity's 6D, so decoding never starts from a near-zero
    vector; dt and ds (network units) start at exactly zero. The model turns them into
    t = centroid + point_scale dt and size = mean_size + point_scale ds. forward = regress(pool(...)): `pool` is
    eq. 6 pooled, (B, 4H); `regress` the output layers, eqs. 7-8, which `build_output` builds (the paper's separate
    MLP_R, MLP_t, MLP_s are a variant: variants.ThreePoseHeads).
    """

    def __init__(self, cfg: Config):
        super().__init__()
        H = cfg.pose_hidden
        self.from_tokens = mlp([cfg.width, H, 2 * H], norm=False)
        self.from_nocs = mlp([3, H, 2 * H], norm=False)
        self.from_points = mlp([3, H, 2 * H], norm=False)
        self.build_output(cfg)
        self.register_buffer("rot6d_identity", torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), persistent=False)

    def build_output(self, cfg: Config) -> None:
        """The layers of `regress`: one MLP to 12 numbers, the rows of dt and ds zero-initialised. (A method so that a
        subclass can build other output layers, drawn here, after the pooled features' MLPs.)"""
        H = cfg.pose_hidden
        self.out = mlp([4 * H, 2 * H, 12])
        nn.init.zeros_(self.out[-1].weight[6:])
        nn.init.zeros_(self.out[-1].bias[6:])

    def forward(self, tokens, interp, nocs, points):
        return self.regress(self.pool(tokens, interp, nocs, points))

    def pool(self, tokens, interp, nocs, points) -> torch.Tensor:
        """f_pose per point (eq. 6), max- and mean-pooled over the points: (B, 4H)."""
        f = interp @ self.from_tokens(tokens)  # (B, N, 2H)
        f = f + self.from_nocs(nocs - 0.5) + self.from_points(points)
        f = F.silu(f)  # (B, N, 2H) = SiLU(mix(concat[MLP(tokens), MLP(NOCS), MLP(points)]))
        return torch.cat([f.amax(1), f.mean(1)], -1)  # (B, 4H)

    def regress(self, pooled: torch.Tensor):
        """pooled (B, 4H) -> (rot6d (B, 6), dt (B, 3), ds (B, 3)): eqs. 7-8."""
        raw = self.out(pooled)  # (B, 12)
        return raw[:, :6] + self.rot6d_identity, raw[:, 6:9], raw[:, 9:12]


# --------------------------------------------------------------------------------------------------
# 9. LEGAU
# --------------------------------------------------------------------------------------------------


@dataclass
class LEGAUOutput:
    """Everything the model predicts for a batch of B samples (N points, K Gaussians, M = R*R local tokens)."""

    nocs: torch.Tensor  # (B, N, 3) NOCS of each input point, ~[0, 1]
    rot6d: torch.Tensor  # (B, 6) raw 6D rotation [a1 (x column), a2 (y column)]
    rotation: torch.Tensor  # (B, 3, 3) rot6d decoded y-first: object (canonical) to camera
    translation: torch.Tensor  # (B, 3) metres, camera frame: the bounding-box centre
    size: torch.Tensor  # (B, 3) metres, bounding-box side lengths
    local_tokens: torch.Tensor  # (B, M, C) refined local tokens
    local_index: torch.Tensor  # (B, M) int64: the point at the centre of each local token
    plane_tokens: torch.Tensor | None = None  # (B, 3, R, R, C) refined triplane (xy, xz, yz); None without field
    # the Gaussians, canonical frame (cube [-0.5, 0.5]^3), ready for splat.rasterize; None without the field
    means: torch.Tensor | None = None  # (B, K, 3)
    quats: torch.Tensor | None = None  # (B, K, 4) unit, (w, x, y, z)
    scales: torch.Tensor | None = None  # (B, K, 3) linear, canonical units
    opacities: torch.Tensor | None = None  # (B, K) in (0, 1)
    colors: torch.Tensor | None = None  # (B, K, 3) in (0, 1)
    features: torch.Tensor | None = None  # (B, K, C_f); None also when semantic_features is off
    nocs_log_b: torch.Tensor | None = None  # (B, N) log of each point's NOCS error scale: the variant
    # Config.nocs_confidence, in variants.py; None in this model. estimators.py and train.py read it.
    extras: dict = field(default_factory=dict)  # anything else a caller asked to inspect


@dataclass
class LEGAUTokens:
    """The token sequence that enters the first alternating block, with what the heads reuse (`LEGAU.tokens`)."""

    sequence: torch.Tensor  # (B, G*M, C) [plane xy | plane xz | plane yz | local], group embeddings added
    n_groups: int  # what forward passes to every block as G: [xy, xz, yz, local] = 4 with the field, 1 without
    points: torch.Tensor  # (B, N, 3) the points centred on their centroid and divided by Config.point_scale
    centroid: torch.Tensor  # (B, 3) metres: the translation is predicted relative to it
    point_feats: torch.Tensor  # (B, N, C) fused per-point features (the NOCS head's skip connection)
    centre_idx: torch.Tensor  # (B, M) int64: the point at the centre of each local token
    interp: torch.Tensor  # (B, N, M) propagation matrix from the M local tokens back to the N points
    point_rgb: torch.Tensor  # (B, N, 3) the crop's colour at each point's pixel
    text_tokens: torch.Tensor | None = None  # (B, T, C) for the cross modes
    text_vec: torch.Tensor | None = None  # (B, C) for adaln


def scale_grad(x: torch.Tensor, factor: float) -> torch.Tensor:
    """x in the forward pass; factor * (incoming gradient) in the backward pass.

    Written as x.detach() + factor (x - x.detach()): the value is exactly x, and the only path that carries a
    gradient is multiplied by factor. factor = 1 returns x itself (no extra nodes), factor = 0 detaches.
    """
    if factor == 1.0:
        return x
    if factor == 0.0:
        return x.detach()
    d = x.detach()
    return d + factor * (x - d)


def observed_points(out, t, point_tokens: torch.Tensor, rows, field_grad_scale: float) -> tuple:
    """What `ObservedPlanes` reads: the points where the NOCS head puts them, with what the network knows of them.

    xyz (B, N, 3) = the predicted NOCS - 0.5, without its gradient (the field's losses must not move the NOCS);
    feats (B, N, 2C + 3) = [refined token, fused point feature, colour], behind the trunk's gradient factor like the
    plane tokens. Both are kept in out.extras["field_points"] (training's second decode reads them again) and returned
    for the rendered rows: ((xyz[rows], feats[rows]),), the decoder's extra argument.
    """
    xyz = out.nocs.detach() - 0.5  # where the points sit in the canonical frame: the NOCS, without its gradient
    feats = torch.cat([point_tokens, t.point_feats, t.point_rgb], -1)  # (B, N, 2C + 3)
    out.extras["field_points"] = (xyz, feats)
    return ((xyz[rows], scale_grad(feats[rows], field_grad_scale)),)


class LEGAU(nn.Module):
    """The LEGAU network: forward(batch) -> LEGAUOutput.

    `batch` is a data.Batch or any object with the attributes that `check_batch` reads. The frozen image
    encoder (encoder.load_image_encoder(cfg.image_encoder), or the module passed as `image_encoder`) runs under
    no_grad and stays in eval mode; its features can also be passed precomputed as `image_features`
    (B, C_img, H', W') to skip it (they can be cached: the encoder never changes).
    With `point_rgb` each point's image feature is extended by the crop's colour at its pixel (3 numbers): the
    paper's DINOv2 features carry colour, the small stand-in CNN's features carry less of it (it was pretrained for masks,
    NOCS and category, not colour), and the field's Gaussians can learn their colours only from what the
    tokens carry. With `colour_from_points` the Gaussians' colours are residuals around the points' mean
    observed colour: the first model, without it, learned one dark grey for every object (README, "Deviations from the paper").
    With use_text the category reaches the network only through the text embedding; the size residual
    is added to the category's mean size (looked up by id, the one place the id is read). With use_text off the
    category enters only through that mean size.
    A Config that switches on a variant (`variant_switches`) is refused here: variants.build_model builds any Config.
    """

    # the classes of the decoder and heads it builds (a subclass can swap them; the order below fixes the init)
    decoder_class, nocs_head_class, pose_head_class = GaussianDecoder, NOCSHead, PoseHead

    def __init__(self, cfg: Config, image_encoder: nn.Module | None = None):
        super().__init__()
        on = variant_switches(cfg)  # a variant's parts are subclasses in variants.py
        _check(not on or type(self) is not LEGAU, f"Config {on}: a variant; build it with variants.build_model")
        self.cfg = cfg
        if image_encoder is None:
            from .encoder import load_image_encoder

            image_encoder = load_image_encoder(cfg.image_encoder)
        for p in image_encoder.parameters():
            p.requires_grad_(False)
        self.image_encoder = image_encoder.eval()
        C = cfg.width
        if cfg.mean_sizes is None:
            from .categories import mean_sizes

            sizes = torch.as_tensor(mean_sizes(), dtype=torch.float32)
        else:
            sizes = torch.as_tensor(cfg.mean_sizes, dtype=torch.float32)
        _check(
            sizes.shape == (cfg.n_categories, 3),
            f"Config.mean_sizes must be (n_categories={cfg.n_categories}, 3) metres, got {tuple(sizes.shape)}",
        )
        self.register_buffer("mean_sizes", sizes)
        self.local = LocalEmbedding(cfg, image_encoder.out_dim + (3 if cfg.point_rgb else 0))
        self.text = TextEmbedding(cfg) if cfg.use_text else None
        self.field = TriplaneField(cfg) if cfg.use_field else None
        self.group_embed = nn.Parameter(0.02 * torch.randn(4, C))  # planes xy, xz, yz, local tokens
        self.blocks = nn.ModuleList(AlternatingBlock(cfg) for _ in range(cfg.n_blocks))
        self.norm = nn.LayerNorm(C)
        self.gaussians = self.decoder_class(cfg) if cfg.use_field else None
        self.nocs_head = self.nocs_head_class(cfg)
        self.pose_head = self.pose_head_class(cfg)

    def train(self, mode: bool = True) -> LEGAU:
        super().train(mode)
        self.image_encoder.eval()  # frozen: its normalisation statistics never switch to training mode
        return self

    def num_params(self, trainable: bool = True) -> int:
        """Trainable parameters (trainable=True) or the frozen image encoder's (trainable=False)."""
        ps = self.parameters() if trainable else self.image_encoder.parameters()
        return sum(p.numel() for p in ps if p.requires_grad == trainable)

    def forward(
        self,
        batch,
        image_features: torch.Tensor | None = None,
        field_grad_scale: float = 1.0,
        field_rows: int | None = None,
    ) -> LEGAUOutput:
        """batch: rgb (B, 3, H, W), points (B, N, 3), uv (B, N, 2), category_id (B,), text_emb (B, T, D)
        (checked by `check_batch`); image_features: optional (B, C_img, H', W') encoder output for batch.rgb.
        field_grad_scale: the factor on the gradient that the Gaussian decoder sends back into the shared trunk
        (the refined plane tokens); the forward values are unchanged, and the decoder itself gets its full
        gradient. 1 is the plain multi-task sum, 0 a stop-gradient; training's loss balancing sets it
        (`LossWeights.render_to_trunk`, see losses.py). The learnable planes enter the trunk as tokens, so their
        share of the rendered gradient is scaled with the trunk's.
        field_rows: decode the Gaussians of the first field_rows samples only (None: all B). Training uses it: the
        decoder's cost grows with the samples (8 of them: 42-46 ms of a 340 ms step, step_cost.md), and its losses
        need only a few samples per step.
        Returns a LEGAUOutput (shapes in its definition; the Gaussians have field_rows rows when it is given)."""
        t = self.tokens(batch, image_features)  # the embeddings, assembled into one sequence
        x = t.sequence
        for blk in self.blocks:
            x = blk(x, t.n_groups, t.text_tokens, t.text_vec)
        x = self.norm(x)  # (B, G*M, C) the refined sequence [planes | local]
        out, point_tokens = self.heads(batch, t, x)
        if self.field is not None:
            self.decode_field(out, t, x, point_tokens, field_grad_scale, field_rows)
        return out

    def heads(self, batch, t: LEGAUTokens, x: torch.Tensor) -> tuple[LEGAUOutput, torch.Tensor]:
        """NOCS and pose from the refined sequence x (B, G*M, C) -> (the output without the Gaussians,
        point_tokens (B, N, C): the refined local tokens propagated to the points)."""
        local = x[:, -self.cfg.n_local :]  # (B, M, C) refined local embedding
        point_tokens = t.interp @ local  # (B, N, C) refined tokens propagated to the points
        nocs = self.nocs_head(point_tokens, t.point_feats)
        rot6d, dt, ds = self.pose_head(local, t.interp, nocs, t.points)
        return self.pose_output(batch, t, local, nocs, rot6d, dt, ds), point_tokens

    def pose_output(self, batch, t: LEGAUTokens, local, nocs, rot6d, dt, ds, extras=None) -> LEGAUOutput:
        """The heads' raw outputs as a LEGAUOutput: rot6d decoded y-first, t = centroid + point_scale dt,
        size = the category's mean size + point_scale ds."""
        cfg = self.cfg
        return LEGAUOutput(
            nocs=nocs,
            rot6d=rot6d,
            rotation=rotation_6d_to_matrix(rot6d, y_first=True),
            translation=t.centroid + cfg.point_scale * dt,
            size=self.mean_sizes[batch.category_id] + cfg.point_scale * ds,
            local_tokens=local,
            local_index=t.centre_idx,
            extras={} if extras is None else extras,
        )

    def decode_field(self, out: LEGAUOutput, t: LEGAUTokens, x, point_tokens, field_grad_scale, field_rows) -> None:
        """Fill out's plane tokens and (unless field_rows == 0) the Gaussians of the first field_rows samples,
        decoded from the refined planes behind `scale_grad(., field_grad_scale)` (see `forward`)."""
        cfg = self.cfg
        B, R, M = len(x), cfg.plane_res, cfg.n_local
        out.plane_tokens = x[:, : 3 * M].view(B, 3, R, R, -1)
        if field_rows == 0:
            return
        base = t.point_rgb.mean(1) if cfg.colour_from_points else None  # (B, 3)
        rows = slice(0, B if field_rows is None else field_rows)
        planes = scale_grad(out.plane_tokens[rows], field_grad_scale)
        out.extras["base_colour"] = base  # (B, 3) or None: what the decoder's colours are residuals around
        more = self.decoder_inputs(out, t, point_tokens, rows, field_grad_scale)
        for k, v in self.gaussians(planes, None if base is None else base[rows], *more).items():
            setattr(out, k, v)

    def decoder_inputs(self, out, t, point_tokens, rows, field_grad_scale) -> tuple:
        """What the Gaussian decoder reads besides the planes and the base colour: with Config.observed_planes the
        observed points at their predicted NOCS (`observed_points`), else nothing."""
        return observed_points(out, t, point_tokens, rows, field_grad_scale) if self.cfg.observed_planes else ()

    def tokens(self, batch, image_features: torch.Tensor | None = None) -> LEGAUTokens:
        """The first stage of `forward`: the embeddings assembled into one token sequence (a LEGAUTokens).

        The local embedding (frozen image features at the points' pixels, PointNet on the centred points, Voronoi
        pooling into M tokens), the field's 3 M plane tokens with their group embeddings, and the text, before
        any alternating block. `forward` starts with exactly this call.
        """
        cfg = self.cfg
        check_batch(batch, cfg, image_features)
        rgb, points, uv = batch.rgb, batch.points, batch.uv
        B, _, H, W = rgb.shape
        M = cfg.n_local

        # local embedding: frozen image features at the points' pixels, PointNet on the centred points
        with torch.no_grad():
            feats = self.image_encoder(rgb) if image_features is None else image_features
            img = sample_features(feats, uv, (H, W))  # (B, N, C_img), bilinear at the pixel centres
            point_rgb = sample_features(rgb, uv, (H, W))  # (B, N, 3) the colour at each point's pixel
            if cfg.point_rgb:  # the pixel's own colour: the small frozen CNN keeps only about half of it
                img = torch.cat([img, point_rgb], -1)  # (B, N, C_img + 3)
        centroid = points.mean(1)  # (B, 3): translation is predicted relative to it
        p = (points - centroid[:, None]) / cfg.point_scale  # (B, N, 3)
        local, point_feats, centre_idx, interp = self.local(p, img)

        # token sequence: [plane xy | plane xz | plane yz | local], each group M tokens
        groups = [local + self.group_embed[3]]
        if self.field is not None:  # each plane is a group of its own: local attention runs within xy, xz, yz, local
            planes = self.field.tokens(B).view(B, 3, M, -1) + self.group_embed[:3, None]
            groups = [*planes.unbind(1), *groups]
        x = torch.cat(groups, 1)  # (B, G*M, C)
        text_tokens, text_vec = self.text(batch.text_emb) if self.text is not None else (None, None)
        return LEGAUTokens(
            x, len(groups), p, centroid, point_feats, centre_idx, interp, point_rgb, text_tokens, text_vec
        )


# --------------------------------------------------------------------------------------------------
# 10. Input checks (LEGAU.tokens runs check_batch first)
# --------------------------------------------------------------------------------------------------


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


_INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def check_batch(batch, cfg: Config, image_features: torch.Tensor | None = None) -> None:
    """Raise a ValueError naming the field and the expected shape unless `batch` is a valid model input.

    Reads rgb (B, 3, H, W) float, points (B, N, 3) float finite with N = cfg.n_points, uv (B, N, 2) float
    finite, category_id (B,) integer in [0, n_categories), and text_emb (B, T, D = cfg.text_dim) float when the
    text is used (it may be absent otherwise); and precomputed image_features (B, C_img, h, w) if given.
    """
    need = {
        "rgb": "(B, 3, H, W) float image in [0, 1]",
        "points": f"(B, {cfg.n_points}, 3) float camera-frame metres",
        "uv": f"(B, {cfg.n_points}, 2) float pixel coordinates",
        "category_id": "(B,) int64 category index",
    }
    if cfg.use_text:
        need["text_emb"] = f"(B, T, {cfg.text_dim}) float prompt embeddings"
    for name, what in need.items():
        _check(isinstance(getattr(batch, name, None), torch.Tensor), f"batch.{name} must be a tensor {what}")
    rgb, pts, uv, cat = batch.rgb, batch.points, batch.uv, batch.category_id
    _check(rgb.ndim == 4 and rgb.shape[1] == 3, f"batch.rgb must be {need['rgb']}, got shape {tuple(rgb.shape)}")
    B = rgb.shape[0]
    for name, t, tail in (("points", pts, (cfg.n_points, 3)), ("uv", uv, (cfg.n_points, 2))):
        _check(
            t.ndim == 3 and t.shape[0] == B and tuple(t.shape[1:]) == tail,
            f"batch.{name} must be {need[name]} with B = {B}, got shape {tuple(t.shape)} (Config.n_points = {cfg.n_points})",
        )
    for name in ("rgb", "points", "uv") + (("text_emb",) if cfg.use_text else ()):
        t = getattr(batch, name)
        _check(t.is_floating_point(), f"batch.{name} must be a float tensor, got dtype {t.dtype}")
    _check(
        bool(torch.isfinite(pts).all()),
        "batch.points contains NaN or inf: drop invalid depth before sampling the points",
    )
    _check(bool(torch.isfinite(uv).all()), "batch.uv contains NaN or inf")
    _check(
        cat.shape == (B,) and cat.dtype in _INT_DTYPES,
        f"batch.category_id must be {need['category_id']} with B = {B}, got shape {tuple(cat.shape)} dtype {cat.dtype}",
    )
    bad = cat[(cat < 0) | (cat >= cfg.n_categories)]
    _check(
        bad.numel() == 0,
        f"batch.category_id has {bad.tolist()} outside the registry's [0, {cfg.n_categories}): use categories.category_id(name)",
    )
    if cfg.use_text:
        txt = batch.text_emb
        _check(
            txt.ndim == 3 and txt.shape[0] == B and txt.shape[1] >= 1 and txt.shape[2] == cfg.text_dim,
            f"batch.text_emb must be {need['text_emb']} with B = {B}, got shape {tuple(txt.shape)}",
        )
    if image_features is not None:
        _check(
            image_features.ndim == 4 and image_features.shape[0] == B,
            f"image_features must be the encoder's (B = {B}, C_img, h, w) map, got shape {tuple(image_features.shape)}",
        )
