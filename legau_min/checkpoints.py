"""Checkpoint files: `save_checkpoint` (atomic), `read_checkpoint`, `load_checkpoint` (clear errors).

A checkpoint is one torch.save'd dict with a format tag and a version (`files.read_tagged` checks both), the
model `Config` (as `dataclasses.asdict`, its mean sizes filled in, so loading needs no shape code), the image
encoder's config, the full state dict (the frozen encoder's weights included: the file is self-contained),
the step, the `TrainConfig`, the optimiser state and any extra keys. Training writes them; evaluation,
prediction and the demo only read them, so this module imports the model but not training.
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import torch

from .distributed import strip_module_prefix
from .encoder import ConvEncoder, EncoderConfig, freeze
from .errors import BadFile, BadInput
from .files import atomic_write, read_tagged
from .model import FIELD_CONFIG, LEGAU, Config
from .variants import build_model

CKPT_FORMAT = "legau_min.checkpoint"
CKPT_VERSION = 3  # bump when the file layout or the model changes: older files then fail to load with a clear message
# 2: Config.opacity_gain, point_rgb, colour_from_points (a version-1 file would load them as defaults that it was not trained with)
# 3: local attention in four groups (xy, xz, yz, local; version 2 ran it in two), Config.plane_upsample and the
#    16^3 grid (a version-2 file would load with a decoder it was not trained with)
RETRAIN = (
    "python -m legau_min train --config small --data data/legau_small --out runs/legau_small --steps 20000 --threads 1 "
    "--val-every 500"
)
ADDED_SWITCHES = {"nocs_from_field": False, "nocs_second_pass": False, "pose_reads_field": False, "pose_heads": "one",
                  "nocs_confidence": False, "observed_planes": False, "observed_channels": 16}  # fmt: skip
"""Config fields added after version 3 whose value in an older file is known: the switches were off (they add
modules; a file without them has none), so a missing one takes this value instead of failing."""
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "data_samples" / "legau_small.pt"


def config_from_dict(cls, d: dict, what: str, path):
    """Rebuild a dataclass from its saved `asdict` (lists back to tuples); a clear error for unknown fields."""
    known = {f.name for f in fields(cls)}
    if cls is Config:
        d = {**{k: v for k, v in ADDED_SWITCHES.items() if k not in d}, **d}
    unknown, missing = sorted(set(d) - known), sorted(known - set(d))
    if unknown:
        raise BadFile(
            f"{path}: its {what} has fields {unknown} that this code's {cls.__name__} does not know: it was "
            "written by another version of legau_min; retrain it or use the matching code"
        )
    if missing:  # a default would describe a model the file was not trained as
        raise BadFile(f"{path}: its {what} lacks the fields {missing} of this code's {cls.__name__}: it was written "
                      f"by an older legau_min; train a new one with `{RETRAIN}`")  # fmt: skip

    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    return cls(**{k: tup(v) for k, v in d.items()})


def save_checkpoint(path, model: LEGAU, step: int, tc=None, optimizer=None, **extra) -> None:
    """Write the model (and optionally the optimiser) atomically: a temp file in the same folder, os.replace.

    tc: the run's `train.TrainConfig` (any dataclass), stored as a dict; `extra`: more keys (e.g. elapsed time).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg_d = asdict(model.cfg)
    cfg_d["mean_sizes"] = [list(map(float, r)) for r in model.mean_sizes.tolist()]
    enc_cfg = getattr(model.image_encoder, "cfg", None)
    blob = {
        "format": CKPT_FORMAT,
        "version": CKPT_VERSION,
        "model_config": cfg_d,
        "encoder_config": asdict(enc_cfg) if enc_cfg is not None else None,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "step": int(step),
        "train_config": asdict(tc) if tc is not None else None,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "torch": str(torch.__version__),
        **extra,
    }
    with atomic_write(path) as f:
        torch.save(blob, f)


def read_checkpoint(path) -> dict:
    """The raw checkpoint dict, after checking that it is a complete legau_min checkpoint of this version."""
    path = Path(path)
    fix = (f"train one with `{RETRAIN}` (README, Reproduce; the shipped one is {SHIPPED_CHECKPOINT}); a truncated "
           "copy: copy it again")  # fmt: skip
    blob = read_tagged(path, CKPT_FORMAT, CKPT_VERSION, "checkpoint", fix)
    for key in ("model_config", "state_dict", "step"):
        if key not in blob:
            raise BadFile(f"{path} lacks '{key}': an incomplete checkpoint")
    return blob


def load_checkpoint(path, expect_config: Config | None = None) -> tuple[LEGAU, dict]:
    """Build the model a checkpoint describes and load its weights -> (model in eval mode, the raw dict).

    expect_config: if given, every field must match the file's config, else a BadInput lists the fields that
    differ (e.g. resuming a `tiny` run with `--config small`). When neither has a field (use_field False), the
    fields only the field reads (model.FIELD_CONFIG) are not compared: they build no module there, and a default
    that changed since (observed_planes) must not stop a no-field run from resuming.
    """
    blob = read_checkpoint(path)
    cfg = config_from_dict(Config, blob["model_config"], "model config", path)
    if expect_config is not None:
        mine, theirs = asdict(expect_config), asdict(cfg)
        skip = {"mean_sizes", *(FIELD_CONFIG if not (mine["use_field"] or theirs["use_field"]) else ())}
        diff = [k for k in mine if k not in skip and _norm(mine[k]) != _norm(theirs[k])]
        if diff:
            detail = ", ".join(f"{k}: file {theirs[k]!r} vs requested {mine[k]!r}" for k in diff)
            raise BadInput(f"{path} was trained with another model config ({detail}); use a new --out")
    enc = None
    if blob.get("encoder_config") is not None:
        enc = freeze(ConvEncoder(config_from_dict(EncoderConfig, blob["encoder_config"], "encoder config", path)))
    model = build_model(cfg, image_encoder=enc)  # a variant's file builds its variant (variants.py)
    try:
        model.load_state_dict(strip_module_prefix(blob["state_dict"]))  # a DDP-saved file too
    except RuntimeError as e:
        raise BadFile(
            f"{path}: its weights do not fit the model its config describes (written by another version of "
            f"model.py?); retrain it. Details: {' '.join(str(e).split())[:400]}"
        ) from e
    model.recommended_refine = blob.get("refine")  # refine.RECORD_KEY: what `--refine auto` uses (tune-refine)
    model.recommended_pose_from = blob.get("pose_from")  # what `--pose-from auto` uses (estimators.resolve_pose_from)
    return model.eval(), blob


def _norm(v):
    return tuple(_norm(x) for x in v) if isinstance(v, (list, tuple)) else v
