"""Variants of LEGAU that a study tried and rejected, and `build_model`, which builds the model of any Config.

model.py holds the model that ships. Each variant here is a switch of `model.Config` (off by default; checkpoints
store it, and `checkpoints.ADDED_SWITCHES` fills it in for files older than the switch) and a subclass of a part of
model.py. `build_model(cfg)` returns the plain `model.LEGAU` when no switch is on (`model.variant_switches`) and
`CoupledLEGAU` otherwise; everything that builds a model from a Config goes through it (training, checkpoint loading,
the benches), so a checkpoint of a variant still loads, and the ablation's arms `nocs_from_field`, `nocs_second_pass`,
`pose_reads_field`, `front` and `no_field_front` (ablate.ARMS, trained by train.train) still train. What each is, and
what the study found (data_samples/results/):

- `nocs_from_field` (`SecondPassNOCSHead`): a second NOCS pass reads the decoded planes at each point's first estimate
  and corrects it. Screened at 1,200 steps on val, two seeds (couplings.md, screening_1200.md): 5deg2cm -1.0 points
  against the recipe that shipped then (today's `template` arm), within both intervals; two seeds of one arm differ by 7.5 to 9.2 points.
- `nocs_second_pass` (`SecondPassNOCSHead`): its control, the same second pass fed the first estimate instead of the
  field: -2.2 points. Its laptop gain (+3.6) equals nocs_from_field's, so that gain is the extra pass, not the field.
- `pose_reads_field` (`FieldPoseHead`): the pose head also reads the decoded planes at 4^3 centres of the whole cube,
  the hidden side included (for partial views): -1.3 points. No coupling helped pose; none entered the recipe.
- `field_from_points` (`PointsDecoder`, `project_to_planes`): the observed points' features are scatter-averaged into
  the decoded planes at their predicted NOCS (ConvONet). At 800 steps on val over two seeds (field.md), the means
  differ by less than two seeds of one arm do (with it against without: Chamfer 0.0385 against 0.0373, 10deg5cm
  0.652 against 0.658).
- `observed_planes` was one of them (`ObservedPlanes`, screened with two ways of training the Gaussians' means,
  field.md); with `LossWeights.means_without_colour` it ships, in model.py, and is no longer a variant.
- `pose_heads="three"` (`ThreePoseHeads`): the paper's separate MLP_R, MLP_t, MLP_s (eqs. 7-8), each with its own
  hidden layer on the pooled features, in place of the one MLP that outputs all 12 numbers. Rejected:
  data_samples/results/front_pose.md (screened together with `pose_length` and `rotation_form` on val at 5,000
  steps, 2 seeds: 5deg2cm +0.8 points, p[-1.6, +3.2], not real).
- `nocs_confidence` (`NOCSConfidence`): a per-point log b, the scale of each point's NOCS error, from the NOCS head's
  inputs detached, for the confidence-weighted Umeyama (estimators.py's `nocs_weighted` and `fused` read
  LEGAUOutput.nocs_log_b); trained by `losses.confidence_loss` alone (train.loss_terms) and clipped on its own
  (train.OWN_CLIP), so the rest of the network trains exactly as without it (it cannot change the head). Rejected:
  data_samples/results/front_pose.md (its estimators lost to the head on val: 5deg2cm nocs_weighted 58.9 / 62.0,
  fused 72.2 / 71.2, head 74.1 / 74.0; tune-pose chose the head on both seeds). Its NLL, e / b + log b, is
  negative once the error is below 1/e, so a run with it logs a negative total (the curves' log axis drops it).

The two couplings and the control start as the model without them (their added last layer is zero-initialised: for
the same weights an untrained coupling returns the plain model's outputs); field_from_points adds to the planes from
the start. Every variant's extra layers are built where model.py builds the part they extend (LEGAU's
`decoder_class`, `nocs_head_class`, `pose_head_class`, `GaussianDecoder.build_planes`, `PoseHead.build_output`; the
confidence head last, after the pose head, under the state_dict prefix `nocs_confidence.`), so its random
initialisation, its state_dict keys and their order are those of the model.py that had these switches inline: old
checkpoints load, and a run trained then is reproduced bit for bit (tests/test_variants.py checks both against
fingerprints recorded with that code).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .model import (
    LEGAU,
    Config,
    GaussianDecoder,
    NOCSHead,
    PoseHead,
    interp_matrix,
    mlp,
    observed_points,
    project_to_planes,
    sample_triplane,
    sample_triplane_grid,
    variant_switches,
)


def build_model(cfg: Config, image_encoder: nn.Module | None = None) -> LEGAU:
    """The model cfg describes: `model.LEGAU` when no variant switch is on (`model.variant_switches`), else
    `CoupledLEGAU`.

    image_encoder: the frozen image encoder (None: the one cfg.image_encoder names). The random initialisation is
    drawn from torch's global generator, as LEGAU(cfg) draws it (seed it first for a reproducible model).
    """
    cls = CoupledLEGAU if variant_switches(cfg) else LEGAU
    return cls(cfg, image_encoder=image_encoder)


# --------------------------------------------------------------------------------------------------
# nocs_from_field, nocs_second_pass: a second NOCS pass
# --------------------------------------------------------------------------------------------------


class SecondPassNOCSHead(NOCSHead):
    """The NOCS head with a second pass (Config.nocs_from_field, or its control Config.nocs_second_pass).

    A coupling of the field to the correspondence, the paper's "participates in fusion" made concrete:
    `correct(nocs, point_tokens, point_feats, planes)` reads the decoded planes at each point's first estimate
    (`sample_triplane` at nocs - 0.5, the position without its gradient: the field says what the canonical shape
    holds there, and the correction, not the sampling position, learns from it) and adds MLP([token, feature,
    field]) to the estimate. Its last layer starts at zero, so the untrained second pass returns the first. The
    NOCS loss reaches the planes, and through them the trunk's plane tokens, at full weight; training supervises
    both passes (train.loss_terms: the mean of the two NOCS losses, from LEGAUOutput.extras["nocs_first"]).
    The control (`planes=None`) is the same second pass, the same size and the same supervision, fed the first
    estimate itself (nocs - 0.5, without its gradient) instead of the field.
    """

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        extra = cfg.plane_channels if cfg.nocs_from_field else 3
        self.second = mlp([2 * cfg.width + extra, cfg.head_hidden, cfg.head_hidden, 3])
        nn.init.zeros_(self.second[-1].weight)
        nn.init.zeros_(self.second[-1].bias)

    def correct(self, nocs, point_tokens, point_feats, planes=None) -> torch.Tensor:
        """nocs (B, N, 3) first estimate; planes (B, 3, R', R', C_F) decoded, channels last, or None (the control:
        the estimate itself is the extra input) -> nocs (B, N, 3)."""
        if planes is None:
            f = nocs.detach() - 0.5  # (B, N, 3)
        else:
            f = sample_triplane(planes.permute(0, 1, 4, 2, 3), nocs.detach() - 0.5)  # (B, N, C_F)
        return nocs + self.second(torch.cat([point_tokens, point_feats, f], -1))


# --------------------------------------------------------------------------------------------------
# pose_reads_field: the pose head reads the whole cube
# --------------------------------------------------------------------------------------------------


class FieldPoseHead(PoseHead):
    """The pose head that also reads the decoded planes over the whole cube (Config.pose_reads_field).

    A coupling for partial views: the field holds the whole canonical shape, the points only its visible side.
    forward(..., field) with field (B, 3, R', R', C_F), the decoded planes, read at the FIELD_READ^3 centres of a
    regular grid over the cube; MLP([feature, centre]) per centre is max- and mean-pooled and added, through a
    linear layer that starts at zero, to the pooled point features (`PoseHead.pool`) before the output layers
    (`PoseHead.regress`). The pose loss reaches the planes at full weight.
    """

    FIELD_READ = 4  # the field is read at 4^3 = 64 centres of the canonical cube

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        H, g = cfg.pose_hidden, self.FIELD_READ
        a = (torch.arange(g) + 0.5) / g - 0.5
        centres = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), -1).view(-1, 3)  # (64, 3), x slowest
        self.register_buffer("read_centres", centres, persistent=False)
        self.register_buffer("read_weights", interp_matrix(a, cfg.plane_res * cfg.plane_upsample), persistent=False)
        self.from_field = mlp([cfg.plane_channels + 3, H, 2 * H], norm=False)
        self.field_mix = nn.Linear(4 * H, 4 * H)
        nn.init.zeros_(self.field_mix.weight)
        nn.init.zeros_(self.field_mix.bias)

    def forward(self, tokens, interp, nocs, points, field):
        pooled = self.pool(tokens, interp, nocs, points)  # (B, 4H)
        W = self.read_weights
        psi = sample_triplane_grid(field, (W, W, W)).flatten(1, 3)  # (B, 64, C_F), the whole cube
        c = self.read_centres.expand(len(psi), -1, -1)
        g = F.silu(self.from_field(torch.cat([psi, c], -1)))  # (B, 64, 2H)
        return self.regress(pooled + self.field_mix(torch.cat([g.amax(1), g.mean(1)], -1)))


# --------------------------------------------------------------------------------------------------
# pose_heads="three": the paper's MLP_R, MLP_t, MLP_s
# --------------------------------------------------------------------------------------------------


class ThreePoseHeads(PoseHead):
    """The pose head with the paper's three output MLPs (Config.pose_heads="three"; eqs. 7-8 as written).

    MLP_R, MLP_t and MLP_s each have their own hidden layer on the pooled features (`PoseHead.pool`), in place of the
    one MLP to 12 numbers. As there, rot6d = raw + the identity's 6D, and dt and ds start at exactly zero (the last
    layers of MLP_t and MLP_s are zero-initialised).
    """

    def build_output(self, cfg: Config) -> None:
        H = cfg.pose_hidden
        self.out_R, self.out_t, self.out_s = mlp([4 * H, 2 * H, 6]), mlp([4 * H, 2 * H, 3]), mlp([4 * H, 2 * H, 3])
        for m in (self.out_t, self.out_s):
            nn.init.zeros_(m[-1].weight)
            nn.init.zeros_(m[-1].bias)

    def regress(self, pooled: torch.Tensor):
        return self.out_R(pooled) + self.rot6d_identity, self.out_t(pooled), self.out_s(pooled)


class FieldThreePoseHeads(ThreePoseHeads, FieldPoseHead):
    """pose_reads_field with pose_heads="three": FieldPoseHead's forward, ThreePoseHeads' output layers."""


# --------------------------------------------------------------------------------------------------
# nocs_confidence: how far each point's NOCS can be trusted
# --------------------------------------------------------------------------------------------------


class NOCSConfidence(nn.Module):
    """How far each point's NOCS can be trusted: log b per point, for the confidence-weighted Umeyama.

    Not in the paper (its pose comes from the regression head alone). forward(point_tokens (B, N, C),
    point_feats (B, N, C)) -> log_b (B, N), an MLP on the NOCS head's own inputs, detached: it is trained by
    `losses.confidence_loss` (the Laplace NLL of the NOCS error) and by nothing else, so the trunk, the NOCS and
    the pose learn exactly as without it (its gradient is also clipped on its own, train.clip_gradients). Its last
    layer starts at zero with the bias at log(0.05): every point starts at b = 0.05 NOCS units, about the trained
    error (the untrained one is 3-4 times that: the NLL's first steps raise b). `geometry.weighted_pose_from_nocs` weighs a point by
    exp(-2 log b) = 1 / b^2.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.mlp = mlp([2 * cfg.width, cfg.head_hidden, 1])
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.constant_(self.mlp[-1].bias, math.log(0.05))

    def forward(self, point_tokens: torch.Tensor, point_feats: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([point_tokens, point_feats], -1).detach())[..., 0]


# --------------------------------------------------------------------------------------------------
# field_from_points: the observation written into the decoded planes (model.project_to_planes)
# --------------------------------------------------------------------------------------------------


class PointsDecoder(GaussianDecoder):
    """The Gaussian decoder that also writes the observation into its planes (Config.field_from_points; ConvONet).

    Each observed point's features (its refined token, its fused feature, its colour; a linear map to C_F) are
    scatter-averaged into the upsampled planes at its predicted canonical position (`project_to_planes`; the NOCS
    head's output, without its gradient, so the field's losses do not move the NOCS), spread by a 3 x 3 convolution
    and added before eq. 2 reads the planes. The transformer's planes carry the category and what the tokens
    exchanged; these texels carry where this instance's surface was seen.

    forward(plane_tokens, base_colour, points) with points = (xyz (B, N, 3) the points' predicted canonical
    positions, feats (B, N, 2C + 3)), which CoupledLEGAU passes (and keeps in LEGAUOutput.extras["field_points"]).
    """

    def build_planes(self, cfg: Config) -> None:
        super().build_planes(cfg)
        CF = cfg.plane_channels
        self.from_points = nn.Linear(2 * cfg.width + 3, CF)  # [refined token, fused point feature, colour]
        self.points_context = nn.Conv2d(CF, CF, 3, padding=1)  # spreads the evidence to neighbouring texels

    def forward(self, plane_tokens: torch.Tensor, base_colour: torch.Tensor | None = None, points=None) -> dict:
        if points is None:
            raise ValueError(
                "Config.field_from_points: the decoder needs points=(xyz, feats) (CoupledLEGAU passes them)"
            )
        planes = self.planes(plane_tokens)
        Rf = planes.shape[2]
        obs = project_to_planes(points[0], self.from_points(points[1]), Rf)[0]  # (B, 3, R', R', C_F)
        obs = self.points_context(obs.flatten(0, 1).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return self.attributes(planes + obs.reshape(planes.shape), base_colour)


# --------------------------------------------------------------------------------------------------
# The model with the variants
# --------------------------------------------------------------------------------------------------


class CoupledLEGAU(LEGAU):
    """LEGAU with the parts its variant switches replace (`build_model` builds it when one is on).

    The parts are built where LEGAU builds its own (the class properties below), so the random initialisation is
    drawn in the same order; the NOCS confidence (Config.nocs_confidence) is built last, after everything LEGAU
    builds, so every other parameter's initialisation is the same with it or without it. `forward` is LEGAU's; its
    stages `heads` and `decoder_inputs` are overridden with four additions, each under its switch: the decoded planes computed for the heads
    (`GaussianDecoder.planes` of the refined plane tokens, with the NOCS and pose losses' full gradient) and the NOCS
    head's second pass; the planes passed to the pose head; the confidence's log b (LEGAUOutput.nocs_log_b); the
    points passed to the decoder. With every switch off it computes exactly what LEGAU does (tests/test_variants.py).
    """

    def __init__(self, cfg: Config, image_encoder: nn.Module | None = None):
        super().__init__(cfg, image_encoder=image_encoder)
        self.nocs_confidence = NOCSConfidence(cfg) if cfg.nocs_confidence else None  # last: the others' init is kept

    @property
    def decoder_class(self):
        return PointsDecoder if self.cfg.field_from_points else GaussianDecoder

    @property
    def nocs_head_class(self):
        return SecondPassNOCSHead if self.cfg.nocs_from_field or self.cfg.nocs_second_pass else NOCSHead

    @property
    def pose_head_class(self):
        if self.cfg.pose_heads == "three":
            return FieldThreePoseHeads if self.cfg.pose_reads_field else ThreePoseHeads
        return FieldPoseHead if self.cfg.pose_reads_field else PoseHead

    def heads(self, batch, t, x):
        """As `LEGAU.heads`; extras also hold "nocs_first" (B, N, 3), the first NOCS pass (nocs_from_field,
        nocs_second_pass), and the output `nocs_log_b` (nocs_confidence)."""
        cfg = self.cfg
        B, R, M = len(x), cfg.plane_res, cfg.n_local
        local = x[:, -M:]  # (B, M, C) refined local embedding
        point_tokens = t.interp @ local  # (B, N, C) refined tokens propagated to the points
        nocs = self.nocs_head(point_tokens, t.point_feats)
        decoded = None  # the decoded planes, when a coupling reads them (the NOCS and pose losses reach them fully)
        if cfg.nocs_from_field or cfg.pose_reads_field:
            decoded = self.gaussians.planes(x[:, : 3 * M].view(B, 3, R, R, -1))
        extras = {}
        if cfg.nocs_from_field or cfg.nocs_second_pass:
            extras["nocs_first"] = nocs  # (B, N, 3) the first pass; training supervises both
            nocs = self.nocs_head.correct(nocs, point_tokens, t.point_feats, decoded if cfg.nocs_from_field else None)
        field = (decoded,) if cfg.pose_reads_field else ()
        rot6d, dt, ds = self.pose_head(local, t.interp, nocs, t.points, *field)
        out = self.pose_output(batch, t, local, nocs, rot6d, dt, ds, extras)
        if self.nocs_confidence is not None:
            out.nocs_log_b = self.nocs_confidence(point_tokens, t.point_feats)
        return out, point_tokens

    def decoder_inputs(self, out, t, point_tokens, rows, field_grad_scale) -> tuple:
        """As `LEGAU.decoder_inputs`; with field_from_points the decoder reads the points at their NOCS as
        ObservedPlanes does (the same extras "field_points")."""
        if not self.cfg.field_from_points:
            return super().decoder_inputs(out, t, point_tokens, rows, field_grad_scale)
        return observed_points(out, t, point_tokens, rows, field_grad_scale)
